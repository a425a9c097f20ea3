"""The package's shape: imports go one way, private names stay home, old paths still import."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import networkx as nx
import pytest

import formsim
from formsim._moved import MOVED, MOVED_NAMES

ROOT = Path(formsim.__file__).parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in ROOT.rglob("*.py")}


def _type_checking_lines(tree: ast.AST) -> set[int]:
    """Line numbers inside ``if TYPE_CHECKING:`` blocks (never executed)."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for sub in node.body:
                lines.update(range(sub.lineno, (sub.end_lineno or sub.lineno) + 1))
    return lines


def _imports(name: str, path: Path, modules: dict[str, Path]):
    """``(imported module, imported names, line)`` for every executed import of a module."""
    tree = ast.parse(path.read_text("utf-8"))
    skip = _type_checking_lines(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("formsim"):
                    yield alias.name, (), node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("formsim"):
                continue
            names = tuple(a.name for a in node.names)
            # ``from pkg import submodule`` imports the submodule
            subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in modules]
            yield target, names, node.lineno
            for s in subs:
                yield s, (), node.lineno


def _graph() -> nx.DiGraph:
    modules = _modules()
    g = nx.DiGraph()
    g.add_nodes_from(modules)
    for name, path in modules.items():
        for target, _, _ in _imports(name, path, modules):
            target = MOVED.get(target, target)
            if target in modules and target != name:
                g.add_edge(name, target)
    return g


def test_no_import_cycle_counting_imports_inside_functions():
    g = _graph()
    # The top-level package re-exports the API; everything may import it for __version__.
    g.remove_node("formsim")
    cycles = [c for c in nx.strongly_connected_components(g) if len(c) > 1]
    assert not cycles, f"import cycles: {cycles}"


def test_no_module_imports_an_old_path():
    modules = _modules()
    offenders = [
        f"{name}:{line} imports {target}"
        for name, path in modules.items()
        if name != "formsim._moved"
        for target, _, line in _imports(name, path, modules)
        if target in MOVED
    ]
    assert not offenders


def test_private_names_do_not_cross_packages():
    """A ``_private`` module or name imported from another package is a defect."""
    modules = _modules()
    offenders = []
    for name, path in modules.items():
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for target, names, line in _imports(name, path, modules):
            owner = (
                target
                if target in modules and modules[target].name == "__init__.py"
                else (target.rpartition(".")[0])
            )
            private_module = target.rpartition(".")[2].startswith("_")
            private_names = [n for n in names if n.startswith("_") and n != "__version__"]
            crosses = not (here == owner or here.startswith(owner + "."))
            if crosses and (private_module or private_names):
                offenders.append(f"{name}:{line} takes {target} {private_names}")
    assert not offenders


def test_core_imports_neither_outputs_nor_cli():
    core = (
        "formsim.model",
        "formsim.protocols",
        "formsim.integrate",
        "formsim.backends",
        "formsim.scenario",
        "formsim.dynamics",
        "formsim.simulate",
        "formsim.metrics",
    )
    g = _graph()
    for name in g:
        if name.startswith(core):
            for target in g.successors(name):
                assert not target.startswith(
                    ("formsim.outputs", "formsim.cli", "formsim.studies")
                ), f"{name} imports {target}"


@pytest.mark.parametrize("old", sorted(MOVED))
def test_old_module_paths_still_import(old):
    module = importlib.import_module(old)
    assert module is importlib.import_module(MOVED[old])


def test_public_names_import():
    for name in formsim.__all__:
        assert getattr(formsim, name) is not None


def test_names_that_left_a_moved_module_still_import():
    for old, names in MOVED_NAMES.items():
        module = importlib.import_module(old)
        for name, home in names.items():
            assert getattr(module, name) is getattr(importlib.import_module(home), name)
