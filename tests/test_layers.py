"""The import graph of bac/ and envs/ (read with ast, nothing imported): no cycle between
modules, and between layers only downward arrows. Every import counts, a lazy one inside a
function too: it is an arrow all the same, only taken later."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# Bottom first. A module may import its own layer and the layers below, never one above.
# The package roots (bac/__init__.py: the bac.load / bac.train facade, and __main__) sit on top.
LAYERS: list[tuple[str, ...]] = [
    ("envs",),
    ("bac.base",),
    ("bac.core",),
    ("bac.rl",),
    ("bac.io",),
    ("bac.build", "bac.agent", "bac.program", "bac.stopping", "bac.runner",
     "bac.side_by_side"),
    ("bac.eval",),
    ("bac.report",),
    ("bac.cli", "bac.commands", "bac.render"),
    ("bac", "bac.__main__"),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for top in ("bac", "envs")
            for p in sorted((REPO / top).rglob("*.py"))}


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules `name` imports (`from a import b` counts as a.b when that is one)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.module == "bac" and all(a.name.startswith("__") for a in node.names):
                continue  # bac.__version__: a constant, not the facade
            base = node.module or ""
            if node.level:  # relative: from . import x / from .m import x
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # bac.base.config.Config -> bac.base.config
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {n: imported(n, p, set(mods)) for n, p in mods.items()}


def layer_of(name: str) -> int:
    """Index in LAYERS of the longest prefix naming `name`'s layer."""
    best, best_len = None, -1
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            if (name == prefix or name.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = i, len(prefix)
    assert best is not None, f"{name} is in no layer: add it to LAYERS"
    return best


def test_every_module_has_a_layer_and_the_graph_is_read():
    g = graph()
    assert {"bac.cli", "bac.commands.eval_noise", "bac.base.config", "envs.contract"} <= set(g)
    for name in g:
        layer_of(name)
    # the reader sees the arrows it must (a check that it is not blind)
    assert "bac.commands.eval_noise" in g["bac.cli"]  # a lazy import inside a function
    assert "bac.base.config" in g["bac.io.rundir"]


def test_no_import_cycle():
    g = graph()
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(n, stack):
        state[n] = 1
        for m in sorted(g[n]):
            if state.get(m) == 1:
                cycle = stack[stack.index(m):] + [m]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m, stack + [m])
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n, [n])


def test_imports_only_point_down():
    up = [f"{a} (layer {layer_of(a)}) imports {b} (layer {layer_of(b)})"
          for a, deps in sorted(graph().items()) for b in sorted(deps)
          if layer_of(b) > layer_of(a)]
    assert not up, "upward imports:\n" + "\n".join(up)


def test_envs_never_imports_bac():
    bad = [f"{a} imports {b}" for a, deps in graph().items() if a.startswith("envs")
           for b in deps if b.split(".")[0] == "bac"]
    assert not bad, bad


def test_no_module_over_400_lines():
    """One idea per module: a module that grows past 400 lines holds more than one (split it by
    idea, as CONTRIBUTING.md says)."""
    long = {name: n for name, path in modules().items()
            if (n := len(path.read_text().splitlines())) > 400}
    assert not long, f"modules over 400 lines: {long}"
