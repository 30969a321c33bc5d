"""The layers of the house and the rules between them (docs/architecture.md).

From the bottom up:

1. foundations: ``firmware_py.errors``, ``firmware_py._jit``, ``firmware_py.model``,
   ``firmware_py.nn``, ``firmware_py.rt`` (no I/O);
2. ``drivers``: the hardware interfaces and their CAN and serial implementations;
3. the firmware proper: the rest of ``firmware_py`` (controllers, force, cartesian, stability,
   executive, safety, telemetry, checkpoint, config, calibration-file format, ``system``: the
   wiring that builds a running system from a deployment config);
4. ``calibration``: the procedures, written against the driver interfaces and the firmware;
5. ``hil``: the emulated world and the harness that runs the deployed wiring against it;
6. ``lab``: offline simulation, reproductions, sweeps, benchmarks, plots;
7. ``nnctl``: the command line, one module per subcommand, imported on demand.

A module may import only its own layer and the layers below. Every import counts, including
the ones inside functions (a lazy import is still a dependency). There is no import circle
between modules, nor between packages (the units one level below the top: ``firmware_py.force``,
``drivers.can_drives``, ...). No function in firmware_py, drivers, calibration or hil is longer
than 150 lines.
"""
from __future__ import annotations

import ast
import pathlib
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOP = ("firmware_py", "drivers", "calibration", "hil", "lab", "nnctl")
FOUNDATIONS = ("firmware_py.errors", "firmware_py._jit", "firmware_py.model", "firmware_py.nn",
               "firmware_py.rt")
LAYER_NAMES = {1: "foundations", 2: "drivers", 3: "firmware", 4: "calibration", 5: "hil", 6: "lab",
               7: "nnctl"}
MAX_FUNCTION_LINES = 150
LENGTH_CHECKED = ("firmware_py", "drivers", "calibration", "hil")


def layer(module: str) -> int | None:
    """The layer of a dotted module name of ours, or None for a module that is not ours."""
    top = module.split(".")[0]
    if top not in TOP:
        return None
    if module == "firmware_py" or any(module == f or module.startswith(f + ".") for f in FOUNDATIONS):
        return 1
    return {"drivers": 2, "firmware_py": 3, "calibration": 4, "hil": 5, "lab": 6, "nnctl": 7}[top]


def module_name(path: pathlib.Path, root: pathlib.Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool):
    """(line, candidates) for every import anywhere in ``source``: ``import a.b`` gives
    ``[a.b]``; ``from a import b`` gives ``[a.b, a]``, the first that is a module of ours counts
    (importing a submodule runs its package's ``__init__`` too, but that is not a dependency on
    the package: every submodule import does it)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, [a.name]) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            out += [(node.lineno, [f"{target}.{a.name}", target]) for a in node.names]
    return out


def scan(root: pathlib.Path = ROOT):
    """{module: [(line, imported module of ours)]} for every module of the six packages."""
    files = {}
    for top in TOP:
        for p in sorted((root / top).rglob("*.py")):
            files[module_name(p, root)] = p
    known = set(files)
    graph = {}
    for mod, p in files.items():
        deps = set()
        for line, candidates in imports_of(p.read_text(), mod, p.name == "__init__.py"):
            if candidates[0].split(".")[0] not in TOP:
                continue
            target = next((c for c in candidates if c in known), candidates[-1])
            while target not in known and "." in target:   # import a.b.name: the module a.b
                target = target.rsplit(".", 1)[0]
            if target in known and target != mod:
                deps.add((line, target))
        graph[mod] = sorted(deps)
    return files, graph


def wrong_direction(files, graph):
    bad = []
    for mod, deps in graph.items():
        for line, target in deps:
            if layer(target) > layer(mod):
                bad.append(f"{files[mod].relative_to(ROOT)}:{line}: {mod} ({LAYER_NAMES[layer(mod)]}) "
                           f"imports {target} ({LAYER_NAMES[layer(target)]})")
    return bad


def cycles(edges: dict) -> list:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(edges.get(root, ())))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(edges.get(w, ()))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def unit(module: str) -> str:
    """The package a module belongs to, one level below the top (``firmware_py.force``)."""
    return ".".join(module.split(".")[:2])


def module_cycles(graph):
    return cycles({m: {t for _, t in deps} for m, deps in graph.items()})


def package_cycles(graph):
    edges = {}
    for m, deps in graph.items():
        edges.setdefault(unit(m), set()).update(unit(t) for _, t in deps if unit(t) != unit(m))
    return cycles(edges)


def long_functions(files):
    out = []
    for mod, p in files.items():
        if mod.split(".")[0] not in LENGTH_CHECKED:
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    out.append(f"{p.relative_to(ROOT)}:{node.lineno}: {node.name} has {n} lines")
    return out


FILES, GRAPH = scan()


def test_every_module_is_in_a_layer():
    assert FILES, "no modules found"
    assert all(layer(m) is not None for m in FILES)


def test_no_import_goes_up_a_layer():
    assert wrong_direction(FILES, GRAPH) == []


def test_no_import_circle_between_modules():
    assert module_cycles(GRAPH) == []


def test_no_import_circle_between_packages():
    assert package_cycles(GRAPH) == []


def test_no_function_over_150_lines():
    assert long_functions(FILES) == []


# ---------------------------------------------------------------- the checks themselves can fail
def _tree(tmp_path, files: dict):
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))
    for top in TOP:
        (tmp_path / top).mkdir(exist_ok=True)
        (tmp_path / top / "__init__.py").touch()
    return scan(tmp_path)


def test_a_lazy_upward_import_is_caught(tmp_path):
    files, graph = _tree(tmp_path, {
        "hil/__init__.py": "",
        "hil/plant.py": "X = 1\n",
        "firmware_py/executive.py": "def f():\n    from hil.plant import X\n    return X\n",
    })
    global ROOT
    old, ROOT = ROOT, tmp_path
    try:
        bad = wrong_direction(files, graph)
    finally:
        ROOT = old
    assert len(bad) == 1 and "firmware_py.executive (firmware) imports hil.plant (hil)" in bad[0]


@pytest.mark.parametrize("importer, imported, ok", [
    ("drivers.can_drives", "firmware_py.errors", True),
    ("drivers.can_drives", "firmware_py.safety", False),       # drivers see only the foundations
    ("firmware_py.rt.ring", "firmware_py.executive", False),   # foundations see nothing above
    ("firmware_py.system.deploy", "hil.plant", False),
    ("calibration.session", "hil.emulator", False),
    ("hil.runner", "lab.simulate", False),
    ("lab.simulate", "hil.plant", True),
    ("nnctl.hil", "lab.plots", True),
])
def test_layer_order(importer, imported, ok):
    assert (layer(imported) <= layer(importer)) is ok


def test_a_circle_is_caught():
    graph = {"firmware_py.force.a": [(1, "firmware_py.force.b")],
             "firmware_py.force.b": [(1, "firmware_py.force.a")],
             "firmware_py.executive": [(1, "firmware_py.rt.cycle")],
             "firmware_py.rt.cycle": [(1, "firmware_py.telemetry")],
             "firmware_py.telemetry": [(1, "firmware_py.executive")]}
    assert sorted(module_cycles(graph)) == [
        ["firmware_py.executive", "firmware_py.rt.cycle", "firmware_py.telemetry"],
        ["firmware_py.force.a", "firmware_py.force.b"]]
    assert package_cycles(graph) == [["firmware_py.executive", "firmware_py.rt",
                                      "firmware_py.telemetry"]]


def test_a_long_function_is_caught(tmp_path):
    body = "def f():\n" + "    x = 1\n" * 150
    files, _ = _tree(tmp_path, {"hil/long.py": body})
    global ROOT
    old, ROOT = ROOT, tmp_path
    try:
        assert len(long_functions(files)) == 1
    finally:
        ROOT = old
