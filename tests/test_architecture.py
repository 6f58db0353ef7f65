"""The package's architecture: no import cycle, no arrow that runs upward, no argparse below
the CLI, and one home for the ideas that used to be written several times.

Every ``import`` statement of ``parta2/`` counts, function-local ones included
(they are how cycles hide). The layers, bottom to top (a module may import its
own layer's package and the layers below; siblings of one rank do not import
each other):

    0  version, errors, machine,       leaves: the version string, error types, the CPU's name,
       capture, intra_op               whether a graph is being captured, fewer threads for a block
    1  config, structures              config machinery; Frame/Batch/Detections dataclasses
    2  geometry                        box maths
    3  sparse, ops                     sparse conv engine; voxelize, RoI-aware pooling
    4  data, model                     KITTI/synthetic data; the detector
    5  eval                            KITTI metric, recall
    6  viz                             pictures (draws what it is given)
    7  engine                          build, train, evaluate, inference, demo, ablate
    8  export                          the whole detector as one graph; exported-file runtimes
    9  cli                             the ``parta2`` command and its subcommands
   10  parta2 (the package root)       the public facade (``Detector``), ``__main__``
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "parta2"

RANKS = {
    "version": 0, "errors": 0, "machine": 0, "capture": 0, "intra_op": 0,
    "config": 1, "structures": 1,
    "geometry": 2,
    "sparse": 3, "ops": 3,
    "data": 4, "model": 4,
    "eval": 5,
    "viz": 6,
    "engine": 7,
    "export": 8,
    "cli": 9,
    "": 10, "__main__": 10,
}


def _modules() -> dict[str, Path]:
    mods = {}
    for path in ROOT.rglob("*.py"):
        parts = ("parta2", *path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path], module_level: bool = False) -> set[str]:
    """The parta2 modules that ``name``'s import statements load (besides ancestor packages);
    ``module_level``: only the statements run when the module is imported (not those inside
    functions or classes)."""
    is_pkg = path.name == "__init__.py"
    out = set()
    tree = ast.parse(path.read_text(), str(path))
    nodes = _top_level(tree) if module_level else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                out.add(sub if sub in mods else target)
    return {m for m in out if m in mods and m != name}


def _top_level(tree: ast.Module):
    """Statements run at import: the module body, into if/try/with blocks, not into defs."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        yield node
        if isinstance(node, ast.If | ast.Try | ast.With):
            for field in ("body", "orelse", "finalbody", "handlers"):
                todo.extend(getattr(node, field, []))
        elif isinstance(node, ast.ExceptHandler):
            todo.extend(node.body)


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(name, path, mods) for name, path in mods.items()}


def _graph_with_packages() -> dict[str, set[str]]:
    """The import graph with the packages each import runs (``import parta2.data.kitti.frame``
    runs ``parta2/data/kitti/__init__.py``). A package ``__init__`` contributes only what it
    imports when it runs (its module-level imports), not the lazy ``__getattr__`` re-exports
    of a facade such as ``parta2.model`` or the package root."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        targets = _imports(name, path, mods, module_level=path.name == "__init__.py")
        for t in list(targets):
            parts = t.split(".")
            targets.update(".".join(parts[:k]) for k in range(2, len(parts)))
        graph[name] = {t for t in targets if t != name and not name.startswith(t + ".")}
    return graph


def _group(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    top = stack.pop()
                    on_stack.discard(top)
                    comp.append(top)
                    if top == node:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_every_module_has_a_layer():
    unknown = sorted({_group(m) for m in _modules()} - set(RANKS))
    assert not unknown, f"give these packages a rank in RANKS: {unknown}"


def test_no_import_cycle():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_no_import_cycle_through_a_package():
    """Counting the packages an import runs: ``data/database.py`` imported the KITTI file
    boundary inside a function because the ``parta2.data.kitti`` package imported the dataset,
    which imports the database — a cycle the plain graph does not show."""
    cycles = _cycles(_graph_with_packages())
    assert not cycles, "import cycles through packages:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_no_upward_or_sideways_import():
    bad = []
    for module, targets in sorted(_graph().items()):
        rank, group = RANKS[_group(module)], _group(module)
        for target in sorted(targets):
            t_group = _group(target)
            if t_group == group:
                continue
            if RANKS[t_group] >= rank:
                bad.append(f"{module} -> {target}")
    assert not bad, "imports that run upward or sideways:\n" + "\n".join(bad)


def test_no_argparse_below_the_cli():
    bad = []
    for module, path in sorted(_modules().items()):
        if _group(module) in ("cli", "", "__main__"):
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import) and any(a.name == "argparse" for a in node.names):
                bad.append(module)
            elif isinstance(node, ast.ImportFrom) and node.module == "argparse":
                bad.append(module)
            elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if any(a.arg == "args" for a in node.args.args) and node.name.endswith("from_args"):
                    bad.append(f"{module}.{node.name}")
    assert not bad, f"argparse objects below the CLI layer: {sorted(set(bad))}"


def test_the_walker_sees_function_local_imports(tmp_path):
    """The walker itself: a function-local import is an edge, ``from pkg import submodule`` is
    an edge to the submodule, a relative import resolves against the package."""
    mods = {"parta2.a": tmp_path / "a.py", "parta2.b": tmp_path / "b.py",
            "parta2.pkg": tmp_path / "pkg" / "__init__.py", "parta2.pkg.c": tmp_path / "pkg" / "c.py"}
    (tmp_path / "pkg").mkdir()
    mods["parta2.a"].write_text("def f():\n    from parta2 import b\n    from .pkg import c\n")
    mods["parta2.pkg"].write_text("from . import c\nfrom ..a import f\n")
    assert _imports("parta2.a", mods["parta2.a"], mods) == {"parta2.b", "parta2.pkg.c"}
    assert _imports("parta2.pkg", mods["parta2.pkg"], mods) == {"parta2.pkg.c", "parta2.a"}
    graph = {"x": {"y"}, "y": {"z"}, "z": {"x"}, "w": {"x"}}
    assert _cycles(graph) == [["x", "y", "z"]]


@pytest.mark.parametrize("needle", ["o.dimensions[2], o.dimensions[0], o.dimensions[1]"])
def test_the_kitti_label_conversion_is_written_once(needle):
    hits = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py") if needle in p.read_text()]
    assert len(hits) == 1, f"the KITTI label -> LiDAR box reorder appears in {hits}"


# ``A * cos + B * sin``: the x' term of a rotation into a box's frame, however it is spelled.
_TERM = r"[\w\[\]\.\(\) ,:-]+?"
_ROTATION = re.compile(rf"({_TERM})\s*\*\s*(\w*cos\w*(?:\([^()]*\))?|c)\s*\+\s*({_TERM})\s*\*\s*"
                       rf"(\w*sin\w*(?:\([^()]*\))?|s)(?!\w)")


def test_the_box_frame_rotation_is_written_once():
    """``R(-heading)(p - centre)`` lives in ``geometry.boxes.points_to_box_frame``; the data
    pipeline, points_in_boxes, roiaware_pool3d, the part targets and stage II call it.
    (The synthetic world's own scene geometry is not a box frame and is left out.)"""
    hits = []
    for path in sorted(ROOT.rglob("*.py")):
        if "synthetic" in path.parts:
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip().startswith("#") and _ROTATION.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}")
    assert len(hits) == 1 and hits[0].startswith("geometry/boxes.py:"), hits
    assert _ROTATION.search("lx = (px - x) * cos(h) + (py - y) * sin(h)")  # the old spellings
    assert _ROTATION.search("d[..., 0] * cos + d[..., 1] * sin,")
