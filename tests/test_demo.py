"""The README's demo: the toy closed loop shows the paper's shape end to end."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import ROOT


def test_toy_demo_rescues_the_shifted_world() -> None:
    r = subprocess.run([sys.executable, "-m", "clients.demo", "--env", "toy"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    table = {tuple(line.split()[:-1]): line.split()[-1]
             for line in r.stdout.splitlines() if line.startswith("model ")}
    assert table[("model", "right", "none")] == "failure"
    assert table[("model", "right", "pessimistic")] == "success"
    assert table[("model", "wrong", "latentsafe")] == "failure"
    assert table[("model", "wrong", "pessimistic")] == "success"
    assert "prediction" not in r.stderr


def test_demo_refuses_a_missing_bundle(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "clients.demo", "--env", "toy", "--bundle",
                        str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a bundle folder" in r.stderr


@pytest.mark.sim
def test_dubins_demo_runs_the_filters_it_is_given(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "clients.demo", "--episodes", "1", "--filters",
                        "none", "acofi", "--out", str(tmp_path)], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [line.split("|")[1].strip() for line in
            (tmp_path / "dubins_table.md").read_text().splitlines()
            if line.startswith("| ") and "---" not in line and "filter" not in line]
    assert sorted(set(rows)) == ["acofi", "none"] and len(rows) == 4
