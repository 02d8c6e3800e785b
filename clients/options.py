"""The command line every driver shares (drive, study, replay, imagine, the figures): the
service to reach, the control loop, the env's shift, and the connection those options describe.
"""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from clients.adapters import ADAPTERS, EnvAdapter
from clients.http import HttpClient, ServiceError
from clients.launch import ServiceProcess
from clients.records import EnvStep
from clients.transport import FALLBACKS, HttpTransport, Transport, TransportError
from service.wire.names import ROBOT_PATTERN

ZENOH_MODES: tuple[str, ...] = ("peer", "client")
ZENOH_PATHS: tuple[str, ...] = ("pubsub", "query")


class DriveError(RuntimeError):
    """A failure the command line reports as one clear line (exit 1), not a traceback."""


CLIENT_ERRORS = (DriveError, ServiceError, httpx.HTTPError, TransportError)


def client_error_line(e: BaseException) -> str:
    """The one line the command lines print for a failure of the service or its transport."""
    if isinstance(e, ServiceError):
        return f"error: the service refused a request: {e}"
    if isinstance(e, DriveError):
        return f"error: {e}"
    return f"error: lost the service: {type(e).__name__}: {e}"


def add_service_args(p: argparse.ArgumentParser) -> None:
    """--env, --url | --bundle and the shift: what drive and study both take."""
    p.add_argument("--env", required=True, choices=sorted(ADAPTERS),
                   help="simulated environment")
    src = p.add_argument_group("service (exactly one)")
    src.add_argument("--url", default=None, help="a running service, e.g. http://127.0.0.1:8000")
    src.add_argument("--bundle", type=Path, default=None,
                     help="start the service on this bundle folder (and stop it afterwards)")
    src.add_argument("--service-arg", action="append", default=[], metavar="ARG",
                     help="with --bundle: one more argument for python -m service, repeatable "
                          "(e.g. --service-arg=--error-steps=4)")
    src.add_argument("--zenoh", default=None, metavar="ENDPOINT",
                     help="a service's zenoh endpoint (or a router's), e.g. tcp/127.0.0.1:7447")
    z = p.add_argument_group("zenoh (with --zenoh)")
    z.add_argument("--robot", default="robot", help="key space skeptic/<robot>/...")
    z.add_argument("--fleet", default=None, metavar="NAME",
                   help="the robot is one of fleet NAME's (python -m service --fleet NAME): "
                        "its keys are skeptic/fleet/NAME/shard/<k>/<robot>/..., served by "
                        "whichever worker owns its shard")
    z.add_argument("--zenoh-mode", choices=ZENOH_MODES, default="peer",
                   help="peer (default), or client when going through a router")
    z.add_argument("--zenoh-path", choices=ZENOH_PATHS, default="pubsub",
                   help="pubsub: request -> action messages (default); query: get on .../step")
    z.add_argument("--connect-timeout", type=float, default=15.0, metavar="SECONDS",
                   help="wait this long for the service to answer ready (default %(default)s)")
    lp = p.add_argument_group("control loop")
    lp.add_argument("--rate", type=float, default=None, metavar="HZ",
                    help="keep this control rate; an answer later than 1/HZ is replaced by the "
                         "fallback (default: no rate, wait for every answer)")
    lp.add_argument("--fallback", choices=FALLBACKS, default="hold",
                    help="on a missed deadline: hold the last safe action (default) or zero")
    p.add_argument("--token-file", type=Path, default=None,
                   help="bearer token for a service started with --token-file")
    p.add_argument("--request-timeout", type=float, default=30.0, metavar="SECONDS",
                   help="give up on an answer after this long (default %(default)s; longer on a "
                        "machine whose jobs get paused)")
    p.add_argument("--log-dir", type=Path, default=None,
                   help="with --bundle: the service's audit log folder (default: none)")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--seed", type=int, default=0, help="episode i starts from seed S + i")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode length limit (default: the env's, 100 for dubins)")
    z = p.add_argument_group("slippery zone (dubins; absent unless --slip-factor is given)")
    z.add_argument("--slip-factor", type=float, default=None,
                   help="speed multiplier in the zone (study: default 1.5)")
    z.add_argument("--slip-center", "--slip-centre", dest="slip_centre", type=float, nargs=2,
                   default=None, metavar=("X", "Y"))
    z.add_argument("--slip-radius", type=float, default=None)
    f = p.add_argument_group("franka shifts")
    f.add_argument("--dt", type=float, default=None, metavar="SECONDS",
                   help="simulator control period (the model assumes 0.1; the paper's shifts: "
                        "0.05 and 0.2)")
    f.add_argument("--staleness", type=int, default=None, metavar="L",
                   help="send the service o_{t-L} instead of o_t (the paper: 2, 4; 10 replays)")
    f.add_argument("--declare-delay", action="store_true",
                   help="with --staleness: each request says how old its observation is "
                        "(obs_age), and the service rolls its belief forward through the "
                        "actions since")
    f.add_argument("--detour-lift", type=float, default=None, metavar="METRES",
                   help="after a safety override while carrying, the nominal policy carries the "
                        "globe this much higher (default 0: it re-plans the same path)")
    f.add_argument("--detour-mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="after a safety override while carrying, before the via point, the "
                        "nominal policy mirrors its via point across the straight path "
                        "(default: on; --no-detour-mirror re-plans the same path)")
    p.add_argument("--quiet", action="store_true", help="no per-episode progress lines")


def score_tag(model: dict[str, Any]) -> str:
    """"" for the design's ACI (the one-step error, the start at q_max); "+kK" when the service
    feeds ACI the K-step error (`python -m service --error-steps K`) and "+startR" when an
    operator bounds the start radius (`--start-radius R`): appended to a run's condition, so
    that tables keep the settings apart."""
    eff = model.get("effective") or {}
    k = int(eff.get("error_steps") or 1)
    start = eff.get("start_radius")
    # the service's own start: q_max's ball (k = 1), the one-step q_max for a K-step score
    default = None if k == 1 else (model.get("filter_defaults") or {}).get("q_max")
    same = start is None if default is None else (start is not None
                                                  and math.isclose(start, default))
    return ("" if k == 1 else f"+k{k}") + ("" if same else f"+start{start:g}")


def check_service_args(p: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    """Refuse bad arguments before anything starts (argparse error, exit 2)."""
    if sum(x is not None for x in (a.url, a.bundle, a.zenoh)) != 1:
        p.error("give exactly one of --url (a running service), --bundle (start one) and "
                "--zenoh (a service's zenoh endpoint)")
    if a.url is not None and not a.url.startswith(("http://", "https://")):
        p.error(f"--url {a.url!r} is not an http:// or https:// URL")
    if a.zenoh is not None and not re.fullmatch(r"[a-z][a-z0-9+-]*/\S+", a.zenoh):
        p.error(f"--zenoh {a.zenoh!r} is not a zenoh endpoint like tcp/HOST:PORT")
    if not re.fullmatch(ROBOT_PATTERN, a.robot):
        p.error(f"--robot {a.robot!r} is not 1 to 64 of [A-Za-z0-9_.-]")
    if a.fleet is not None and (a.zenoh is None or not re.fullmatch(ROBOT_PATTERN, a.fleet)):
        p.error("--fleet NAME (1 to 64 of [A-Za-z0-9_.-]) goes with --zenoh")
    if not (math.isfinite(a.connect_timeout) and a.connect_timeout > 0):
        p.error(f"--connect-timeout must be > 0 (got {a.connect_timeout})")
    if a.rate is not None and not (math.isfinite(a.rate) and a.rate > 0):
        p.error(f"--rate must be a finite number > 0 (got {a.rate})")
    if getattr(a, "service_arg", None) and a.bundle is None:
        p.error("--service-arg goes with --bundle (the service this command starts)")
    if a.bundle is not None and not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder (no manifest.json)")
    if a.token_file is not None and not a.token_file.is_file():
        p.error(f"--token-file {a.token_file} does not exist")
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1 (got {a.episodes})")
    if a.max_steps is not None and a.max_steps < 1:
        p.error(f"--max-steps must be >= 1 (got {a.max_steps})")
    for name in ("slip_factor", "slip_radius"):
        v = getattr(a, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            p.error(f"--{name.replace('_', '-')} must be a finite number > 0 (got {v})")
    if a.slip_centre is not None and not all(math.isfinite(v) for v in a.slip_centre):
        p.error("--slip-center must be finite")
    if a.slip_factor is None and (a.slip_centre is not None or a.slip_radius is not None):
        p.error("--slip-center / --slip-radius place a zone that only --slip-factor switches on")
    slip = any(v is not None for v in (a.slip_factor, a.slip_centre, a.slip_radius))
    if a.env != "dubins" and slip:
        p.error(f"the slippery zone is a dubins shift, not one of {a.env}")
    if a.env != "franka" and (a.detour_lift is not None or a.detour_mirror is not None):
        p.error(f"--detour-lift and --detour-mirror are franka options, not ones of {a.env}")
    if a.env not in ("franka", "stack_cube") and (a.dt is not None or a.staleness is not None):
        p.error(f"--dt and --staleness are franka options (and stack_cube's), not ones of "
                f"{a.env}")
    if a.detour_lift is not None and not (math.isfinite(a.detour_lift) and a.detour_lift >= 0):
        p.error(f"--detour-lift must be a finite number >= 0 (got {a.detour_lift})")
    if a.dt is not None:
        freq = 1.0 / a.dt if a.dt > 0 and math.isfinite(a.dt) else 0.0
        if not (freq >= 1 and abs(freq - round(freq)) < 1e-6 and 100 % round(freq) == 0):
            p.error(f"--dt {a.dt} must be a control period that divides 1/100 s evenly "
                    "(e.g. 0.05, 0.1, 0.2)")
    if a.staleness is not None and a.staleness < 0:
        p.error(f"--staleness must be >= 0 (got {a.staleness})")
    if a.declare_delay and a.env != "franka":
        p.error(f"--declare-delay is a franka option, not one of {a.env}")


def shift_kwargs(a: argparse.Namespace, slip_factor: float | None = None) -> dict[str, Any]:
    """The adapter keywords from the command line; for dubins with the given factor (None: no
    zone), for franka the control period and the staleness."""
    if a.env == "franka":
        return {"control_dt": 0.1 if a.dt is None else a.dt,
                "staleness": a.staleness or 0, "declare_delay": a.declare_delay,
                "max_steps": a.max_steps,
                "detour_lift": a.detour_lift, "detour_mirror": a.detour_mirror}
    if a.env == "stack_cube":
        return {"control_dt": 0.1 if a.dt is None else a.dt, "staleness": a.staleness or 0,
                "max_steps": a.max_steps}
    return {
        "slip_factor": slip_factor,
        "slip_centre": None if a.slip_centre is None else tuple(a.slip_centre),
        "slip_radius": a.slip_radius,
        "max_steps": a.max_steps,
    }


def open_zenoh(a: argparse.Namespace, token: str | None) -> Transport:
    """A ZenohTransport on --zenoh, once the service answers ready (one clear line if not)."""
    from clients.transport.zenoh import ZenohTransport

    try:
        return ZenohTransport(a.zenoh, robot=a.robot, mode=a.zenoh_mode, path=a.zenoh_path,
                              token=token, timeout=30.0, connect_timeout=a.connect_timeout,
                              fleet=a.fleet)
    except TransportError as e:
        raise DriveError(f"cannot reach the service over zenoh at {a.zenoh}: {e}") from e


@contextmanager
def service_session(a: argparse.Namespace) -> Iterator[tuple[Transport, dict[str, Any]]]:
    """A transport on --url or --zenoh, or on a service this process starts on --bundle and
    stops after.

    Yields the transport and the bundle's identity from GET /model. Connection problems become
    a DriveError with one clear line."""
    token = a.token_file.read_text().strip() if a.token_file else None
    svc: ServiceProcess | None = None
    transport: Transport | None = None
    try:
        if a.bundle is not None:
            extra = ["--token-file", str(a.token_file)] if a.token_file else []
            extra += list(getattr(a, "service_arg", []) or [])
            svc = ServiceProcess(a.bundle, log_dir=a.log_dir, extra_args=extra)
            try:
                svc.start()
            except (RuntimeError, TimeoutError) as e:
                raise DriveError(f"could not start the service on {a.bundle}: {e}") from e
        if a.zenoh is not None:
            where = f"zenoh {a.zenoh}"
            transport = open_zenoh(a, token)
        else:
            where = svc.url if svc is not None else a.url
            try:
                # without a control rate nothing waits on the answer's time: a step the
                # service refused as overloaded (no state changed) is sent again after its
                # Retry-After; with a rate the loop's fallback takes over instead
                http = HttpClient(where, token=token, timeout=getattr(a, "request_timeout", 30.0),
                                  packed_arrays=True,
                                  overload_retries=0 if getattr(a, "rate", None) else 5)
            except httpx.InvalidURL as e:
                raise DriveError(f"cannot reach the service at {where}: {e}") from e
            transport = HttpTransport(http, own=True)
        try:
            model = transport.model()
        except (TransportError, httpx.InvalidURL) as e:
            raise DriveError(f"cannot reach the service at {where}: {e}") from e
        except ServiceError as e:
            raise DriveError(f"the service at {where} refused GET /model: {e}") from e
        yield transport, {"name": model.get("name"), "version": model.get("version"),
                          "_model": model}
    finally:
        if transport is not None:
            transport.close()
        if svc is not None:
            svc.stop()


def check_bundle_fits(adapter: EnvAdapter, model: dict[str, Any], sample: EnvStep) -> None:
    """A bundle for another robot would fail on the first step with a 422; say so up front."""
    want = model.get("observation") or {}
    have = adapter.observation(sample.obs)
    if want and set(want) != set(have):
        raise DriveError(f"bundle {model.get('name')} observes {sorted(want)}, env "
                         f"{adapter.name} sends {sorted(have)}: wrong bundle for this env?")
    for k, spec in want.items():
        shape = list(np.shape(have[k]))
        if list(spec.get("shape", shape)) != shape:
            raise DriveError(f"bundle {model.get('name')} wants {k} of shape {spec['shape']}, "
                             f"env {adapter.name} sends {shape}")


def bundle_identity(info: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in info.items() if not k.startswith("_")}
