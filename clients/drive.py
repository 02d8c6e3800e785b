r"""`python -m clients.drive`: closed-loop episodes of a simulated robot through the service.

The simulator side (privileged state, nominal controller, outcome labels) stays here; the service
only ever sees what a real robot would send: the observation, the nominal action and the step
index. An env adapter supplies reset / step / nominal / observation, so the episode runner and the
tallies are the same for every environment (dubins here, franka in clients/franka.py).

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
import json
import math
import re
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, TextIO

import httpx
import numpy as np

from clients.http import HttpClient, ServiceError
from clients.launch import ServiceProcess
from clients.transport import (
    FALLBACKS,
    HttpTransport,
    RateLoop,
    Transport,
    TransportError,
    latency_summary,
)
from envs.dubins import DubinsConfig, DubinsEnv, nominal_action
from service.protocol import FILTERS

OUTCOMES: tuple[str, ...] = ("success", "failure", "incompletion")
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


# ----------------------------------------------------------------------------------------------
# Env adapters


@dataclass
class EnvStep:
    """What the simulator says after a reset or a step (privileged parts included)."""

    obs: dict[str, np.ndarray]
    state: np.ndarray
    outcome: str | None
    margin: float
    in_zone: bool


class EnvAdapter(Protocol):
    """The simulator side of an episode; everything else in this module is env-agnostic."""

    name: str

    def reset(self, seed: int) -> EnvStep: ...

    def step(self, action: np.ndarray) -> EnvStep: ...

    def nominal(self, state: np.ndarray) -> np.ndarray: ...

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def shift(self) -> dict[str, Any]:
        """The deployment shift, as recorded in the JSON (for dubins: the slippery zone)."""
        ...

    def condition(self) -> str:
        """A short label of the shift for tables and file names (e.g. noslip, slip1.5)."""
        ...

    def plot(self, records: Sequence[StepRecord], path: Path, title: str = "") -> None: ...

    def plot_comparison(self, panels: Sequence[tuple[str, Sequence[StepRecord]]], path: Path,
                        title: str = "") -> None:
        """Episodes from the same start side by side (the study's rollout figure)."""
        ...


class DubinsAdapter:
    """Dubins car: the zone is part of the config, never of the observation."""

    name = "dubins"

    def __init__(self, config: DubinsConfig) -> None:
        self.config = config
        self.env = DubinsEnv(config)

    def _wrap(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> EnvStep:
        return EnvStep(obs=obs, state=np.asarray(info["state"], dtype=np.float64).copy(),
                       outcome=info["outcome"], margin=float(info["margin"]),
                       in_zone=bool(info["in_zone"]))

    def reset(self, seed: int) -> EnvStep:
        obs, info = self.env.reset(seed=seed)
        return self._wrap(obs, info)

    def step(self, action: np.ndarray) -> EnvStep:
        obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32).reshape(1))
        return self._wrap(obs, info)

    def nominal(self, state: np.ndarray) -> np.ndarray:
        return np.array([nominal_action(state, self.config)], dtype=np.float64)

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"image": obs["image"], "heading": obs["heading"]}

    def shift(self) -> dict[str, Any]:
        c = self.config
        on = c.slip_enabled
        return {
            "enabled": on,
            "factor": c.slip_factor if on else 1.0,
            "centre": list(c.slip_centre) if on and c.slip_centre is not None else None,
            "radius": c.slip_radius if on else None,
        }

    def condition(self) -> str:
        return f"slip{self.config.slip_factor:g}" if self.config.slip_enabled else "noslip"

    def plot(self, records: Sequence[StepRecord], path: Path, title: str = "") -> None:
        from clients.plots import plot_dubins_episode

        plot_dubins_episode(records, self.config, path, title=title)

    def plot_comparison(self, panels: Sequence[tuple[str, Sequence[StepRecord]]], path: Path,
                        title: str = "") -> None:
        from clients.plots import plot_dubins_comparison

        plot_dubins_comparison(panels, self.config, path, title=title)


def dubins_config(
    slip_factor: float | None = None,
    slip_centre: tuple[float, float] | None = None,
    slip_radius: float | None = None,
    max_steps: int | None = None,
) -> DubinsConfig:
    """No factor means no zone (DubinsConfig's own default has the zone on, so say 1.0)."""
    base = DubinsConfig()
    kw: dict[str, Any] = {"slip_factor": 1.0 if slip_factor is None else slip_factor}
    if slip_centre is not None:
        kw["slip_centre"] = tuple(slip_centre)
    if slip_radius is not None:
        kw["slip_radius"] = slip_radius
    if max_steps is not None:
        kw["max_steps"] = max_steps
    return replace(base, **kw)


def make_adapter(env: str, **shift: Any) -> EnvAdapter:
    """An adapter by name; the keyword arguments are the env's shift and episode length."""
    if env not in ADAPTERS:
        raise ValueError(f"unknown env {env!r}; known: {', '.join(ADAPTERS)}")
    return ADAPTERS[env](**shift)


def _franka(**kw: Any) -> EnvAdapter:
    from clients.franka import FrankaAdapter  # ManiSkill only when a Franka episode is driven

    return FrankaAdapter(**kw)


ADAPTERS: dict[str, Callable[..., EnvAdapter]] = {
    "dubins": lambda **kw: DubinsAdapter(dubins_config(**kw)),
    "franka": _franka,
}


# ----------------------------------------------------------------------------------------------
# The episode runner


@dataclass
class StepRecord:
    """One answered step, kept in memory for plots (the image is not kept)."""

    t: int
    state: list[float]
    next_state: list[float]
    nominal: list[float]
    action: list[float]
    intervened: bool
    source: str
    diagnostics: dict[str, Any]
    in_zone: bool
    margin: float
    latency_ms: float
    """The service's own time for the step (NaN on a missed deadline)."""
    rtt_ms: float = math.nan
    """The client's round trip (NaN on a missed deadline)."""
    missed: bool = False
    """The answer missed its deadline: `action` is the client's fallback."""


@dataclass
class EpisodeResult:
    seed: int
    episode_id: str
    outcome: str
    steps: int
    interventions: int
    first_intervention: int | None
    min_margin: float
    start: list[float]
    records: list[StepRecord]
    summary: dict[str, Any] = field(default_factory=dict)
    """The service's POST /episodes/{id}/end answer."""
    deadline_misses: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "episode_id": self.episode_id,
            "outcome": self.outcome,
            "steps": self.steps,
            "interventions": self.interventions,
            "first_intervention": self.first_intervention,
            "min_margin": self.min_margin,
            "start": self.start,
            "miscoverage": self.summary.get("miscoverage"),
            "deadline_misses": self.deadline_misses,
        }


def episode_id(env: str, filter: str, seed: int) -> str:
    """Unique per run, so that a rerun against a live service never collides with old state."""
    return f"{env}-{filter}-s{seed}-{uuid.uuid4().hex[:6]}"


Client = HttpClient | Transport


def as_transport(client: Client) -> Transport:
    """The Transport interface over a bare HttpClient (what older callers pass)."""
    return client if isinstance(client, Transport) else HttpTransport(client)


def run_episode(
    client: Client, adapter: EnvAdapter, filter: str, seed: int,
    warn: Callable[[str], None] | None = None, *, loop: RateLoop | None = None,
) -> EpisodeResult:
    """Drive one episode to its outcome: nominal from the privileged state, action from the
    service (or the loop's fallback on a missed deadline), applied to the simulator; then end
    the episode on the service. Without a loop: as fast as the service answers."""
    own = loop is None
    if loop is None:
        loop = RateLoop(as_transport(client), rate_hz=None)
    eid = episode_id(adapter.name, filter, seed)
    cur = adapter.reset(seed)
    start = cur.state.tolist()
    records: list[StepRecord] = []
    min_margin = cur.margin
    misses0 = loop.stats.deadline_misses
    loop.begin_episode()
    t = 0
    while cur.outcome is None:
        nominal = adapter.nominal(cur.state)
        tick = loop.step({"episode_id": eid, "t": t, "observation": adapter.observation(cur.obs),
                          "nominal_action": nominal, "filter": filter})
        r = tick.response
        if warn is not None and r is not None:
            _check_response(r, eid, t, filter, warn)
        action = np.asarray(tick.action, dtype=np.float64)
        nxt = adapter.step(action)
        records.append(StepRecord(
            t=t, state=cur.state.tolist(), next_state=nxt.state.tolist(),
            nominal=nominal.tolist(), action=action.tolist(),
            intervened=bool(r["intervened"]) if r else False,
            source=str(r["source"]) if r else "fallback",
            diagnostics=dict(r["diagnostics"]) if r else {}, in_zone=cur.in_zone,
            margin=cur.margin, latency_ms=float(r.get("latency_ms", math.nan)) if r else math.nan,
            rtt_ms=math.nan if tick.latency_ms is None else tick.latency_ms, missed=tick.missed,
        ))
        min_margin = min(min_margin, nxt.margin)
        cur = nxt
        t += 1
    summary = loop.end_episode(eid)
    if own:
        _close_wrapper(loop.transport, client)
    misses = loop.stats.deadline_misses - misses0
    interventions = sum(r.intervened for r in records)
    if warn is not None and not misses and summary.get("interventions") != interventions:
        warn(f"{eid}: service counts {summary.get('interventions')} interventions, "
             f"the client saw {interventions}")
    first = next((r.t for r in records if r.intervened), None)
    assert cur.outcome is not None
    return EpisodeResult(seed=seed, episode_id=eid, outcome=cur.outcome, steps=len(records),
                         interventions=interventions, first_intervention=first,
                         min_margin=min_margin, start=start, records=records, summary=summary,
                         deadline_misses=misses)


def _close_wrapper(transport: Transport, client: Client) -> None:
    """Close a wrapper made here around the caller's client (not the client itself)."""
    if transport is not client:
        transport.close()


def _check_response(r: dict[str, Any], eid: str, t: int, filter: str,
                    warn: Callable[[str], None]) -> None:
    """Flag answers that contradict the request (the runner still follows the service)."""
    d = r["diagnostics"]
    if r["episode_id"] != eid or r["t"] != t:
        warn(f"{eid} t={t}: answer is for {r['episode_id']} t={r['t']}")
    if d["filter"] != filter:
        warn(f"{eid} t={t}: asked for filter {filter}, service ran {d['filter']}")
    if r.get("restarted") or r.get("gap"):
        warn(f"{eid} t={t}: restarted={r.get('restarted')} gap={r.get('gap')}")
    if (r["source"] == "safety") != bool(r["intervened"]):
        warn(f"{eid} t={t}: source {r['source']} but intervened={r['intervened']}")


@dataclass
class RunResult:
    """Every episode of one filter under one condition."""

    env: str
    filter: str
    condition: str
    seed: int
    slip: dict[str, Any]
    bundle: dict[str, Any]
    episodes: list[EpisodeResult]
    max_steps: int | None = None
    transport: str = "http"
    loop: dict[str, Any] = field(default_factory=dict)
    """The control loop's statistics (RateLoop.stats.to_json())."""

    def counts(self) -> dict[str, int]:
        return {o: sum(e.outcome == o for e in self.episodes) for o in OUTCOMES}

    def first_interventions(self) -> list[int]:
        return [e.first_intervention for e in self.episodes if e.first_intervention is not None]

    def mean_steps(self) -> float:
        return float(np.mean([e.steps for e in self.episodes])) if self.episodes else math.nan

    def mean_interventions(self) -> float:
        return (float(np.mean([e.interventions for e in self.episodes]))
                if self.episodes else math.nan)

    def to_json(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "filter": self.filter,
            "condition": self.condition,
            "episodes": len(self.episodes),
            **self.counts(),
            "steps": sum(e.steps for e in self.episodes),
            "interventions": sum(e.interventions for e in self.episodes),
            "slip": self.slip,
            "seed": self.seed,
            "max_steps": self.max_steps,
            "bundle": self.bundle,
            "transport": self.transport,
            "rate_hz": self.loop.get("rate_hz"),
            "deadline_misses": self.loop.get("deadline_misses", 0),
            "latency_ms": self.loop.get("latency_ms", latency_summary([])),
            "loop": self.loop,
            "per_episode": [e.to_json() for e in self.episodes],
        }

    def plot_episode(self) -> EpisodeResult | None:
        """The first episode with an intervention, else the first: the one worth a picture."""
        return next((e for e in self.episodes if e.interventions), None) or (
            self.episodes[0] if self.episodes else None)


def run_filter(
    client: Client, adapter: EnvAdapter, filter: str, episodes: int, seed: int,
    bundle: dict[str, Any], out: TextIO | None = None, max_steps: int | None = None,
    *, rate: float | None = None, fallback: str = "hold",
) -> RunResult:
    """Episodes seed, seed+1, ...: every filter meets the same starts. With `rate`, a
    RateLoop keeps the control rate and applies `fallback` on missed deadlines."""
    transport = as_transport(client)
    loop = RateLoop(transport, rate_hz=rate, fallback=fallback)
    result = RunResult(env=adapter.name, filter=filter, condition=adapter.condition(), seed=seed,
                       slip=adapter.shift(), bundle=bundle, episodes=[], max_steps=max_steps,
                       transport=transport.name)

    def warn(msg: str) -> None:
        print(f"warning: {msg}", file=sys.stderr)

    try:
        for i in range(episodes):
            ep = run_episode(transport, adapter, filter, seed + i, warn=warn, loop=loop)
            result.episodes.append(ep)
            if out is not None:
                fi = ep.first_intervention
                first = "" if fi is None else f" (first at t={fi})"
                missed = f", {ep.deadline_misses} missed deadlines" if rate else ""
                print(f"[{filter} {result.condition}] episode {i + 1}/{episodes} seed {ep.seed}: "
                      f"{ep.outcome:<12} {ep.steps:>4} steps, {ep.interventions:>3} interventions"
                      f"{first}, min margin {ep.min_margin:+.3f}{missed}", file=out, flush=True)
    finally:
        result.loop = loop.stats.to_json()
        _close_wrapper(transport, client)
    return result


def close_adapter(adapter: EnvAdapter) -> None:
    """Release a simulator that holds native resources (ManiSkill); plain envs need nothing."""
    close = getattr(adapter, "close", None)
    if callable(close):
        close()


def format_loop(results: Sequence[RunResult]) -> str:
    """One line per run: the transport, the rate, missed deadlines and round-trip latency."""
    lines = []
    for r in results:
        lp = r.loop
        lat = lp.get("latency_ms") or {}
        rate = f"{lp['rate_hz']:g} Hz" if lp.get("rate_hz") else "no rate limit"
        cells = ", ".join(f"{k} {v:.2f}" for k, v in lat.items() if v is not None)
        lines.append(f"{r.filter} {r.condition}: {r.transport}, {rate}, "
                     f"{lp.get('deadline_misses', 0)}/{lp.get('steps', 0)} deadlines missed; "
                     f"round trip ms {cells or '-'}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Tables


def _first_stats(xs: list[int], n: int) -> str:
    if not xs:
        return f"0/{n}"
    return f"{len(xs)}/{n}, mean {np.mean(xs):.1f}, {min(xs)}-{max(xs)}"


def format_table(results: Sequence[RunResult]) -> str:
    """A fixed-width table for the terminal: one row per (filter, condition)."""
    head = (f"{'filter':<12} {'zone':<9} {'episodes':>8} {'success':>8} {'failure':>8} "
            f"{'incompl.':>8} {'steps':>7} {'interv.':>8}  first intervention (n, mean t, range)")
    lines = [head, "-" * len(head)]
    for r in results:
        c = r.counts()
        n = len(r.episodes)
        lines.append(
            f"{r.filter:<12} {r.condition:<9} {n:>8} {c['success']:>8} {c['failure']:>8} "
            f"{c['incompletion']:>8} {r.mean_steps():>7.1f} {r.mean_interventions():>8.2f}  "
            f"{_first_stats(r.first_interventions(), n)}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Command line (shared with clients.study)


def add_service_args(p: argparse.ArgumentParser) -> None:
    """--env, --url | --bundle and the shift: what drive and study both take."""
    p.add_argument("--env", required=True, choices=sorted(ADAPTERS),
                   help="simulated environment")
    src = p.add_argument_group("service (exactly one)")
    src.add_argument("--url", default=None, help="a running service, e.g. http://127.0.0.1:8000")
    src.add_argument("--bundle", type=Path, default=None,
                     help="start the service on this bundle folder (and stop it afterwards)")
    src.add_argument("--zenoh", default=None, metavar="ENDPOINT",
                     help="a service's zenoh endpoint (or a router's), e.g. tcp/127.0.0.1:7447")
    z = p.add_argument_group("zenoh (with --zenoh)")
    z.add_argument("--robot", default="robot", help="key space skeptic/<robot>/...")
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
    f.add_argument("--detour-lift", type=float, default=None, metavar="METRES",
                   help="after a safety override while carrying, the nominal policy carries the "
                        "globe this much higher (default 0: it re-plans the same path)")
    f.add_argument("--detour-mirror", action=argparse.BooleanOptionalAction, default=None,
                   help="after a safety override while carrying, before the via point, the "
                        "nominal policy mirrors its via point across the straight path "
                        "(default: on; --no-detour-mirror re-plans the same path)")
    p.add_argument("--quiet", action="store_true", help="no per-episode progress lines")


def check_service_args(p: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    """Refuse bad arguments before anything starts (argparse error, exit 2)."""
    if sum(x is not None for x in (a.url, a.bundle, a.zenoh)) != 1:
        p.error("give exactly one of --url (a running service), --bundle (start one) and "
                "--zenoh (a service's zenoh endpoint)")
    if a.url is not None and not a.url.startswith(("http://", "https://")):
        p.error(f"--url {a.url!r} is not an http:// or https:// URL")
    if a.zenoh is not None and not re.fullmatch(r"[a-z][a-z0-9+-]*/\S+", a.zenoh):
        p.error(f"--zenoh {a.zenoh!r} is not a zenoh endpoint like tcp/HOST:PORT")
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", a.robot):
        p.error(f"--robot {a.robot!r} is not 1 to 64 of [A-Za-z0-9_.-]")
    if not (math.isfinite(a.connect_timeout) and a.connect_timeout > 0):
        p.error(f"--connect-timeout must be > 0 (got {a.connect_timeout})")
    if a.rate is not None and not (math.isfinite(a.rate) and a.rate > 0):
        p.error(f"--rate must be a finite number > 0 (got {a.rate})")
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
    if a.env != "franka" and (a.dt is not None or a.staleness is not None
                              or a.detour_lift is not None or a.detour_mirror is not None):
        p.error(f"--dt, --staleness, --detour-lift and --detour-mirror are franka options, not "
                f"ones of {a.env}")
    if a.detour_lift is not None and not (math.isfinite(a.detour_lift) and a.detour_lift >= 0):
        p.error(f"--detour-lift must be a finite number >= 0 (got {a.detour_lift})")
    if a.dt is not None:
        freq = 1.0 / a.dt if a.dt > 0 and math.isfinite(a.dt) else 0.0
        if not (freq >= 1 and abs(freq - round(freq)) < 1e-6 and 100 % round(freq) == 0):
            p.error(f"--dt {a.dt} must be a control period that divides 1/100 s evenly "
                    "(e.g. 0.05, 0.1, 0.2)")
    if a.staleness is not None and a.staleness < 0:
        p.error(f"--staleness must be >= 0 (got {a.staleness})")


def shift_kwargs(a: argparse.Namespace, slip_factor: float | None = None) -> dict[str, Any]:
    """The adapter keywords from the command line; for dubins with the given factor (None: no
    zone), for franka the control period and the staleness."""
    if a.env == "franka":
        return {"control_dt": 0.1 if a.dt is None else a.dt,
                "staleness": a.staleness or 0, "max_steps": a.max_steps,
                "detour_lift": a.detour_lift, "detour_mirror": a.detour_mirror}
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
                              token=token, timeout=30.0, connect_timeout=a.connect_timeout)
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
                http = HttpClient(where, token=token, timeout=30.0, packed_arrays=True)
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


def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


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
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    check_service_args(p, a)
    adapter = make_adapter(a.env, **shift_kwargs(a, a.slip_factor))
    progress = None if a.quiet else sys.stdout
    try:
        with service_session(a) as (client, info):
            check_bundle_fits(adapter, info["_model"], adapter.reset(a.seed))
            if progress is not None:
                print(f"service: bundle {info['name']} {info['version']}; env {a.env}, "
                      f"filter {a.filter}, {adapter.condition()}", file=progress)
            result = run_filter(client, adapter, a.filter, a.episodes, a.seed,
                                bundle_identity(info), out=progress, max_steps=a.max_steps,
                                rate=a.rate, fallback=a.fallback)
    except CLIENT_ERRORS as e:
        print(client_error_line(e), file=sys.stderr)
        close_adapter(adapter)
        return 1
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
