"""The package layout is the architecture: each layer imports only the layers below it, and
no module imports another that (directly or not) imports it back.

Every ``import`` in every module counts, the ones inside functions too: a lazy import is
for an optional heavy dependency, never a way round a layer or a circle.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "lensd"

#: lowest first; a module may import its own layer and the ones before it
LAYERS = ("errors", "core", "io", "maps", "teach", "ros", "config", "bus", "devices", "daemon", "cli")


def _module(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The lensd modules ``path`` imports (``from lensd.x import y``: lensd.x.y if that is a
    module, else lensd.x)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("lensd"))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("lensd") and not node.level:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.add(sub if _exists(sub) else node.module)
    return out


def _exists(module: str) -> bool:
    p = PACKAGE.parent.joinpath(*module.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _graph() -> dict[str, set[str]]:
    return {_module(p): _imports(p) for p in PACKAGE.rglob("*.py")}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def test_every_module_is_in_a_layer():
    loose = sorted(m for m in _graph() if _layer(m) is None and m not in ("lensd", "lensd.__main__"))
    assert not loose, f"modules outside the layers {LAYERS}: {loose}"


def test_no_import_runs_back_up_a_layer():
    upward = sorted(f"{m} -> {i}" for m, deps in _graph().items() for i in deps
                    if _layer(m) is not None and _layer(i) is not None and _layer(i) > _layer(m))
    assert not upward, "imports that run back up a layer:\n" + "\n".join(upward)


def test_no_import_circles():
    graph = _graph()
    circles: list[list[str]] = []
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if d == m or d == "lensd":
                continue
            if state.get(d) == 1:
                circles.append(stack[stack.index(d):] + [d])
            elif d in graph and not state.get(d):
                visit(d, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if not state.get(m):
            visit(m, [])
    assert not circles, "import circles:\n" + "\n".join(" -> ".join(c) for c in circles)
