r"""`python -m clients.demo_fleet`: a fleet of workers loses one to SIGKILL mid-run, measured.

    python -m clients.demo_fleet --bundle exported_models/toy --workers 3 --robots 16
    python -m clients.demo_fleet --transport http --workers 2 --robots 16 --json fleet_http.json

No Docker: it starts a zenoh router (clients.router) and W workers in one fleet
(`python -m service ... --fleet NAME`), or, with `--transport http`, W workers behind nginx
(clients.proxy); then N simulated robots step at `--rate` Hz, each its own episode and its own
thread with a fixed phase, and at `--kill-at` seconds the worker serving robot 0 is SIGKILLed.
The report says what an operator must know about such a failure:

- acknowledged steps (answers a robot received) missing from every worker's audit log: must be 0;
- the moved robots (those the dead worker served): their deadline misses during the move, how
  many restarted, that each restart came at radius q_max (the bundle's, or --start-radius), and
  how long until every one of them was answered again;
- the robots of the surviving workers: their deadline misses over the whole run (none expected:
  their shards do not move).

A tick is missed when its answer is not back one period after the tick was due (late, refused,
lost, or not sent because the robot still waited for the previous answer). The robots only send
(pre-built bodies, no simulator), so the numbers are the fleet's, not a physics engine's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.http import HttpClient
from clients.launch import ServiceProcess
from clients.transport.base import wire_request
from service.engine.audit import read_episode
from service.wire.codec import decode_body, encode_body
from service.wire.names import (
    EPISODE_HEADER,
    JSON_TYPE,
    ROUTE_STEP,
    UPSTREAM_HEADER,
    Keys,
    fleet_prefix,
)

TRANSPORTS: tuple[str, ...] = ("zenoh", "http")


# --------------------------------------------------------------------------------------------
# The processes


class FleetProcesses:
    """W workers in one zenoh fleet behind a router, or W HTTP workers behind nginx."""

    def __init__(self, bundle: Path | str, transport: str, workers: int, run_dir: Path, *,
                 fleet: str = "demo", service_args: Sequence[str] = ()) -> None:
        if transport not in TRANSPORTS:
            raise ValueError(f"transport {transport!r} is not one of {TRANSPORTS}")
        if workers < 1:
            raise ValueError("a fleet needs at least one worker")
        self.bundle, self.transport, self.n = Path(bundle), transport, workers
        self.run_dir, self.fleet = Path(run_dir), fleet
        self.service_args = list(service_args)
        self.router: Any = None
        self.nginx: Any = None
        self.workers: list[ServiceProcess] = []
        self.names = [f"w{i}" for i in range(workers)]

    def audit_dir(self, i: int) -> Path:
        return self.run_dir / f"audit-{self.names[i]}"

    def start(self) -> FleetProcesses:
        """Start everything from this thread (children die with the thread that started them)."""
        try:
            extra: list[str] = []
            if self.transport == "zenoh":
                from clients.router import RouterProcess

                self.router = RouterProcess().start()
                extra = ["--zenoh-connect", self.router.endpoint, "--zenoh-mode", "client",
                         "--fleet", self.fleet]
            for i, name in enumerate(self.names):
                args = [*extra, *(["--fleet-worker", name] if extra else []),
                        *self.service_args]
                self.workers.append(ServiceProcess(self.bundle, log_dir=self.audit_dir(i),
                                                   extra_args=args).start())
            if self.transport == "http":
                from clients.proxy import NginxProcess

                self.nginx = NginxProcess([w.url for w in self.workers],
                                          self.run_dir / "nginx").start()
        except BaseException:
            self.stop()
            raise
        return self

    @property
    def url(self) -> str:
        """Where HTTP clients go: nginx, or (zenoh) the first worker's own HTTP port."""
        return self.nginx.url if self.nginx is not None else self.workers[0].url

    def name_of_address(self, addr: str) -> str | None:
        """The worker behind an upstream address nginx reports (the last one it tried)."""
        last = addr.split(",")[-1].strip()
        for name, w in zip(self.names, self.workers, strict=True):
            if w.url.endswith(f"//{last}"):
                return name
        return None

    def kill(self, i: int) -> None:
        self.workers[i].kill()

    def stop(self) -> None:
        for part in (self.nginx, *self.workers, self.router):
            if part is not None:
                part.stop()

    def __enter__(self) -> FleetProcesses:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------------------------
# Sending one step and saying who answered


@dataclass
class Answer:
    status: int
    """200, the service's error status, or 0 without any answer (timeout, connection)."""
    code: str | None
    response: dict[str, Any] | None
    worker: str | None
    received: float


class ZenohSender:
    """One client session through the router; a get on each robot's fleet step key. The worker
    that answered is the replier's zenoh id, named through the health answers."""

    def __init__(self, endpoint: str, fleet: str, robots: Sequence[str]) -> None:
        import zenoh

        from clients.transport.zenoh import client_config

        self._zenoh = zenoh
        self.session = zenoh.open(client_config([endpoint], mode="client"))
        self.keys = [Keys.in_fleet(fleet, r) for r in robots]
        self.fleet = fleet
        self.names: dict[str, str] = {}

    def health(self, robot: int, timeout: float = 1.0) -> str | None:
        """The worker serving this robot's shard now (None: nobody yet)."""
        for reply in self.session.get(self.keys[robot].health, timeout=timeout):
            if reply.ok is not None:
                info = json.loads(reply.ok.payload.to_bytes())
                rid = reply.replier_id
                if rid is not None and info.get("worker"):
                    self.names[str(rid.zid)] = str(info["worker"])
                return str(info.get("worker"))
        return None

    def send(self, robot: int, payload: bytes, timeout: float) -> Answer:
        for reply in self.session.get(self.keys[robot].step, payload=payload,
                                      encoding=JSON_TYPE, timeout=timeout):
            now = time.perf_counter()
            rid = reply.replier_id
            worker = None if rid is None else self.names.get(str(rid.zid), str(rid.zid))
            if reply.ok is not None:
                return Answer(200, None, json.loads(reply.ok.payload.to_bytes()), worker, now)
            body = json.loads(reply.err.payload.to_bytes())
            return Answer(int(body.get("status", 500)), str(body["error"]["code"]), None,
                          worker, now)
        return Answer(0, "no_answer", None, None, time.perf_counter())

    def close(self) -> None:
        self.session.close()


class HttpSender:
    """One keep-alive client per robot, through nginx; the worker from its upstream header."""

    def __init__(self, url: str, robots: int, fleet: FleetProcesses, timeout: float) -> None:
        import httpx

        self._httpx = httpx
        self.fleet = fleet
        self.clients = [httpx.Client(base_url=url, timeout=timeout) for _ in range(robots)]

    def send(self, robot: int, payload: bytes, episode_id: str) -> Answer:
        try:
            r = self.clients[robot].post(ROUTE_STEP, content=payload, headers={
                "content-type": JSON_TYPE, EPISODE_HEADER: episode_id})
        except self._httpx.HTTPError as e:
            return Answer(0, type(e).__name__, None, None, time.perf_counter())
        now = time.perf_counter()
        worker = self.fleet.name_of_address(r.headers.get(UPSTREAM_HEADER, ""))
        data = decode_body(r.content, r.headers.get("content-type"))
        if r.status_code == 200:
            return Answer(200, None, data, worker, now)
        code = data.get("error", {}).get("code") if isinstance(data, dict) else None
        return Answer(r.status_code, code, None, worker, now)

    def close(self) -> None:
        for c in self.clients:
            c.close()


# --------------------------------------------------------------------------------------------
# The robots


@dataclass
class Step:
    t: int
    due: float
    answer: Answer


@dataclass
class RobotLog:
    name: str
    episode_id: str
    steps: list[Step] = field(default_factory=list)
    not_sent: list[float] = field(default_factory=list)
    """Due times of ticks skipped while the previous step was still unanswered."""


def random_request(model: dict[str, Any], episode_id: str, rng: np.random.Generator,
                   filter_name: str | None) -> dict[str, Any]:
    """A valid t = 0 step for the bundle /model describes, drawn once per robot."""
    obs = {}
    for name, o in model["observation"].items():
        lo = 0.0 if o["low"] is None else o["low"]
        hi = lo + 1.0 if o["high"] is None else o["high"]
        if o["dtype"] == "uint8":
            obs[name] = rng.integers(int(lo), int(hi) + 1, size=o["shape"], dtype=np.uint8)
        else:
            obs[name] = rng.uniform(lo, hi, size=o["shape"]).astype(np.float32)
    a = model["action"]
    lo, hi = np.asarray(a["low"], dtype=float), np.asarray(a["high"], dtype=float)
    req: dict[str, Any] = {"episode_id": episode_id, "t": 0, "observation": obs,
                           "nominal_action": rng.uniform(lo, hi).reshape(a["shape"])}
    if filter_name is not None:
        req["filter"] = filter_name
    return wire_request(req, packed=True, binary=False)


def run_robot(log: RobotLog, send: Any, template: dict[str, Any], start: float, end: float,
              period: float) -> None:
    """Tick at start + k * period until `end`; one request in flight, consecutive t."""
    t, due = 0, start
    while due < end:
        delay = due - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        ans = send(encode_body({**template, "t": t}))
        log.steps.append(Step(t, due, ans))
        t += 1
        due += period
        now = time.perf_counter()
        while due < min(now, end):
            log.not_sent.append(due)
            due += period


# --------------------------------------------------------------------------------------------
# The run


@dataclass(frozen=True)
class DemoConfig:
    bundle: Path = Path("exported_models/toy")
    transport: str = "zenoh"
    workers: int = 3
    robots: int = 12
    rate: float = 15.0
    seconds: float = 8.0
    kill_at: float = 4.0
    warmup: float = 1.0
    """Misses of the first seconds (connections, first steps, the engine's cost model learning)
    are not counted; the kill comes later."""
    fleet: str = "demo"
    filter: str | None = None
    seed: int = 0
    timeout: float = 1.0
    """A step unanswered this long after it left is given up (counted a miss)."""
    run_dir: Path | None = None
    """Audit logs and nginx's files (None: a temporary folder, removed at the end)."""
    service_args: tuple[str, ...] = ()


def wait_for_owners(sender: ZenohSender, robots: int, timeout: float = 20.0) -> list[str]:
    """Every robot's shard served, by the owner the live set says (the moves have settled)."""
    from service.fronts.shards import assignment
    from service.wire.names import shard_of

    deadline = time.monotonic() + timeout
    names: list[str | None] = []
    while time.monotonic() < deadline:
        members = [r.ok.key_expr for r in sender.session.liveliness().get(
            f"{fleet_prefix(sender.fleet)}/member/*", timeout=1.0) if r.ok is not None]
        live = [str(k).rsplit("/", 1)[-1] for k in members]
        want = assignment(live)
        names = [sender.health(i) for i in range(robots)]
        if live and all(n == want[shard_of(k.robot)] for n, k in zip(names, sender.keys,
                                                                     strict=True)):
            return [str(n) for n in names]
        time.sleep(0.1)
    raise TimeoutError(f"the fleet's shards did not settle within {timeout} s: {names}")


def run_demo(cfg: DemoConfig, fleet: FleetProcesses) -> dict[str, Any]:
    """Drive the robots against a started fleet, kill the worker of robot 0, report."""
    robots = [f"r{i}" for i in range(cfg.robots)]
    prefix = f"demo-{int(time.time() * 1000) % 36**6:x}"
    ids = [f"{prefix}-{r}" for r in robots]
    with HttpClient(fleet.workers[0].url) as c:
        model = c.model()
    start_radius = model["effective"].get("start_radius")
    q_max = model["filter_defaults"]["q_max"] if start_radius is None else start_radius
    sender: Any
    if cfg.transport == "zenoh":
        sender = ZenohSender(fleet.router.endpoint, cfg.fleet, robots)
        wait_for_owners(sender, cfg.robots)
        sends = [lambda p, i=i: sender.send(i, p, cfg.timeout) for i in range(cfg.robots)]
    else:
        sender = HttpSender(fleet.url, cfg.robots, fleet, cfg.timeout)
        sends = [lambda p, i=i: sender.send(i, p, ids[i]) for i in range(cfg.robots)]
    rng = np.random.default_rng(cfg.seed)
    templates = [random_request(model, e, np.random.default_rng([cfg.seed, i]), cfg.filter)
                 for i, e in enumerate(ids)]
    period = 1.0 / cfg.rate
    phases = rng.uniform(0, period, size=cfg.robots)
    logs = [RobotLog(r, e) for r, e in zip(robots, ids, strict=True)]
    start = time.perf_counter() + 0.5
    end = start + cfg.seconds
    threads = [threading.Thread(target=run_robot, args=(logs[i], sends[i], templates[i],
                                                        start + phases[i], end, period),
                                daemon=True) for i in range(cfg.robots)]
    try:
        for th in threads:
            th.start()
        time.sleep(max(start + cfg.kill_at - time.perf_counter(), 0.0))
        before = [_owner_before(lg, time.perf_counter()) for lg in logs]
        victim = before[0] or next((b for b in before if b), fleet.names[0])
        killed_at = time.perf_counter()
        fleet.kill(fleet.names.index(victim))
        for th in threads:
            th.join(cfg.seconds + 30)
    finally:
        sender.close()
    return report(cfg, fleet, logs, before, victim, killed_at, q_max, period,
                  start + cfg.warmup)


def _owner_before(log: RobotLog, at: float) -> str | None:
    ok = [s for s in log.steps if s.answer.status == 200 and s.answer.received < at]
    return ok[-1].answer.worker if ok else None


def _missed_ticks(log: RobotLog, period: float, lo: float, hi: float) -> list[float]:
    """Due times in [lo, hi) of ticks whose answer was not back within one period."""
    out = [d for d in log.not_sent if lo <= d < hi]
    out += [s.due for s in log.steps if lo <= s.due < hi and not (
        s.answer.status == 200 and s.answer.received - s.due <= period)]
    return sorted(out)


def _misses(log: RobotLog, period: float, lo: float, hi: float) -> int:
    return len(_missed_ticks(log, period, lo, hi))


def report(cfg: DemoConfig, fleet: FleetProcesses, logs: Sequence[RobotLog],
           before: Sequence[str | None], victim: str, killed_at: float, q_max: float,
           period: float, counted_from: float) -> dict[str, Any]:
    """`counted_from`: misses of ticks due earlier are warm-up, not counted."""
    moved = [i for i, b in enumerate(before) if b == victim]
    survivors = [i for i, b in enumerate(before) if b is not None and b != victim]
    back: dict[int, float | None] = {}
    restarted: dict[int, list[float]] = {}
    for i, lg in enumerate(logs):
        after = [s for s in lg.steps if s.answer.status == 200 and s.answer.received > killed_at]
        back[i] = (after[0].answer.received - killed_at) if after else None
        radii = [float(s.answer.response["diagnostics"]["radius"]) for s in after
                 if s.answer.response and s.answer.response.get("restarted")]
        if radii:
            restarted[i] = radii
    ack = 0
    missing: list[tuple[str, int]] = []
    for lg in logs:
        acked = {s.t for s in lg.steps if s.answer.status == 200}
        ack += len(acked)
        logged = {int(r["t"]) for w in range(fleet.n)
                  for r in read_episode(fleet.audit_dir(w), lg.episode_id)}
        missing += [(lg.episode_id, t) for t in sorted(acked - logged)]
    recovered = [back[i] for i in moved]
    move_end = killed_at + max([x for x in recovered if x is not None], default=0.0) + period
    first_due = counted_from
    codes: dict[str, int] = {}
    for lg in logs:
        for s in lg.steps:
            if s.answer.status != 200:
                key = f"{s.answer.status}:{s.answer.code}"
                codes[key] = codes.get(key, 0) + 1
    return {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "workers": fleet.names,
        "killed": victim,
        "q_max": q_max,
        "robots": len(logs),
        "ticks": sum(len(lg.steps) + len(lg.not_sent) for lg in logs),
        "acknowledged_steps": ack,
        "acknowledged_missing_from_audit": len(missing),
        "missing_examples": missing[:10],
        "moved_robots": len(moved),
        "moved_restarted": sum(i in restarted for i in moved),
        "restarts_at_q_max": all(math.isclose(r, q_max, rel_tol=1e-6, abs_tol=1e-9)
                                 for rs in restarted.values() for r in rs),
        "restarted_robots": len(restarted),
        "moved_misses_during_move": sum(_misses(logs[i], period, killed_at, move_end)
                                        for i in moved),
        "answered_again_s": {"moved_max": max([x for x in recovered if x is not None],
                                              default=None),
                             "all_max": None if any(v is None for v in back.values())
                             else max(back.values(), default=None),  # type: ignore[type-var]
                             "unanswered_robots": sum(v is None for v in back.values())},
        "survivor_robots": len(survivors),
        "survivor_misses": sum(_misses(logs[i], period, first_due, math.inf)
                               for i in survivors),
        "survivor_misses_during_move": sum(_misses(logs[i], period, killed_at, move_end)
                                           for i in survivors),
        "survivor_miss_offsets_s": sorted(
            round(d - killed_at, 3) for i in survivors
            for d in _missed_ticks(logs[i], period, first_due, math.inf))[:50],
        "all_misses": sum(_misses(lg, period, first_due, math.inf) for lg in logs),
        "refusals_and_errors": codes,
    }


def format_report(r: dict[str, Any]) -> str:
    a = r["answered_again_s"]

    def s(x: float | None) -> str:
        return "-" if x is None else f"{x * 1e3:.0f} ms"

    return "\n".join([
        f"fleet of {len(r['workers'])} workers ({r['config']['transport']}), {r['robots']} "
        f"robots at {r['config']['rate']:g} Hz; SIGKILL {r['killed']} at "
        f"{r['config']['kill_at']:g} s",
        f"  acknowledged steps: {r['acknowledged_steps']}, missing from the audit logs: "
        f"{r['acknowledged_missing_from_audit']}",
        f"  moved robots: {r['moved_robots']}, restarted: {r['moved_restarted']} (all restarts "
        f"at radius q_max = {r['q_max']:g}: {'yes' if r['restarts_at_q_max'] else 'NO'})",
        f"  deadline misses of the moved robots during the move: "
        f"{r['moved_misses_during_move']}",
        f"  every moved robot answered again after {s(a['moved_max'])} (every robot: "
        f"{s(a['all_max'])}; never again: {a['unanswered_robots']})",
        f"  robots of the surviving workers: {r['survivor_robots']}, deadline misses: "
        f"{r['survivor_misses']} over the run after its first {r['config']['warmup']:g} s, "
        f"{r['survivor_misses_during_move']} during the move",
        f"  refusals and errors: {r['refusals_and_errors'] or 'none'}",
    ])


def build_parser() -> argparse.ArgumentParser:
    d = DemoConfig()
    p = argparse.ArgumentParser(prog="python -m clients.demo_fleet", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, default=d.bundle)
    p.add_argument("--transport", choices=TRANSPORTS, default=d.transport)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--robots", type=int, default=d.robots)
    p.add_argument("--rate", type=float, default=d.rate, metavar="HZ")
    p.add_argument("--seconds", type=float, default=d.seconds)
    p.add_argument("--kill-at", type=float, default=d.kill_at, metavar="S")
    p.add_argument("--warmup", type=float, default=d.warmup, metavar="S",
                   help="misses of the first seconds are not counted")
    p.add_argument("--fleet", default=d.fleet)
    p.add_argument("--filter", default=d.filter)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--timeout", type=float, default=d.timeout)
    p.add_argument("--run-dir", type=Path, default=None,
                   help="keep the audit logs and nginx's files here")
    p.add_argument("--service-arg", action="append", default=[], dest="service_args",
                   metavar="ARG", help="passed to every worker (repeatable)")
    p.add_argument("--json", type=Path, default=None)
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder")
    if a.workers < 2:
        p.error("--workers must be >= 2 (one is killed)")
    if not 0 <= a.warmup < a.kill_at < a.seconds:
        p.error("--kill-at must fall inside --seconds, after --warmup")
    if a.robots < 1 or not a.rate > 0 or not a.timeout > 0:
        p.error("--robots >= 1, --rate > 0 and --timeout > 0")
    cfg = DemoConfig(bundle=a.bundle, transport=a.transport, workers=a.workers,
                     robots=a.robots, rate=a.rate, seconds=a.seconds, kill_at=a.kill_at,
                     warmup=a.warmup,
                     fleet=a.fleet, filter=a.filter, seed=a.seed, timeout=a.timeout,
                     run_dir=a.run_dir, service_args=tuple(a.service_args))
    with tempfile.TemporaryDirectory(prefix="skeptic-fleet-") as tmp:
        run_dir = a.run_dir or Path(tmp)
        try:
            with FleetProcesses(cfg.bundle, cfg.transport, cfg.workers, run_dir,
                                fleet=cfg.fleet, service_args=cfg.service_args) as fleet:
                res = run_demo(cfg, fleet)
        except (RuntimeError, TimeoutError, OSError) as e:
            print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
            return 1
    print(format_report(res))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {a.json}")
    return 0 if res["acknowledged_missing_from_audit"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
