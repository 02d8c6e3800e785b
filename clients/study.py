r"""`python -m clients.study`: the paper's tables. Every filter under every condition, on the
same seeds, through one service process. Dubins: without and with the slippery zone; Franka: in
distribution and under the transition-scale and staleness shifts (`--conditions`).

    python -m clients.study --env dubins --bundle exported_models/dubins --episodes 100 --seed 0 \
        --slip-factor 1.5 --out docs/results --filters none latentsafe pessimistic
    python -m clients.study --env franka --bundle exported_models/franka --episodes 30 --seed 0 \
        --conditions nominal dt0.05 dt0.2 stale2 stale4 --out docs/results

Writes OUT/<env>_table.md, OUT/<env>_results.csv, OUT/<env>_results.json and
OUT/<env>_rollout.png (one shifted episode, pessimistic beside latentsafe from the same start; a
seed where latentsafe fails if there is one). Episodes are driven by the drivers' episode loop
(clients/episode.py), and the service options are drive's (clients/options.py): --url, --bundle
or --zenoh ENDPOINT, and --rate HZ for a control loop with deadlines (each run's JSON then
reports deadline_misses and latency_ms).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from clients.adapters import EnvAdapter, close_adapter, make_adapter
from clients.conditions import parse_condition
from clients.episode import run_filter
from clients.options import (
    CLIENT_ERRORS,
    add_service_args,
    bundle_identity,
    check_bundle_fits,
    check_service_args,
    client_error_line,
    score_tag,
    service_session,
    shift_kwargs,
)
from clients.records import EpisodeResult, RunResult, format_loop, format_table, write_json
from service.wire.schema import FILTERS

CSV_FIELDS = (
    "env", "filter", "condition", "slip_factor", "episodes", "success", "failure",
    "incompletion", "success_rate", "failure_rate", "incompletion_rate", "mean_steps",
    "mean_interventions", "episodes_with_intervention", "mean_first_intervention", "seed",
    "bundle", "bundle_version",
)


def _rate(k: int, n: int) -> float:
    return k / n if n else math.nan


def csv_row(r: RunResult) -> dict[str, Any]:
    c, n = r.counts(), len(r.episodes)
    first = r.first_interventions()
    return {
        "env": r.env, "filter": r.filter, "condition": r.condition,
        "slip_factor": r.slip.get("factor", 1.0), "episodes": n, **c,
        **{f"{o}_rate": round(_rate(k, n), 4) for o, k in c.items()},
        "mean_steps": round(r.mean_steps(), 2),
        "mean_interventions": round(r.mean_interventions(), 3),
        "episodes_with_intervention": len(first),
        "mean_first_intervention": round(sum(first) / len(first), 2) if first else "",
        "seed": r.seed, "bundle": r.bundle.get("name"), "bundle_version": r.bundle.get("version"),
    }


def _cell(k: int, n: int) -> str:
    return f"{k} ({100 * _rate(k, n):.0f}%)"


def markdown_table(results: Sequence[RunResult], env: str) -> str:
    """Rows filter x condition, as in the paper: counts with rates, and mean interventions."""
    first = results[0] if results else None
    n = len(first.episodes) if first else 0
    head = [
        f"# {env}: outcomes per filter and condition",
        "",
        f"{n} episodes per row, seeds {first.seed}..{first.seed + n - 1} for every row; "
        f"bundle {first.bundle.get('name')} {first.bundle.get('version')}." if first else "",
        "",
        "| filter | condition | Success | Failure | Incompletion | mean interventions "
        "| first intervention (mean t) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    rows = []
    for r in results:
        c, k = r.counts(), len(r.episodes)
        fi = r.first_interventions()
        if "enabled" in r.slip:  # dubins
            cond = "no zone" if not r.slip["enabled"] else f"zone x{r.slip['factor']:g}"
        else:
            cond = r.condition
        rows.append(
            f"| {r.filter} | {cond} | {_cell(c['success'], k)} | {_cell(c['failure'], k)} "
            f"| {_cell(c['incompletion'], k)} | {r.mean_interventions():.2f} "
            f"| {f'{sum(fi) / len(fi):.1f} ({len(fi)}/{k})' if fi else '-'} |")
    return "\n".join(head + rows) + "\n"


def pick_rollout_seed(by_filter: dict[str, RunResult]) -> int | None:
    """A seed where latentsafe fails and pessimistic does not, else where latentsafe fails, else
    where pessimistic intervenes, else the first: the start that shows the difference."""
    ls, pe = by_filter.get("latentsafe"), by_filter.get("pessimistic")
    ref = ls or pe or next(iter(by_filter.values()), None)
    if ref is None or not ref.episodes:
        return None
    pe_of = {e.seed: e for e in pe.episodes} if pe else {}
    if ls:
        fails = [e.seed for e in ls.episodes if e.outcome == "failure"]
        rescued = [s for s in fails if s in pe_of and pe_of[s].outcome != "failure"]
        if rescued or fails:
            return (rescued or fails)[0]
    if pe:
        hit = next((e.seed for e in pe.episodes if e.interventions), None)
        if hit is not None:
            return hit
    return ref.episodes[0].seed


def _episode(r: RunResult, seed: int) -> EpisodeResult | None:
    return next((e for e in r.episodes if e.seed == seed), None)


def plot_rollout(adapter: EnvAdapter, by_filter: dict[str, RunResult], path: Path) -> int | None:
    """Pessimistic beside latentsafe (whichever of them ran) on one zone seed."""
    seed = pick_rollout_seed(by_filter)
    if seed is None:
        return None
    names = [f for f in ("pessimistic", "latentsafe") if f in by_filter] or list(by_filter)[:2]
    panels = []
    for f in names:
        ep = _episode(by_filter[f], seed)
        if ep is not None:
            panels.append((f"{f}: {ep.outcome}, {ep.interventions} interventions", ep.records))
    adapter.plot_comparison(panels, path, title=f"{adapter.condition()}, seed {seed}: same start")
    return seed


FRANKA_CONDITIONS = ("nominal", "dt0.05", "dt0.2", "stale2", "stale4")


def rollout_adapter(adapters: Sequence[EnvAdapter], results: Sequence[RunResult]) -> EnvAdapter:
    """The shifted condition worth a picture: the one where latentsafe fails most (dubins: the
    zone; ties go to the first listed shift)."""
    shifted = adapters[1:] or adapters
    failures = {r.condition: r.counts()["failure"] for r in results if r.filter == "latentsafe"}
    return max(shifted, key=lambda ad: failures.get(ad.condition(), 0))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_service_args(p)
    p.add_argument("--conditions", nargs="+", default=None, metavar="COND",
                   help="franka: nominal, dtS (e.g. dt0.2), staleL (e.g. stale4) or both joined "
                        "by +, and +declared to declare the delay (default: nominal dt0.05 "
                        "dt0.2 stale2 stale4; --declare-delay declares it in every stale one); "
                        "dubins: no zone and --slip-factor (default 1.5)")
    p.add_argument("--out", type=Path, default=Path("docs/results"))
    p.add_argument("--filters", nargs="+", choices=FILTERS, default=None,
                   help="default: every filter the service's bundle supports")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if a.env == "dubins" and a.slip_factor is None:
        a.slip_factor = 1.5
    check_service_args(p, a)
    if a.env == "dubins" and a.conditions is not None:
        p.error("--conditions is for franka; dubins runs no zone and --slip-factor")
    if a.slip_factor == 1.0:
        p.error("--slip-factor 1.0 is no zone: the study compares no zone with a zone")
    filters = list(dict.fromkeys(a.filters)) if a.filters else []
    if a.env in ("franka", "stack_cube"):  # the same shifts: control period, staleness
        try:
            shifts = [parse_condition(c, a.declare_delay)
                      for c in (a.conditions or list(FRANKA_CONDITIONS))]
        except ValueError as e:
            p.error(str(e))
        policy = ({"detour_lift": a.detour_lift, "detour_mirror": a.detour_mirror}
                  if a.env == "franka" else {})
        adapters = [make_adapter(a.env, **sh, max_steps=a.max_steps, **policy) for sh in shifts]
    else:
        adapters = [make_adapter(a.env, **shift_kwargs(a, None)),
                    make_adapter(a.env, **shift_kwargs(a, a.slip_factor))]
    progress = None if a.quiet else sys.stdout
    results: list[RunResult] = []
    try:
        with service_session(a) as (client, info):
            check_bundle_fits(adapters[0], info["_model"], adapters[0].reset(a.seed))
            if not filters:
                filters = list(info["_model"].get("filters") or FILTERS[:3])
            tag = score_tag(info["_model"])
            for adapter in adapters:
                for f in filters:
                    r = run_filter(client, adapter, f, a.episodes, a.seed,
                                   bundle_identity(info), out=progress,
                                   max_steps=a.max_steps, rate=a.rate, fallback=a.fallback)
                    r.condition += tag
                    results.append(r)
    except CLIENT_ERRORS as e:
        print(client_error_line(e), file=sys.stderr)
        return 1
    finally:
        for ad in adapters:
            close_adapter(ad)

    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(results, a.env)
    (out / f"{a.env}_table.md").write_text(table)
    with (out / f"{a.env}_results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(csv_row(r) for r in results)
    shown = rollout_adapter(adapters, results)
    zone = {r.filter: r for r in results if r.condition == shown.condition()}
    fig = out / f"{a.env}_rollout.png"
    fig.unlink(missing_ok=True)  # never report a stale figure from an earlier run
    seed = plot_rollout(shown, zone, fig)
    write_json(out / f"{a.env}_results.json", {
        "env": a.env, "seed": a.seed, "episodes": a.episodes, "filters": filters,
        "bundle": results[0].bundle if results else None,
        "rollout": {"seed": seed, "condition": shown.condition(),
                    "figure": fig.name if fig.exists() else None},
        "runs": [r.to_json() for r in results],
    })
    print()
    print(format_loop(results))
    print()
    print(format_table(results))
    print()
    print(table)
    print(f"wrote {out}/{a.env}_table.md, {a.env}_results.csv, {a.env}_results.json"
          + (f", {fig.name} (seed {seed})" if fig.exists() else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
