"""Shared fixtures: the committed toy bundle, and in-process service apps built on it; and the
test parts (markers `train` and `sim`, registered in pyproject.toml).

A test that asks for a bundle trained here is marked `train`. A file whose own `pytestmark`
the -m expression deselects is not even imported, so `pytest -m "not train and not sim"` runs
where torch, ManiSkill, gymnasium and matplotlib are not installed (the service and client
extras only).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from _pytest.mark.expression import Expression
from fastapi.testclient import TestClient

from service.fronts.app import create_app
from service.fronts.runtime import Runtime
from service.fronts.settings_sources import settings_of

ROOT = Path(__file__).resolve().parents[1]
TOY = ROOT / "exported_models" / "toy"
COMMITTED_BUNDLES = tuple(sorted(p.name for p in (ROOT / "exported_models").iterdir()
                                 if (p / "manifest.json").is_file()))
"""Every bundle under exported_models/ (each folder there is one), so a new one is checked too."""


TRAINING_FIXTURES = frozenset({"dubins_tiny_bundle", "franka_tiny_bundle"})
"""Fixtures that run the training pipeline (torch; ManiSkill for Franka)."""
_FILE_MARKS = re.compile(r"^pytestmark\s*=\s*(.+)$", re.M)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if TRAINING_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.train)


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """True for a test file whose every test -m deselects by the file's own markers: importing it
    would fail where its extra is not installed, and none of its tests would run anyway."""
    expr = config.getoption("markexpr", "")
    if not expr or collection_path.suffix != ".py" or not collection_path.name.startswith("test_"):
        return None
    found = _FILE_MARKS.search(collection_path.read_text())
    if found is None:
        return None
    marks = set(re.findall(r"pytest\.mark\.(\w+)", found.group(1)))
    every = marks | {m.split(":")[0].strip() for m in config.getini("markers")}
    try:
        compiled = Expression.compile(expr)
        # deselected whatever other markers its tests carry
        if not any(compiled.evaluate(lambda name, _m=m, **kw: name in _m) for m in (marks, every)):
            return True
    except Exception:  # an expression this hook cannot read: let pytest collect and decide
        return None
    return None


@pytest.fixture(scope="session")
def toy_bundle() -> Path:
    return TOY


@pytest.fixture
def make_client(tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """Build a TestClient over a fresh Runtime; keyword arguments: flat settings (settings_of)."""
    clients: list[TestClient] = []

    def make(**kw: object) -> TestClient:
        kw.setdefault("bundle", TOY)
        kw.setdefault("log_dir", tmp_path / "audit")
        runtime = Runtime(settings_of(**kw))  # type: ignore[arg-type]
        c = TestClient(create_app(runtime), raise_server_exceptions=False)
        c.__enter__()
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()


def count_thread_starts(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """From now on, the name of every Python thread started in this process (zenoh-python's
    default callbacks start one each: a thread a step, if a get is given one)."""
    import threading

    starts: list[str] = []
    start = threading.Thread.start

    def counting_start(self: threading.Thread) -> None:
        starts.append(self.name)
        start(self)

    monkeypatch.setattr(threading.Thread, "start", counting_start)
    return starts


def step_body(
    episode: str = "ep-1",
    t: int = 0,
    state: tuple[float, float] = (-2.0, 0.15),
    action: tuple[float, float] = (1.0, 0.0),
    **extra: object,
) -> dict:
    return {
        "episode_id": episode,
        "t": t,
        "observation": {"state": list(state)},
        "nominal_action": list(action),
        **extra,
    }


@pytest.fixture(scope="session")
def dubins_tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny Dubins pipeline, run once per test session (about half a minute)."""
    import subprocess
    import sys

    work = tmp_path_factory.mktemp("dubins-tiny")
    out = work / "bundle"
    r = subprocess.run(
        [sys.executable, "-m", "training", "dubins", "--preset", "tiny", "--no-progress",
         "--work", str(work), "--out", str(out)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out


FRANKA_TINY_WM_STEPS = 24
"""Not the tiny preset's 20, so the tests see that --wm-steps reaches the world model."""


@pytest.fixture(scope="session")
def franka_tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny Franka pipeline (ManiSkill data, world model, value, export), once per session
    (about a minute and a half: most of it is building and rendering the simulator)."""
    import subprocess
    import sys

    work = tmp_path_factory.mktemp("franka-tiny")
    out = work / "bundle"
    r = subprocess.run(
        [sys.executable, "-m", "training", "franka", "--preset", "tiny", "--no-progress",
         "--threads", "1", "--work", str(work), "--out", str(out),
         "--wm-steps", str(FRANKA_TINY_WM_STEPS)],
        capture_output=True, text=True, timeout=3600, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out
