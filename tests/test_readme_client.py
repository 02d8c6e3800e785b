"""The README's controller example runs as written, over HTTP and over zenoh, against the toy
bundle; and (marked `venv`) in a virtualenv with only the `client` extra installed."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import venv
from collections.abc import Iterator
from pathlib import Path

import pytest

from clients.launch import ServiceProcess, free_port
from tests.conftest import ROOT, TOY

README = ROOT / "README.md"
SECTION = "### A robot's controller"
HTTP_URL = "http://127.0.0.1:8000"
ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
LINE = re.compile(r"^(http|zenoh) (\d+) steps, (\d+) interventions, (\d+) missed deadlines$",
                  re.M)


def example_blocks() -> list[str]:
    """The python blocks of the README's controller section, in order."""
    text = README.read_text()
    assert SECTION in text, f"README has no section {SECTION!r}"
    section = re.split(r"\n#{2,3} ", text.split(SECTION, 1)[1], maxsplit=1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def run_example(python: str, code: str, url: str, endpoint: str, where: Path,
                env: dict[str, str] | None = None) -> list[tuple[str, int, int]]:
    """Run the code with the README's addresses replaced by the test service's; one
    (transport, steps, interventions) per episode it printed."""
    script = where / "controller.py"
    script.write_text(code.replace(HTTP_URL, url).replace(ZENOH_ENDPOINT, endpoint))
    r = subprocess.run([python, str(script)], capture_output=True, text=True, timeout=120,
                       cwd=where, env={**os.environ, **(env or {})})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return [(m[0], int(m[1]), int(m[2])) for m in LINE.findall(r.stdout)]


@pytest.fixture(scope="module")
def toy_service() -> Iterator[tuple[str, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ServiceProcess(TOY, extra_args=["--zenoh-listen", endpoint, "--robot", "toy"]) as svc:
        yield svc.url, endpoint


def test_readme_shows_the_loop_over_http_then_zenoh() -> None:
    http, zen = example_blocks()
    assert "HttpTransport" in http and HTTP_URL in http and "RateLoop" in http
    assert "ZenohTransport" in zen and ZENOH_ENDPOINT in zen and "control_loop" in zen


def test_http_example_runs_and_the_filter_steers(toy_service: tuple[str, str],
                                                 tmp_path: Path) -> None:
    http, _ = example_blocks()
    # the toy controller heads through the unit disc: the pessimistic filter must step in
    [(name, steps, interventions)] = run_example(sys.executable, http, *toy_service, tmp_path)
    assert name == "http" and steps == 30 and interventions > 0


def test_zenoh_example_runs_the_same_loop(toy_service: tuple[str, str], tmp_path: Path) -> None:
    http, zen = example_blocks()
    runs = run_example(sys.executable, http + "\n" + zen, *toy_service, tmp_path)
    assert [r[0] for r in runs] == ["http", "zenoh"]
    assert all(steps == 30 and interventions > 0 for _, steps, interventions in runs)


@pytest.mark.venv
@pytest.mark.timeout(600)
def test_http_example_runs_with_only_the_client_extra(
        toy_service: tuple[str, str], tmp_path_factory: pytest.TempPathFactory) -> None:
    """`pip install -e .[client]` in a fresh venv: none of the simulation, training or service
    runtime packages, and the README's HTTP loop still runs (from outside the source tree)."""
    env_dir = tmp_path_factory.mktemp("client-only") / "venv"
    venv.create(env_dir, with_pip=True)
    py = str(env_dir / "bin" / "python")
    r = subprocess.run([py, "-m", "pip", "install", "--disable-pip-version-check", "-q", "-e",
                        f"{ROOT}[client]"], capture_output=True, text=True, timeout=500,
                       env={**os.environ, "PIP_NO_INPUT": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    absent = ["gymnasium", "matplotlib", "torch", "onnxruntime", "fastapi", "zenoh"]
    probe = ("import importlib.util as u; "
             f"print(' '.join(m for m in {absent!r} if u.find_spec(m) is not None))")
    r = subprocess.run([py, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "", r.stdout + r.stderr
    http, _ = example_blocks()
    where = tmp_path_factory.mktemp("controller")
    [(name, steps, _)] = run_example(py, http, *toy_service, where, env={"PYTHONPATH": ""})
    assert name == "http" and steps == 30
