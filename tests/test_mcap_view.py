"""The MCAP recording for Foxglove: one Dubins episode through the slippery zone written by
`clients.drive --mcap` and read back with the `mcap` package (not the writer): every topic, its
schema and message count, the step stream's values, and camera frames that decode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from clients.drive import main as drive
from clients.mcap_view import (
    EPISODE_TOPIC,
    STEP_TOPIC,
    McapConfig,
    images,
    main,
    message_counts,
    schemas,
    steps,
)

pytestmark = pytest.mark.sim
BUNDLE = Path(__file__).resolve().parents[1] / "exported_models" / "dubins"


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    d = tmp_path_factory.mktemp("mcap")
    out = d / "run.json"
    assert drive(["--env", "dubins", "--bundle", str(BUNDLE), "--filter", "pessimistic",
                  "--episodes", "1", "--seed", "5", "--slip-factor", "1.5", "--quiet",
                  "--robot", "dubins-5", "--mcap", str(d / "{robot}.mcap"),
                  "--json", str(out)]) == 0
    return d / "dubins-5.mcap", json.loads(out.read_text())


def test_every_topic_has_a_message_per_step(recording: tuple[Path, dict]) -> None:
    path, run = recording
    n, interventions = run["steps"], run["interventions"]
    assert interventions > 0
    assert message_counts(path) == {
        "/camera/image": n, STEP_TOPIC: n, EPISODE_TOPIC: 2,  # its start and its outcome
        # the dubins bundle has a decoder: both imaginations at every intervention
        "/imagination/nominal/image": interventions, "/imagination/worst/image": interventions}
    kinds = schemas(path)
    assert kinds[STEP_TOPIC] == ("skeptic.Step", "json")
    assert kinds["/camera/image"] == ("foxglove.RawImage", "protobuf")
    assert kinds[EPISODE_TOPIC] == ("foxglove.Log", "protobuf")


def test_the_step_stream_is_the_filter_s_decisions(recording: tuple[Path, dict]) -> None:
    path, run = recording
    rows = steps(path)
    assert [r["t"] for r in rows] == list(range(run["steps"]))
    assert rows[0]["e_t"] is None and all(r["e_t"] is not None for r in rows[1:])
    assert sum(r["intervened"] for r in rows) == run["interventions"]
    (episode,) = run["per_episode"]
    assert {r["episode_id"] for r in rows} == {episode["episode_id"]}
    assert min(t for t, r in enumerate(rows) if r["intervened"]) == episode["first_intervention"]
    for r in rows:
        assert r["V_bar"] <= r["V"] + 1e-9
        assert r["intervened"] == (r["V_bar"] <= r["threshold"])
        assert len(r["nominal"]) == len(r["executed"]) == 1
    assert any(r["in_zone"] for r in rows)  # the episode crosses the slippery zone
    radius = [r["radius"] for r in rows]
    assert max(radius) > min(radius)  # ACI moved


def test_camera_frames_and_imaginations_decode(recording: tuple[Path, dict]) -> None:
    path, run = recording
    frames = images(path, "/camera/image")
    assert len(frames) == run["steps"]
    assert frames[0].shape[2] == 3 and frames[0].dtype == np.uint8
    assert len({f.tobytes() for f in frames}) > 1  # the car moves
    worst = images(path, "/imagination/worst/image")
    assert len(worst) == run["interventions"] and worst[0].shape == frames[0].shape


def test_summary_cli_and_config(recording: tuple[Path, dict],
                                capsys: pytest.CaptureFixture[str]) -> None:
    path, run = recording
    assert main(["summary", str(path)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary[STEP_TOPIC] == {"messages": run["steps"], "schema": "skeptic.Step",
                                   "encoding": "json"}
    with pytest.raises(ValueError, match=r"\.mcap"):
        McapConfig(path=Path("out.rrd"))
