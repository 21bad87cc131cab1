"""The package layering holds: no import circles, and no package imports a layer above it (lazy imports
inside functions included, so a circle cannot hide behind a function-level import)."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "mindvla_jax"

# A package may import only what is listed for it (besides itself and the foundation modules).
FOUNDATION = {"config", "nn", "sharding", "geometry", "intents"}
ALLOWED = {
    "metrics": set(),
    "data": {"metrics"},   # the synthetic world's reference report and frame view use the official metric
    "model": set(),
    "memory": set(),
    "hf": {"model", "data"},
    "streaming": {"model", "memory"},
    "train": {"streaming", "model", "memory", "data"},
    "evaluation": {"streaming", "model", "memory", "data", "metrics"},
    "closedloop": {"data", "metrics"},    # the simulator side of `mindvla drive`: no model
    "drive": {"closedloop", "evaluation", "streaming", "model", "memory", "data", "metrics", "train"},
    "bench": {"streaming", "model", "memory", "data", "metrics", "evaluation", "train", "hf", "closedloop", "drive"},
    "rl": {"train", "model", "memory", "metrics"},
    "commands": {"train", "evaluation", "streaming", "model", "memory", "data", "metrics", "hf", "closedloop",
                 "drive", "rl"},
    "notebook": set(),   # what the notebooks share (finding the work directory); they import the rest themselves
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in out if m.startswith("mindvla_jax.")}


def _graph():
    modules = {_module_name(p): p for p in PKG.rglob("*.py")}
    edges = {}
    for name, path in modules.items():
        edges[name] = {m for m in _imports(path) if m in modules and m != name}
    return modules, edges


def _top(module: str) -> str:
    return module.split(".")[1] if module.count(".") >= 1 else ""


def test_no_package_imports_a_layer_above_it():
    _, edges = _graph()
    bad = []
    for src, dsts in edges.items():
        a = _top(src)
        if a not in ALLOWED:
            continue
        for dst in dsts:
            b = _top(dst)
            if b != a and b not in FOUNDATION and b not in ALLOWED[a]:
                bad.append(f"{src} -> {dst}")
    assert not bad, "imports across layers:\n" + "\n".join(sorted(bad))


def test_no_import_circles_between_modules():
    """No cycle among modules (a package's ``__init__`` re-exporting its own submodules is not a cycle)."""
    _, edges = _graph()

    def real(src, dst):  # drop package -> own submodule edges (re-exports)
        return not dst.startswith(src + ".")

    g = {s: {d for d in ds if real(s, d)} for s, ds in edges.items()}
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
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

    for v in g:
        if v not in index:
            visit(v)
    assert not cycles, f"import circles: {cycles}"
