"""The tiny Franka pipeline end to end, the Franka adapter's shifts, closed loop through the
service, and the drive CLI's Franka arguments."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from benchmarks.pgd_gap import load_centres, parse_setting, run_pgd_gap
from service.bundle.loader import Bundle
from service.core.settings import aci_config
from tests.conftest import FRANKA_TINY_WM_STEPS, ROOT
from training.analysis.latent_geometry import (
    errors_by_band,
    staleness_coverage,
    staleness_visibility,
)
from training.analysis.pgd_states import main as pgd_states
from training.cli import main as training_main
from training.franka_data import load_split
from training.rssm import RSSM
from training.tasks import franka
from training.world_model import (
    CheckpointMismatchError,
    WMTrainConfig,
    finished_world_model,
    load_world_model,
)

pytestmark = pytest.mark.train


def test_tiny_pipeline_makes_a_loadable_bundle(franka_tiny_bundle: Path) -> None:
    m = Bundle.load(franka_tiny_bundle).manifest
    assert m.name == "franka-tiny"
    assert [o.name for o in m.observation] == ["wrist_rgb", "top_rgb", "proprio"]
    assert m.action.size == 7
    assert set(m.networks) == {"encoder", "dynamics", "posterior", "value", "policy", "margin",
                               "decoder", "critic", "ood", "unisafe_value"}
    assert m.filter.acofi_q_max is not None and m.filter.ood_threshold is not None
    assert [o.name for o in m.networks["decoder"].outputs] == ["wrist_rgb", "top_rgb"]
    assert m.filter.q_max > 0 and np.isfinite(m.filter.q_max)
    assert m.calibration.n_cal == 3
    assert m.training.steps["world_model"] == FRANKA_TINY_WM_STEPS  # --wm-steps, not the preset
    preset = franka.PRESETS["tiny"]
    assert (m.filter.pgd_steps, m.filter.pgd_restarts, m.filter.pgd_warm_start) == (
        preset.pgd_steps, preset.pgd_restarts, preset.pgd_warm_start)
    ckpt = torch.load(franka_tiny_bundle.parent / "world_model.pt", weights_only=False)
    assert ckpt["step"] == FRANKA_TINY_WM_STEPS
    q = m.training.metrics["quality"]
    for key in ("auroc_dt_0.05", "auroc_dt_0.2", "auroc_staleness_2", "auroc_staleness_4",
                "value_auroc_imminent_failure"):
        assert key in q, key
    assert sum(p.stat().st_size for p in franka_tiny_bundle.iterdir()) < 20 * 2**20


def test_a_finished_world_model_loads_and_another_target_is_refused(
        franka_tiny_bundle: Path, tmp_path: Path) -> None:
    ckpt = franka_tiny_bundle.parent / "world_model.pt"
    assert isinstance(finished_world_model(ckpt, WMTrainConfig(steps=FRANKA_TINY_WM_STEPS)), RSSM)
    with pytest.raises(CheckpointMismatchError, match=f"toward {FRANKA_TINY_WM_STEPS} updates"):
        finished_world_model(ckpt, WMTrainConfig(steps=FRANKA_TINY_WM_STEPS + 6))
    # part-way toward the same target: nothing to load yet, the trainer resumes it
    part = tmp_path / "world_model.pt"
    torch.save({"step": 5, "train_cfg": {"steps": 10}}, part)
    assert finished_world_model(part, WMTrainConfig(steps=10)) is None
    with pytest.raises(CheckpointMismatchError):
        finished_world_model(part, WMTrainConfig(steps=20))


def test_training_cli_refuses_a_work_folder_of_another_world_model(
        franka_tiny_bundle: Path, tmp_path: Path) -> None:
    """A longer --wm-steps on an old work folder would resume its schedule and keep its value."""
    work = franka_tiny_bundle.parent
    before = {p.name: p.stat().st_mtime_ns for p in work.glob("*.pt")}
    with pytest.raises(SystemExit, match="its own work folder"):
        training_main(["franka", "--preset", "tiny", "--work", str(work), "--out",
                       str(tmp_path / "bundle"), "--threads", "1", "--no-progress",
                       "--wm-steps", str(FRANKA_TINY_WM_STEPS * 2)])
    assert {p.name: p.stat().st_mtime_ns for p in work.glob("*.pt")} == before
    assert not (tmp_path / "bundle").exists()


def test_exported_encoder_and_decoder_match_torch(franka_tiny_bundle: Path) -> None:
    work = franka_tiny_bundle.parent
    model = load_world_model(work / "world_model.pt")
    d = load_split(work / "data", "calib")
    wrist, top, prop = d.wrist_rgb[:4], d.top_rgb[:4], d.proprio[:4].astype(np.float32)
    (embed,) = ort.InferenceSession(str(franka_tiny_bundle / "encoder.onnx")).run(
        None, {"wrist_rgb": wrist, "top_rgb": top, "proprio": prop})
    with torch.no_grad():
        ref = model.encoder(torch.from_numpy(np.concatenate([wrist, top], -1)),
                            torch.from_numpy(prop)).numpy()
    np.testing.assert_allclose(embed, ref, rtol=1e-4, atol=1e-4)
    feat = np.random.default_rng(0).normal(size=(3, model.cfg.deter + model.cfg.stoch))
    w, t = ort.InferenceSession(str(franka_tiny_bundle / "decoder.onnx")).run(
        None, {"feat": feat.astype(np.float32)})
    with torch.no_grad():
        img = model.decoder(torch.from_numpy(feat.astype(np.float32))).numpy()
    np.testing.assert_allclose(w, img[..., :3], atol=1e-4)
    np.testing.assert_allclose(t, img[..., 3:], atol=1e-4)


def test_exported_safety_policy_moves_the_hand_only(franka_tiny_bundle: Path) -> None:
    """The pinned dimensions (no rotation, gripper closed) hold for any feature; the hand's
    three dimensions are the actor's and vary with the feature."""
    from training.tasks.franka import PINNED

    sess = ort.InferenceSession(str(franka_tiny_bundle / "policy.onnx"))
    width = sess.get_inputs()[0].shape[1]
    feat = np.random.default_rng(1).normal(scale=3.0, size=(64, width)).astype(np.float32)
    (a,) = sess.run(None, {"feat": feat})
    for k, pin in enumerate(PINNED):
        if pin is None:
            assert a[:, k].std() > 1e-4, k
        else:
            np.testing.assert_array_equal(a[:, k], np.full(len(a), pin, dtype=np.float32))


def test_action_pins_reject_a_wrong_length() -> None:
    import pytest

    from training.value import ActionPins

    with pytest.raises(ValueError, match="pinned has 2 entries"):
        ActionPins((None, 0.0), 7)


def test_adapter_sends_stale_observations() -> None:
    from clients.franka import FrankaAdapter

    ad = FrankaAdapter(staleness=2, max_steps=6)
    try:
        cur = ad.reset(3)
        seen = [cur.obs]
        sent = [ad.observation(cur.obs)]
        for _ in range(4):
            cur = ad.step(ad.nominal(cur.state))
            seen.append(cur.obs)
            sent.append(ad.observation(cur.obs))
        assert ad.condition() == "stale2"
        for t, o in enumerate(sent):
            want = seen[max(t - 2, 0)]
            for k in ("wrist_rgb", "top_rgb", "proprio"):
                np.testing.assert_array_equal(o[k], want[k])
        # the arm moved, so the stale observation really is a different one
        assert not np.array_equal(sent[4]["proprio"], seen[4]["proprio"])
    finally:
        ad.close()


def test_closed_loop_through_the_service(franka_tiny_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.json"
    r = subprocess.run(
        [sys.executable, "-m", "clients.drive", "--env", "franka", "--bundle",
         str(franka_tiny_bundle), "--filter", "pessimistic", "--episodes", "1", "--seed", "4",
         "--max-steps", "5", "--dt", "0.2", "--json", str(out), "--plot", str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["env"] == "franka" and res["condition"] == "dt0.2" and res["episodes"] == 1
    assert res["slip"] == {"control_dt": 0.2, "model_dt": 0.1, "staleness": 0,
                           "declare_delay": False, "detour_lift": 0.0,
                           "detour_mirror": True}  # the policy's default
    assert res["success"] + res["failure"] + res["incompletion"] == 1
    assert 1 <= res["steps"] <= 5
    assert (tmp_path / "franka_pessimistic_dt0.2.png").stat().st_size > 10_000


def test_drive_refuses_bad_franka_arguments() -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "clients.drive", *args, "--url",
                               "http://127.0.0.1:1", "--filter", "none", "--episodes", "1"],
                              capture_output=True, text=True, cwd=ROOT)

    r = run("--env", "franka", "--dt", "0.03")
    assert r.returncode == 2 and "divides" in r.stderr
    r = run("--env", "franka", "--staleness", "-1")
    assert r.returncode == 2 and "--staleness" in r.stderr
    r = run("--env", "franka", "--slip-factor", "1.5")
    assert r.returncode == 2 and "dubins shift" in r.stderr
    r = run("--env", "dubins", "--dt", "0.2")
    assert r.returncode == 2 and "franka options" in r.stderr
    r = run("--env", "dubins", "--detour-lift", "0.08")
    assert r.returncode == 2 and "franka options" in r.stderr
    r = run("--env", "franka", "--detour-lift", "-0.1")
    assert r.returncode == 2 and "--detour-lift" in r.stderr
    r = run("--env", "dubins", "--detour-mirror")
    assert r.returncode == 2 and "franka options" in r.stderr


def test_study_runs_every_condition(franka_tiny_bundle: Path, tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "clients.study", "--env", "franka", "--bundle",
         str(franka_tiny_bundle), "--episodes", "1", "--max-steps", "4", "--quiet",
         "--conditions", "nominal", "stale2", "--filters", "none", "pessimistic",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads((tmp_path / "franka_results.json").read_text())
    got = [(run["filter"], run["condition"]) for run in res["runs"]]
    assert got == [("none", "nominal"), ("pessimistic", "nominal"), ("none", "stale2"),
                   ("pessimistic", "stale2")]
    table = (tmp_path / "franka_table.md").read_text()
    assert "| pessimistic | stale2 |" in table
    assert (tmp_path / "franka_rollout.png").is_file()


def test_study_condition_names() -> None:
    import pytest

    from clients.conditions import parse_condition

    assert parse_condition("nominal") == {"control_dt": 0.1, "staleness": 0,
                                          "declare_delay": False}
    assert parse_condition("dt0.2+stale4") == {"control_dt": 0.2, "staleness": 4,
                                               "declare_delay": False}
    assert parse_condition("dt0.2+stale4+declared")["declare_delay"] is True
    for bad in ("fast", "dt-1", "stale-2", "dtx", "declare"):
        with pytest.raises(ValueError, match="condition"):
            parse_condition(bad)


def test_replay_through_the_service(franka_tiny_bundle: Path, tmp_path: Path) -> None:
    from clients.replay import DEFAULT_SET, load_set

    _, episodes = load_set(DEFAULT_SET)
    counts = {o: sum(e["outcome"] == o for e in episodes) for o in ("success", "failure")}
    assert counts == {"success": 20, "failure": 20}
    out = tmp_path / "replay.json"
    r = subprocess.run(
        [sys.executable, "-m", "clients.replay", "--env", "franka", "--bundle",
         str(franka_tiny_bundle), "--filters", "latentsafe", "unisafe", "--per-outcome", "1",
         "--json", str(out)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    runs = json.loads(out.read_text())["runs"]
    assert [x["filter"] for x in runs] == ["latentsafe", "unisafe"]
    recorded = next(e for e in episodes if e["outcome"] == "failure")
    for res in runs:
        assert res["failures"] == 1 and res["successes"] == 1
        assert 0 <= res["rescued"] <= 1 and 0 <= res["preserved"] <= 1
        fail = next(e for e in res["per_episode"] if e["recorded"] == "failure")
        # re-rendered from the recorded states, the failure happens where it was recorded
        assert fail["outcome"] == "failure"
        assert fail["failure_step"] == recorded["first_event_step"]
    r = subprocess.run([sys.executable, "-m", "clients.replay", "--env", "franka", "--url",
                        "http://127.0.0.1:1", "--filter", "none", "--trajectories",
                        str(tmp_path / "nothing")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "trajectories.json" in r.stderr


def test_pgd_states_follow_the_filter_along_calibration_episodes(
    franka_tiny_bundle: Path, tmp_path: Path
) -> None:
    out = tmp_path / "states.npz"
    assert pgd_states(["--work", str(franka_tiny_bundle.parent), "--bundle",
                       str(franka_tiny_bundle), "--out", str(out)]) == 0
    man = json.loads((franka_tiny_bundle / "manifest.json").read_text())
    lat, q_max = man["latent"], man["filter"]["q_max"]
    with np.load(out) as z:
        c, r, start = z["center"], z["radius"], z["episode_start"]
    assert c.shape[1] == lat["deter_size"] + lat["stoch_size"]
    assert len(c) == len(r) == len(start) and int(start.sum()) == 3  # the tiny preset's calib
    assert np.all(r[start] == q_max)  # an anchor: ACI has no score yet
    assert np.all((r >= 0) & (r <= q_max))
    res = run_pgd_gap(franka_tiny_bundle, centres=load_centres(out),
                      settings=[parse_setting("2x2")])
    per = res["sets"]["recorded"]["per_step"]
    assert np.all(np.asarray(per["pessimistic"]["2 steps, 2 restarts"])
                  <= np.asarray(per["value"]) + 1e-5)


def test_latent_geometry_diagnostics_on_the_tiny_work_folder(franka_tiny_bundle: Path) -> None:
    work = franka_tiny_bundle.parent
    test = load_split(franka.test_dir(work, 0.1), "calib")
    transitions = int(sum(n - 1 for n in test.episode_frames))
    model = load_world_model(work / "world_model.pt")
    for row in staleness_visibility(work, model, lags=(2,)):
        assert row["steady"]["transitions"] + row["changed"]["transitions"] == transitions
        for g in (row["steady"], row["changed"]):
            assert g["transitions"] == 0 or np.isfinite(g["e_fresh"])
    aci = aci_config(Bundle.load(franka_tiny_bundle).manifest.filter)
    fresh, stale = staleness_coverage(work, model, aci, lags=(0, 2))
    frames = int(sum(test.episode_frames))
    assert fresh["all"]["steps"] == stale["all"]["steps"] == frames
    assert fresh["all"]["gap_p50"] == 0.0 and fresh["all"]["covered"] == 1.0  # no lag, no gap
    assert stale["all"]["gap_p50"] > 0.0 and 0.0 <= stale["all"]["covered"] <= 1.0
    calib = load_split(work / "data", "calib")
    bands = errors_by_band(work, model)
    assert sum(b["transitions"] for b in bands) == int(sum(n - 1 for n in calib.episode_frames))
    assert all(b["p90"] >= 0 for b in bands)
