"""clients.tables: joining study halves and replay results into one table."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from clients.tables import load_runs, paired_table, replay_table, sign_test, study_table
from tests.conftest import ROOT


def _run(cond: str, filt: str, fail: int) -> dict:
    return {"env": "franka", "condition": cond, "filter": filt, "episodes": 10,
            "success": 10 - fail, "failure": fail, "incompletion": 0, "steps": 300,
            "interventions": 5, "seed": 0}


def test_rows_follow_the_given_order(tmp_path: Path) -> None:
    a = tmp_path / "a.json"
    b = tmp_path / "b.json"
    a.write_text(json.dumps({"runs": [_run("dt0.2", "pessimistic", 1), _run("dt0.2", "none", 4)]}))
    b.write_text(json.dumps({"runs": [_run("nominal", "none", 2)]}))
    table = study_table(load_runs([a, b]), ["nominal", "dt0.2"])
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert [r.split(" | ")[:2] for r in rows[1:]] == [
        ["| nominal", "none"], ["| dt0.2", "none"], ["| dt0.2", "pessimistic"]]
    assert "| 4 (40%) |" in rows[2] and "0.50 |" in rows[2]


def test_runs_of_one_filter_and_condition_on_other_seeds_pool_into_one_row() -> None:
    first = _run("stale4", "pessimistic", 3)
    second = {**_run("stale4", "pessimistic", 1), "seed": 10, "incompletion": 2, "success": 7,
              "interventions": 15}
    other = _run("stale4", "none", 4)
    table = study_table([first, other, second], ["stale4"])
    rows = [x for x in table.splitlines() if x.startswith("| stale4")]
    assert rows == [
        "| stale4 | none | 10 | 6 (60%) | 4 (40%) | 0 (0%) | 0.50 |",
        "| stale4 | pessimistic | 20 | 14 (70%) | 4 (20%) | 2 (10%) | 1.00 |",
    ]
    assert "10 from seed 0, 10 from seed 10" in table


def test_replay_table_and_cli(tmp_path: Path) -> None:
    r = {"condition": "forceful", "filter": "latentsafe", "rescued": 3, "failures": 9,
         "preserved": 7, "successes": 11, "lead": 3}
    assert "| forceful | latentsafe | 3 / 9 | 7 / 11 |" in replay_table([r])
    f = tmp_path / "r.json"
    f.write_text(json.dumps(r))
    out = tmp_path / "t.md"
    p = subprocess.run([sys.executable, "-m", "clients.tables", "--replays", str(f), "--out",
                        str(out)], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0 and "3 / 9" in out.read_text()
    p = subprocess.run([sys.executable, "-m", "clients.tables", str(tmp_path / "nope.json"),
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and "no such file" in p.stderr


def test_replay_files_with_several_filters_are_flattened(tmp_path: Path) -> None:
    from clients.tables import load_replays

    base = {"condition": "stale10", "rescued": 1, "failures": 2, "preserved": 2,
            "successes": 2, "lead": 3}
    multi = tmp_path / "m.json"
    multi.write_text(json.dumps({"runs": [{**base, "filter": "acofi"},
                                          {**base, "filter": "unisafe"}]}))
    single = tmp_path / "s.json"
    single.write_text(json.dumps({**base, "filter": "none"}))
    got = load_replays([multi, single])
    assert [r["filter"] for r in got] == ["acofi", "unisafe", "none"]
    table = replay_table(got)
    assert table.index("| stale10 | none |") < table.index("| stale10 | acofi |")



def test_sign_test_is_the_exact_binomial() -> None:
    assert sign_test(0, 0) == 1.0
    assert sign_test(0, 10) == pytest.approx(2 / 1024)
    assert sign_test(10, 0) == sign_test(0, 10)
    assert sign_test(1, 3) == pytest.approx(2 * (1 + 4) / 16)  # 0.625
    assert sign_test(5, 5) == 1.0


def test_paired_table_counts_discordant_seeds() -> None:
    def run(filt: str, outcomes: list[str]) -> dict:
        r = _run("stale2", filt, outcomes.count("failure"))
        r["per_episode"] = [{"seed": i, "outcome": o} for i, o in enumerate(outcomes)]
        return r

    pess = run("pessimistic", ["success", "incompletion", "failure", "success"])
    base = run("latentsafe", ["failure", "failure", "failure", "incompletion"])
    table = paired_table([base, pess], ["stale2"], "pessimistic")
    row = next(x for x in table.splitlines() if x.startswith("| stale2 | latentsafe"))
    # failed: only pessimistic 0, only latentsafe 2 (seeds 0, 1); succeeded: 2 / 0 (seeds 0, 3)
    assert row == "| stale2 | latentsafe (4 seeds) | 0 / 2 | 0.500 | 2 / 0 | 0.500 |"
    assert "| stale2 | pessimistic" not in table
    # a second run on other seeds pools with the first
    more = run("pessimistic", ["success"] * 4)
    more_base = run("latentsafe", ["failure"] * 4)
    for r in (more, more_base):
        r["per_episode"] = [{**e, "seed": e["seed"] + 10} for e in r["per_episode"]]
    pooled = paired_table([base, pess, more, more_base], ["stale2"], "pessimistic")
    row = next(x for x in pooled.splitlines() if x.startswith("| stale2 | latentsafe"))
    assert row.startswith("| stale2 | latentsafe (8 seeds) | 0 / 6 | 0.031 | 6 / 0 | 0.031 |")


def test_a_cut_off_replay_log_and_its_resumed_json_pool_into_one_row(tmp_path: Path) -> None:
    from clients.tables import load_replays

    log = tmp_path / "part1.log"
    log.write_text(
        "WARNING some simulator line\n"
        "[stale10+declared] 1/40 seed 7: recorded failure, now failure (failure at 22); first "
        "intervention: none None, pessimistic 19\n"
        "[stale10+declared] 2/40 seed 8: recorded failure, now failure (failure at 22); first "
        "intervention: none None, pessimistic 20\n"
        "[stale10+declared] 3/40 seed 9: recorded success, now success (failure at None); first "
        "intervention: none None, pessimistic 30\n"
        "error: the service refused a request: 503 overloaded\n")
    rest = tmp_path / "part2.json"
    rest.write_text(json.dumps({"runs": [
        {"condition": "stale10+declared", "filter": "pessimistic", "lead": 3, "episodes": 1,
         "failures": 0, "rescued": 0, "successes": 1, "preserved": 1, "per_episode": [{}]}]}))
    got = {r["filter"]: r for r in load_replays([log, rest])}
    p = got["pessimistic"]
    # 19 <= 22 - 3 rescues, 20 does not; an intervention at 30 spoils the success
    assert (p["failures"], p["rescued"], p["successes"], p["preserved"]) == (2, 1, 2, 1)
    assert p["episodes"] == 4 and len(p["per_episode"]) == 4
    assert (got["none"]["rescued"], got["none"]["preserved"]) == (0, 1)


def test_a_service_setting_becomes_a_filter_paired_with_the_default() -> None:
    from clients.tables import settings_as_filters

    def run(cond: str, outcomes: list[str]) -> dict:
        r = _run(cond, "pessimistic", outcomes.count("failure"))
        r["per_episode"] = [{"seed": i, "outcome": o} for i, o in enumerate(outcomes)]
        return r

    plain = run("stale4", ["failure", "failure", "success", "success"])
    k4 = run("stale4+k4+start1.0463", ["success", "failure", "success", "incompletion"])
    declared = run("stale4+declared", ["success"] * 4)
    runs = settings_as_filters([plain, k4, declared])
    assert [(r["condition"], r["filter"]) for r in runs] == [
        ("stale4", "pessimistic"), ("stale4", "pessimistic+k4+start1.0463"),
        ("stale4+declared", "pessimistic")]
    table = paired_table(runs, ["stale4"], "pessimistic")
    row = next(x for x in table.splitlines() if x.startswith("| stale4 | pessimistic+k4"))
    # failed only pessimistic: seed 0; only k4: none; succeeded only pessimistic: seed 3
    assert row == ("| stale4 | pessimistic+k4+start1.0463 (4 seeds) | 1 / 0 | 1.000 | "
                   "1 / 1 | 1.000 |")
