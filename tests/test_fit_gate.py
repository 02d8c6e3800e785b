"""What makes a fit worth serving: the data checked before training (with what to change), the
whitened latent (the same model in new coordinates, its residuals white), the draws that favour
the few frames before failures, the held-out gate's metrics, and a hopeless dataset refused."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from service.bundle.check import check
from service.bundle.loader import Bundle
from training.fit_checks import preflight, scores_needed, stratified_split
from training.fit_quality import (
    Replay,
    failures_foreseen,
    safe_intervention_rate,
    skip_frames,
    value_auroc,
)
from training.latent_norm import fold, residual_whitening
from training.margin import band_weights
from training.recordings import Recording, RecordingError
from training.rssm import RSSM, RSSMConfig

pytestmark = pytest.mark.train


def _recording(lengths: list[int], failing: set[int]) -> Recording:
    """Episodes of the given lengths; the failing ones fail on their last two frames."""
    fail = np.concatenate([np.arange(n) >= n - 2 if i in failing else np.zeros(n, bool)
                           for i, n in enumerate(lengths)])
    m = int(sum(lengths))
    return Recording(cameras={"cam": np.zeros((m, 16, 16, 3), np.uint8)},
                     state=np.zeros((m, 2), np.float32), action=np.zeros((m, 2), np.float32),
                     fail=fail, episode_frames=np.array(lengths),
                     episode_ids=[str(i) for i in range(len(lengths))])


def test_scores_needed_is_the_services_order_statistic() -> None:
    from service.core.aci import conformal_quantile

    for alpha in (0.05, 0.1, 0.2, 0.25, 0.5):
        n = scores_needed(alpha)
        assert np.isfinite(conformal_quantile([1.0] * n, alpha))
        assert not np.isfinite(conformal_quantile([1.0] * (n - 1), alpha))
    assert (scores_needed(0.1), scores_needed(0.05)) == (9, 19)


def test_the_split_is_stratified_by_failure() -> None:
    rec = _recording([20] * 50, failing=set(range(10)))
    val, cal, train = stratified_split(rec, (0.2, 0.2))
    assert sorted(val + cal + train) == list(range(50))
    for part in (val, cal):  # 10 episodes each, 2 of them failing
        assert len(part) == 10 and sum(i < 10 for i in part) == 2
    assert stratified_split(rec, (0.2, 0.2)) == [val, cal, train]  # seeded


def test_a_safe_only_part_leaves_the_failures_to_training() -> None:
    """Calibration from never-failing episodes: the validation part is the same as without it,
    the calibration part holds no failure, and training keeps the 8 failures not validated."""
    rec = _recording([20] * 50, failing=set(range(10)))
    val, cal, train = stratified_split(rec, (0.2, 0.2), safe_only=(1,))
    assert val == stratified_split(rec, (0.2, 0.2))[0]
    assert len(cal) == 10 and not any(i < 10 for i in cal)
    assert sum(i < 10 for i in train) == 8 and sorted(val + cal + train) == list(range(50))


def test_preflight_stops_short_calibration_episodes_before_training() -> None:
    """The held-out failure mode: episodes ending at a failure within 9 frames have too few
    scores for the trajectory quantile at alpha_traj 0.1, and 30 calibration episodes are too
    few once those are left out."""
    calib = _recording([8] * 12 + [30] * 18, failing=set(range(12)))
    ok = _recording([30] * 20, failing={0, 1, 2, 3})
    pf = preflight(ok, calib, ok, alpha_cal=0.05, alpha_traj=0.1)
    assert pf.calib_episodes == list(range(12, 30))
    assert any("12 of 30 episodes have fewer than 10 frames" in n for n in pf.notes)
    (problem,) = pf.problems
    assert "18 episodes of at least 10 frames" in problem and "needs 19" in problem
    assert "--calib" in problem and "--alpha-cal" in problem
    with pytest.raises(RecordingError, match="found before training"):
        pf.raise_if_failed()
    calib.episode_frames[:12] = 10  # long enough now: 30 usable episodes
    assert preflight(ok, calib, ok, alpha_cal=0.05, alpha_traj=0.1).problems == []


def test_preflight_wants_failing_and_safe_held_out_episodes() -> None:
    train = _recording([30] * 20, failing={0, 1, 2})
    val = _recording([30] * 6, failing=set())
    problems = preflight(train, train, val, 0.5, 0.5).problems
    assert len(problems) == 1 and "0 failing held-out episodes" in problems[0]


def _rssm() -> RSSM:
    torch.manual_seed(0)
    return RSSM(RSSMConfig(image_size=16, proprio_size=2, action_size=2, privileged_size=2,
                           deter=8, stoch=4, hidden=16, embed=8, cnn_depth=4, keypoints=2,
                           decoder_depth=4)).eval()


@pytest.mark.parametrize("kind", ["diag", "full"])
def test_the_folded_model_is_the_same_model_in_whitened_coordinates(kind: str) -> None:
    m = _rssm()
    B = 64
    img = torch.randint(0, 255, (B, 16, 16, 3), dtype=torch.uint8)
    prop, act = torch.randn(B, 2), torch.randn(B, 2)
    h = torch.randn(B, 8)
    with torch.no_grad():
        embed = m.encoder(img, prop)
        post, _ = m.posterior(h, embed)
        h2, prior, _ = m.step(h, post, act)
        post2, _ = m.posterior(h2, embed.flip(0))
        resid = post2 - prior
        feat = torch.cat([h2, post2], -1)
        before = [m.margin_head(feat), m.proprio_head(feat), m.decoder(feat),
                  m.privileged_head(post2)]
    w = residual_whitening(resid, kind)  # type: ignore[arg-type]
    f = fold(copy.deepcopy(m), w)
    with torch.no_grad():
        post_w, _ = f.posterior(h, embed)
        h2_w, prior_w, _ = f.step(h, post_w, act)
        post2_w, _ = f.posterior(h2_w, embed.flip(0))
        feat_w = torch.cat([h2_w, post2_w], -1)
        after = [f.margin_head(feat_w), f.proprio_head(feat_w), f.decoder(feat_w),
                 f.privileged_head(post2_w)]
    torch.testing.assert_close(post_w, post @ w.W.T, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(h2_w, h2, atol=1e-4, rtol=1e-4)  # the dynamics is unchanged
    for x, y in zip(before, after, strict=True):
        torch.testing.assert_close(x, y, atol=1e-4, rtol=1e-4)
    r = post2_w - prior_w
    second = r.T @ r / len(r)
    if kind == "full":
        torch.testing.assert_close(second, torch.eye(4), atol=2e-3, rtol=0)
    else:
        torch.testing.assert_close(torch.diagonal(second), torch.ones(4), atol=2e-3, rtol=0)


def test_a_noisy_coordinate_no_longer_drowns_a_precise_one() -> None:
    """e in raw coordinates is the noisy coordinate's; whitened, a shift on the precise one shows
    (the StackCube failure mode: a few well-predicted dimensions under many noisy ones)."""
    rng = np.random.default_rng(0)
    nominal = torch.from_numpy(np.stack([rng.normal(0, 0.01, 4000), rng.normal(0, 1, 4000)], 1))
    shifted = nominal.clone()
    shifted[:, 0] += 0.05  # five standard deviations of the precise coordinate
    from training.quality import auroc

    raw = auroc(nominal.norm(dim=1).numpy(), shifted.norm(dim=1).numpy())
    w = residual_whitening(nominal.float(), "diag")
    white = auroc((nominal.float() @ w.W.T).norm(dim=1).numpy(),
                  (shifted.float() @ w.W.T).norm(dim=1).numpy())
    assert raw < 0.6 < 0.85 < white


def test_band_weights_favour_the_frames_before_failures() -> None:
    targets = torch.ones(1000)
    targets[:10] = torch.linspace(-1, 0.9, 10)
    w = band_weights(targets, 0.5)
    assert w is not None and float(w[:10].sum()) == pytest.approx(0.5)
    assert band_weights(targets, 0.005) is None  # already common enough
    assert band_weights(torch.ones(10), 0.5) is None  # nothing to favour


def _replay(values: list[float], intervened: list[bool], fail_at: int | None) -> Replay:
    n = len(values)
    fail = np.zeros(n, bool)
    if fail_at is not None:
        fail[fail_at:] = True
    z = np.zeros(n)
    return Replay(errors=z, value=np.array(values),
                  intervened=np.array(intervened), fail=fail)


def test_gate_metrics_count_what_the_issue_asks() -> None:
    safe = _replay([1.0] * 10, [False] * 9 + [True], None)
    late = _replay([1.0] * 8 + [-1.0] * 4, [False] * 10 + [True] * 2, fail_at=10)
    early = _replay([1.0] * 6 + [0.2] * 4 + [-1.0] * 2, [False] * 7 + [True] * 5, fail_at=10)
    assert safe_intervention_rate([safe, late, early]) == pytest.approx(0.1)
    # an intervention at the failure itself is too late: one of two foreseen
    assert failures_foreseen([safe, late, early], horizon=10) == pytest.approx(0.5)
    assert failures_foreseen([late], horizon=10) == 0.0
    # -V within 10 steps of the failure against never-failing frames, up to the failure frame
    assert value_auroc([safe, early], horizon=3) == pytest.approx(1.0)
    assert np.isnan(value_auroc([safe], horizon=3))


def test_the_intervention_threshold_is_priced_on_never_failing_episodes() -> None:
    """delta where the filter would act on the given share of nominal steps, never below the
    floor; a rate outside (0, 1) or no steps at all is an error, not a threshold."""
    from training.fit_quality import calibrated_delta

    eps = [Replay(errors=np.zeros(50), value=np.zeros(50), intervened=np.zeros(50, bool),
                  fail=np.zeros(50, bool), pessimistic=np.linspace(-0.5, 1.5, 50) + k)
           for k in (0.0, 0.01)]
    delta = calibrated_delta(eps, 0.1, floor=-10.0)
    acted = np.concatenate([r.pessimistic for r in eps]) <= delta
    assert acted.mean() == pytest.approx(0.1, abs=0.02)
    assert calibrated_delta(eps, 0.1, floor=0.5) == 0.5
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="rate"):
            calibrated_delta(eps, bad, floor=0.0)
    with pytest.raises(ValueError, match="no calibration steps"):
        calibrated_delta([], 0.1, floor=0.0)


def test_skipped_frames_tell_the_model_one_step_passed_where_two_did() -> None:
    img = torch.arange(7).reshape(7, 1, 1, 1).expand(7, 2, 2, 3).to(torch.uint8)
    prop = torch.arange(7.0)[:, None]
    act = torch.arange(6.0)[:, None]
    ((i, p, a),) = skip_frames([(img, prop, act)], every=2)
    assert p[:, 0].tolist() == [0, 2, 4, 6] and a[:, 0].tolist() == [0, 2, 4]
    assert i[:, 0, 0, 0].tolist() == [0, 2, 4, 6]


def test_a_hopeless_dataset_is_refused_by_the_gate(tmp_path: Path) -> None:
    """Failure labels drawn independently of everything observed: which episodes fail, and
    from which step on, is a coin and a die, so nothing in the frames (not where an episode
    starts, not how long it has run) predicts them and V cannot foresee a failure; fit writes
    the bundle marked weak, exits non-zero, and the checker names the value metric. (Labels
    shuffled within each failing episode would not do: the failing episodes are still the ones
    heading for the obstacle, and a linear margin learns that.)"""
    from tests.test_fit import _episodes, write_maniskill
    from training.cli import WEAK_EXIT
    from training.cli import main as training_main

    eps = _episodes(n=20, steps=14, seed=3)
    rng = np.random.default_rng(0)
    for e in eps:
        fail = np.zeros(len(e["fail"]), dtype=bool)
        if rng.random() < 0.5:
            fail[rng.integers(3, len(fail)) :] = True
        e["fail"] = fail
    data = write_maniskill(tmp_path / "hopeless.h5", eps)
    out = tmp_path / "bundle"
    code = training_main(["fit", "--data", str(data), "--out", str(out), "--preset", "tiny",
                          "--work", str(tmp_path / "work"), "--threads", "1", "--no-progress"])
    assert code == WEAK_EXIT
    m = Bundle.load(out).manifest
    assert m.quality is not None and m.quality.verdict == "weak"
    value = next(x for x in m.quality.metrics if x.name == "value_auroc")
    assert not value.passed
    fails = {c.name: c.detail for c in check(out).checks if c.status == "FAIL"}
    assert set(fails) == {"quality"} and "is weak" in fails["quality"]


def test_the_ablation_job_scores_every_latent_metric_on_one_world_model(tmp_path: Path) -> None:
    import json

    from tests.test_fit import _episodes, write_maniskill
    from training.cli import main as training_main
    from training.fit_ablation import main as ablation_main

    data = write_maniskill(tmp_path / "point.h5", _episodes(n=12, steps=14, seed=4))
    work = tmp_path / "work"
    training_main(["fit", "--data", str(data), "--out", str(tmp_path / "b"), "--preset", "tiny",
                   "--work", str(work), "--threads", "1", "--no-progress"])
    out = tmp_path / "ablation.csv"
    assert ablation_main(["--data", str(data), "--work", str(work), "--out", str(out),
                          "--preset", "tiny"]) == 0
    rows = json.loads(out.with_suffix(".json").read_text())
    assert [r["latent"] for r in rows] == ["none", "diag", "full"]
    for r in rows:
        assert 0.0 <= r["auroc frames skipped x2"] <= 1.0 and r["q_max"] >= 0
    # whitened, the nominal error is about sqrt(stoch) whatever the raw scale was
    assert rows[2]["e_nominal_median"] != pytest.approx(rows[0]["e_nominal_median"], rel=0.05)


def test_the_replays_skipped_frames_are_the_gates() -> None:
    """clients.replay_recorded --skip-frames builds the shift the gate measures in-process."""
    from clients.replay_recorded import skip_recording

    rec = _recording([7, 4], failing={1})
    rec.state[:, 0] = np.arange(len(rec))
    rec.action[:, 0] = np.arange(len(rec))
    sk = skip_recording(rec, 2)
    assert sk.episode_frames.tolist() == [4, 2]
    assert sk.state[:, 0].tolist() == [0, 2, 4, 6, 7, 9] == sk.action[:, 0].tolist()
    assert sk.fail.tolist() == [False] * 4 + [False, True]
    inputs = [(torch.zeros(n, 2, 2, 3, dtype=torch.uint8), torch.from_numpy(rec.state[sl]),
               torch.from_numpy(rec.action[sl])) for sl, n in zip(rec.slices(), [7, 4],
                                                                   strict=True)]
    gate_view = skip_frames(inputs, 2)
    assert [p[:, 0].tolist() for _, p, _ in gate_view] == [[0, 2, 4, 6], [7, 9]]
