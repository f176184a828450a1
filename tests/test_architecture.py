"""The packages' import graph: no cycle, no import from a lower layer to a higher one, and
plugins that import only the contract.

The layers, lowest first (a module may import modules of its own room or of a lower layer;
rooms of the same layer are independent of each other):

====  ==============================================  ==========================================
rank  room                                            what it is
====  ==============================================  ==========================================
0     ``chunk_adapters.core``                         the contract: hook specs, Sim3, predictions
1     ``chunk_adapters.io``                           atomic writes, pose files, chunk files
2     ``chunk_adapters.align``                        the hosts' alignment numerics
3     ``chunk_adapters.hosts``                        adapters that patch real hosts, registry
3.5   ``chunk_adapters`` (the package ``__init__``)   the public names
4     ``sgia_plugin``, ``tta_plugin``,                the plugins; the in-tree loops; the
      ``chunk_adapters.reference_hosts``, ``chunk_adapters.sim``  simulated models
5     ``tta_plugin.testing``                          test models and scenes for TTA
6     ``vggt_align``                                  the user tools (realign, eval, plots, CLI)
====  ==============================================  ==========================================

A plugin room (``tta_plugin``) imports from ``chunk_adapters`` only the contract
(``chunk_adapters.core.*``) and the package face (``chunk_adapters``).

Every import is read from the source with :mod:`ast`, including imports inside functions.

The plugins see the host side only through its contract: ``sgia_plugin`` and ``tta_plugin``
(not ``tta_plugin.testing``) import from ``chunk_adapters`` nothing but ``chunk_adapters.core``
and the package face ``chunk_adapters`` itself.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {
    "chunk_adapters": ROOT / "adapters" / "chunk_adapters",
    "sgia_plugin": ROOT / "src" / "sgia_plugin",
    "tta_plugin": ROOT / "src" / "tta_plugin",
    "vggt_align": ROOT / "src" / "vggt_align",
}
ROOMS: list[tuple[str, float]] = [       # longest prefix wins
    ("chunk_adapters.core", 0),
    ("chunk_adapters.io", 1),
    ("chunk_adapters.align", 2),
    ("chunk_adapters.hosts", 3),
    ("chunk_adapters", 3.5),
    ("chunk_adapters.reference_hosts", 4),
    ("chunk_adapters.sim", 4),
    ("sgia_plugin", 4),
    ("tta_plugin", 4),
    ("tta_plugin.testing", 5),
    ("vggt_align", 6),
]


def module_files() -> dict[str, Path]:
    """Every module of the four packages: dotted name -> file."""
    out = {}
    for pkg, folder in PACKAGE_DIRS.items():
        for f in sorted(folder.rglob("*.py")):
            rel = f.relative_to(folder).with_suffix("")
            parts = [pkg, *rel.parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


MODULES = module_files()


def room(module: str) -> tuple[str, float]:
    best = max((r for r in ROOMS if module == r[0] or module.startswith(r[0] + ".")), key=lambda r: len(r[0]))
    return best


def imports_of(module: str, path: Path) -> set[str]:
    """The project modules ``module`` imports (resolved, relative imports included)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    package = module if is_pkg else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            targets = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
        for t in targets:
            while t and t not in MODULES:      # 'pkg.mod.name' -> 'pkg.mod'
                t = t.rpartition(".")[0]
            if t and t != module:
                found.add(t)
    return found


GRAPH = {m: imports_of(m, p) for m, p in MODULES.items()}


def test_the_packages_are_found():
    assert {"chunk_adapters.core.hookspecs", "chunk_adapters.hosts.registry", "chunk_adapters.reference_hosts.vggt_long",
            "sgia_plugin.plugin", "tta_plugin.plugin", "vggt_align.cli"} <= set(MODULES)
    assert sum(len(v) for v in GRAPH.values()) > 50


def test_every_module_has_a_room():
    assert all(room(m) for m in MODULES)


def _cycle() -> list[str] | None:
    """One import cycle among the project's modules, or None.  A package ``__init__`` that
    re-exports its submodules is an edge like any other."""
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        colour[m] = 1
        stack.append(m)
        for n in sorted(GRAPH.get(m, ())):
            if colour.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if not colour.get(n):
                found = visit(n)
                if found:
                    return found
        stack.pop()
        colour[m] = 2
        return None

    for m in sorted(GRAPH):
        if not colour.get(m):
            found = visit(m)
            if found:
                return found
    return None


def test_no_import_cycle():
    cycle = _cycle()
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_import_from_a_lower_layer_to_a_higher_one(module):
    name, rank = room(module)
    bad = []
    for target in sorted(GRAPH[module]):
        t_name, t_rank = room(target)
        if t_name != name and t_rank >= rank:
            bad.append(f"{target} (room {t_name}, layer {t_rank})")
    assert not bad, f"{module} (room {name}, layer {rank}) imports " + ", ".join(bad)


PLUGINS = ("sgia_plugin", "tta_plugin")
CONTRACT = ("chunk_adapters", "chunk_adapters.core")


def _is_plugin(module: str) -> bool:
    return room(module)[0] in PLUGINS


def _in_contract(target: str) -> bool:
    return target == CONTRACT[0] or target == CONTRACT[1] or target.startswith(CONTRACT[1] + ".")


@pytest.mark.parametrize("module", sorted(m for m in MODULES if _is_plugin(m)))
def test_plugins_import_only_the_contract(module):
    bad = sorted(t for t in GRAPH[module] if t.split(".")[0] == "chunk_adapters" and not _in_contract(t))
    assert not bad, f"plugin module {module} reaches past the contract into " + ", ".join(bad)


def test_the_checker_sees_a_violation_and_a_cycle():
    """The checks above can fail: a synthetic upward import and a synthetic cycle."""
    saved = {k: set(v) for k, v in GRAPH.items()}
    try:
        GRAPH["chunk_adapters.core.sim3"].add("vggt_align.realign")
        with pytest.raises(AssertionError, match="vggt_align.realign"):
            test_no_import_from_a_lower_layer_to_a_higher_one("chunk_adapters.core.sim3")
        GRAPH["tta_plugin.plugin"].add("chunk_adapters.hosts.base")
        with pytest.raises(AssertionError, match="chunk_adapters.hosts.base"):
            test_plugins_import_only_the_contract("tta_plugin.plugin")
        GRAPH["chunk_adapters.core.chunking"].add("chunk_adapters.core.sim3")
        GRAPH["chunk_adapters.core.sim3"].add("chunk_adapters.core.chunking")
        assert _cycle() is not None
        GRAPH["sgia_plugin.plugin"].add("chunk_adapters.align.irls")     # a plugin reaching into a host's numerics
        with pytest.raises(AssertionError, match="chunk_adapters.align.irls"):
            test_plugins_import_only_the_contract("sgia_plugin.plugin")
        assert not _is_plugin("tta_plugin.testing.vggt_arch") and _in_contract("chunk_adapters.core.records")
    finally:
        GRAPH.clear()
        GRAPH.update(saved)
