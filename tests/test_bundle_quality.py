"""The quality gate on the service's side: a weak bundle is refused by the checker (naming the
metric, its value and its threshold) and by the service unless `--allow-weak-bundle`, and then
every surface says it is weak; a bundle without a quality block is unknown, never good."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.bundle.check import check
from service.bundle.manifest import BundleError
from service.bundle.quality import QualityMetric, QualityRecord, explain
from service.fronts.runtime import Runtime
from service.fronts.settings_sources import settings_of
from tests.conftest import ROOT, TOY, step_body


def _metric(name: str, value: float | None, threshold: float = 0.8,
            direction: str = "at_least") -> QualityMetric:
    return QualityMetric(name=name, value=value, threshold=threshold,
                         direction=direction)  # type: ignore[arg-type]


def _with_quality(tmp_path: Path, record: QualityRecord | None) -> Path:
    b = tmp_path / "toy"
    shutil.copytree(TOY, b)
    m = json.loads((b / "manifest.json").read_text())
    m["quality"] = None if record is None else record.model_dump(mode="json")
    (b / "manifest.json").write_text(json.dumps(m, indent=2))
    return b


WEAK = QualityRecord.judge([_metric("error_auroc", 0.53), _metric("value_auroc", 0.91),
                            _metric("safe_intervention_rate", 0.64, 0.25, "at_most")],
                           "12 held-out episodes")
USABLE = QualityRecord.judge([_metric("error_auroc", 0.93), _metric("value_auroc", 0.91)],
                             "12 held-out episodes")


def test_the_verdict_follows_the_metrics_and_a_contradiction_is_refused() -> None:
    assert WEAK.verdict == "weak" and [m.name for m in WEAK.failures()] == [
        "error_auroc", "safe_intervention_rate"]
    assert USABLE.verdict == "usable"
    assert QualityRecord.judge([_metric("value_auroc", None)], "x").verdict == "weak"
    assert QualityRecord.judge([], "x").verdict == "weak"
    with pytest.raises(ValueError, match="contradicts"):
        QualityRecord(verdict="usable", measured_on="x", metrics=[_metric("error_auroc", 0.1)])
    words = explain("b", WEAK)
    assert "error_auroc = 0.53, needs >= 0.8" in words
    assert "safe_intervention_rate = 0.64, needs <= 0.25" in words
    assert "value_auroc" not in words  # only what fell short is named


def test_the_checker_refuses_a_weak_bundle_and_names_the_metric(tmp_path: Path) -> None:
    b = _with_quality(tmp_path, WEAK)
    fails = {c.name: c.detail for c in check(b).checks if c.status == "FAIL"}
    assert set(fails) == {"quality"}
    assert "error_auroc = 0.53, needs >= 0.8" in fails["quality"]
    r = subprocess.run([sys.executable, "-m", "service.bundle", "check", str(b)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 1 and "FAIL  quality" in r.stdout and "is weak" in r.stdout
    r = subprocess.run([sys.executable, "-m", "service.bundle", "check", str(b), "--allow-weak"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and "WARN  quality" in r.stdout


def test_the_checker_passes_a_usable_bundle_and_warns_on_an_unknown_one(tmp_path: Path) -> None:
    good = {c.name: c for c in check(_with_quality(tmp_path / "a", USABLE)).checks}
    assert good["quality"].status == "PASS" and "usable" in good["quality"].detail
    old = {c.name: c for c in check(_with_quality(tmp_path / "b", None)).checks}
    assert old["quality"].status == "WARN" and "unknown" in old["quality"].detail


def test_the_service_refuses_a_weak_bundle_without_the_operators_word(tmp_path: Path) -> None:
    b = _with_quality(tmp_path, WEAK)
    with pytest.raises(BundleError, match="--allow-weak-bundle") as e:
        Runtime(settings_of(bundle=b))
    assert "error_auroc = 0.53" in str(e.value)


def test_a_weak_bundle_served_knowingly_says_so_everywhere(
        tmp_path: Path, make_client: Callable[..., TestClient]) -> None:
    c = make_client(bundle=_with_quality(tmp_path, WEAK), allow_weak_bundle=True)
    model = c.get("/model").json()
    assert model["quality"]["verdict"] == "weak" and "error_auroc" in model["quality"]["summary"]
    r = c.post("/step", json=step_body())
    assert r.status_code == 200 and r.json()["diagnostics"]["bundle_quality"] == "weak"
    metrics = c.get("/metrics").text
    assert "skeptic_bundle_weak 1.0" in metrics
    assert 'skeptic_bundle_info{name="toy",quality="weak"' in metrics


def test_an_unknown_bundle_is_served_and_labelled_unknown(
        make_client: Callable[..., TestClient]) -> None:
    c = make_client()
    assert c.get("/model").json()["quality"]["verdict"] == "unknown"
    assert c.post("/step", json=step_body()).json()["diagnostics"]["bundle_quality"] == "unknown"
    assert "skeptic_bundle_weak 0.0" in c.get("/metrics").text


def test_auroc_is_the_mann_whitney_statistic_with_ties_halved() -> None:
    from service.bundle.quality import auroc

    assert auroc(np.array([0.0, 1.0]), np.array([2.0, 3.0])) == 1.0
    assert auroc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 0.0
    assert auroc(np.array([1.0, 1.0]), np.array([1.0])) == 0.5
    assert auroc(np.array([0.0, 1.0, 2.0]), np.array([1.0, 3.0])) == pytest.approx(4.5 / 6)
    assert np.isnan(auroc(np.zeros(0), np.array([1.0])))
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=50).round(1), rng.normal(0.5, size=40).round(1)
    brute = np.mean([(y > x) + 0.5 * (y == x) for x in a for y in b])
    assert auroc(a, b) == pytest.approx(brute)
