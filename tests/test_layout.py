"""The package layering of docs/conventions.md: no import cycle, core/ imports nothing of inmp,
world/ and model/ never import data/, and box geometry is defined once."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def _imports() -> dict[str, set[str]]:
    """inmp module -> the inmp modules it imports (module level and inside functions)."""
    mods = {}
    for p in (SRC / "inmp").rglob("*.py"):
        name = ".".join(p.relative_to(SRC).with_suffix("").parts).removesuffix(".__init__")
        mods[name] = p

    def resolve(n: str) -> str | None:
        while n and n not in mods:
            n = n.rpartition(".")[0]
        return n or None

    graph = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("inmp"):
                names = [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names if a.name.startswith("inmp")]
            for n in names:
                t = resolve(n)
                if t and t != m and t != "inmp":
                    graph[m].add(t)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_and_the_layers_hold():
    graph = _imports()
    assert _cycles(graph) == []
    for m, deps in graph.items():
        if m.startswith("inmp.core"):
            assert all(d.startswith("inmp.core") for d in deps), (m, deps)
        if m.startswith(("inmp.world", "inmp.model", "inmp.metrics", "inmp.losses")):
            assert not any(d.startswith("inmp.data") for d in deps), (m, deps)
        if m.startswith(("inmp.model", "inmp.losses", "inmp.metrics")):
            assert not any(d.startswith(("inmp.lit", "inmp.jobs")) for d in deps), (m, deps)


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_box_geometry_is_defined_once():
    defs = []
    for p in (SRC / "inmp").rglob("*.py"):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef) and node.name in (
                "box_corners",
                "boxes_overlap",
                "box_corners_2d",
            ):
                defs.append((p.relative_to(SRC).as_posix(), node.name))
    assert sorted(defs) == [
        ("inmp/core/boxes.py", "box_corners"),
        ("inmp/core/boxes.py", "boxes_overlap"),
    ]
