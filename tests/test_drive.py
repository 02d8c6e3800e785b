"""Closed-loop driving through a real service process: JSON, same starts per seed, plots, study,
and the command line's refusals. Short episodes (--max-steps) keep the whole file fast."""

from __future__ import annotations

import csv
import itertools
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from clients import drive, study
from clients.http import HttpClient
from clients.launch import ServiceProcess, free_port
from envs.dubins import DubinsConfig, DubinsEnv, step_dynamics
from service.wire.schema import FILTERS, Diagnostics
from tests.conftest import ROOT, TOY

pytestmark = pytest.mark.sim

MAX_STEPS = 8
PER_EPISODE_KEYS = {"seed", "outcome", "steps", "interventions", "first_intervention",
                    "min_margin"}


@pytest.fixture(scope="session")
def tiny_bundle(dubins_tiny_bundle: Path) -> Path:
    """conftest's session build of the tiny Dubins pipeline (shared with the training tests)."""
    return dubins_tiny_bundle


@pytest.fixture(scope="module")
def service_url(tiny_bundle: Path) -> Iterator[str]:
    with ServiceProcess(tiny_bundle) as svc:
        yield svc.url


def _drive(*args: str) -> int:
    return drive.main(["--env", "dubins", *args])


def test_no_slip_factor_means_no_zone() -> None:
    # DubinsConfig's own default has the zone on; drive must switch it off unless asked
    assert DubinsConfig().slip_enabled
    assert not drive.dubins_config().slip_enabled
    on = drive.dubins_config(slip_factor=1.5)
    assert on.slip_enabled and on.slip_centre == DubinsConfig().slip_centre
    moved = drive.dubins_config(slip_factor=2.0, slip_centre=(0.1, 0.2), slip_radius=0.3,
                                max_steps=5)
    assert (moved.slip_centre, moved.slip_radius, moved.max_steps) == ((0.1, 0.2), 0.3, 5)


def test_every_filter_json_and_same_starts(service_url: str, tmp_path: Path) -> None:
    seed, n = 7, 2
    starts = {}
    for f in FILTERS:
        out = tmp_path / f"{f}.json"
        rc = _drive("--url", service_url, "--filter", f, "--episodes", str(n), "--seed",
                    str(seed), "--slip-factor", "1.5", "--max-steps", str(MAX_STEPS),
                    "--json", str(out), "--quiet")
        assert rc == 0
        d = json.loads(out.read_text())
        assert d["env"] == "dubins" and d["filter"] == f and d["seed"] == seed
        assert d["episodes"] == n == len(d["per_episode"])
        assert d["success"] + d["failure"] + d["incompletion"] == n
        assert d["steps"] == sum(e["steps"] for e in d["per_episode"])
        assert d["slip"] == {"enabled": True, "factor": 1.5, "centre": [-0.75, 0.0],
                             "radius": 0.35}
        assert d["bundle"]["name"] and d["bundle"]["version"]
        for i, e in enumerate(d["per_episode"]):
            assert set(e) >= PER_EPISODE_KEYS
            assert e["seed"] == seed + i
            assert e["outcome"] in ("success", "failure", "incompletion")
            assert 1 <= e["steps"] <= MAX_STEPS
            assert (e["first_intervention"] is None) == (e["interventions"] == 0)
            assert (e["outcome"] == "failure") == (e["min_margin"] < 0)
            if f == "none":
                assert e["interventions"] == 0
        starts[f] = [e["start"] for e in d["per_episode"]]
    for f in FILTERS:
        assert starts[f] == starts["none"]
    env = DubinsEnv(drive.dubins_config(slip_factor=1.5))
    expected = [env.reset(seed=seed + i)[1]["state"].tolist() for i in range(n)]
    assert starts["none"] == expected
    assert expected[0] != expected[1]


def test_runner_records_follow_the_service(service_url: str) -> None:
    """The env executes the service's action (not the nominal) and the records chain up."""
    adapter = drive.make_adapter("dubins", slip_factor=1.5, max_steps=MAX_STEPS)
    with HttpClient(service_url, packed_arrays=True) as c:
        res = {f: drive.run_filter(c, adapter, f, 1, 3, {"name": "x"}) for f in FILTERS}
    for f, r in res.items():
        ep = r.episodes[0]
        recs = ep.records
        assert [x.t for x in recs] == list(range(ep.steps))
        assert recs[0].state == ep.start == res["none"].episodes[0].start
        for a, b in itertools.pairwise(recs):
            assert a.next_state == b.state
        for x in recs:
            assert set(x.diagnostics) == set(Diagnostics.model_fields)
            assert x.diagnostics["filter"] == f
            assert x.source == ("safety" if x.intervened else "nominal")
            want = step_dynamics(np.array(x.state), float(np.float32(x.action[0])),
                                 adapter.config)  # type: ignore[attr-defined]
            np.testing.assert_allclose(x.next_state, want, atol=1e-9)
            if f == "none":
                np.testing.assert_allclose(x.action, x.nominal, atol=1e-6)
        assert recs[0].diagnostics["prediction_error"] is None
        assert all(x.diagnostics["prediction_error"] is not None for x in recs[1:])
        assert ep.interventions == ep.summary["interventions"]


def test_bundle_mode_cli_writes_plot(tiny_bundle: Path, tmp_path: Path) -> None:
    """The real entry point, starting (and stopping) its own service."""
    r = subprocess.run(
        [sys.executable, "-m", "clients.drive", "--env", "dubins", "--bundle",
         str(tiny_bundle), "--filter", "pessimistic", "--episodes", "2", "--seed", "0",
         "--slip-factor", "1.5", "--max-steps", "6", "--plot", str(tmp_path / "figs"),
         "--json", str(tmp_path / "out.json")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    png = tmp_path / "figs" / "dubins_pessimistic_slip1.5.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "episode 2/2 seed 1" in r.stdout and "first intervention" in r.stdout
    assert json.loads((tmp_path / "out.json").read_text())["episodes"] == 2


def test_study_writes_table_csv_json_and_figure(service_url: str, tmp_path: Path) -> None:
    out = tmp_path / "results"
    rc = study.main(["--env", "dubins", "--url", service_url, "--episodes", "2", "--seed", "0",
                     "--max-steps", "5", "--out", str(out), "--filters", "latentsafe",
                     "pessimistic", "--quiet"])
    assert rc == 0
    rows = list(csv.DictReader((out / "dubins_results.csv").open()))
    assert [(r["filter"], r["condition"]) for r in rows] == [
        ("latentsafe", "noslip"), ("pessimistic", "noslip"),
        ("latentsafe", "slip1.5"), ("pessimistic", "slip1.5")]
    for r in rows:
        assert int(r["success"]) + int(r["failure"]) + int(r["incompletion"]) == 2
    table = (out / "dubins_table.md").read_text()
    assert "| pessimistic | zone x1.5 |" in table and "| latentsafe | no zone |" in table
    d = json.loads((out / "dubins_results.json").read_text())
    assert len(d["runs"]) == 4 and d["rollout"]["figure"] == "dubins_rollout.png"
    starts = {(r["filter"], r["condition"]): [e["start"] for e in r["per_episode"]]
              for r in d["runs"]}
    assert len({json.dumps(v) for v in starts.values()}) == 1
    assert (out / "dubins_rollout.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "franka-moon"], "invalid choice"),
        (["--url", "http://127.0.0.1:1", "--bundle", "x"], "exactly one of --url"),
        ([], "exactly one of --url"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--slip-factor", "0"], "--slip-factor must be"),
        (["--slip-factor", "-1.5"], "--slip-factor must be"),
        (["--slip-factor", "nan"], "--slip-factor must be"),
        (["--slip-radius", "0.3"], "only --slip-factor switches on"),
        (["--filter", "magic"], "invalid choice"),
        (["--max-steps", "0"], "--max-steps must be >= 1"),
        (["--url", "localhost:8000"], "is not an http"),
        (["--bundle", "/nonexistent/bundle"], "no manifest.json"),
    ],
)
def test_bad_arguments_exit_2(args: list[str], message: str,
                              capsys: pytest.CaptureFixture[str]) -> None:
    base = {"--env": "dubins", "--filter": "none", "--episodes": "1"}
    flags = set(args)
    argv = [x for k, v in base.items() if k not in flags for x in (k, v)]
    if not flags & {"--url", "--bundle"} and args:
        argv += ["--url", "http://127.0.0.1:1"]
    with pytest.raises(SystemExit) as e:
        drive.main(argv + args)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_unreachable_url_is_one_clear_line(capsys: pytest.CaptureFixture[str]) -> None:
    rc = _drive("--url", f"http://127.0.0.1:{free_port()}", "--filter", "none",
                "--episodes", "1", "--quiet")
    err = capsys.readouterr().err
    assert rc == 1 and "cannot reach the service" in err and "Traceback" not in err


def test_wrong_bundle_for_env_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    rc = _drive("--bundle", str(TOY), "--filter", "none", "--episodes", "1", "--quiet")
    err = capsys.readouterr().err
    assert rc == 1 and "wrong bundle for this env" in err


def test_study_with_a_k_step_service_tags_its_conditions(tiny_bundle: Path,
                                                         tmp_path: Path) -> None:
    """--service-arg reaches the service this command starts; a service feeding ACI the K-step
    error tags the run's conditions +kK, so tables keep it apart from the one-step runs."""
    import shutil

    b = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, b)
    doc = json.loads((b / "manifest.json").read_text())
    doc["filter"]["k_step_q_max"] = {"3": doc["filter"]["q_max"]}
    (b / "manifest.json").write_text(json.dumps(doc))
    (b / "manifest.sig").unlink(missing_ok=True)
    out = tmp_path / "results"
    rc = study.main(["--env", "dubins", "--bundle", str(b), "--service-arg=--error-steps=3",
                     "--episodes", "1", "--seed", "0", "--max-steps", "5", "--out", str(out),
                     "--filters", "pessimistic", "--quiet"])
    assert rc == 0
    rows = list(csv.DictReader((out / "dubins_results.csv").open()))
    assert [r["condition"] for r in rows] == ["noslip+k3", "slip1.5+k3"]
    with pytest.raises(SystemExit):
        study.main(["--env", "dubins", "--url", "http://127.0.0.1:1", "--episodes", "1",
                    "--service-arg=--error-steps=3"])
