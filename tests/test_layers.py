"""The package's imports run one way (docs/architecture.md): no cycles, counting the imports
inside functions, and no module imports a layer above its own."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "difik"

#: Lowest first; a module may import its own layer and those below. A module belongs to the
#: longest prefix that names it.
LAYERS = [
    "difik.errors difik.geometry difik.shapes difik.threads",
    "difik.urdf difik.kinematics difik.placement",
    "difik.robot",
    "difik.floating",
    "difik.mjcf difik.pk_chain difik.mjcf_collision",
    "difik.load",
    "difik.casadi_kinematics difik.jit",
    "difik.world difik.spheres difik.narrow difik.collision",
    "difik.ik",
    "difik.learn difik.reference difik.plots",
    "difik",
    "difik.cli difik.viz difik.__main__",
]


def modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def imports(mods: dict[str, Path]) -> list[tuple[str, str, int]]:
    """(importer, imported, line) for every import between the package's modules, the ones
    inside functions included."""
    found = []
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found += [(name, a.name, node.lineno) for a in node.names if a.name in mods]
            elif isinstance(node, ast.ImportFrom):
                base = package
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                target = (f"{base}.{node.module}" if node.module else base) if node.level \
                    else node.module
                for a in node.names:
                    if f"{target}.{a.name}" in mods:
                        found.append((name, f"{target}.{a.name}", node.lineno))
                    elif target in mods:
                        found.append((name, target, node.lineno))
    return [(a, b, n) for a, b, n in found if a != b]


def layer_of(name: str) -> int:
    best, layer = -1, None
    for i, line in enumerate(LAYERS):
        for prefix in line.split():
            if (name == prefix or name.startswith(prefix + ".")) and len(prefix) > best:
                best, layer = len(prefix), i
    assert layer is not None, f"{name} is in no layer: add it to LAYERS (and docs/architecture.md)"
    return layer


@pytest.fixture(scope="module")
def graph():
    mods = modules()
    return mods, imports(mods)


def test_no_import_cycles(graph):
    mods, edges = graph
    succ = {m: set() for m in mods}
    for a, b, _ in edges:
        succ[a].add(b)
    # Tarjan's strongly connected components
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for m in sorted(mods):
        if m not in index:
            visit(m)
    where = [f"{a} -> {b} (line {n})" for c in cycles for a, b, n in edges
             if a in c and b in c]
    assert not cycles, f"import cycles {cycles}: " + "; ".join(where)


def test_imports_run_down_the_layers(graph):
    mods, edges = graph
    up = [f"{a}:{n} imports {b}" for a, b, n in edges if layer_of(b) > layer_of(a)]
    assert not up, "imports from a lower layer up: " + "; ".join(up)


def test_the_checker_sees_a_cycle_and_an_upward_import(tmp_path, monkeypatch):
    """The checks above can fail: a package with a lazy import back is a cycle."""
    pkg = tmp_path / "difik"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "errors.py").write_text("def f():\n    from . import robot\n")
    (pkg / "robot.py").write_text("from .errors import f\n")
    monkeypatch.setitem(globals(), "ROOT", pkg)
    mods = modules()
    edges = imports(mods)
    assert ("difik.errors", "difik.robot", 2) in edges and ("difik.robot", "difik.errors", 1) \
        in edges
    assert layer_of("difik.robot") > layer_of("difik.errors")
    with pytest.raises(AssertionError, match="import cycles"):
        test_no_import_cycles((mods, edges))
    with pytest.raises(AssertionError, match="lower layer up"):
        test_imports_run_down_the_layers((mods, edges))
