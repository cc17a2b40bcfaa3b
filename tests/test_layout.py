"""Imports run only downwards: no module imports from a higher layer, and no import circle (docs/layout.md).

Every ``import`` and ``from ... import`` of every module under mvfan/ is read with :mod:`ast`, those
inside functions included (a deferred import is still an import). ``from package import name``
counts as an import of ``package.name`` where that is a module. The package a module sits in is
not counted as imported: Python runs a package's ``__init__`` first, but that is no dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Dict, List, Optional, Set, Tuple

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mvfan"

# Bottom to top, as docs/layout.md draws them; a module imports only from its own layer or a lower
# one. Each entry is a module or a package (then every module in it; but "mvfan" is
# mvfan/__init__.py alone); the longest entry that names a module decides its layer.
LAYERS: Tuple[Tuple[str, Tuple[str, ...]], ...] = (
    ("base", ("mvfan", "mvfan.errors", "mvfan.structures", "mvfan.reliability", "mvfan.io")),
    ("ops/config", ("mvfan.ops", "mvfan.config")),
    ("data/model", ("mvfan.data", "mvfan.model")),
    ("eval", ("mvfan.eval",)),
    ("datasets", ("mvfan.datasets",)),
    ("sim/viz", ("mvfan.sim", "mvfan.viz")),
    ("engine", ("mvfan.engine", "mvfan.bench", "mvfan.deploy")),
    ("cli", ("mvfan.cli", "mvfan.__main__")),
)


def module_name(path: Path, root: Path = PACKAGE) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_modules(root: Path = PACKAGE) -> Dict[str, Path]:
    """Module name -> file, for every .py file under ``root``."""
    return {module_name(p, root): p for p in sorted(root.rglob("*.py"))}


def layer_of(module: str) -> Optional[int]:
    best: Optional[Tuple[int, int]] = None  # (length of the matching entry, layer)
    for layer, (_, entries) in enumerate(LAYERS):
        for entry in entries:
            inside = module.startswith(entry + ".") and entry != "mvfan"  # the root entry is mvfan/__init__.py alone
            if (module == entry or inside) and (best is None or len(entry) > best[0]):
                best = (len(entry), layer)
    return None if best is None else best[1]


def imports_of(module: str, path: Path, modules: Dict[str, Path]) -> List[Tuple[str, int, str]]:
    """(imported module, line, the import as written) for each mvfan module that ``module`` imports."""
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "mvfan":
                    found.append((alias.name, node.lineno, f"import {alias.name}"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "mvfan":
                continue
            written = f"from {'.' * node.level}{node.module or ''} import {', '.join(a.name for a in node.names)}"
            names = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules]
            for name in names or [target]:
                found.append((name, node.lineno, written))
            if names and len(names) < len(node.names):
                found.append((target, node.lineno, written))  # also names defined in the package itself
    return [(name, line, text) for name, line, text in found if name != module]


def import_graph(root: Path = PACKAGE) -> Dict[str, List[Tuple[str, int, str]]]:
    modules = package_modules(root)
    graph = {}
    for module, path in modules.items():
        edges = []
        for name, line, text in imports_of(module, path, modules):
            # `import mvfan.a.b` of a name that is no module file (a typo) still counts, as its longest module prefix
            while name not in modules and "." in name:
                name = name.rsplit(".", 1)[0]
            edges.append((name, line, text))
        graph[module] = edges
    return graph


def upward_imports(graph, root: Path = PACKAGE) -> List[str]:
    problems = []
    for module, edges in sorted(graph.items()):
        own = layer_of(module)
        for name, line, text in edges:
            theirs = layer_of(name)
            if own is not None and theirs is not None and theirs > own:
                path = package_modules(root)[module].relative_to(root.parent)
                problems.append(f"{path}:{line}: {module} (layer {LAYERS[own][0]}) imports {name} (layer "
                                f"{LAYERS[theirs][0]}), a higher layer: `{text}`")
    return problems


def import_circles(graph) -> List[List[str]]:
    """The strongly connected components of more than one module (Tarjan), each as a sorted list."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    circles = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w, _, _ in graph.get(v, []):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return circles


def describe_circle(graph, circle: List[str]) -> str:
    members = set(circle)
    lines = [f"{m} imports {n} (line {line}: `{text}`)" for m in circle for n, line, text in graph[m] if n in members]
    return "import circle of " + ", ".join(circle) + ":\n    " + "\n    ".join(lines)


def test_every_module_has_a_layer():
    unplaced = [m for m in package_modules() if layer_of(m) is None]
    assert not unplaced, f"modules in no layer of tests/test_layout.py LAYERS (add them, and to docs/layout.md): {unplaced}"


def test_no_module_imports_from_a_higher_layer():
    problems = upward_imports(import_graph())
    assert not problems, "imports that run up the layers (docs/layout.md):\n  " + "\n  ".join(problems)


def test_no_import_circle():
    graph = import_graph()
    circles = import_circles(graph)
    assert not circles, "\n".join(describe_circle(graph, c) for c in circles)


def test_the_checks_catch_an_upward_import_and_a_circle(tmp_path):
    root = tmp_path / "mvfan"
    for name, text in {
        "__init__.py": "",
        "errors.py": "from mvfan.engine.trainer import train\n",  # base imports engine
        "ops/__init__.py": "",
        "ops/a.py": "def f():\n    from mvfan.ops import b\n",  # a deferred import is an import
        "ops/b.py": "from .a import f\n",  # relative
        "engine/__init__.py": "",
        "engine/trainer.py": "from mvfan.errors import MvfanError\n",
    }.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    graph = import_graph(root)
    [problem] = upward_imports(graph, root)
    assert problem.startswith("mvfan/errors.py:1: mvfan.errors (layer base) imports mvfan.engine.trainer (layer engine)")
    circles = import_circles(graph)
    assert sorted(circles) == [["mvfan.engine.trainer", "mvfan.errors"], ["mvfan.ops.a", "mvfan.ops.b"]]
    assert "mvfan.ops.a imports mvfan.ops.b (line 2: `from mvfan.ops import b`)" in describe_circle(graph, circles[-1])


@pytest.mark.parametrize("module,layer", [("mvfan", 0), ("mvfan.io", 0), ("mvfan.config.schema", 1), ("mvfan.eval.kitti_ap", 3),
                                          ("mvfan.datasets.vod.loader", 4), ("mvfan.bench", 6), ("mvfan.cli.args", 7)])
def test_layer_of_takes_the_longest_entry(module, layer):
    assert layer_of(module) == layer


# --------------------------------------------------------------------------- one home per dataset

DATASET_NAMES = ("vod", "astyx")
LOADER_CLASSES = ("VodDataset", "AstyxDataset")
# Outside mvfan/datasets/ a dataset's name is data (the names of config/dataset_names.py, the built-in
# configs, the simulator's profiles) and nothing compares against one, except where the name is
# that of something else: the bench's input "astyx" (the real release, next to two simulated VoD
# inputs) and the simulator report's --astyx-root (statistics of the real Astyx release).
NOT_DATASET_BRANCHES = ("mvfan.bench", "mvfan.sim.report")


def dataset_branches(path: Path) -> List[str]:
    """``x == "vod"``-style comparisons (==, !=, in, not in) with a dataset name, and ``isinstance(x, VodDataset)``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Compare):
            operands = [node.left, *node.comparators]
            names = [n.value for n in operands if isinstance(n, ast.Constant) and n.value in DATASET_NAMES]
            names += [e.value for n in operands if isinstance(n, (ast.Tuple, ast.List, ast.Set)) for e in n.elts
                      if isinstance(e, ast.Constant) and e.value in DATASET_NAMES]
            if names:
                found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: compares with {names[0]!r}")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "isinstance" and len(node.args) == 2:
            classes = [n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name) and n.id in LOADER_CLASSES]
            if classes:
                found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: isinstance(..., {classes[0]})")
    return found


def test_no_dataset_name_branches_outside_the_dataset_homes():
    problems = [p for module, path in package_modules().items()
                if not (module == "mvfan.datasets" or module.startswith("mvfan.datasets.")) and module not in NOT_DATASET_BRANCHES
                for p in dataset_branches(path)]
    assert not problems, ("branches on a dataset's name outside mvfan/datasets/ (ask its entry of mvfan.datasets.DATASETS "
                          "instead, docs/layout.md):\n  " + "\n  ".join(problems))


def test_the_branch_check_catches_a_comparison_and_an_isinstance(tmp_path):
    path = tmp_path / "mvfan" / "m.py"
    path.parent.mkdir()
    path.write_text('def f(fmt, ds):\n    a = fmt == "vod"\n    b = fmt in ("astyx", "x")\n    return isinstance(ds, (int, VodDataset))\n')
    found = [line.split(": ", 1)[1] for line in _relative(dataset_branches, path, tmp_path)]
    assert found == ["compares with 'vod'", "compares with 'astyx'", "isinstance(..., VodDataset)"]


def _relative(check, path: Path, root: Path) -> List[str]:
    global PACKAGE
    saved, PACKAGE = PACKAGE, root / "mvfan"
    try:
        return check(path)
    finally:
        PACKAGE = saved


def test_the_dataset_table_and_the_config_names_agree():
    from mvfan.config.dataset_names import NUM_SCANS, PROTOCOLS, TITLES
    from mvfan.datasets import DATASETS

    assert tuple(DATASETS) == tuple(PROTOCOLS) == tuple(TITLES) == tuple(NUM_SCANS)
    for name, entry in DATASETS.items():
        assert entry.name == name and entry.protocols == PROTOCOLS[name]
