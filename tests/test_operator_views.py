"""The operator's views render: a Dubins episode recorded to .rrd and read back, the recording in
Rerun's web viewer in headless Chromium, Debian's Prometheus scraping a live worker and a robot,
and every query of the generated Grafana dashboard answered by that Prometheus."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from clients import dashboard
from clients.drive import main as drive
from clients.launch import ServiceProcess, free_port
from clients.prometheus_local import PrometheusConfig, PrometheusProcess
from clients.rerun_view import RerunConfig, WebViewer, scalar_series, series_lengths
from clients.robot_metrics import RobotMetrics
from clients.screenshot import inspect_png, screenshot

pytestmark = pytest.mark.sim
BUNDLE = Path(__file__).resolve().parents[1] / "exported_models" / "dubins"


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One pessimistic Dubins episode through the slippery zone, recorded (seed 5: the radius has
    narrowed before the zone and widens in it)."""
    d = tmp_path_factory.mktemp("rerun")
    rrd, out = d / "dubins.rrd", d / "run.json"
    assert drive(["--env", "dubins", "--bundle", str(BUNDLE), "--filter", "pessimistic",
                  "--episodes", "1", "--seed", "5", "--slip-factor", "1.5", "--quiet",
                  "--rerun", str(rrd), "--json", str(out)]) == 0
    return rrd, json.loads(out.read_text())


def test_recording_has_every_series_for_every_step(recording: tuple[Path, dict]) -> None:
    rrd, run = recording
    steps, interventions = run["steps"], run["interventions"]
    assert interventions > 0
    n = series_lengths(rrd)
    for entity in ("/camera/image", "/aci/radius", "/safety/V", "/safety/V_bar",
                   "/safety/threshold", "/decision/intervened", "/decision/in_zone",
                   "/action/nominal/0", "/action/executed/0"):
        assert n[entity] == steps, entity
    assert n["/aci/e_t"] == steps - 1  # no error at t = 0
    # the dubins bundle has a decoder: both imaginations at every intervention
    assert n["/imagination/nominal/image"] == interventions
    assert n["/imagination/worst/image"] == interventions
    intervened = scalar_series(rrd, "/decision/intervened")
    assert sum(intervened.values()) == interventions
    vbar, v = scalar_series(rrd, "/safety/V_bar"), scalar_series(rrd, "/safety/V")
    assert all(vbar[t] <= v[t] + 1e-9 for t in v)
    threshold = scalar_series(rrd, "/safety/threshold")
    assert all((vbar[t] <= threshold[t]) == bool(intervened[t]) for t in vbar)


def test_config_refuses_unknown_targets() -> None:
    with pytest.raises(ValueError, match="rerun target"):
        RerunConfig(targets=["out.png"])


def test_web_viewer_draws_the_recording(recording: tuple[Path, dict], tmp_path: Path) -> None:
    rrd, _ = recording
    png = tmp_path / "viewer.png"
    with WebViewer(rrd, web_port=free_port(), grpc_port=free_port()) as viewer:
        shot = screenshot(viewer.url, png, width=1400, height=900, settle_s=6.0)
    assert not shot.blank
    assert shot.distinct_colours > 200  # plots and camera frames, not the bare chrome


def test_blank_page_is_detected(tmp_path: Path) -> None:
    from PIL import Image

    Image.new("RGB", (64, 64), (250, 250, 250)).save(tmp_path / "blank.png")
    assert inspect_png(tmp_path / "blank.png").blank


def test_prometheus_scrapes_a_worker_and_a_robot() -> None:
    from prometheus_client import CollectorRegistry

    robot_port = free_port()
    robot = RobotMetrics("dubins-1", port=robot_port, registry=CollectorRegistry())
    with ServiceProcess(BUNDLE) as svc:
        assert drive(["--env", "dubins", "--url", svc.url, "--filter", "pessimistic",
                      "--episodes", "1", "--seed", "5", "--slip-factor", "1.5", "--quiet",
                      "--max-steps", "20"]) == 0
        assert httpx.get(svc.url + "/metrics").status_code == 200
        robot.steps.inc(3)
        robot.interventions.inc()
        robot.prediction_error.set(0.25)
        cfg = PrometheusConfig(targets=[f"127.0.0.1:{svc.port}"],
                               robot_targets=[f"127.0.0.1:{robot_port}"])
        with PrometheusProcess(cfg) as prom:
            steps = prom.wait_for('skeptic_steps_total{filter="pessimistic"}')
            assert steps and sum(float(s["value"][1]) for s in steps) == 20
            info = prom.wait_for("skeptic_bundle_info")
            assert info[0]["metric"]["name"] == "dubins"
            assert info[0]["metric"]["quality"] in ("usable", "weak", "unknown")
            e_t = prom.wait_for('skeptic_robot_prediction_error{robot="dubins-1"}')
            assert float(e_t[0]["value"][1]) == 0.25
            for expr in dashboard.queries():  # every panel's PromQL is valid here
                assert prom.query(expr)["resultType"] in ("vector", "matrix", "scalar")


def test_dashboard_file_is_what_the_code_generates() -> None:
    path = Path(__file__).resolve().parents[1] / "docker" / "grafana" / "dashboards"
    assert dashboard.main(["--check", str(path / "skeptic.json")]) == 0
    board = json.loads((path / "skeptic.json").read_text())
    assert {p["datasource"]["uid"] for p in board["panels"]} == {dashboard.DATASOURCE_UID}
    exprs = [t["expr"] for p in board["panels"] for t in p["targets"]]
    assert exprs == dashboard.queries()
