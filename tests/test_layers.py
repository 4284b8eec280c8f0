"""The package's layers: no module imports a layer above its own.

The order is docs/design.md's, written once here. Every import of a cpgevo
module counts, at module level or inside a function (a lazy import is still
an arrow). The synthetic cases show that the check fails where it should.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "cpgevo"

# Lowest first. A module may import its own layer and the layers before it.
LAYERS = (
    "base",  # cpgevo/__init__, errors, jaxcache
    "cpg",  # oscillator, genome, gait, controller
    "model",  # the robot model and its reader
    "measure",  # kinematics, ZMP, fitness terms, stability
    "plots",  # figures: arrays in, PNG out
    "planar",  # the planar walker and its fitness
    "body",  # the 3-D robot: environment, walk backend, 3-D fitness
    "evolve",  # GA, driver, config, checkpoints, run folder, artifacts
    "analysis",  # screening, connections, balance
    "cli",  # the command line
)
# Siblings that never reach each other: both walkers share ``measure``.
APART = {("body", "planar"), ("planar", "body")}
# Pure algorithm modules that import nothing of cpgevo.
PURE = {"cpgevo.evolve.ssga", "cpgevo.evolve.halloffame"}


def layer_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in ("errors", "jaxcache"):
        return "base"
    if parts[1] == "cli":
        return "cli"
    return parts[1]


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """The cpgevo modules that ``path`` imports (``from cpgevo.x import y``
    counts as ``cpgevo.x.y`` when ``y`` is a module, else ``cpgevo.x``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("cpgevo")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            mod = node.module or ""
            if mod.split(".")[0] != "cpgevo":
                continue
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                is_module = (PACKAGE.parent / (sub.replace(".", "/") + ".py")).exists()
                is_pkg = (PACKAGE.parent / sub.replace(".", "/")).is_dir()
                found.add(sub if is_module or is_pkg else mod)
    return found


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Each arrow of ``graph`` (module -> imported modules) that runs back up."""
    rank = {name: i for i, name in enumerate(LAYERS)}
    bad = []
    for src, targets in sorted(graph.items()):
        a = layer_of(src)
        for dst in sorted(targets):
            b = layer_of(dst)
            if a not in rank or b not in rank:
                bad.append(f"{src} -> {dst}: a module outside the layers")
            elif src in PURE and dst != src:
                bad.append(f"{src} -> {dst}: {src} imports nothing of cpgevo")
            elif rank[b] > rank[a] or (a, b) in APART:
                bad.append(f"{src} ({a}) -> {dst} ({b})")
    return bad


def package_graph() -> dict[str, set[str]]:
    return {module_name(p): imports_of(p) for p in sorted(PACKAGE.rglob("*.py"))}


def test_every_module_is_in_a_layer():
    for name in package_graph():
        assert layer_of(name) in LAYERS, name


def test_no_import_runs_back_up():
    assert violations(package_graph()) == []


def test_no_flat_module_names_left_in_the_package():
    # The 0.1 names are aliases for users; the package itself uses the new ones.
    import cpgevo

    graph = package_graph()
    old = {f"cpgevo.{name}" for name in cpgevo.MOVED}
    used = {(src, dst) for src, dsts in graph.items() for dst in dsts if dst in old}
    assert used == set()


@pytest.mark.parametrize(
    "graph, expected",
    [
        ({"cpgevo.cpg.gait": {"cpgevo.evolve.ssga"}}, 1),  # up two layers
        ({"cpgevo.body.walk3d": {"cpgevo.planar.walker2d"}}, 1),  # siblings
        ({"cpgevo.planar.fitness": {"cpgevo.body.humanoid"}}, 1),
        ({"cpgevo.evolve.ssga": {"cpgevo.cpg.genome"}}, 1),  # ssga stays pure
        ({"cpgevo.model.robot": {"cpgevo.cli"}}, 1),
        ({"cpgevo.analysis.screen": {"cpgevo.body.walk3d", "cpgevo.errors"}}, 0),
        ({"cpgevo.cli": {"cpgevo.analysis.screen", "cpgevo.evolve.config"}}, 0),
    ],
)
def test_the_check_catches_a_synthetic_upward_import(graph, expected):
    assert len(violations(graph)) == expected


def test_imports_are_read_from_function_bodies_too(tmp_path):
    src = tmp_path / "lazy.py"
    src.write_text("def f():\n    from cpgevo.evolve import ssga\n    return ssga\n")
    assert "cpgevo.evolve.ssga" in imports_of(src)


def test_the_old_flat_names_are_the_moved_modules():
    import importlib
    import sys

    import cpgevo
    from cpgevo.evolve import ssga

    for name in ("ssga", "walk3d"):  # as if never imported by the old name
        sys.modules.pop(f"cpgevo.{name}", None)
        vars(cpgevo).pop(name, None)
    with pytest.warns(DeprecationWarning, match="moved to cpgevo.evolve.ssga"):
        old = importlib.import_module("cpgevo.ssga")
    assert old is ssga and old.__spec__.name == "cpgevo.evolve.ssga"
    with pytest.warns(DeprecationWarning):
        from cpgevo import walk3d  # noqa: F401  (the 0.1 spelling)
    assert set(cpgevo.MOVED) == {
        p.stem for p in PACKAGE.glob("*/*.py") if p.stem in cpgevo.MOVED
    }
