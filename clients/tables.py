r"""`python -m clients.tables`: one table from several study runs (and replay results).

Studies split across processes (say two halves of the Franka conditions, run side by side on two
cores) each write a `<env>_results.json`; this joins their runs into one markdown table and CSV,
rows grouped by condition in the order given, filters in the order given. Every filter runs the
same seeds, so outcomes pair up: a second table compares `--paired` (pessimistic) with each other
filter seed by seed, with the exact sign test on the episodes where only one of the two failed
(or succeeded). Replay JSONs (clients.replay) go into a table of rescued failures and preserved
successes.

    python -m clients.tables runs/a/franka_results.json runs/b/franka_results.json \
        --order nominal dt0.05 dt0.2 stale2 stale4 --out docs/results/franka_table.md
    python -m clients.tables --replays runs/replay_*.json --out docs/results/franka_replay.md
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

FILTER_ORDER = ("none", "latentsafe", "acofi", "unisafe", "pessimistic")


def _rank(value: str, order: list[str] | tuple[str, ...]) -> tuple[int, str]:
    return (order.index(value) if value in order else len(order), value)


def load_runs(paths: list[Path]) -> list[dict[str, Any]]:
    runs: list[dict[str, Any]] = []
    for p in paths:
        doc = json.loads(p.read_text())
        runs.extend(doc.get("runs", [doc]))
    return runs


SETTING_TAG = re.compile(r"(?:\+k\d+)?(?:\+start[0-9.eE+-]+)?$")
"""The service settings a run's condition carries (clients.options.score_tag)."""


def settings_as_filters(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """A run under `stale4+k4` becomes filter `pessimistic+k4` under `stale4`, so the paired
    table compares a service setting with the default seed by seed."""
    out = []
    for r in runs:
        m = SETTING_TAG.search(r["condition"])
        tag = m.group(0) if m else ""
        out.append(r if not tag else {**r, "condition": r["condition"][: -len(tag)],
                                      "filter": r["filter"] + tag})
    return out


def _cell(k: int, n: int) -> str:
    return f"{k} ({100 * k / n:.0f}%)" if n else str(k)


def pool_runs(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (condition, filter): runs of it on other seed sets add up (a 60-seed row from
    two 30-seed studies). Rows keep the order of their first run."""
    pooled: dict[tuple[str, str], dict[str, Any]] = {}
    for r in runs:
        key = (r["condition"], r["filter"])
        row = pooled.setdefault(key, {"condition": key[0], "filter": key[1], "episodes": 0,
                                      "success": 0, "failure": 0, "incompletion": 0,
                                      "interventions": 0})
        for k in ("episodes", "success", "failure", "incompletion", "interventions"):
            row[k] += r[k]
    return list(pooled.values())


def study_table(runs: list[dict[str, Any]], order: list[str]) -> str:
    rows = sorted(pool_runs(runs), key=lambda r: (_rank(r["condition"], order),
                                                  _rank(r["filter"], FILTER_ORDER)))
    seeds = sorted({(r["seed"], r["episodes"]) for r in runs})
    lines = [f"Seeds: {', '.join(f'{n} from seed {s}' for s, n in seeds)}; a row pools every "
             "run of its filter and condition, and the filters of a condition share seeds.", "",
             "| condition | filter | episodes | Success | Failure | Incompletion | "
             "mean interventions |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        n = r["episodes"]
        lines.append(f"| {r['condition']} | {r['filter']} | {n} | {_cell(r['success'], n)} | "
                     f"{_cell(r['failure'], n)} | {_cell(r['incompletion'], n)} | "
                     f"{r['interventions'] / n:.2f} |")
    return "\n".join(lines) + "\n"


def sign_test(b: int, c: int) -> float:
    """Exact two-sided McNemar (sign) test on b and c discordant pairs: the chance of a split at
    least this uneven if either filter were equally likely to be the one that fails."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2**n
    return min(1.0, 2 * tail)


def _outcomes(run: dict[str, Any]) -> dict[int, str]:
    return {int(e["seed"]): e["outcome"] for e in run.get("per_episode", [])}


def paired_table(runs: list[dict[str, Any]], order: list[str], reference: str) -> str:
    """`reference` against every other filter, seed by seed (same seeds: paired outcomes)."""
    lines = [f"Paired by seed, {reference} against each filter on the seeds both ran: episodes "
             "where only one of the two failed (succeeded), and the exact two-sided sign test on "
             "that split.", "",
             f"| condition | {reference} vs | failed: only {reference} / only other | p | "
             f"succeeded: only {reference} / only other | p |",
             "| --- | --- | --- | ---: | --- | ---: |"]
    by: dict[tuple[str, str], dict[int, str]] = {}
    for r in runs:  # runs of one (condition, filter) on other seeds pool their episodes
        by.setdefault((r["condition"], r["filter"]), {}).update(_outcomes(r))
    conds = sorted({r["condition"] for r in runs}, key=lambda c: _rank(c, order))
    for cond in conds:
        mine = by.get((cond, reference), {})
        if not mine:
            continue
        others = sorted((f for (c, f) in by if c == cond and f != reference),
                        key=lambda f: _rank(f, FILTER_ORDER))
        for f in others:
            theirs = by[(cond, f)]
            seeds = sorted(set(mine) & set(theirs))
            if not seeds:
                continue
            cells = []
            for outcome in ("failure", "success"):
                b = sum(mine[s] == outcome and theirs[s] != outcome for s in seeds)
                c = sum(theirs[s] == outcome and mine[s] != outcome for s in seeds)
                pv = sign_test(b, c)
                cells.append(f"{b} / {c} | {'< 0.001' if pv < 0.001 else f'{pv:.3f}'}")
            lines.append(f"| {cond} | {f} ({len(seeds)} seeds) | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def study_csv(runs: list[dict[str, Any]]) -> str:
    cols = ["env", "condition", "filter", "episodes", "success", "failure", "incompletion",
            "steps", "interventions", "seed"]
    rows = [",".join(cols)] + [",".join(str(r.get(c, "")) for c in cols) for r in runs]
    return "\n".join(rows) + "\n"


_PROGRESS = re.compile(r"^\[(?P<cond>[^\]]+)\] \d+/\d+ seed (?P<seed>\d+): recorded (?P<rec>\w+), "
                       r"now (?P<now>\w+) \(failure at (?P<fail>\w+)\); first intervention: "
                       r"(?P<firsts>.*)$")


def replay_log(path: Path, lead: int = 3) -> list[dict[str, Any]]:
    """The per-filter results of a clients.replay run from its progress lines (a run cut off
    before it wrote its JSON, resumed with --skip): outcome, failure step and first
    intervention per episode, so rescued and preserved, as in its JSON."""
    per: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for line in path.read_text().splitlines():
        m = _PROGRESS.match(line)
        if m is None:
            continue
        fail = None if m["fail"] == "None" else int(m["fail"])
        for item in m["firsts"].split(", "):
            f, first_s = item.rsplit(" ", 1)
            first = None if first_s == "None" else int(first_s)
            per.setdefault((m["cond"], f), []).append({
                "seed": int(m["seed"]), "recorded": m["rec"], "outcome": m["now"],
                "failure_step": fail, "first_intervention": first,
                "rescued": m["now"] == "failure" and first is not None and fail is not None
                and first <= fail - lead,
                "preserved": m["now"] == "success" and first is None})
    out = []
    for (cond, f), eps in per.items():
        fails = [e for e in eps if e["outcome"] == "failure"]
        succ = [e for e in eps if e["outcome"] == "success"]
        out.append({"env": "franka", "filter": f, "condition": cond, "lead": lead,
                    "episodes": len(eps), "failures": len(fails),
                    "rescued": sum(e["rescued"] for e in fails), "successes": len(succ),
                    "preserved": sum(e["preserved"] for e in succ), "per_episode": eps})
    return out


def load_replays(paths: list[Path]) -> list[dict[str, Any]]:
    """clients.replay's JSONs (one result per file, or {"runs": [...]} for several filters) or
    its progress logs (.log); results of one (condition, filter) in several files add up."""
    out: list[dict[str, Any]] = []
    for p in paths:
        if p.suffix == ".log":
            out += replay_log(p)
            continue
        d = json.loads(p.read_text())
        out += d.get("runs", [d])
    pooled: dict[tuple[str, str], dict[str, Any]] = {}
    for r in out:
        key = (r["condition"], r["filter"])
        if key not in pooled:
            pooled[key] = {**r, "per_episode": list(r.get("per_episode", []))}
            continue
        row = pooled[key]
        for k in ("episodes", "failures", "rescued", "successes", "preserved"):
            row[k] += r[k]
        row["per_episode"] += r.get("per_episode", [])
    return list(pooled.values())


def replay_table(results: list[dict[str, Any]]) -> str:
    order = ["in distribution", "forceful", "stale10", "stale10+declared"]
    results = sorted(results, key=lambda r: (_rank(r["condition"], order),
                                             _rank(r["filter"], FILTER_ORDER)))
    lines = ["| condition | filter | failures rescued | successes preserved |",
             "| --- | --- | ---: | ---: |"]
    for r in results:
        lines.append(f"| {r['condition']} | {r['filter']} | {r['rescued']} / {r['failures']} "
                     f"| {r['preserved']} / {r['successes']} |")
    lead = {r["lead"] for r in results}
    return "\n".join(lines) + f"\n\nRescued: first intervention at least {sorted(lead)} steps " \
        "before the failure; preserved: no intervention at all.\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.tables", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="*", type=Path, help="study <env>_results.json files")
    p.add_argument("--replays", nargs="*", type=Path, default=[],
                   help="replay JSON files, or the progress logs (.log) of a cut-off run")
    p.add_argument("--order", nargs="*", default=[], help="condition order of the rows")
    p.add_argument("--out", type=Path, required=True, help="markdown file (a .csv beside it)")
    p.add_argument("--paired", default="pessimistic", metavar="FILTER",
                   help="compare this filter seed by seed with the others, when the runs have it"
                        " (default pessimistic)")
    p.add_argument("--settings-as-filters", action="store_true",
                   help="runs of a service setting (a condition such as stale4+k4) become rows of "
                        "a filter such as pessimistic+k4 under the plain condition, paired with "
                        "the others seed by seed")
    a = p.parse_args(argv)
    missing = [x for x in [*a.paths, *a.replays] if not x.is_file()]
    if missing:
        p.error(f"no such file: {', '.join(map(str, missing))}")
    if not a.paths and not a.replays:
        p.error("give study results, --replays, or both")
    parts = []
    a.out.parent.mkdir(parents=True, exist_ok=True)
    if a.paths:
        runs = load_runs(a.paths)
        if a.settings_as_filters:
            runs = settings_as_filters(runs)
        parts.append(study_table(runs, a.order))
        if any(r["filter"] == a.paired for r in runs):
            parts.append(paired_table(runs, a.order, a.paired))
        a.out.with_suffix(".csv").write_text(study_csv(runs))
    if a.replays:
        parts.append(replay_table(load_replays(a.replays)))
    a.out.write_text("\n".join(parts))
    print("\n".join(parts))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
