# User documentation: `mkdocs serve` (live preview) or `mkdocs build --strict` (what
# tests/test_docs.py runs, warnings as errors). Needs mkdocs and mkdocstrings[python];
# mkdocs-material is optional (without it: `mkdocs build -t mkdocs`).
site_name: firmware_py
site_description: >-
  Neural-network controllers for robot manipulators (S. Jung, 1996) on a 3-joint PUMA 560:
  simulation, reproduction of the thesis, HIL and deployment.
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: false

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - attr_list
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true

validation:
  nav:
    omitted_files: info
    not_found: warn
  links:
    not_found: warn
    anchors: info
    unrecognized_links: info

nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Architecture: architecture.md
  - Model and trajectories:
      - Robot model: model.md
      - Any serial arm (URDF): arms.md
      - Trajectories and metrics: trajectories.md
  - Controllers:
      - Baseline controllers: controllers.md
      - Neural-network schemes: schemes.md
      - Cartesian and force control: force.md
      - Stability bounds: stability.md
  - Running:
      - The real-time executive: executive.md
      - Parameter sweeps: sweep.md
      - Drivers and HIL: hil.md
      - Calibration: calibration.md
      - Reliability and faults: reliability.md
      - Deployment: deploy.md
      - Wire protocols: protocols.md
  - Results:
      - "The given tables at the printed eta": reproduction.md
      - "Baseline controllers": results/baseline.md
      - "Chapter 3 (identification, inverse control)": results/ch3.md
      - "Table 4.1": results/table-4.1.md
      - "Table 4.2": results/table-4.2.md
      - "Table 4.3": results/table-4.3.md
      - "Table 4.4": results/table-4.4.md
      - "Table 4.5": results/table-4.5.md
      - "Table 4.6": results/table-4.6.md
      - "Table 4.7": results/table-4.7.md
      - "Table 4.7s": results/table-4.7s.md
      - "Fig. 4.12": results/fig-4.12.md
      - "Fig. 4.13": results/fig-4.13.md
      - "Table 5.1": results/table-5.1.md
      - "Table 5.2": results/table-5.2.md
      - "Table 5.3": results/table-5.3.md
      - "Table 5.5": results/table-5.5.md
      - "Table 5.6": results/table-5.6.md
      - "Table 5.7": results/table-5.7.md
      - "Fig. 5.10": results/fig-5.10.md
      - "Table 6.1": results/table-6.1.md
      - "Table 6.2": results/table-6.2.md
      - "Table 6.3": results/table-6.3.md
      - "Fig. 6.7": results/fig-6.7.md
      - "Fig. 7.9": results/fig-7.9.md
      - "Fig. 7.12": results/fig-7.12.md
      - "Fig. 7.15": results/fig-7.15.md
      - "Fig. 7.16": results/fig-7.16.md
      - "Fig. 7.18": results/fig-7.18.md
      - "Fig. 7.19": results/fig-7.19.md
      - "Fig. 7.27": results/fig-7.27.md
      - "Fig. 7.29": results/fig-7.29.md
      - "Fig. 7.34": results/fig-7.34.md
      - "Fig. 7.41": results/fig-7.41.md
      - "Fig. 7.43": results/fig-7.43.md
      - "Fig. 8.9": results/fig-8.9.md
      - "Fig. 8.10": results/fig-8.10.md
      - "Fig. 8.11": results/fig-8.11.md
      - "Fig. 8.12": results/fig-8.12.md
      - "Fig. 8.13": results/fig-8.13.md
      - "Fig. 8.14": results/fig-8.14.md
  - API reference: api.md
