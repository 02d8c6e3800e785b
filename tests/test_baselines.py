"""The paper's baselines as filters of the runtime: ACoFi's and UNISafe's arithmetic on the
analytic toy bundle (exact numbers), and both through the service."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.bundle.loader import Bundle
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from tests.conftest import TOY, step_body

G = Bundle.load(TOY).manifest.filter.gamma
"""The bundle's discount as the service reads it (the toy critic is built with the same)."""


def _filter() -> SafetyFilter:
    b = Bundle.load(TOY)
    return SafetyFilter(LatentModel(b), FilterSettings.from_defaults(b.manifest.filter))


def _v(s: np.ndarray) -> float:
    return float(np.linalg.norm(s)) - 1.0


def _q(s: np.ndarray, a: np.ndarray) -> float:
    return (1 - G) * _v(s) + G * min(_v(s), _v(s + 0.1 * a))


def test_toy_lists_every_filter() -> None:
    assert _filter().available() == ("none", "latentsafe", "pessimistic", "acofi", "unisafe")


def test_acofi_threshold_and_score_are_exact() -> None:
    f = _filter()
    s0, a0 = np.array([-2.0, 0.3], np.float32), np.array([1.0, 0.0], np.float32)
    d0, st = f.step(None, {"state": s0}, a0, "acofi", anchor=True)
    # anchor: no score yet, the quantile is +inf so the threshold uses the cap acofi_q_max = 0.5
    assert d0.acofi_score is None and d0.radius == pytest.approx(0.5)
    assert d0.threshold == pytest.approx(0.5 + G * 0.0 + (1 - G) * _v(s0), abs=1e-6)
    assert d0.value == pytest.approx(_q(s0, a0), abs=1e-6)
    assert not d0.intervened  # Q = 0.89 > 0.5

    # the world moved 0.05 further toward the obstacle than the model predicted
    s1 = s0 + 0.1 * a0 + np.array([0.05, 0.0], np.float32)
    d1, st = f.step(st, {"state": s1}, a0, "acofi", anchor=False)
    realised = (1 - G) * _v(s0) + G * min(_v(s0), _v(s1))
    assert d1.acofi_score == pytest.approx(max(_q(s0, a0) - realised, 0.0), abs=1e-6)
    assert d1.acofi_score == pytest.approx(G * (_v(s0 + 0.1 * a0) - _v(s1)), abs=1e-5)
    assert d1.acofi_score > 0.04

    # a transition the model predicts exactly scores 0
    s2 = s1 + 0.1 * a0
    d2, _ = f.step(st, {"state": s2}, a0, "acofi", anchor=False)
    assert d2.acofi_score == pytest.approx(0.0, abs=1e-6)


def test_acofi_intervenes_when_q_is_under_the_adapted_threshold() -> None:
    f = _filter()
    near = np.array([-1.5, 0.0], np.float32)  # Q ~ 0.4 < 0.5 + delta
    d, _ = f.step(None, {"state": near}, np.array([1.0, 0.0], np.float32), "acofi", anchor=True)
    assert d.value < d.threshold and d.intervened
    np.testing.assert_allclose(d.action, [-1.0, 0.0], atol=1e-6)  # the toy's safety policy


def test_acofi_threshold_follows_its_quantile() -> None:
    """After scores come in, the threshold is the capped ACI quantile + gamma delta + (1-g) l."""
    f = _filter()
    a = np.array([1.0, 0.0], np.float32)
    s = np.array([-3.0, 0.0], np.float32)
    d, st = f.step(None, {"state": s}, a, "acofi", anchor=True)
    for k in range(12):
        s = s + 0.1 * a + np.array([0.01 * (k % 3), 0.0], np.float32)
        d, st = f.step(st, {"state": s}, a, "acofi", anchor=False)
        q = d.quantile
        cap = min(q, 0.5) if math.isfinite(q) else 0.5
        assert d.radius == pytest.approx(max(0.0, cap), abs=1e-9)
        assert d.threshold == pytest.approx(d.radius + (1 - G) * _v(s), abs=1e-6)
    assert math.isfinite(d.quantile) and d.quantile < 0.5


def test_unisafe_penalises_out_of_distribution_transitions() -> None:
    f = _filter()
    a = np.array([1.0, 0.0], np.float32)
    inside = np.array([-2.5, 0.0], np.float32)
    d, _ = f.step(None, {"state": inside}, a, "unisafe", anchor=True)
    nxt = inside + 0.1 * a
    assert d.ood_score == pytest.approx(0.0, abs=1e-6)
    assert d.value == pytest.approx(min(_v(nxt), 3.5 - np.linalg.norm(nxt)), abs=1e-6)
    assert not d.intervened
    # leaving the data region: the score passes the threshold and V is the penalty
    out = np.array([3.6, 0.0], np.float32)
    d, _ = f.step(None, {"state": out}, a, "unisafe", anchor=True)
    assert d.ood_score == pytest.approx(np.linalg.norm(out + 0.1 * a) - 3.0, abs=1e-6)
    assert d.value == pytest.approx(-1.0) and d.intervened
    # near the edge but in distribution: UNISafe's own value is already low
    edge = np.array([3.3, 0.0], np.float32)
    d, _ = f.step(None, {"state": edge}, -a, "unisafe", anchor=True)
    assert d.ood_score == pytest.approx(0.2, abs=1e-5) and d.value < 0.5


def test_baselines_through_the_service(client: TestClient) -> None:
    for mode in ("acofi", "unisafe"):
        for t in range(3):
            r = client.post("/step", json=step_body(f"b-{mode}", t, state=(-2.0 + 0.1 * t, 0.2),
                                                     filter=mode))
            assert r.status_code == 200, r.text
        d = r.json()["diagnostics"]
        assert d["filter"] == mode
        if mode == "acofi":
            assert d["acofi_score"] is not None and d["ood_score"] is None
        else:
            assert d["ood_score"] is not None and d["acofi_score"] is None
    assert client.get("/model").json()["filters"] == ["none", "latentsafe", "pessimistic",
                                                      "acofi", "unisafe"]


def test_a_bundle_without_the_networks_refuses_the_baselines(
        make_client: Callable[..., TestClient], tmp_path: Path) -> None:
    import json
    import shutil

    plain = tmp_path / "toy-plain"
    shutil.copytree(TOY, plain)
    manifest = json.loads((plain / "manifest.json").read_text())
    for role in ("critic", "ood", "unisafe_value"):
        (plain / manifest["networks"].pop(role)["file"]).unlink()
    (plain / "manifest.json").write_text(json.dumps(manifest))
    c = make_client(bundle=plain)
    assert c.get("/model").json()["filters"] == ["none", "latentsafe", "pessimistic"]
    for mode in ("acofi", "unisafe"):
        r = c.post("/step", json=step_body(f"no-{mode}", 0, filter=mode))
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "unavailable_filter"
        assert mode in r.json()["error"]["message"]
        assert c.get(f"/episodes/no-{mode}").status_code == 404  # nothing was created
    assert c.post("/step", json=step_body("plain", 0, filter="pessimistic")).status_code == 200
