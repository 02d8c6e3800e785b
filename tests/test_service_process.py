"""The real service process: audit log survives SIGKILL, CLI errors, and no torch at run time."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import venv
from pathlib import Path

import pytest

from clients.http import HttpClient, ServiceError
from clients.launch import ServiceProcess
from service.engine.audit import read_episode
from tests.conftest import ROOT, TOY


def test_audit_log_survives_sigkill(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    svc = ServiceProcess(TOY, log_dir=logs).start()
    acked = []
    try:
        with HttpClient(svc.url) as c:
            x = -3.0
            for t in range(25):
                r = c.step("killed-episode", t, {"state": [x, 0.4]}, [1.0, 0.0])
                acked.append(r)
                x += 0.1 * r["action"][0]
        svc.kill()
    finally:
        svc.stop()
    assert svc.proc is not None and svc.proc.returncode == -9
    log = read_episode(logs, "killed-episode")
    assert [x["t"] for x in log] == list(range(25))
    assert [x["response"] for x in log] == acked

    # a new process picks the episode up conservatively
    with ServiceProcess(TOY, log_dir=logs) as svc2, HttpClient(svc2.url) as c:
        r = c.step("killed-episode", 25, {"state": [-0.5, 0.9]}, [1.0, 0.0])
        assert r["restarted"] and r["diagnostics"]["radius"] == pytest.approx(0.5)
        with pytest.raises(ServiceError) as e:
            c.step("killed-episode", 3, {"state": [-0.5, 0.9]}, [1.0, 0.0])
        assert e.value.status == 409
    assert [x["t"] for x in read_episode(logs, "killed-episode")][-1] == 25


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in state  # a zombie has exited


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_service_child_dies_with_a_killed_parent() -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c",
         "import time; from clients.launch import ServiceProcess; "
         f"s = ServiceProcess({str(TOY)!r}).start(); print(s.proc.pid, flush=True); "
         "time.sleep(120)"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.kill()  # SIGKILL: no __exit__, no atexit
        parent.wait(10)
        deadline = time.monotonic() + 15
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(child)
    finally:
        parent.kill()


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service", *args], capture_output=True,
                          text=True, timeout=60, cwd=ROOT)


def test_cli_refuses_bad_arguments(tmp_path: Path) -> None:
    r = run_cli("--bundle", str(tmp_path))
    assert r.returncode == 2 and "no manifest.json" in r.stderr
    r = run_cli("--bundle", str(TOY), "--filter", "magic")
    assert r.returncode == 2 and "invalid choice" in r.stderr
    r = run_cli("--bundle", str(TOY), "--port", "70000")
    assert r.returncode == 2 and "not a TCP port" in r.stderr
    r = run_cli("--bundle", str(TOY), "--token-file", str(tmp_path / "missing"))
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = run_cli()
    assert r.returncode == 2 and "--bundle" in r.stderr


def test_cli_refuses_a_tampered_bundle(tmp_path: Path) -> None:
    import shutil

    b = tmp_path / "toy"
    shutil.copytree(TOY, b)
    (b / "value.onnx").write_bytes((b / "value.onnx").read_bytes() + b"\0")
    r = run_cli("--bundle", str(b))
    assert r.returncode == 2 and "value: sha256" in r.stderr


def test_service_process_never_imports_torch() -> None:
    code = (
        "import sys, numpy as np\n"
        "import service.__main__, service.fronts.app\n"
        "from service.fronts.app import create_app\n"
        "from service.fronts.runtime import Runtime\n"
        "from service.fronts.settings_sources import settings_of\n"
        "from fastapi.testclient import TestClient\n"
        f"rt = Runtime(settings_of(bundle={str(TOY)!r}))\n"
        "with TestClient(create_app(rt)) as c:\n"
        "    r = c.post('/step', json={'episode_id': 'e', 't': 0,\n"
        "        'observation': {'state': [-2.0, 0.1]}, 'nominal_action': [1.0, 0.0]})\n"
        "    assert r.status_code == 200, r.text\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in\n"
        "       ('torch', 'mani_skill', 'sapien', 'training', 'clients', 'envs')]\n"
        "print('BAD', bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.venv
@pytest.mark.timeout(900)
def test_service_extra_alone_installs_and_serves(tmp_path_factory: pytest.TempPathFactory) -> None:
    """A venv with `pip install .[service]` only: no torch to import, and the service works."""
    env_dir = tmp_path_factory.mktemp("service-only") / "venv"
    venv.create(env_dir, with_pip=True)
    py = str(env_dir / "bin" / "python")
    pip = [py, "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    r = subprocess.run([*pip, f"{ROOT}[service]"], capture_output=True, text=True, timeout=800,
                       env={**os.environ, "PIP_NO_INPUT": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    r = subprocess.run([py, "-c", "import torch"], capture_output=True, text=True)
    assert r.returncode != 0 and "No module named 'torch'" in r.stderr
    # run the service from that venv; talk to it from ours
    with ServiceProcess(TOY, python=py, env={"PYTHONPATH": ""}) as svc, HttpClient(svc.url) as c:
        r1 = c.step("solo", 0, {"state": [-1.3, 0.0]}, [1.0, 0.0], filter="pessimistic")
        assert r1["intervened"] and r1["bundle"] == "toy"


def test_free_port_never_repeats_a_port(monkeypatch: pytest.MonkeyPatch) -> None:
    import clients.launch as launch

    handed = iter([45001, 45001, 45001, 45002])  # the OS offering a just-closed port again

    class FakeSocket:
        def __enter__(self) -> FakeSocket:
            return self

        def __exit__(self, *exc: object) -> None:
            pass

        def bind(self, addr: object) -> None:
            pass

        def getsockname(self) -> tuple[str, int]:
            return ("127.0.0.1", next(handed))

    monkeypatch.setattr(launch, "_HANDED_OUT", set())
    monkeypatch.setattr(launch.socket, "socket", FakeSocket)
    assert launch.free_port() == 45001
    assert launch.free_port() == 45002
