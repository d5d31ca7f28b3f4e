"""The package's shape (issue 35): module-level imports inside ``reeffield`` form no circle, the
runtime never imports ``export``, ``bench``, ``lab`` or torch, ``export`` imports neither bench nor lab
code (not even inside a function), and the bench's peer tables do not depend on the lab."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module_imports(pkg: str) -> dict[str, set[str]]:
    """{module: modules of the same package it imports at module level (not inside functions)}."""
    base = ROOT / pkg
    graph: dict[str, set[str]] = {}
    for path in base.rglob("*.py"):
        rel = path.relative_to(ROOT).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        package = name if rel.name == "__init__" else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.parse(path.read_text()).body:  # module level only: lazy imports break no circle
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = package.split(".")
                    target = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                # `from pkg import sub` needs the submodule, `from mod import name` the module
                deps.update(f"{target}.{a.name}" if (base.parent / f"{target}.{a.name}".replace(".", "/")).with_suffix(
                    ".py").exists() or (base.parent / f"{target}.{a.name}".replace(".", "/")).is_dir() else target
                    for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        graph[name] = deps
    return graph


def test_no_import_circles_in_the_runtime():
    graph = _module_imports("reeffield")
    known = set(graph)
    edges = {m: {d for d in deps if d in known and d != m} for m, deps in graph.items()}
    # a package's __init__ importing nothing of its own keeps it out of every cycle
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(edges[m]):
            if state.get(d) == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(d):] + [d]))
            if d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m, [m])


def test_the_runtime_imports_no_training_bench_or_torch_code():
    for module, deps in _module_imports("reeffield").items():
        bad = {d for d in deps if d.split(".")[0] in ("export", "bench", "lab", "torch", "torchvision")}
        assert not bad, (module, bad)


def _every_import(pkg: str) -> dict[str, set[str]]:
    """{file: top-level packages it imports anywhere, functions included}."""
    out = {}
    for path in (ROOT / pkg).rglob("*.py"):
        tops = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and not node.level and node.module:
                tops.add(node.module.split(".")[0])
            elif isinstance(node, ast.Import):
                tops.update(a.name.split(".")[0] for a in node.names)
        out[str(path.relative_to(ROOT))] = tops
    return out


def test_export_and_the_runtime_never_import_the_bench_or_the_lab():
    for pkg in ("export", "reeffield"):
        for module, tops in _every_import(pkg).items():
            assert not tops & {"bench", "lab"}, (module, tops & {"bench", "lab"})


def test_the_bench_does_not_import_the_lab():
    for module, tops in _every_import("bench").items():
        assert "lab" not in tops, module
