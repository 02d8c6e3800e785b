"""The clients' layering: no import circle (imports inside functions count), and the transport a
robot's controller installs alone needs nothing of the simulators, training or the service's
runtime, and spells no wire name of its own (service.wire.names defines them once)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

CLIENTS = ROOT / "clients"


def module_name(root: Path, package: str, path: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join((package, *parts))


def imported(path: Path, module: str) -> set[str]:
    """Every dotted name `module` imports anywhere in its source, with the packages each one
    initialises on the way (importing a.b.c runs a/b/__init__.py first)."""
    pkg = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join([*up, *([base] if base else [])])
            names |= {base} | {f"{base}.{a.name}" for a in node.names}
    return {".".join(n.split(".")[:i]) for n in names for i in range(1, n.count(".") + 2)}


def module_graph(root: Path, package: str) -> dict[str, set[str]]:
    """Module -> the package's modules it imports. A module's own enclosing packages are left
    out: they are initialised before it, importing them from inside is no circle."""
    files = {module_name(root, package, p): p for p in root.rglob("*.py")}
    return {m: {d for d in imported(p, m) if d in files and d != m and not m.startswith(d + ".")}
            for m, p in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as a path that returns to its start, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return [*stack[stack.index(d):], d]
            if d not in state and (found := visit(d)) is not None:
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)) is not None:
            return found
    return None


def test_the_checker_sees_a_circle_through_a_function_level_import(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from pkg.sub.b import B\n")
    (pkg / "a.py").write_text("from pkg.sub.b import B\n")
    (pkg / "sub" / "b.py").write_text("B = 1\n\ndef late():\n    from pkg import a\n")
    (pkg / "c.py").write_text("from . import a\n")
    graph = module_graph(pkg, "pkg")
    assert graph["pkg.c"] == {"pkg.a"}
    assert graph["pkg.sub.b"] == {"pkg.a"}  # its own package pkg.sub is no edge
    assert find_cycle(graph) == ["pkg.a", "pkg.sub", "pkg.sub.b", "pkg.a"]
    (pkg / "sub" / "b.py").write_text("B = 1\n")
    assert find_cycle(module_graph(pkg, "pkg")) is None


def test_clients_have_no_import_circle() -> None:
    graph = module_graph(CLIENTS, "clients")
    assert {"clients.drive", "clients.franka", "clients.plots"} <= set(graph)
    assert find_cycle(graph) is None


def test_the_transport_imports_only_the_wire() -> None:
    code = ("import json, sys\n"
            "import clients.transport, clients.transport.zenoh\n"
            "print(json.dumps(sorted(sys.modules)))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    loaded = json.loads(r.stdout)
    heavy = {"torch", "gymnasium", "matplotlib", "onnxruntime", "fastapi", "uvicorn",
             "starlette", "mani_skill", "sapien", "envs", "training", "benchmarks"}
    assert sorted({m.split(".")[0] for m in loaded} & heavy) == []
    ours = {m for m in loaded if m.split(".")[0] in ("clients", "service")}
    allowed = {"clients", "clients.http", "service", "service.wire", "service.wire.names",
               "service.wire.errors", "service.wire.schema", "service.wire.codec"}
    assert sorted(m for m in ours if m not in allowed
                  and not m.startswith("clients.transport")) == []


def _docstrings(tree: ast.Module) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list):
            ids |= {id(s.value) for s in body
                    if isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant)}
    return ids


def test_the_transport_spells_no_route_key_or_media_type() -> None:
    wire_names = ("skeptic/", "/step", "/model", "/health", "/episodes", "/metrics",
                  "application/")
    files = [*sorted((CLIENTS / "transport").glob("*.py")), CLIENTS / "http.py",
             CLIENTS / "launch.py"]
    spelled = []
    for f in files:
        tree = ast.parse(f.read_text())
        docs = _docstrings(tree)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Constant) and isinstance(node.value, str)
                    and id(node) not in docs
                    and any(w in node.value for w in wire_names)):
                spelled.append(f"{f.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert spelled == []
