"""`python -m service --bundle PATH`: serve a bundle over HTTP and/or zenoh, one process.

HTTP (uvicorn) and zenoh share one Runtime, so an episode can step over either. zenoh starts
with `--zenoh-listen tcp/HOST:PORT` (peer: others connect to us) and/or `--zenoh-connect
tcp/HOST:PORT` (a router or another peer); `--zenoh-mode client` when only connecting to a
router. Multicast scouting stays off unless `--zenoh-multicast`. `--no-http` serves zenoh only.

`--fleet NAME` joins a fleet of workers (docs/deploy.md): any number of such processes, on any
machines, reaching one zenoh router network, share the robots by shard; robots need no
configuration beyond the fleet's name.

    python -m service --bundle B --zenoh-connect tcp/ROUTER:7447 --zenoh-mode client --fleet F
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import socket
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from service.bundle.manifest import BundleError
from service.core.settings import MAX_ERROR_STEPS
from service.fronts.app import create_app
from service.fronts.runtime import DEFAULT_ACI_WINDOW, Runtime, ServiceConfig
from service.ops.collector import settle
from service.ops.watchdog import Watchdog, WatchdogSettings, engine_probe
from service.wire.names import ANY_ROBOT, ROBOT_PATTERN
from service.wire.schema import FILTERS, MAX_OBS_AGE

if TYPE_CHECKING:
    from service.fronts.zenoh_endpoint import ZenohEndpoint

_ENDPOINT = re.compile(r"^(?P<proto>[a-z][a-z0-9+-]*)/(?P<addr>\S+)$")


def zenoh_endpoint(value: str) -> str:
    """argparse type: a zenoh locator such as tcp/127.0.0.1:7447 (tcp and udp need a port)."""
    m = _ENDPOINT.match(value)
    if m is None:
        raise argparse.ArgumentTypeError(f"{value!r} is not a zenoh endpoint like tcp/HOST:PORT")
    if m["proto"] in ("tcp", "udp"):
        host, _, port = m["addr"].split("#")[0].rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) < 65536:
            raise argparse.ArgumentTypeError(f"{value!r} needs HOST:PORT, e.g. tcp/0.0.0.0:7447")
    return value


def build_parser() -> argparse.ArgumentParser:
    d = ServiceConfig()
    p = argparse.ArgumentParser(prog="python -m service", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, required=True, help="bundle folder (with manifest.json)")
    p.add_argument("--trusted-key", type=Path, default=None, metavar="PEM",
                   help="refuse a bundle whose manifest.sig does not verify against this "
                        "ed25519 public key (committed bundles: "
                        "keys/skeptic-bundles.pub)")
    p.add_argument("--allow-weak-bundle", action="store_true",
                   help="serve a bundle whose held-out quality verdict is weak (refused "
                        "otherwise); answers, GET /model and /metrics then say it is weak")
    p.add_argument("--host", default=d.host, help="bind address (default: loopback only)")
    p.add_argument("--port", type=int, default=d.port)
    p.add_argument("--log-dir", type=Path, default=None, help="audit logs, one JSONL per episode")
    p.add_argument("--filter", choices=FILTERS, default=None,
                   help="default filter for new episodes (default: the bundle's)")
    p.add_argument("--token-file", type=Path, default=None,
                   help="require 'Authorization: Bearer <token>' on all but /health/* "
                        "(over zenoh: the token as the request's attachment)")
    p.add_argument("--ttl", type=float, default=d.ttl_seconds, help="idle seconds before eviction")
    p.add_argument("--max-episodes", type=int, default=d.max_episodes)
    p.add_argument("--max-episodes-per-client", type=int, default=None,
                   help="live episodes one token's client may hold (token file lines 'NAME "
                        "TOKEN'; default: all with one client, three quarters with several)")
    p.add_argument("--delta", type=float, default=None, help="override the bundle's threshold")
    p.add_argument("--pgd-steps", type=int, default=None)
    p.add_argument("--pgd-restarts", type=int, default=None)
    p.add_argument("--warm-start", action=argparse.BooleanOptionalAction, default=None,
                   help="start one PGD restart at the previous step's worst-case offset "
                        "(default: the bundle's)")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the PGD random starts")
    p.add_argument("--start-radius", type=float, default=None, metavar="R",
                   help="radius while ACI has no finite quantile yet (an episode's first "
                        "steps; default: the bundle's q_max, as docs/design.md says)")
    p.add_argument("--threads", type=int, default=d.intra_op_threads,
                   help="onnxruntime intra-op threads per network")
    p.add_argument("--encoder-threads", type=int, default=d.encoder_threads,
                   help="intra-op threads of the encoder, most of a batched step "
                        "(default: %(default)s)")
    p.add_argument("--fast-path", action=argparse.BooleanOptionalAction, default=d.fast_path,
                   help="answer small POST /step requests from the HTTP parser's callbacks, "
                        "without ASGI (default: on)")
    p.add_argument("--answers-per-turn", type=int, default=d.answers_per_turn, metavar="N",
                   help="fast-path answers the event loop writes before it reads its sockets "
                        "again: a batch's answers do not hold up the steps arriving meanwhile "
                        "(default: %(default)s)")
    p.add_argument("--parse-ms-per-turn", type=float, default=d.parse_ms_per_turn,
                   metavar="MS",
                   help="milliseconds a turn the event loop spends parsing and submitting steps "
                        "before it reads its sockets again (at least one step): refusals and "
                        "the next reads do not wait behind a burst of parses "
                        "(default: %(default)s)")
    p.add_argument("--gc-freeze", action=argparse.BooleanOptionalAction, default=d.gc_freeze,
                   help="once started, freeze the objects start-up built out of the garbage "
                        "collector's full scans, which else pause every step (default: on)")
    p.add_argument("--gc-young-threshold", type=int, default=d.gc_young_threshold, metavar="N",
                   help="net new containers between the collector's young collections; 0 keeps "
                        "CPython's 700 (default: %(default)s)")
    p.add_argument("--linger-ms", type=float, default=d.linger_ms,
                   help="under load, how long a batch may wait for more steps to join it; never "
                        "past a step's deadline, only for robots that could send one (default: "
                        "%(default)s)")
    p.add_argument("--slack-ms", type=float, default=d.slack_ms,
                   help="of each step's deadline, what admission keeps free for what its "
                        "prediction of the wait misses (default: %(default)s)")
    p.add_argument("--cost-quantile", type=float, default=d.cost_quantile, metavar="Q",
                   help="admission predicts each batch's time at this quantile of the recent "
                        "batches' measured / predicted times; 0: at their mean "
                        "(default: %(default)s)")
    p.add_argument("--late-target", type=float, default=d.late_target, metavar="P",
                   help="admission takes a margin off every step's budget, learnt so that this "
                        "share of the steps it admits is answered late; 0: no margin "
                        "(default: %(default)s)")
    p.add_argument("--late-cap-ms", type=float, default=d.late_cap_ms,
                   help="that margin at most (default: %(default)s)")
    p.add_argument("--late-quiet-s", type=float, default=d.late_quiet_s, metavar="S",
                   help="after S seconds with no late answer the margin also halves every S "
                        "seconds; 0: it falls only per answer in time (default: %(default)s)")
    p.add_argument("--aci-window", type=int, default=d.aci_window,
                   help="scores ACI keeps per episode at most, whatever the bundle says "
                        f"(default: {DEFAULT_ACI_WINDOW}; bounds memory and step time)")
    p.add_argument("--max-obs-age", type=int, default=d.max_obs_age, metavar="STEPS",
                   help="the oldest observation a step may declare with obs_age (the belief is "
                        "rolled forward through the actions since; default and most: "
                        f"{MAX_OBS_AGE})")
    p.add_argument("--error-steps", type=int, default=d.error_steps, metavar="K",
                   help="prediction error fed to ACI: 1 is the one-step e_t (default); K >= 2 "
                        "the K-step error, which sees an undeclared delay (needs the bundle's "
                        "filter.k_step_q_max[K], from python -m training.calibrate_score)")
    p.add_argument("--max-batch", type=int, default=d.max_batch,
                   help="steps of different episodes answered in one batch at most")
    p.add_argument("--deadline-ms", type=float, default=d.deadline_ms,
                   help="a step's deadline when its request sets no deadline_ms; steps that "
                        "would miss it are refused at once with 503 overloaded "
                        "(default: the 15 Hz period)")
    p.add_argument("--max-body-bytes", type=int, default=None,
                   help="largest step body (default: what the bundle's largest request needs)")
    p.add_argument("--header-timeout", type=float, default=d.header_timeout,
                   help="seconds a connection may take to send a request's headers")
    p.add_argument("--body-timeout", type=float, default=d.body_timeout,
                   help="seconds a step's body may take to arrive")
    p.add_argument("--keep-alive", type=float, default=d.keep_alive,
                   help="seconds an idle keep-alive connection stays open (whole seconds, "
                        "at least 1)")
    p.add_argument("--max-connections", type=int, default=None,
                   help="HTTP connections at most (default: max-episodes + 64, lowered to "
                        "what RLIMIT_NOFILE allows)")
    p.add_argument("--fsync", action="store_true", help="fsync the audit log after every batch")
    p.add_argument("--audit-segment-mb", type=float, default=d.audit_segment_bytes / 2**20,
                   help="the audit log starts a new segment past this size")
    p.add_argument("--log-level", default="info")
    z = p.add_argument_group("zenoh (off unless an endpoint or --zenoh-multicast is given)")
    z.add_argument("--zenoh-listen", action="append", type=zenoh_endpoint, default=[],
                   metavar="tcp/HOST:PORT", help="listen here for peers and clients (repeatable)")
    z.add_argument("--zenoh-connect", action="append", type=zenoh_endpoint, default=[],
                   metavar="tcp/HOST:PORT", help="connect to a router or peer (repeatable)")
    z.add_argument("--zenoh-mode", choices=("peer", "client"), default=d.zenoh_mode,
                   help="peer (default), or client when only connecting to a router")
    z.add_argument("--zenoh-multicast", action="store_true",
                   help="enable multicast scouting (off by default: containers drop multicast)")
    z.add_argument("--robot", default=d.robot,
                   help="key space skeptic/<robot>/... (default: %(default)s); '*' serves every "
                        "robot's key space, each robot its own episodes")
    z.add_argument("--fleet", default=None, metavar="NAME",
                   help="join fleet NAME: serve the shards of skeptic/fleet/NAME/shard/<k>/... "
                        "this worker owns among the live workers (instead of --robot)")
    z.add_argument("--zenoh-lease-ms", type=int, default=d.zenoh_lease_ms, metavar="MS",
                   help="zenoh lease: the router drops a session silent this long (a dead "
                        "host, dropped packets, a stopped process) and its fleet tokens, so "
                        "its shards move (default: %(default)s; zenoh's own is 10000)")
    z.add_argument("--fleet-settle", type=float, default=d.fleet_settle, metavar="S",
                   help="seconds a fresh shard claim must stand unchallenged before it is "
                        "served; above how long liveliness news takes to reach every worker "
                        "(default: %(default)s)")
    p.add_argument("--stall-timeout", type=float, default=d.stall_timeout, metavar="S",
                   help="a watchdog thread withdraws this worker (zenoh tokens and shards; "
                        "/health/ready answers 503) when its inference or zenoh loop made no "
                        "progress this long with work waiting, or the process was stopped "
                        "(default: %(default)s)")
    p.add_argument("--rejoin-after", type=float, default=d.rejoin_after, metavar="S",
                   help="seconds of progress after such a stall before the worker serves "
                        "again (default: %(default)s)")
    z.add_argument("--fleet-worker", default=None, metavar="NAME",
                   help="this worker's name in the fleet, unique in it (default: its zenoh "
                        "session id; a pod or host name reads better in logs)")
    p.add_argument("--no-http", dest="http", action="store_false",
                   help="serve zenoh only (no uvicorn; --host and --port are ignored)")
    return p


def parse_args(argv: list[str] | None = None) -> ServiceConfig:
    p = build_parser()
    a = p.parse_args(argv)
    if a.gc_young_threshold < 0:
        p.error(f"--gc-young-threshold must be >= 0 (got {a.gc_young_threshold})")
    if not 0 < a.port < 65536:
        p.error(f"--port {a.port} is not a TCP port")
    if a.max_episodes < 1:
        p.error("--max-episodes must be >= 1")
    if a.ttl <= 0:
        p.error("--ttl must be > 0")
    if a.start_radius is not None and not (math.isfinite(a.start_radius)
                                           and a.start_radius >= 0):
        p.error(f"--start-radius must be a finite number >= 0 (got {a.start_radius})")
    if a.token_file is not None and not a.token_file.is_file():
        p.error(f"--token-file {a.token_file} does not exist")
    if a.robot != ANY_ROBOT and not re.fullmatch(ROBOT_PATTERN, a.robot):
        p.error(f"--robot {a.robot!r} is not 1 to 64 of [A-Za-z0-9_.-] (or '*')")
    for name in ("encoder_threads", "aci_window", "max_batch", "threads"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if not 1 <= a.error_steps <= MAX_ERROR_STEPS:
        p.error(f"--error-steps must be in [1, {MAX_ERROR_STEPS}] (got {a.error_steps})")
    if not 0 <= a.max_obs_age <= MAX_OBS_AGE:
        p.error(f"--max-obs-age must be in [0, {MAX_OBS_AGE}] (got {a.max_obs_age})")
    if not a.linger_ms >= 0:
        p.error(f"--linger-ms must be >= 0 (got {a.linger_ms})")
    if not 0 <= a.cost_quantile < 1:
        p.error(f"--cost-quantile must be in [0, 1) (got {a.cost_quantile})")
    if not 0 <= a.late_target < 1:
        p.error(f"--late-target must be in [0, 1) (got {a.late_target})")
    if not a.late_cap_ms >= 0:
        p.error(f"--late-cap-ms must be >= 0 (got {a.late_cap_ms})")
    if not a.late_quiet_s >= 0:
        p.error(f"--late-quiet-s must be >= 0 (got {a.late_quiet_s})")
    if not a.slack_ms >= 0:
        p.error(f"--slack-ms must be >= 0 (got {a.slack_ms})")
    if a.answers_per_turn < 1:
        p.error(f"--answers-per-turn must be >= 1 (got {a.answers_per_turn})")
    if not a.parse_ms_per_turn > 0:
        p.error(f"--parse-ms-per-turn must be > 0 (got {a.parse_ms_per_turn})")
    for name in ("deadline_ms", "header_timeout", "body_timeout", "keep_alive",
                 "audit_segment_mb"):
        if not getattr(a, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    zenoh_on = bool(a.zenoh_listen or a.zenoh_connect or a.zenoh_multicast)
    if a.fleet is not None:
        if not re.fullmatch(ROBOT_PATTERN, a.fleet):
            p.error(f"--fleet {a.fleet!r} is not 1 to 64 of [A-Za-z0-9_.-]")
        if not zenoh_on:
            p.error("--fleet needs a zenoh endpoint (--zenoh-connect to the fleet's router)")
        if a.robot != ServiceConfig().robot:
            p.error("--fleet and --robot exclude each other: a fleet worker serves shards")
    if a.fleet_worker is not None and not re.fullmatch(ROBOT_PATTERN, a.fleet_worker):
        p.error(f"--fleet-worker {a.fleet_worker!r} is not 1 to 64 of [A-Za-z0-9_.-]")
    if not 10 <= a.zenoh_lease_ms <= 3_600_000:
        p.error(f"--zenoh-lease-ms must be in [10, 3600000] (got {a.zenoh_lease_ms})")
    for name in ("fleet_settle", "stall_timeout", "rejoin_after"):
        if not getattr(a, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    if not a.http and not zenoh_on:
        p.error("--no-http needs a zenoh endpoint (--zenoh-listen or --zenoh-connect)")
    if a.zenoh_mode == "client" and (a.zenoh_listen or not a.zenoh_connect):
        p.error("--zenoh-mode client connects to a router: give --zenoh-connect, "
                "not --zenoh-listen")
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    return ServiceConfig(
        bundle=a.bundle, trusted_key=a.trusted_key, allow_weak_bundle=a.allow_weak_bundle,
        host=a.host, port=a.port, log_dir=a.log_dir,
        filter=a.filter,
        token_file=a.token_file, ttl_seconds=a.ttl, max_episodes=a.max_episodes,
        max_episodes_per_client=a.max_episodes_per_client, delta=a.delta,
        pgd_steps=a.pgd_steps, pgd_restarts=a.pgd_restarts, warm_start=a.warm_start,
        seed=a.seed, start_radius=a.start_radius, intra_op_threads=a.threads, fsync=a.fsync,
        encoder_threads=a.encoder_threads, fast_path=a.fast_path,
        answers_per_turn=a.answers_per_turn, parse_ms_per_turn=a.parse_ms_per_turn,
        gc_freeze=a.gc_freeze,
        gc_young_threshold=a.gc_young_threshold,
        linger_ms=a.linger_ms, slack_ms=a.slack_ms, cost_quantile=a.cost_quantile,
        late_target=a.late_target, late_cap_ms=a.late_cap_ms, late_quiet_s=a.late_quiet_s,
        aci_window=a.aci_window, max_batch=a.max_batch,
        max_obs_age=a.max_obs_age, error_steps=a.error_steps,
        deadline_ms=a.deadline_ms, max_body_bytes=a.max_body_bytes,
        header_timeout=a.header_timeout, body_timeout=a.body_timeout, keep_alive=a.keep_alive,
        audit_segment_bytes=int(a.audit_segment_mb * 2**20),
        max_connections=a.max_connections or a.max_episodes + 64, http=a.http,
        zenoh_listen=tuple(a.zenoh_listen), zenoh_connect=tuple(a.zenoh_connect),
        zenoh_mode=a.zenoh_mode, zenoh_multicast=a.zenoh_multicast, robot=a.robot,
        fleet=a.fleet, fleet_worker=a.fleet_worker, zenoh_lease_ms=a.zenoh_lease_ms,
        fleet_settle=a.fleet_settle, stall_timeout=a.stall_timeout, rejoin_after=a.rejoin_after,
    )


class _TerminatedError(Exception):
    """Raised by the SIGTERM handler so that the zenoh session is closed on the way out."""


def _on_signal(signum: int, frame: FrameType | None) -> None:
    raise _TerminatedError(signum)


SWITCH_INTERVAL = 0.0005
"""Seconds a thread may hold the GIL while another waits (CPython's default is 5 ms). The step
engine's worker gives the GIL up for every onnxruntime call and needs it back after; with the
default, an event loop busy parsing requests could hold each of those returns up for 5 ms."""


def _export_shard_owners(runtime: Runtime, endpoint: ZenohEndpoint) -> None:
    """skeptic_fleet_shard_owned{shard}: the shards this worker serves at each scrape, none
    while the watchdog has it withdrawn (its controller still lists them until it recovers)."""
    fleet = endpoint.fleet
    assert fleet is not None
    runtime.metrics.watch_shards(lambda: () if endpoint.fenced else frozenset(fleet.serving),
                                 fleet.settings.shards)


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL)
    try:
        runtime = Runtime(config)
    except (BundleError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    runtime.warm_up()
    endpoint = None
    if config.zenoh:
        from service.fronts.zenoh_endpoint import ZenohEndpoint
        from service.fronts.zenoh_session import ZenohSettings

        settings = ZenohSettings(listen=config.zenoh_listen, connect=config.zenoh_connect,
                                 robot=config.robot, mode=config.zenoh_mode,
                                 multicast=config.zenoh_multicast, fleet=config.fleet,
                                 fleet_worker=config.fleet_worker,
                                 fleet_settle=config.fleet_settle,
                                 lease_ms=config.zenoh_lease_ms)
        try:
            endpoint = ZenohEndpoint(runtime, settings).start()
        except Exception as e:  # zenoh.ZError (port taken, router unreachable), ValueError
            print(f"error: zenoh: {e}", file=sys.stderr)
            return 2
        print(f"skeptic: {endpoint.describe()}", flush=True)
        if endpoint.fleet is not None:
            _export_shard_owners(runtime, endpoint)
    runtime.engine.worker = (endpoint.worker_id if endpoint is not None and endpoint.worker_id
                             else config.fleet_worker or f"{socket.gethostname()}:{config.port}")
    watchdog = Watchdog({"the inference worker": engine_probe(runtime.engine)},
                        WatchdogSettings(stall=config.stall_timeout,
                                         rejoin_after=config.rejoin_after),
                        on_stall=endpoint.withdraw if endpoint is not None else None,
                        on_recover=endpoint.rejoin if endpoint is not None else None)
    if endpoint is not None:
        watchdog.add("the zenoh worker", endpoint.inbox_probe)
    # uvicorn restores the handlers it found and re-raises the signal after its shutdown, so
    # SIGTERM reaches this handler either way and the finally below closes zenoh
    signal.signal(signal.SIGTERM, _on_signal)
    app = create_app(runtime, watchdog=watchdog) if config.http else None
    # what start-up built (the app included) is frozen before the first request
    settle(runtime.metrics.gc_pause, freeze=config.gc_freeze,
           young_threshold=config.gc_young_threshold)
    watchdog.start()  # after start-up's own long pauses (the collector's settle above)
    try:
        if app is not None:
            from service.fronts.http_server import HttpSettings, serve

            print(f"skeptic: serving bundle {runtime.bundle.name} {runtime.bundle.version} on "
                  f"http://{config.host}:{config.port} "
                  f"(filter {runtime.store.config.default_filter})", flush=True)
            route = app.step_route
            serve(app, HttpSettings(
                host=config.host, port=config.port, header_timeout=config.header_timeout,
                body_timeout=config.body_timeout, keep_alive=config.keep_alive,
                max_connections=config.max_connections,
                answers_per_turn=config.answers_per_turn,
                parse_ms_per_turn=config.parse_ms_per_turn),
                fast=route.fast_route() if config.fast_path and route is not None else None)
        else:
            print(f"skeptic: serving bundle {runtime.bundle.name} {runtime.bundle.version} over "
                  f"zenoh only (filter {runtime.store.config.default_filter})", flush=True)
            forever = threading.Event()
            while not forever.wait(1.0):
                pass
    except (_TerminatedError, KeyboardInterrupt):
        pass
    finally:
        watchdog.stop()
        if endpoint is not None:
            endpoint.stop()
        runtime.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
