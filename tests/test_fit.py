"""`python -m training fit`: bundles from ManiSkill trajectory files and LeRobot folders written
here, that the service loads and steps; the readers' errors; the margin without privileged data;
the pipeline's presets and device option."""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.bundle.loader import Bundle
from service.wire.names import ROUTE_MODEL
from service.wire.schema import encode_array
from training.cli import WEAK_EXIT
from training.cli import main as training_main
from training.recordings import ReadOptions, RecordingError, read

pytestmark = pytest.mark.train

SIZE = 32


def _render(p: np.ndarray) -> np.ndarray:
    """A 32x32 view of a point in [-1, 1]^2 (white disc) with a red obstacle at the origin."""
    ys, xs = np.mgrid[0:SIZE, 0:SIZE]
    c = (p + 1) / 2 * (SIZE - 1)
    img = np.zeros((SIZE, SIZE, 3), dtype=np.uint8)
    img[(xs - SIZE / 2) ** 2 + (ys - SIZE / 2) ** 2 < (0.3 * SIZE / 2) ** 2, 0] = 200
    img[(xs - c[0]) ** 2 + (ys - c[1]) ** 2 < 4] = 255
    return img


def _episodes(n: int = 8, steps: int = 12, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """A point that moves by 0.1 a; failure = inside the disc of radius 0.3 at the origin. Half
    of the episodes head for the obstacle."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        x = rng.uniform(-0.9, 0.9, 2)
        if i % 2 == 0:
            x = np.array([-0.9, rng.uniform(-0.1, 0.1)])
        pos, acts, fail = [x.copy()], [], []
        for _ in range(steps):
            a = (np.array([1.0, 0.0]) + rng.normal(0, 0.2, 2) if i % 2 == 0
                 else rng.uniform(-1, 1, 2))
            a = np.clip(a, -1, 1)
            x = np.clip(x + 0.1 * a, -1, 1)
            pos.append(x.copy())
            acts.append(a)
            fail.append(bool(np.hypot(*x) < 0.3))
        pos_a = np.array(pos, dtype=np.float32)
        out.append({"pos": pos_a, "rgb": np.stack([_render(p) for p in pos_a]),
                    "actions": np.array(acts, dtype=np.float32), "fail": np.array(fail)})
    assert any(e["fail"].any() for e in out) and not all(e["fail"].any() for e in out)
    return out


def write_maniskill(path: Path, episodes: list[dict[str, np.ndarray]]) -> Path:
    """The .h5 + .json pair as ManiSkill's RecordEpisode lays it out."""
    import h5py

    with h5py.File(path, "w") as f:
        for i, e in enumerate(episodes):
            g = f.create_group(f"traj_{i}")
            g["obs/sensor_data/base_camera/rgb"] = e["rgb"]
            g["obs/agent/qpos"] = e["pos"]
            g["obs/agent/qvel"] = np.zeros_like(e["pos"])
            g["actions"] = e["actions"]
            g["fail"] = e["fail"]
            g["success"] = np.zeros_like(e["fail"])
            g["terminated"] = e["fail"]
            g["truncated"] = np.zeros_like(e["fail"])
    meta = {"env_info": {"env_id": "PointObstacle-v0", "env_kwargs": {"obs_mode": "rgb"},
                         "max_episode_steps": 12},
            "episodes": [{"episode_id": i, "episode_seed": i, "control_mode": "pd_joint_delta_pos",
                          "elapsed_steps": len(e["actions"]), "success": False,
                          "fail": bool(e["fail"].any())} for i, e in enumerate(episodes)]}
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


def write_lerobot(root: Path, episodes: list[dict[str, np.ndarray]]) -> Path:
    """A LeRobot v2.1 dataset folder: meta/info.json, one parquet file per episode, the camera as
    PNG bytes in the parquet (LeRobot's `image` dtype), a per-frame `fail` feature."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    (root / "meta").mkdir(parents=True)
    features = {
        "observation.images.top": {"dtype": "image", "shape": [SIZE, SIZE, 3],
                                   "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["vx", "vy"]},
        "fail": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    total = 0
    for i, e in enumerate(episodes):
        n = len(e["pos"])
        acts = np.concatenate([e["actions"], np.zeros((1, 2), np.float32)])
        fail = np.concatenate([[False], e["fail"]])

        def png(img: np.ndarray) -> dict[str, object]:
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="PNG")
            return {"bytes": buf.getvalue(), "path": None}

        table = pa.table({
            "observation.images.top": [png(im) for im in e["rgb"]],
            "observation.state": [list(map(float, p)) for p in e["pos"]],
            "action": [list(map(float, a)) for a in acts],
            "fail": fail.tolist(),
            "timestamp": (np.arange(n) / 10).tolist(),
            "frame_index": list(range(n)),
            "episode_index": [i] * n,
            "index": list(range(total, total + n)),
            "task_index": [0] * n,
        })
        d = root / "data" / "chunk-000"
        d.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, d / f"episode_{i:06d}.parquet")
        total += n
    info = {"codebase_version": "v2.1", "robot_type": "point", "fps": 10,
            "total_episodes": len(episodes), "total_frames": total, "chunks_size": 1000,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def _step_through_service(bundle: Path, make_client: Callable[..., TestClient],
                          episode: dict[str, np.ndarray], camera: str,
                          velocities: bool = False) -> list[dict]:
    """Four steps of `episode` through a service on `bundle`; `velocities`: the state also
    holds the (zero) joint velocities, as a ManiSkill file's default state does."""
    weak = Bundle.load(bundle).manifest.quality_verdict == "weak"  # a tiny fit usually is
    client = make_client(bundle=bundle, allow_weak_bundle=weak)
    out = []
    for t in range(4):
        pos = episode["pos"][t]
        state = np.concatenate([pos, np.zeros_like(pos)]) if velocities else pos
        body = {"episode_id": "fit-1", "t": t, "filter": "pessimistic",
                "observation": {camera: encode_array(episode["rgb"][t]),
                                "state": state.tolist()},
                "nominal_action": episode["actions"][t].tolist()}
        r = client.post("/step", json=body)
        assert r.status_code == 200, r.text
        out.append(r.json())
    return out


def test_fit_builds_a_served_bundle_from_a_maniskill_file(
        tmp_path: Path, make_client: Callable[..., TestClient],
        capsys: pytest.CaptureFixture[str]) -> None:
    eps = _episodes()
    data = write_maniskill(tmp_path / "point.h5", eps)
    out = tmp_path / "bundle"
    code = training_main(["fit", "--data", str(data), "--out", str(out), "--preset", "tiny",
                          "--work", str(tmp_path / "work"), "--threads", "1", "--baselines",
                          "--no-progress"])
    said = capsys.readouterr().out
    m = Bundle.load(out).manifest
    assert m.quality is not None
    assert code == (0 if m.quality.verdict == "usable" else WEAK_EXIT)
    for metric in m.quality.metrics:  # the verdict per metric, in words
        assert f"quality {'PASS' if metric.passed else 'FAIL'}  {metric.words()}" in said
    assert m.name == "point-tiny"
    assert [o.name for o in m.observation] == ["base_camera", "state"]
    assert m.observation[0].shape == [SIZE, SIZE, 3] and m.action.size == 2
    assert {"encoder", "dynamics", "posterior", "value", "policy", "margin", "decoder", "critic",
            "ood", "unisafe_value"} == set(m.networks)
    assert [x.name for x in m.quality.metrics] == [
        "error_auroc", "value_auroc", "safe_intervention_rate", "failures_foreseen"]
    assert "frames skipped x2" in m.quality.metrics[0].description  # no --shift: synthetic
    q = m.training.metrics["quality"]
    assert {"error_auroc_staleness_2", "error_auroc_frames_skipped_x2", "stage_seconds"} <= set(q)
    assert m.calibration.n_cal == 2  # 0.2 of 8 episodes held out (stratified) for q_max
    assert m.training.metrics["read"]["state"] == ["obs/agent/qpos", "obs/agent/qvel"]
    responses = _step_through_service(out, make_client, eps[0], "base_camera", velocities=True)
    assert [r["t"] for r in responses] == [0, 1, 2, 3]
    assert responses[0]["diagnostics"]["prediction_error"] is None
    assert all(r["diagnostics"]["prediction_error"] is not None for r in responses[1:])
    assert all(np.isfinite(r["diagnostics"]["pessimistic_value"]) for r in responses)


def test_fit_builds_a_served_bundle_from_a_lerobot_folder(
        tmp_path: Path, make_client: Callable[..., TestClient]) -> None:
    eps = _episodes(seed=1)
    root = write_lerobot(tmp_path / "point_lerobot", eps)
    calib = write_lerobot(tmp_path / "point_calib", _episodes(n=4, seed=2))
    out = tmp_path / "bundle"
    assert training_main(["fit", "--data", str(root), "--calib", str(calib), "--out", str(out),
                          "--preset", "tiny", "--work", str(tmp_path / "work"), "--threads", "1",
                          "--no-progress", "--name", "point"]) in (0, WEAK_EXIT)
    m = Bundle.load(out).manifest
    assert m.name == "point"  # --name is the bundle's name as given
    assert [o.name for o in m.observation] == ["images_top", "state"]
    assert m.calibration.n_cal == 4  # the --calib folder's episodes
    _step_through_service(out, make_client, eps[1], "images_top")
    # the k-step error's cap, from the same calibration episodes through the ONNX networks: k = 1
    # reproduces the pipeline's q_max (torch), and the service then runs --error-steps 2
    from training.calibrate_score import main as calibrate_main

    k_out = tmp_path / "bundle_k"
    assert calibrate_main(["--bundle", str(out), "--k", "2", "--data", str(calib),
                           "--out", str(k_out), "--json", str(tmp_path / "k.json")]) == 0
    got = json.loads((tmp_path / "k.json").read_text())["scores"]
    assert got["1"]["q_max"] == pytest.approx(m.filter.q_max, rel=1e-4)
    # fit calibrated the k-step caps itself (torch); the tool's ONNX numbers agree
    assert set(m.filter.k_step_q_max) == {2, 4, 8}
    assert m.filter.k_step_q_max[2] == pytest.approx(got["2"]["q_max"], rel=1e-4)
    mk = Bundle.load(k_out).manifest
    assert mk.filter.k_step_q_max[2] == pytest.approx(got["2"]["q_max"])
    assert mk.filter.k_step_q_max[4] == m.filter.k_step_q_max[4]  # kept
    assert not (k_out / "manifest.sig").exists()  # the old signature signed another manifest
    client = make_client(bundle=k_out, error_steps=2,
                         allow_weak_bundle=mk.quality_verdict == "weak")
    errs = []
    for t in range(4):
        body = {"episode_id": "k-1", "t": t, "filter": "pessimistic",
                "observation": {"images_top": encode_array(eps[1]["rgb"][t]),
                                "state": eps[1]["pos"][t].tolist()},
                "nominal_action": eps[1]["actions"][t].tolist()}
        r = client.post("/step", json=body)
        assert r.status_code == 200, r.text
        errs.append(r.json()["diagnostics"]["prediction_error"])
        assert r.json()["diagnostics"]["radius"] <= mk.filter.k_step_q_max[2] + 1e-9
    assert errs[:2] == [None, None] and None not in errs[2:]
    assert client.get(ROUTE_MODEL).json()["effective"]["error_steps"] == 2


def test_the_two_formats_read_the_same_episodes(tmp_path: Path) -> None:
    eps = _episodes(n=3)
    ms = read(write_maniskill(tmp_path / "p.h5", eps), ReadOptions(progress=False))
    lr = read(write_lerobot(tmp_path / "lr", eps), ReadOptions(progress=False))
    np.testing.assert_array_equal(ms.episode_frames, [13, 13, 13])
    np.testing.assert_array_equal(ms.episode_frames, lr.episode_frames)
    np.testing.assert_array_equal(ms.cameras["base_camera"], lr.cameras["images_top"])
    # ManiSkill's default state is the joint positions and, where recorded, their velocities
    assert ms.state_keys == ("obs/agent/qpos", "obs/agent/qvel")
    assert lr.state_keys == ("observation.state",)
    np.testing.assert_allclose(ms.state[:, : lr.state.shape[1]], lr.state)
    np.testing.assert_allclose(ms.state[:, lr.state.shape[1]:], 0.0)  # the file's velocities
    only_pos = read(tmp_path / "p.h5", ReadOptions(state=("obs/agent/qpos",), progress=False))
    np.testing.assert_allclose(only_pos.state, lr.state)
    import h5py

    with h5py.File(tmp_path / "p.h5", "a") as f:  # a file that recorded no velocities
        for g in f.values():
            del g["obs/agent/qvel"]
    no_vel = read(tmp_path / "p.h5", ReadOptions(progress=False))
    assert no_vel.state_keys == ("obs/agent/qpos",)
    np.testing.assert_allclose(no_vel.state, lr.state)
    np.testing.assert_allclose(ms.action, lr.action)
    np.testing.assert_array_equal(ms.fail, lr.fail)
    # ManiSkill's fail[t] is the label after step t: frame t + 1
    np.testing.assert_array_equal(ms.fail[1:13], eps[0]["fail"])
    assert not ms.fail[0]


def test_malformed_files_are_refused_with_what_is_wrong(tmp_path: Path) -> None:
    import h5py

    data = write_maniskill(tmp_path / "p.h5", _episodes(n=2))
    opts = ReadOptions(progress=False)
    with pytest.raises(RecordingError, match=r"no 'danger'.*there: .*'fail'"):
        read(data, ReadOptions(failure="danger", progress=False))
    with pytest.raises(RecordingError, match="no cameras"):
        with h5py.File(data, "a") as f:
            for k in list(f):
                del f[k]["obs/sensor_data"]
        read(data, opts)
    data.with_suffix(".json").unlink()
    with pytest.raises(RecordingError, match=r"p\.json is missing"):
        read(data, opts)
    bad = tmp_path / "short.h5"
    with h5py.File(bad, "w") as f:
        f["traj_0/obs/sensor_data/cam/rgb"] = np.zeros((5, SIZE, SIZE, 3), np.uint8)
        f["traj_0/obs/agent/qpos"] = np.zeros((5, 2), np.float32)
        f["traj_0/actions"] = np.zeros((6, 2), np.float32)
        f["traj_0/fail"] = np.zeros(6, bool)
    bad.with_suffix(".json").write_text("{}")
    with pytest.raises(RecordingError, match="5 frames for 6 actions"):
        read(bad, opts)
    with pytest.raises(RecordingError, match="not a LeRobot dataset"):
        read(tmp_path, opts)
    lr = write_lerobot(tmp_path / "lr", _episodes(n=2))
    with pytest.raises(RecordingError, match=r"no feature 'next\.fail'"):
        read(lr, ReadOptions(failure="next.fail", progress=False))


def test_fit_cli_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nothing.h5"
    with pytest.raises(SystemExit, match=r"does not exist|missing"):
        training_main(["fit", "--data", str(missing), "--out", str(tmp_path / "b"),
                       "--no-progress"])
    safe = _episodes(n=4)
    for e in safe:
        e["fail"][:] = False
    data = write_maniskill(tmp_path / "safe.h5", safe)
    with pytest.raises(SystemExit, match="no failed frame"):
        training_main(["fit", "--data", str(data), "--out", str(tmp_path / "b"),
                       "--no-progress"])
    with pytest.raises(SystemExit, match="--calib-fraction"):
        training_main(["fit", "--data", str(data), "--out", str(tmp_path / "b"),
                       "--calib-fraction", "1.5"])


def test_steps_to_failure_grades_the_margin_before_a_failure() -> None:
    from training.margin import graded_target
    from training.tasks.recorded import NO_FAILURE, steps_to_failure

    fail = np.array([0, 0, 0, 1, 1, 0, 0], dtype=bool)
    d = steps_to_failure(fail, 2.0)
    np.testing.assert_array_equal(d, [3, 2, 1, -2, -2, NO_FAILURE, NO_FAILURE])
    np.testing.assert_allclose(graded_target(d, 2.0), [1, 1, 0.5, -1, -1, 1, 1])
    assert (graded_target(d, 2.0) < 0).tolist() == fail.tolist()


def test_presets_are_defaults_plus_an_overlay() -> None:
    from training.pipeline import TINY, overlay
    from training.tasks import dubins, franka, recorded

    for module in (dubins, franka, recorded):
        full, tiny = module.PRESETS["full"], module.PRESETS["tiny"]
        assert tiny.name == "tiny" and full.name == "full"
        assert tiny.rssm.deter == TINY["rssm"]["deter"] < full.rssm.deter
        assert tiny.policy == full.policy and tiny.margin_scale == full.margin_scale
    # Franka's tiny keeps what the overlay does not name: 6 image channels, the pinned actor
    f = franka.PRESETS["tiny"]
    assert f.rssm.image_channels == 6 and f.value.pinned == franka.PINNED
    with pytest.raises(ValueError, match="no field"):
        overlay(dubins.PRESETS["full"], {"wm": {"stpes": 3}})


def test_device_option(tmp_path: Path) -> None:
    import torch

    from training.pipeline import Job, run
    from training.tasks import dubins

    with pytest.raises(SystemExit):  # argparse: not a choice
        training_main(["dubins", "--preset", "tiny", "--device", "tpu"])
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            run(dubins.task("tiny"), Job(work=tmp_path, out=tmp_path / "b", device="cuda"))


def test_the_gate_measures_what_the_service_answers(tmp_path: Path) -> None:
    """fit's held-out figures (torch, in-process) against the same validation episodes replayed
    through a served bundle's POST /step (clients.replay_recorded): V and the decisions agree."""
    from clients.replay_recorded import main as replay_main
    from training.fit_checks import stratified_split
    from training.recordings import ReadOptions, read

    eps = _episodes(n=12, steps=14, seed=5)
    data = write_maniskill(tmp_path / "point.h5", eps)
    out = tmp_path / "bundle"
    training_main(["fit", "--data", str(data), "--out", str(out), "--preset", "tiny",
                   "--work", str(tmp_path / "work"), "--threads", "1", "--no-progress"])
    m = Bundle.load(out).manifest
    assert m.quality is not None
    # the served threshold is the one the gate judged with, priced on calibration episodes
    threshold = m.training.metrics["quality"]["intervention_threshold"]
    assert m.filter.delta == pytest.approx(threshold["delta"]) and m.filter.delta >= 0.15
    assert "calibration episodes" in threshold["source"]
    val_idx, _, _ = stratified_split(read(data, ReadOptions(progress=False)), (0.2, 0.2))
    held = write_maniskill(tmp_path / "held.h5", [eps[i] for i in val_idx])
    # every other frame, the action taken there, and the label after the two steps it spans
    shifted = write_maniskill(tmp_path / "shift.h5", [
        {"pos": e["pos"][::2], "rgb": e["rgb"][::2], "actions": e["actions"][::2],
         "fail": e["fail"][1::2]} for e in (eps[i] for i in val_idx)])
    code = replay_main(["--bundle", str(out), "--data", str(held), "--shift", str(shifted),
                        "--allow-weak-bundle", "--json", str(tmp_path / "h.json"),
                        "--traces", str(tmp_path / "h.npz")])
    got = json.loads((tmp_path / "h.json").read_text())
    traces = np.load(tmp_path / "h.npz")
    assert len(traces["nominal_value"]) + len(traces["shift_value"]) == got["steps"]
    assert traces["nominal_episode"].max() + 1 == got["episodes"]
    assert traces["nominal_fail"].dtype == bool
    assert code == (0 if all(got["pass"].values()) else 3)
    assert got["episodes"] == len(val_idx) and got["steps"] > 0
    gate = {x.name: x.value for x in m.quality.metrics}
    for name in ("value_auroc", "safe_intervention_rate", "failures_foreseen"):
        if gate[name] is None:
            assert got[name] != got[name]  # NaN where fit could not measure it either
        else:
            assert got[name] == pytest.approx(gate[name], abs=0.1), name
    # the synthetic shift fit gates on is the frames-skipped file replayed here
    assert got["error_auroc"] == pytest.approx(gate["error_auroc"], abs=0.05)


def test_the_replay_reads_recordings_with_the_keys_the_bundle_was_fitted_on() -> None:
    """A bundle fitted on two state arrays is replayed with both, not the reader's default."""
    from clients.replay_recorded import fitted_read_options

    manifest = {"training": {"metrics": {"read": {
        "cameras": ["base_camera"], "state": ["obs/agent/qpos", "obs/agent/qvel"],
        "action": "", "failure": "fail", "distance": "d", "privileged": ["p"]}}}}
    opts = fitted_read_options(manifest)
    assert opts.state == ("obs/agent/qpos", "obs/agent/qvel")
    assert opts.cameras == ("base_camera",) and opts.failure == "fail"
    assert opts.distance is None and opts.privileged == ()  # training targets, not inputs
    assert fitted_read_options({"training": {}}).state is None  # older bundles: the defaults


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a CUDA device")
def test_fit_runs_the_same_pipeline_on_cuda(tmp_path: Path) -> None:
    data = write_maniskill(tmp_path / "point.h5", _episodes())
    out = tmp_path / "bundle"
    code = training_main(["fit", "--data", str(data), "--out", str(out), "--preset", "tiny",
                          "--work", str(tmp_path / "work"), "--threads", "1", "--no-progress",
                          "--device", "cuda"])
    m = Bundle.load(out).manifest
    assert m.quality is not None and code == (0 if m.quality.verdict == "usable" else WEAK_EXIT)
