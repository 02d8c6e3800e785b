"""service/ as a house of rooms (docs/design.md, "The house"): no import circle (imports inside
functions count), each room imports only the rooms below it and only fronts/ a transport, no
module past ~400 lines, no old module path left behind, uvicorn's internals only under an exact
pin, and no benchmark record in the code's docstrings or comments (docs/results/ holds those)."""

from __future__ import annotations

import ast
import importlib.metadata
import importlib.util
import io
import re
import subprocess
import sys
import tokenize
import tomllib
from pathlib import Path

from tests.conftest import ROOT
from tests.test_client_layers import find_cycle, imported, module_graph, module_name

SERVICE = ROOT / "service"
MAX_LINES = 420
"""About 400 lines a module: one job, readable in one sitting."""

ROOMS: dict[str, set[str]] = {
    "ops": set(),
    "bundle": set(),
    "wire": {"bundle"},
    "core": {"bundle", "wire"},
    "engine": {"core", "wire", "bundle", "ops"},
    "fronts": {"engine", "core", "wire", "bundle", "ops"},
}
"""Each room and the rooms it may import; `python -m service` (service/__main__.py) builds the
process from all of them."""

TRANSPORTS = ("fastapi", "starlette", "uvicorn", "zenoh")
"""Libraries only the fronts (and the process's entry point) may import."""

KNOWS_THE_UVICORN_PIN = {"service/fronts/http_protocol.py"}
"""Modules that import uvicorn's internals (anything below the top-level `uvicorn`): each says
in its docstring that it relies on the exact version pinned in pyproject.toml."""

OLD_MODULES = ("aci", "app", "audit", "auth", "bundle_check", "bundle_quality", "collector",
               "episodes", "filters", "fleet", "http_server", "latent", "logs", "metrics",
               "openapi", "pgd", "protocol", "quick_step", "runtime", "shards", "signature",
               "validation", "watchdog", "zenoh_endpoint")
"""The flat service/ of before the rooms (service.bundle, service.wire and service.engine are
rooms now, whose __init__ exports nothing)."""


def service_files() -> list[Path]:
    return sorted(SERVICE.rglob("*.py"))


def room_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ROOMS else None


# -- import circles ------------------------------------------------------------------------------


def test_the_detector_sees_the_old_bundle_circle(tmp_path: Path) -> None:
    """The shape of the circle the rooms removed: a module whose `__main__` block imports the
    checker, which imports the module back. Caught through the function-level import, and gone
    once the checker is reached from a package's __main__.py instead."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "bundle.py").write_text(
        "X = 1\n\nif __name__ == '__main__':\n    from pkg.bundle_check import main\n")
    (pkg / "bundle_check.py").write_text("from pkg.bundle import X\n\ndef main():\n    return X\n")
    graph = module_graph(pkg, "pkg")
    assert graph["pkg.bundle"] == {"pkg.bundle_check"}
    assert find_cycle(graph) == ["pkg.bundle", "pkg.bundle_check", "pkg.bundle"]
    (pkg / "bundle.py").write_text("X = 1\n")
    (pkg / "__main__.py").write_text("from pkg.bundle_check import main\n")
    assert find_cycle(module_graph(pkg, "pkg")) is None


def test_the_detector_on_a_tiny_graph() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"a", "c"}}) is None


def test_service_has_no_import_circle() -> None:
    graph = module_graph(SERVICE, "service")
    assert {"service.bundle.manifest", "service.bundle.check", "service.engine.scheduler",
            "service.fronts.zenoh_endpoint", "service.__main__"} <= set(graph)
    assert find_cycle(graph) is None


def room_graph() -> dict[str, set[str]]:
    """Room -> the other rooms its modules import."""
    rooms: dict[str, set[str]] = {r: set() for r in ROOMS}
    for module, deps in module_graph(SERVICE, "service").items():
        room = room_of(module)
        if room is not None:
            rooms[room] |= {r for d in deps if (r := room_of(d)) not in (None, room)}
    return rooms


def test_each_room_imports_only_the_rooms_below_it() -> None:
    rooms = room_graph()
    assert find_cycle(rooms) is None
    wrong = {room: sorted(deps - ROOMS[room]) for room, deps in rooms.items()
             if deps - ROOMS[room]}
    assert not wrong, f"rooms importing rooms they may not: {wrong}"


def test_only_the_fronts_import_a_transport() -> None:
    found = []
    for path in service_files():
        module = module_name(SERVICE, "service", path)
        if room_of(module) in (None, "fronts"):
            continue
        hit = sorted({n.split(".")[0] for n in imported(path, module)} & set(TRANSPORTS))
        if hit:
            found.append(f"{path.relative_to(ROOT)}: {hit}")
    assert found == []


# -- the rooms' shape ----------------------------------------------------------------------------


def test_no_module_of_service_is_over_about_400_lines() -> None:
    long = {str(p.relative_to(ROOT)): n for p in service_files()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines (split them along their seams): {long}"


def test_every_module_says_why_it_exists() -> None:
    missing = [str(p.relative_to(ROOT)) for p in service_files()
               if not ast.get_docstring(ast.parse(p.read_text()))]
    assert missing == []


def test_no_old_module_path_is_left_behind() -> None:
    """No module under an old name, not even one that re-exports the new ones; and a package's
    __init__ is its docstring alone, so nothing is importable from two places."""
    old = [f"service.{m}" for m in OLD_MODULES
           if (SERVICE / f"{m}.py").exists() or (SERVICE / m).is_dir()]
    assert old == []
    assert importlib.util.find_spec("service.protocol") is None
    for init in SERVICE.rglob("__init__.py"):
        body = ast.parse(init.read_text()).body
        code = [s for s in body
                if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))]
        assert code == [], f"{init.relative_to(ROOT)} does more than name its room"


def test_the_entry_points_run() -> None:
    for module in ("service", "service.bundle", "service.fronts.auth"):
        r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                           text=True, timeout=120, cwd=ROOT)
        assert r.returncode == 0, f"python -m {module} --help: {r.stderr[-2000:]}"
        assert "usage:" in r.stdout


# -- uvicorn's internals and their pin -----------------------------------------------------------


def uvicorn_requirements() -> list[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lists = [project.get("dependencies", []), *project.get("optional-dependencies", {}).values()]
    return [r for reqs in lists for r in reqs if re.match(r"uvicorn\b", r)]


def test_uvicorn_is_pinned_to_the_installed_version() -> None:
    pins = uvicorn_requirements()
    assert pins, "no extra lists uvicorn"
    installed = importlib.metadata.version("uvicorn")
    assert all(re.fullmatch(r"uvicorn(\[[^\]]*\])?==[0-9][0-9A-Za-z.]*", p) for p in pins), (
        f"uvicorn must be pinned with == wherever it is listed (its internals are used): {pins}")
    assert {p.split("==")[1] for p in pins} == {installed}, (
        f"pyproject.toml pins {pins}, {installed} is installed")


def test_msgspec_is_held_to_the_minor_version_whose_error_texts_are_read() -> None:
    """service/wire/step_codec.py reads msgspec's error texts (not its API): the minor version
    is bounded in pyproject.toml, and the installed one is inside the bound."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    service = project["optional-dependencies"]["service"]
    pins = [r for r in service if re.match(r"msgspec\b", r)]
    assert len(pins) == 1, service
    m = re.fullmatch(r"msgspec>=(\d+)\.(\d+),<(\d+)\.(\d+)", pins[0])
    assert m, pins
    low, high = (int(m[1]), int(m[2])), (int(m[3]), int(m[4]))
    assert high == (low[0], low[1] + 1), f"one minor version only: {pins[0]}"
    installed = tuple(int(x) for x in importlib.metadata.version("msgspec").split(".")[:2])
    assert low <= installed < high, (pins[0], installed)
    doc = ast.get_docstring(ast.parse((SERVICE / "wire" / "step_codec.py").read_text())) or ""
    assert "pinned in pyproject.toml" in doc


def uvicorn_internals(path: Path) -> set[str]:
    """The uvicorn submodules a source file imports (anything but the top-level package)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level
                 else [])
        found |= {n for n in names if n.startswith("uvicorn.")}
    return found


def test_only_the_listed_modules_use_uvicorn_internals() -> None:
    users = {str(p.relative_to(ROOT)) for folder in ("service", "clients", "benchmarks",
                                                     "training", "envs", "tests")
             for p in (ROOT / folder).rglob("*.py") if uvicorn_internals(p)}
    assert users == KNOWS_THE_UVICORN_PIN, (
        f"modules importing uvicorn internals: {sorted(users)}; listed as knowing the pin: "
        f"{sorted(KNOWS_THE_UVICORN_PIN)}")
    for rel in sorted(KNOWS_THE_UVICORN_PIN):
        doc = ast.get_docstring(ast.parse((ROOT / rel).read_text())) or ""
        assert "pyproject.toml" in doc and "pin" in doc, f"{rel} does not name the pin"


def test_a_uvicorn_internal_import_is_seen(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text("import uvicorn\n\ndef f():\n    from uvicorn.protocols.http import h11_impl\n")
    assert uvicorn_internals(src) == {"uvicorn.protocols.http"}
    src.write_text("import uvicorn\nfrom uvicorn import Config\n")
    assert uvicorn_internals(src) == set()


# -- no benchmark records in the code ------------------------------------------------------------

RECORD = [
    re.compile(r"\bmeasured (on|at)\b", re.I),
    re.compile(r"\b\d+[- ]core (host|machine|box)\b", re.I),
]
"""Where a figure was measured: a record, whatever its number."""
SETTING = [
    re.compile(r"\b\d[\d,]*\s+(?:[A-Z][a-z]+\s+)?robots\b"),
    re.compile(r"\bon (a|the) (quiet|saturated|loaded|busy|shared) (core|host|machine)\b", re.I),
]
"""A run's setting (how many robots, which machine): a record when a figure comes with it."""
FIGURE = re.compile(r"\b\d[\d,.]*\s?(?:ms|us|µs|s|%)(?![A-Za-z])")


def benchmark_records(text: str) -> list[str]:
    """The sentences of a docstring or comment that record a measurement: where it was measured,
    or a run's setting (robots, a loaded host) beside a duration or a share."""
    flat = " ".join(text.split())
    found = []
    for sentence in re.split(r"(?<=[.;:])\s+(?=[A-Z(`])", flat):
        if any(r.search(sentence) for r in RECORD) or (
                any(r.search(sentence) for r in SETTING) and FIGURE.search(sentence)):
            found.append(sentence)
    return found


def docstrings_and_comments(path: Path) -> list[tuple[int, str]]:
    source = path.read_text()
    out = []
    for node in ast.walk(ast.parse(source)):
        body = getattr(node, "body", None)
        if isinstance(body, list):  # module, class and function docstrings, attribute docstrings
            out += [(s.lineno, s.value.value) for s in body
                    if isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant)
                    and isinstance(s.value.value, str)]
    out += [(t.start[0], t.string) for t in tokenize.generate_tokens(io.StringIO(source).readline)
            if t.type == tokenize.COMMENT]
    return out


def test_the_record_detector_tells_a_record_from_a_reason() -> None:
    assert benchmark_records("On a saturated 2-core host batches took 25 to 38 ms.")
    assert benchmark_records("Young collections ran 90 times at 48 robots, 1 ms each.")
    assert benchmark_records("(measured at 128 robots: both targets in 5 of 6 runs)")
    assert not benchmark_records("The wait is never taken by a lone robot (15 Hz x 12 ms = 0.18 "
                                 "expected arrivals). CPython's default is 5 ms.")
    assert benchmark_records("It costs about 50 us a Franka step on a quiet core.")
    assert not benchmark_records("A step allocates far more than the default threshold.")
    assert not benchmark_records("On a saturated host batch times spread far above the median.")


def test_no_benchmark_records_in_service_docstrings_or_comments() -> None:
    found = [f"{p.relative_to(ROOT)}:{line}: {s}" for p in service_files()
             for line, text in docstrings_and_comments(p) for s in benchmark_records(text)]
    assert found == [], "move measurements to docs/results, keep the why:\n" + "\n".join(found)
