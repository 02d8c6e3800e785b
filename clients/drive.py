r"""`python -m clients.drive`: closed-loop episodes of a simulated robot through the service.

The simulator side (privileged state, nominal controller, outcome labels) stays in the env's
adapter (clients/adapters.py; franka in clients/franka.py); the service only ever sees what a real
robot would send: the observation, the nominal action and the step index. The loop is
clients/episode.py, the records and tables clients/records.py, the options every driver shares
clients/options.py; this module is the command line.

    python -m clients.drive --env dubins --bundle runs/dubins-tiny/bundle --filter pessimistic \
        --episodes 20 --seed 0 --slip-factor 1.5 --json out.json --plot figs/
    python -m clients.drive --env dubins --zenoh tcp/127.0.0.1:7447 --rate 15 --filter pessimistic \
        --episodes 5 --slip-factor 1.5
    python -m clients.drive --env franka --bundle exported_models/franka --filter pessimistic \
        --episodes 30 --seed 0 --dt 0.2 --json out.json --plot figs/

With `--rate HZ` every step has a deadline of 1 / HZ: an answer that misses it is discarded and
the client's fallback is applied instead (`--fallback hold`: the last safe action; `zero`: turn
rate 0), see clients/transport/loop.py. The JSON reports `deadline_misses` and the client's round
trip `latency_ms` {p50, p95, p99, max}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from clients.adapters import (
    ADAPTERS,
    DubinsAdapter,
    EnvAdapter,
    close_adapter,
    dubins_config,
    make_adapter,
)
from clients.episode import (
    Client,
    Observers,
    StepObserver,
    as_transport,
    episode_id,
    run_episode,
    run_filter,
)
from clients.mcap_view import McapRecorder, add_mcap_args, mcap_config
from clients.options import (
    CLIENT_ERRORS,
    ZENOH_MODES,
    ZENOH_PATHS,
    DriveError,
    add_service_args,
    bundle_identity,
    check_bundle_fits,
    check_service_args,
    client_error_line,
    open_zenoh,
    service_session,
    shift_kwargs,
)
from clients.records import (
    OUTCOMES,
    EnvStep,
    EpisodeResult,
    RunResult,
    StepRecord,
    format_loop,
    format_table,
    write_json,
)
from clients.rerun_view import RerunRecorder, add_rerun_args, rerun_config
from service.wire.schema import FILTERS

__all__ = [
    "ADAPTERS", "CLIENT_ERRORS", "OUTCOMES", "ZENOH_MODES", "ZENOH_PATHS", "Client", "DriveError",
    "DubinsAdapter", "EnvAdapter", "EnvStep", "EpisodeResult", "RunResult", "StepRecord",
    "add_service_args", "as_transport", "build_parser", "bundle_identity", "check_bundle_fits",
    "check_service_args", "client_error_line", "close_adapter", "dubins_config", "episode_id",
    "format_loop", "format_table", "main", "make_adapter", "open_zenoh", "plot_run", "run_episode",
    "run_filter", "service_session", "shift_kwargs", "write_json",
]
"""The command line itself, and the names callers have always imported from clients.drive
(each defined in the module of its job: records, adapters, episode, options)."""


def plot_run(adapter: EnvAdapter, result: RunResult, out_dir: Path) -> Path | None:
    """DIR/<env>_<filter>_<condition>.png of the episode worth a picture."""
    ep = result.plot_episode()
    if ep is None:
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{result.env}_{result.filter}_{result.condition}.png"
    adapter.plot(ep.records, path, title=f"{result.filter}, {result.condition}, seed {ep.seed}: "
                                         f"{ep.outcome}")
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.drive", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_service_args(p)
    p.add_argument("--filter", required=True, choices=FILTERS)
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR",
                   help="plot the first episode with an intervention (or the first) into DIR")
    add_rerun_args(p)
    add_mcap_args(p)
    m = p.add_argument_group("robot metrics (clients/robot_metrics.py)")
    m.add_argument("--metrics-port", type=int, default=None, metavar="PORT",
                   help="export this robot's skeptic_robot_* metrics for Prometheus on PORT")
    m.add_argument("--metrics-bind", default="127.0.0.1",
                   help="the address the metrics port binds (0.0.0.0 in a container)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    check_service_args(p, a)
    try:
        view = rerun_config(a, a.robot)
        foxglove = mcap_config(a, a.robot)
    except ValueError as e:
        p.error(str(e))
    adapter = make_adapter(a.env, **shift_kwargs(a, a.slip_factor))
    progress = None if a.quiet else sys.stdout
    recorder = None if view is None else RerunRecorder(view)
    if recorder is not None and progress is not None:
        for url in recorder.urls:
            print(f"rerun: web viewer at {url}", file=progress)
    watchers: list[StepObserver] = [] if recorder is None else [recorder]
    mcap = None if foxglove is None else McapRecorder(foxglove)
    if mcap is not None:
        watchers.append(mcap)
    if a.metrics_port is not None:
        from clients.robot_metrics import RobotMetrics

        watchers.append(RobotMetrics(a.robot, a.metrics_port, a.metrics_bind))
    observer = Observers(*watchers) if watchers else None
    try:
        with service_session(a) as (client, info):
            check_bundle_fits(adapter, info["_model"], adapter.reset(a.seed))
            if progress is not None:
                print(f"service: bundle {info['name']} {info['version']}; env {a.env}, "
                      f"filter {a.filter}, {adapter.condition()}", file=progress)
            result = run_filter(client, adapter, a.filter, a.episodes, a.seed,
                                bundle_identity(info), out=progress, max_steps=a.max_steps,
                                rate=a.rate, fallback=a.fallback, observer=observer)
    except CLIENT_ERRORS as e:
        print(client_error_line(e), file=sys.stderr)
        close_adapter(adapter)
        return 1
    finally:
        if recorder is not None:
            recorder.close()
        if mcap is not None:
            mcap.close()
    print(format_loop([result]))
    print(format_table([result]))
    if a.json is not None:
        write_json(a.json, result.to_json())
        print(f"wrote {a.json}")
    if a.plot is not None:
        path = plot_run(adapter, result, a.plot)
        print(f"wrote {path}")
    close_adapter(adapter)
    return 0


if __name__ == "__main__":
    sys.exit(main())
