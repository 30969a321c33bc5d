"""What ``nnctl reproduce list`` prints: each ID's one-line description and its expected run
time (seconds, a warm numba cache), in thesis order (:func:`chapter_key`).

The descriptions are the reproductions' own titles; the times are the wall times
``nnctl reproduce ID`` recorded in docs/results/ID.md before those files dropped their wall-time
line (a 2-core machine; a first run adds the kernel compile). Kept here, not in the generated
files, so regenerating docs/results never changes them.
"""
from __future__ import annotations

import re

CATALOG = {
    'table-6.2-readings': ('Table 6.2 under each reading (printed eta)',
        None),
    'ch3': ('Chapter 3: neural identification and direct/indirect inverse control',
        5),
    'fig-4.12': ('Errors versus hidden neurons n_H (alpha = 0.9, eta = 0.01): w(0) = 0 (thesis) and uniform +-0.5 (seed 0)',
        53),
    'fig-4.13': ('Errors versus update rate eta (alpha = 0.9, n_H = 6, w(0) = 0)',
        34),
    'fig-5.10': ('Optimal eta and E_c versus PD-gain factor, RCT I vs FEL I (Fig. 5.10 family K_D = 10A, K_P = 25A^2; Fig. 5.16 family K_P = 50A, K_D = 20A); circle, second cycle',
        5),
    'fig-6.7': ('NN outputs per compensation location (Schemes 1-4)',
        1),
    'fig-7.12': ('TBNNIC, circle on the 45-degree tilted surface (Task 2)',
        3),
    'fig-7.15': ('TBNNIC, flat wall, stiffness (7.43), k_e identified from the sensed force (7.29)',
        10),
    'fig-7.16': ('TBNNIC, circle on the tilted surface, stiffness (7.43), identification method',
        6),
    'fig-7.18': ('PBNNIC, Task 1 (flat wall) under several k_e (Table 7.1)',
        6),
    'fig-7.19': ('PBNNIC, Task 2 (circle, tilted surface) under several k_e (Table 7.2)',
        8),
    'fig-7.27': ('Nonlinear impedance, no uncertainty, estimated surface outside (dx_e < 0)',
        5),
    'fig-7.29': ('Nonlinear impedance, no uncertainty, estimated surface inside (dx_e > 0)',
        4),
    'fig-7.34': ('Time-varying force tracking under the stiffness steps (7.85), nonlinear impedance',
        3),
    'fig-7.41': ('Simple robust NN force control, flat surface',
        4),
    'fig-7.43': ('Simple robust NN force control, sinusoidal surface',
        4),
    'fig-7.9': ('TBNNIC, flat wall: sine in z with 5 N along x (Task 1)',
        3),
    'fig-8.10': ("Force tracking on the crack with x_e' = 0",
        1),
    'fig-8.11': ('Force tracking on the crack with the adaptive law (8.18)',
        3),
    'fig-8.12': ('Force tracking on the crack with the adaptive law (8.18)',
        3),
    'fig-8.13': ('Robust adaptive impedance on the sinusoidal surface',
        2),
    'fig-8.14': ('Robust adaptive impedance on the sinusoidal surface',
        2),
    'fig-8.9': ('Force tracking with different environment position inaccuracies dx_e (8.45)',
        3),
    'table-4.1': ("Tracking errors after convergence (eta = 0.01, alpha = 0.9, n_H = 6, w(0) = 0); Ishiguro's BR and Craig's gamma optimized",
        6),
    'table-4.2': ('Performances with different inputs and trajectories (eta = 0.01, alpha = 0.9, n_H = 6, w(0) = 0)',
        5),
    'table-4.3': ('Circle tracking errors during the second iteration, inverse control (Jacobian approach; eta optimized)',
        2),
    'table-4.4': ('Composite tracking errors during the second iteration, inverse control (Jacobian approach; eta optimized)',
        4),
    'table-4.5': ('Circular tracking errors during the second iteration, feedback-error approach (K_D = 50, K_P = 625; eta optimized)',
        2),
    'table-4.6': ('Circular tracking errors during the second iteration, feedback-error approach (K_D = 10, K_P = 25; eta optimized)',
        2),
    'table-4.7': ('Scheme B (feedback-error) with the training signals v, v_PD, v_P, circle, second iteration (eta optimized)',
        3),
    'table-4.7s': ('Summary of the model-based schemes (the second Table 4.7): E_p for circle and composite (eta optimized)',
        12),
    'table-5.1': ('Circular tracking errors during the second iteration (eta optimized, alpha = 0.9, K_D = 50, K_P = 625)',
        3),
    'table-5.2': ('Composite tracking errors during the second iteration (eta optimized, alpha = 0.9, K_D = 50, K_P = 625)',
        4),
    'table-5.3': ('Tracking errors during the second iteration (K_D = 10, K_P = 25; eta optimized)',
        2),
    'table-5.5': ('Circle tracking errors during the second iteration (K_D = 200, K_P = 500; eta optimized)',
        4),
    'table-5.6': ('Composite tracking errors during the second iteration (K_D = 200, K_P = 500; eta optimized)',
        9),
    'table-5.7': ('Tracking errors during the second iteration (K_D = 20, K_P = 50; eta optimized)',
        7),
    'table-6.1': ('Circular trajectory tracking errors after convergence (eta as printed, alpha = 0.9, n_H = 6, w(0) = 0)',
        28),
    'table-6.2': ('Model-based approach with different filters of Scheme 4 (eta as printed, alpha = 0.9)',
        6),
    'table-6.3': ('Non-model approach, circular tracking errors during the second iteration (eta as printed, alpha = 0.9)',
        3),
}


def chapter_key(rid: str):
    """Sort key: by chapter and number (fig-7.9 before fig-7.43), tables before figures within a
    chapter; IDs without a number (ch3) at their chapter's start."""
    m = re.match(r"^(table|fig)-(\d+)\.(\d+)(.*)$", rid)
    if m:
        return (int(m.group(2)), 1 if m.group(1) == "table" else 2, int(m.group(3)), m.group(4))
    m = re.match(r"^ch(\d+)$", rid)
    if m:
        return (int(m.group(1)), 0, 0, "")
    return (99, 0, 0, rid)
