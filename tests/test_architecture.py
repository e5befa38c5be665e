"""The house's arrows, read from the source with ``ast``: who may import whom, and no import circles.

Every import counts, wherever it is written (module level, inside a function, under ``TYPE_CHECKING``):
an arrow is an arrow even when it is taken late.
"""

from __future__ import annotations

import ast
import graphlib
from collections.abc import Iterable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM_PARTS = ("world", "autopilot", "sitl", "study", "bench")


def module_name(root: Path, path: Path) -> str:
    """The dotted module name of the source file ``path`` under ``root``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(root: Path, path: Path) -> set[str]:
    """The modules ``path`` imports: ``from a.b import c`` counts as ``a.b.c`` when that is a module, else ``a.b``."""
    name = module_name(root, path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                out.add(sub if _is_module(root, sub) else base)
    return out


def _is_module(root: Path, dotted: str) -> bool:
    path = root.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def import_graph(root: Path, packages: Iterable[str]) -> dict[str, set[str]]:
    """Module -> the modules it imports, for every source file of ``packages`` under ``root``."""
    return {module_name(root, p): imports_of(root, p)
            for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}


def part_of(module: str) -> str | None:
    """The ``sim_bridge`` subpackage (``world``, ``sitl``, ...) or top module (``cli``) of ``module``, or None."""
    parts = module.split(".")
    return parts[1] if parts[0] == "sim_bridge" and len(parts) > 1 else None


def forbidden(graph: dict[str, set[str]], importer: str, targets: Iterable[str]) -> list[str]:
    """``module -> imported`` arrows from modules under ``importer`` into any of ``targets`` (dotted prefixes)."""
    def under(name: str, prefix: str) -> bool:
        return name == prefix or name.startswith(prefix + ".")
    return sorted(f"{m} -> {i}" for m, imps in graph.items() if under(m, importer)
                  for i in imps if any(under(i, t) for t in targets))


def circle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``edges`` (node -> nodes it imports), or None."""
    try:
        graphlib.TopologicalSorter({k: v - {k} for k, v in edges.items()}).prepare()
    except graphlib.CycleError as exc:
        return list(exc.args[1])
    return None


def part_edges(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Subpackage -> subpackages of ``sim_bridge`` its modules import."""
    out: dict[str, set[str]] = {}
    for m, imps in graph.items():
        if (src := part_of(m)) is not None:
            out.setdefault(src, set()).update(d for i in imps if (d := part_of(i)) is not None)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph(ROOT, ("esaf2c_offboard", "sim_bridge"))


def test_the_app_never_imports_the_simulator(graph):
    assert forbidden(graph, "esaf2c_offboard", ["sim_bridge"]) == []


def test_the_world_imports_nothing_above_it(graph):
    above = [f"sim_bridge.{p}" for p in SIM_PARTS if p != "world"]
    assert forbidden(graph, "sim_bridge.world", above) == []


def test_the_autopilot_imports_neither_the_sitl_nor_the_study_nor_the_benches(graph):
    assert forbidden(graph, "sim_bridge.autopilot", ["sim_bridge.sitl", "sim_bridge.study", "sim_bridge.bench"]) == []


def test_no_import_circle_among_the_sim_subpackages(graph):
    edges = part_edges(graph)
    assert set(edges) >= set(SIM_PARTS)          # the checker sees every room
    assert circle(edges) is None, circle(edges)


def test_no_import_circle_among_the_modules(graph):
    assert circle(graph) is None, circle(graph)


def test_the_checks_catch_a_planted_wrong_arrow_and_circle(tmp_path: Path):
    """The same checks on a small tree that breaks each rule once: they must see it."""
    files = {
        "esaf2c_offboard/__init__.py": "",
        "esaf2c_offboard/app.py": "def f():\n    import sim_bridge.world.body\n",
        "sim_bridge/__init__.py": "",
        "sim_bridge/world/__init__.py": "",
        "sim_bridge/world/body.py": "from sim_bridge.study import run\n",
        "sim_bridge/study/__init__.py": "",
        "sim_bridge/study/run.py": "from ..world import body\nfrom . import figures\n",
        "sim_bridge/study/figures.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .run import x\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    g = import_graph(tmp_path, ("esaf2c_offboard", "sim_bridge"))
    assert forbidden(g, "esaf2c_offboard", ["sim_bridge"]) == ["esaf2c_offboard.app -> sim_bridge.world.body"]
    assert forbidden(g, "sim_bridge.world", ["sim_bridge.study"]) == ["sim_bridge.world.body -> sim_bridge.study.run"]
    assert set(circle(part_edges(g)) or ()) == {"world", "study"}
    assert circle(g) is not None
    del g["sim_bridge.world.body"]                # what is left: run and figures import each other
    assert set(circle(g) or ()) == {"sim_bridge.study.run", "sim_bridge.study.figures"}


#: private names of the standard library's own public API (namedtuple's), not another module's internals
STDLIB_PRIVATE = {"_replace", "_asdict", "_fields", "_make", "_exit"}


def private_reaches(path: Path) -> list[str]:
    """``_name``s that ``path`` takes from another module: ``from m import _name``, or ``obj._name`` where no
    ``_name`` is defined in ``path`` itself (a function, class, attribute or variable of its own)."""
    tree = ast.parse(path.read_text(), str(path))
    own: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            own.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            own.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            own.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            own.add(node.target.id)

    def private(name: str) -> bool:
        return name.startswith("_") and not name.startswith("__") and name not in STDLIB_PRIVATE

    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] in (
                "esaf2c_offboard", "sim_bridge"):
            out += [f"{path.name}:{node.lineno} imports {a.name}" for a in node.names if private(a.name)]
        elif isinstance(node, ast.Attribute) and private(node.attr) and node.attr not in own:
            out.append(f"{path.name}:{node.lineno} .{node.attr}")
    return out


def test_no_app_module_but_flight_touches_another_modules_private_names():
    files = [p for p in sorted((ROOT / "esaf2c_offboard").rglob("*.py")) if p != ROOT / "esaf2c_offboard" / "flight.py"]
    assert [r for p in files for r in private_reaches(p)] == []


def test_no_simulator_module_touches_another_modules_private_names():
    files = sorted((ROOT / "sim_bridge").rglob("*.py"))
    assert [r for p in files for r in private_reaches(p)] == []


def test_the_private_name_check_catches_a_planted_reach(tmp_path: Path):
    path = tmp_path / "fleet.py"
    path.write_text("from esaf2c_offboard.flight import _Step\n\nclass A:\n    def __init__(self):\n"
                    "        self._own = 1\n\n    def f(self, flight):\n        return self._own + flight._tick\n")
    assert private_reaches(path) == ["fleet.py:1 imports _Step", "fleet.py:8 ._tick"]
