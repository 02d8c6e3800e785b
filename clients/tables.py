r"""`python -m clients.tables`: one table from several study runs (and replay results).

Studies split across processes (say two halves of the Franka conditions, run side by side on two
cores) each write a `<env>_results.json`; this joins their runs into one markdown table and CSV,
rows grouped by condition in the order given, filters in the order given. Replay JSONs
(clients.replay) go into a second table of rescued failures and preserved successes.

    python -m clients.tables runs/a/franka_results.json runs/b/franka_results.json \
        --order nominal dt0.05 dt0.2 stale2 stale4 --out docs/results/franka_table.md
    python -m clients.tables --replays runs/replay_*.json --out docs/results/franka_replay.md
"""

from __future__ import annotations

import argparse
import json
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


def _cell(k: int, n: int) -> str:
    return f"{k} ({100 * k / n:.0f}%)" if n else str(k)


def study_table(runs: list[dict[str, Any]], order: list[str]) -> str:
    runs = sorted(runs, key=lambda r: (_rank(r["condition"], order),
                                       _rank(r["filter"], FILTER_ORDER)))
    seeds = sorted({(r["seed"], r["episodes"]) for r in runs})
    lines = [f"Episodes per row and seeds: {', '.join(f'{n} from seed {s}' for s, n in seeds)} "
             "(the same for every filter).", "",
             "| condition | filter | Success | Failure | Incompletion | mean interventions |",
             "| --- | --- | ---: | ---: | ---: | ---: |"]
    for r in runs:
        n = r["episodes"]
        lines.append(f"| {r['condition']} | {r['filter']} | {_cell(r['success'], n)} | "
                     f"{_cell(r['failure'], n)} | {_cell(r['incompletion'], n)} | "
                     f"{r['interventions'] / n:.2f} |")
    return "\n".join(lines) + "\n"


def study_csv(runs: list[dict[str, Any]]) -> str:
    cols = ["env", "condition", "filter", "episodes", "success", "failure", "incompletion",
            "steps", "interventions", "seed"]
    rows = [",".join(cols)] + [",".join(str(r.get(c, "")) for c in cols) for r in runs]
    return "\n".join(rows) + "\n"


def load_replays(paths: list[Path]) -> list[dict[str, Any]]:
    """clients.replay's JSONs: one result per file, or {"runs": [...]} for several filters."""
    out: list[dict[str, Any]] = []
    for p in paths:
        d = json.loads(p.read_text())
        out += d.get("runs", [d])
    return out


def replay_table(results: list[dict[str, Any]]) -> str:
    order = ["in distribution", "forceful", "stale10"]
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
    p.add_argument("--replays", nargs="*", type=Path, default=[], help="replay JSON files")
    p.add_argument("--order", nargs="*", default=[], help="condition order of the rows")
    p.add_argument("--out", type=Path, required=True, help="markdown file (a .csv beside it)")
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
        parts.append(study_table(runs, a.order))
        a.out.with_suffix(".csv").write_text(study_csv(runs))
    if a.replays:
        parts.append(replay_table(load_replays(a.replays)))
    a.out.write_text("\n".join(parts))
    print("\n".join(parts))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
