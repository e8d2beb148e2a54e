"""No import cycles among the five packages, and the layers import only downwards
(docs/design.md, "Layers"), read statically from the source with ``ast``.

Every import statement counts wherever it is: at module level, inside a function (the lazy
ones) and under ``if TYPE_CHECKING:`` (a cycle through annotations is still a cycle of
design, even when Python tolerates it). ``from pkg import name`` is an import of the module
``pkg.name`` if there is one, else of ``pkg``; relative imports are resolved against the
importing module's package.

``tests/core/test_purity.py`` checks the rest at run time: no clock or I/O in the core
(``time``, ``asyncio``, ``socket``, ...), ``sitl`` loads no ``gcs_guidance`` from its entry
points, and the neutral packages load neither side. Here: what it does not see, the layer
imports of the core and the protocol layer, ``virtual_obstacles``, and ``sitl``'s lazy and
``TYPE_CHECKING`` imports in every module (not only those its entry points load).
"""

from __future__ import annotations

import ast
import importlib.util
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

PACKAGES = ("gcs_guidance", "sitl", "virtual_obstacles", "mavcommon", "mavsign")


@dataclass(frozen=True)
class Module:
    name: str  # dotted: gcs_guidance.shell.web
    path: Path
    is_package: bool  # an __init__.py


@dataclass(frozen=True)
class ImportGraph:
    """``edges``: each project module and the project modules it imports; ``imports``: each
    project module and every module name it imports, third-party and stdlib too."""

    edges: Mapping[str, frozenset[str]]
    imports: Mapping[str, frozenset[str]]


def within(name: str, prefix: str) -> bool:
    """``name`` is the module ``prefix`` or one inside it."""
    return name == prefix or name.startswith(prefix + ".")


def find_modules(packages: Iterable[str]) -> dict[str, Module]:
    found: dict[str, Module] = {}
    for package in packages:
        spec = importlib.util.find_spec(package)  # finds it without importing it
        assert spec is not None and spec.submodule_search_locations, package
        root = Path(next(iter(spec.submodule_search_locations)))
        for path in sorted(root.rglob("*.py")):
            parts = [package, *path.relative_to(root).with_suffix("").parts]
            is_package = parts[-1] == "__init__"
            if is_package:
                parts.pop()
            found[".".join(parts)] = Module(".".join(parts), path, is_package)
    return found


def imported_names(source: str, module: Module, known: Iterable[str]) -> set[str]:
    """Every module that ``source`` (the text of ``module``) imports, anywhere in it."""
    known = set(known)
    package = module.name if module.is_package else module.name.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(source, str(module.path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                if node.level - 1 >= len(parts):
                    raise ValueError(f"{module.name}: relative import beyond the top level")
                base = parts[: len(parts) - (node.level - 1)]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                assert node.module is not None
                origin = node.module
            for alias in node.names:
                submodule = f"{origin}.{alias.name}"
                names.add(submodule if submodule in known else origin)
    names.discard(module.name)
    return names


@cache
def project_graph() -> ImportGraph:
    modules = find_modules(PACKAGES)
    imports = {
        name: frozenset(imported_names(m.path.read_text(encoding="utf-8"), m, modules))
        for name, m in modules.items()
    }
    edges = {name: frozenset(n for n in names if n in modules) for name, names in imports.items()}
    return ImportGraph(edges, imports)


def find_cycle(edges: Mapping[str, Iterable[str]]) -> list[str] | None:
    """One import cycle, as ``[a, b, ..., a]``, or None when there is none (depth first,
    iterative, in sorted order so the cycle reported is always the same)."""
    graph = {node: sorted(targets) for node, targets in edges.items()}
    done: set[str] = set()
    for root in sorted(graph):
        if root in done:
            continue
        path = [root]
        on_path = {root}
        stack = [iter(graph[root])]
        while stack:
            target = next(stack[-1], None)
            if target is None:
                stack.pop()
                done.add(path[-1])
                on_path.discard(path.pop())
            elif target in on_path:
                return [*path[path.index(target) :], target]
            elif target not in done:
                path.append(target)
                on_path.add(target)
                stack.append(iter(graph.get(target, ())))
    return None


def violations(package: str, forbidden: Iterable[str], allowed: Iterable[str] = ()) -> list[str]:
    """``module: imported`` for each import in ``package`` of a forbidden module (or one
    inside it) that is not inside an allowed one."""
    forbidden, allowed = tuple(forbidden), tuple(allowed)
    graph = project_graph()
    return [
        f"{name}: {imported}"
        for name in sorted(graph.imports)
        if within(name, package)
        for imported in sorted(graph.imports[name])
        if any(within(imported, f) for f in forbidden)
        and not any(within(imported, a) for a in allowed)
    ]


# -- the graph itself --------------------------------------------------------------------------


def assert_acyclic(edges: Mapping[str, Iterable[str]]) -> None:
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or ())


def test_the_project_has_no_import_cycle() -> None:
    assert_acyclic(project_graph().edges)


def test_the_graph_sees_every_kind_of_import() -> None:
    """Not a vacuous pass: the project's module-level, lazy and TYPE_CHECKING imports are
    all edges (each of these is of that one kind only)."""
    edges = project_graph().edges
    assert {name.partition(".")[0] for name in edges} == set(PACKAGES)
    assert "gcs_guidance.shell.web.messages" in edges  # subpackages too
    assert "gcs_guidance.shell.bus" in edges["gcs_guidance.shell.service"]  # module level
    assert "gcs_guidance.shell.radio" in edges["gcs_guidance.shell.sim"]  # in a function
    assert "gcs_guidance.shell.links" in edges["gcs_guidance.shell.lockstep"]  # TYPE_CHECKING
    # ``from gcs_guidance.protocol import commands``: the module, not the package.
    assert "gcs_guidance.protocol.commands" in edges["gcs_guidance.shell.service"]


def test_from_imports_and_relative_imports_resolve() -> None:
    known = {"pkg", "pkg.sub", "pkg.sub.leaf", "pkg.sub.twig", "pkg.other"}
    source = (
        "import os.path\n"
        "from pkg.sub import leaf, CONSTANT\n"  # a module, and a name in pkg.sub
        "from . import leaf\n"
        "from .. import other\n"
        "from ..other import Name\n"
        "from .leaf import thing\n"
        "from . import twig\n"  # itself: no edge
        "def f() -> None:\n"
        "    from pkg import VALUE\n"
        "if TYPE_CHECKING:\n"
        "    import json\n"
    )
    twig = Module("pkg.sub.twig", Path("pkg/sub/twig.py"), is_package=False)
    assert imported_names(source, twig, known) == {
        "os.path",
        "pkg.sub.leaf",
        "pkg.sub",
        "pkg.other",
        "pkg",
        "json",
    }
    # In a package's __init__, ``.`` is the package itself.
    sub = Module("pkg.sub", Path("pkg/sub/__init__.py"), is_package=True)
    names = imported_names("from . import leaf\nfrom .. import other\n", sub, known)
    assert names == {"pkg.sub.leaf", "pkg.other"}
    with pytest.raises(ValueError, match="beyond the top level"):
        imported_names("from ... import x\n", twig, known)


def test_the_cycle_finder_finds_a_cycle_and_names_it() -> None:
    assert find_cycle({"a": ["b"], "b": ["c"], "c": []}) is None
    assert find_cycle({"a": ["b", "c"], "b": ["d"], "c": ["d"], "d": []}) is None  # a diamond
    assert find_cycle({"a": ["b"], "b": ["c"], "c": ["a"]}) == ["a", "b", "c", "a"]
    # Off the first path, past a node already explored and an edge to no known module.
    graph = {"a": ["b"], "b": [], "c": ["b", "d"], "d": ["e", "d2"], "e": ["c"]}
    assert find_cycle(graph) == ["c", "d", "e", "c"]
    assert find_cycle({"a": ["a"]}) == ["a", "a"]
    # What the project's test does with one:
    assert_acyclic({"a": ["b"], "b": []})
    with pytest.raises(AssertionError, match="import cycle: a -> b -> a"):
        assert_acyclic({"a": ["b"], "b": ["a"], "c": ["a"]})


# -- the layers (docs/design.md) ---------------------------------------------------------------


def test_the_core_imports_no_outer_layer_and_no_io_library() -> None:
    """The core is planning only. (``asyncio``, ``socket`` and the clocks: test_purity.)"""
    forbidden = ("gcs_guidance.protocol", "gcs_guidance.shell", "pymavlink", "aiomqtt")
    assert violations("gcs_guidance.core", forbidden) == []


def test_the_protocol_layer_imports_no_shell() -> None:
    assert violations("gcs_guidance.protocol", ["gcs_guidance.shell"]) == []


def test_sitl_imports_no_gcs_guidance_anywhere() -> None:
    """Every module, and also the lazy and TYPE_CHECKING imports, which test_purity's run
    time check of the entry points cannot see."""
    assert violations("sitl", ["gcs_guidance"]) == []


def test_virtual_obstacles_imports_only_the_core_of_gcs_guidance() -> None:
    assert violations("virtual_obstacles", ["gcs_guidance"], allowed=["gcs_guidance.core"]) == []
