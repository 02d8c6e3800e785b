"""`python -m service --bundle PATH`: serve a bundle over HTTP and/or zenoh, one process.

HTTP (uvicorn) and zenoh share one Runtime, so an episode can step over either. zenoh starts
with `--zenoh-listen tcp/HOST:PORT` (peer: others connect to us) and/or `--zenoh-connect
tcp/HOST:PORT` (a router or another peer); `--zenoh-mode client` when only connecting to a
router. Multicast scouting stays off unless `--zenoh-multicast`. `--no-http` serves zenoh only.

`--fleet NAME` joins a fleet of workers (docs/deploy.md): any number of such processes, on any
machines, reaching one zenoh router network, share the robots by shard; robots need no
configuration beyond the fleet's name.

    python -m service --bundle B --zenoh-connect tcp/ROUTER:7447 --zenoh-mode client --fleet F
    python -m service --config skeptic.toml --print-config

Every setting is a field of service/fronts/settings.py; the flags below are generated from it.
"""

from __future__ import annotations

import logging
import signal
import socket
import sys
import threading
from collections.abc import Mapping, Sequence
from types import FrameType
from typing import TYPE_CHECKING

from service.bundle.manifest import BundleError
from service.fronts.app import create_app
from service.fronts.runtime import Runtime
from service.fronts.settings import ServiceSettings
from service.fronts.settings_sources import SettingsError, build_parser, dumps, resolve
from service.ops.collector import settle
from service.ops.watchdog import Watchdog, engine_probe

if TYPE_CHECKING:
    from service.fronts.zenoh_endpoint import ZenohEndpoint


def read_settings(argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None
                  ) -> tuple[ServiceSettings, bool]:
    """The settings (command line over environment over `--config` file over defaults), and
    whether only `--print-config` was asked; a refused setting exits with status 2."""
    p = build_parser(__doc__)
    try:
        settings, args = resolve(p, argv, environ)
    except SettingsError as e:
        p.error(str(e))
    return settings, bool(getattr(args, "print_config", False))


def parse_args(argv: Sequence[str] | None = None,
               environ: Mapping[str, str] | None = None) -> ServiceSettings:
    return read_settings(argv, environ)[0]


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
    config, printing = read_settings(argv)
    if printing:
        print(dumps(config), end="")
        return 0
    logging.basicConfig(level=config.process.log_level.upper(),
                        format="%(asctime)s %(name)s %(message)s")
    sys.setswitchinterval(SWITCH_INTERVAL)
    try:
        runtime = Runtime(config)
    except (BundleError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    runtime.warm_up()
    endpoint = None
    if config.zenoh.on:
        from service.fronts.zenoh_endpoint import ZenohEndpoint

        try:
            endpoint = ZenohEndpoint(runtime, config.zenoh).start()
        except Exception as e:  # zenoh.ZError (port taken, router unreachable), ValueError
            print(f"error: zenoh: {e}", file=sys.stderr)
            return 2
        print(f"skeptic: {endpoint.describe()}", flush=True)
        if endpoint.fleet is not None:
            _export_shard_owners(runtime, endpoint)
    runtime.engine.worker = (endpoint.worker_id if endpoint is not None and endpoint.worker_id
                             else config.zenoh.fleet_worker
                             or f"{socket.gethostname()}:{config.http.port}")
    watchdog = Watchdog({"the inference worker": engine_probe(runtime.engine)},
                        config.watchdog,
                        on_stall=endpoint.withdraw if endpoint is not None else None,
                        on_recover=endpoint.rejoin if endpoint is not None else None)
    if endpoint is not None:
        watchdog.add("the zenoh worker", endpoint.inbox_probe)
    # uvicorn restores the handlers it found and re-raises the signal after its shutdown, so
    # SIGTERM reaches this handler either way and the finally below closes zenoh
    signal.signal(signal.SIGTERM, _on_signal)
    app = create_app(runtime, watchdog=watchdog) if config.http.enabled else None
    # what start-up built (the app included) is frozen before the first request
    settle(runtime.metrics.gc_pause, freeze=config.process.gc_freeze,
           young_threshold=config.process.gc_young_threshold)
    watchdog.start()  # after start-up's own long pauses (the collector's settle above)
    try:
        if app is not None:
            from service.fronts.http_server import serve

            print(f"skeptic: serving bundle {runtime.bundle.name} {runtime.bundle.version} on "
                  f"http://{config.http.host}:{config.http.port} "
                  f"(filter {runtime.store.config.default_filter})", flush=True)
            route = app.step_route
            serve(app, config.http, config.connections,
                  fast=route.fast_route() if config.http.fast_path and route is not None
                  else None)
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
