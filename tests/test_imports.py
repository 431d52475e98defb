"""The import structure of the three packages: no cycles, and the layers import downwards only.

``pkm_env`` (the environment) must stand alone, ``controllers`` may use ``pkm_env``, and
``experiments`` may use both.  The graph is read from the source with ``ast`` (nothing is
imported), so a cycle is found even where Python's import order happens to tolerate it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Each package with the project packages it must never import.
LAYERS = {"pkm_env": {"controllers", "experiments"}, "controllers": {"experiments"},
          "experiments": set()}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for package in LAYERS for p in sorted((ROOT / package).rglob(
        "*.py"))}


def _project_module(target: str, modules: dict) -> str:
    """The longest project module that the dotted name starts with ("" if none)."""
    while target and target not in modules:
        target = target.rpartition(".")[0]
    return target


def _from_targets(node: ast.ImportFrom, package: str, modules: dict) -> list[str]:
    """What ``from <base> import <names>`` in ``package`` names: the base, resolved when
    relative, or its submodule for every name that is one."""
    base = node.module or ""
    if node.level:
        anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(anchor + ([base] if base else []))
    return [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base
            for alias in node.names]


def _imports(name: str, path: Path, modules: dict, top_level_only: bool) -> set[str]:
    """Project modules that ``name`` imports: at module level (including under ``if`` and
    ``try``), or anywhere with ``top_level_only=False``."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def add(target: str) -> None:
        module = _project_module(target, modules)
        if module and module != name:
            found.add(module)

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                for alias in child.names:
                    add(alias.name)
            elif isinstance(child, ast.ImportFrom):
                for target in _from_targets(child, package, modules):
                    add(target)
            elif top_level_only and isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                       ast.Lambda)):
                continue  # runs only when called, not at import
            else:
                visit(child)

    visit(tree)
    return found


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules, top_level_only)
            for name, path in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of modules (first == last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def walk(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := walk(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := walk(node)):
            return found
    return None


def test_the_walk_sees_every_package_and_its_imports():
    graph = _graph(top_level_only=True)
    assert {"pkm_env.env", "pkm_env.kernels_task", "controllers.kernels", "experiments.campaign"} \
        <= set(graph)
    assert "pkm_env.task" in graph["pkm_env.env"]
    assert "pkm_env.env" in _graph(top_level_only=False)["pkm_env.wrappers"]  # in a function


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("top_level_only", [True, False], ids=["module-level", "all"])
def test_imports_have_no_cycle(top_level_only):
    """Function-level imports included too: a lazy import that closes a cycle only hides it
    (``warmup`` importing the task that imports the kernels was one)."""
    assert _cycle(_graph(top_level_only)) is None


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_each_layer_imports_only_the_layers_below(package):
    """Function-level imports included: a lazy import of a higher layer is still a
    dependency on it."""
    bad = {(name, target) for name, targets in _graph(top_level_only=False).items()
           if name.split(".")[0] == package for target in targets
           if target.split(".")[0] in LAYERS[package]}
    assert not bad, sorted(bad)


def test_no_module_imports_another_modules_private_names():
    """Issue 28: ``_bvls``, ``_episode_starts``, ``_is_int``, ``_cholesky3`` … were imported
    across modules.  A name another module needs is public (documented) or stays local."""
    modules = _modules()
    bad = []
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                source = _from_targets(node, package, modules)
                bad += [(name, f"{src}.{alias.name}") for src, alias in zip(
                    source, node.names, strict=True)
                        if alias.name.startswith("_") and not alias.name.startswith("__")
                        and _project_module(src, modules)]
    assert not bad, bad
