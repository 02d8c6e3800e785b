r"""`python -m benchmarks.failover`: a worker of a fleet fails mid-run, three ways, measured.

    python -m benchmarks.failover --transport zenoh --fault stop
    python -m benchmarks.failover --transport http --fault drop --json failover.json
    python -m benchmarks.failover --all --json docs/results/failover.json

W workers (`python -m service`) in one zenoh fleet behind a router, or behind HAProxy with active
health checks (docker/haproxy); N robots at `--rate` Hz, each its own RateLoop over its own
transport (clients.transport), so every figure counts what a robot executed: the service's
answer in time from the episode's current owner, or the loop's fallback. At `--fault-at` the
worker serving robot 0 fails:

- kill: SIGKILL (on loopback its sockets reset at once);
- stop: SIGSTOP, and SIGCONT `--cont-after` seconds later, once its robots moved (the woken
  worker finds its steps answered elsewhere: none of its answers may be executed);
- drop: iptables DROP of its loopback packets (a dead host that closes nothing), removed at
  the end; needs root and iptables.

Reported per run: time to detect (the victim's zenoh member token gone at the router, or HAProxy
marking it DOWN), per moved robot the time until it executed an answer again and its worst stall
(the longest time between two executed answers), deadline misses per moved robot and of the
unmoved ones, acknowledged steps missing from every audit log, answers of a replaced owner
executed (epoch below one already executed), and the steps written by two owners with which
record counted (service.engine.audit.counted) and whether that is the one the robot executed.
Misses are also counted in a window from the fault and in one as long before it (warm-up to
fault), with their causes (a refusal's code, `transport`, `fenced`, `late`): on a host that
other jobs load, the robots miss deadlines without any fault, and only the difference is the
failover's.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import csv
import io
import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Generator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.http import HttpClient
from clients.launch import ServiceProcess
from clients.transport import (
    HttpTransport,
    RateLoop,
    Transport,
    TransportError,
    ZenohTransport,
)
from service.engine.audit import counted, double_writes, read_episode
from service.fronts.settings_sources import write_config
from service.wire.names import fleet_prefix

TRANSPORTS = ("zenoh", "http")
FIRST_TRIES = 10
FAULTS = ("kill", "stop", "drop")


@dataclass(frozen=True)
class FailoverConfig:
    bundle: Path = Path("exported_models/toy")
    transport: str = "zenoh"
    fault: str = "kill"
    workers: int = 3
    robots: int = 9
    rate: float = 15.0
    seconds: float = 6.0
    fault_at: float = 2.5
    cont_after: float = 1.0
    """stop: seconds between SIGSTOP and SIGCONT."""
    warmup: float = 1.0
    """Misses of ticks due in the first seconds are not counted."""
    lease_ms: int = 100
    """zenoh lease of the workers (--zenoh-lease-ms)."""
    settle: float = 0.05
    """--fleet-settle of the workers."""
    stall: float = 0.3
    rejoin_after: float = 30.0
    """--rejoin-after: a woken worker stays out for the rest of the run (its move back, a
    graceful one, is not this benchmark's)."""
    check_inter_ms: int = 50
    check_fastinter_ms: int = 20
    check_timeout_ms: int = 50
    fall: int = 2
    connect_ms: int = 100
    timeout: float = 1.0
    """A robot's transport timeout (HTTP) and query timeout (zenoh)."""
    seed: int = 0
    fleet: str = "failover"
    run_dir: Path | None = None


# --------------------------------------------------------------------------------------------
# The processes


class Fleet:
    """A router and W zenoh fleet workers, or W HTTP workers behind HAProxy."""

    def __init__(self, cfg: FailoverConfig, run_dir: Path) -> None:
        self.cfg, self.run_dir = cfg, run_dir
        self.names = [f"w{i}" for i in range(cfg.workers)]
        self.workers: list[ServiceProcess] = []
        self.router: Any = None
        self.proxy: Any = None

    def audit_dir(self, i: int) -> Path:
        return self.run_dir / f"audit-{self.names[i]}"

    def start(self) -> Fleet:
        cfg = self.cfg
        try:
            shared: dict[str, dict[str, Any]] = {
                "watchdog": {"stall": cfg.stall, "rejoin_after": cfg.rejoin_after}}
            if cfg.transport == "zenoh":
                from clients.router import RouterProcess

                self.router = RouterProcess().start()
                shared["zenoh"] = {"connect": [self.router.endpoint], "mode": "client",
                                   "fleet": cfg.fleet, "lease_ms": cfg.lease_ms,
                                   "fleet_settle": cfg.settle}
            self.run_dir.mkdir(parents=True, exist_ok=True)
            config = write_config(self.run_dir / "workers.toml", shared)
            for i, name in enumerate(self.names):
                self.workers.append(ServiceProcess(
                    cfg.bundle, log_dir=self.audit_dir(i),
                    extra_args=["--config", str(config), "--fleet-worker", name]).start())
            if cfg.transport == "http":
                from clients.proxy import HAProxyProcess, HealthChecks

                checks = HealthChecks(inter_ms=cfg.check_inter_ms,
                                      fastinter_ms=cfg.check_fastinter_ms,
                                      timeout_ms=cfg.check_timeout_ms, fall=cfg.fall,
                                      connect_ms=cfg.connect_ms)
                self.proxy = HAProxyProcess([w.url for w in self.workers],
                                            self.run_dir / "haproxy", checks=checks)
                self.proxy.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for w in self.workers:
            if w.proc is not None and w.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(w.proc.pid, signal.SIGCONT)
        for part in (self.proxy, *self.workers, self.router):
            if part is not None:
                part.stop()
        for name, w in zip(self.names, self.workers, strict=False):
            if w.proc is not None and w.proc.stdout is not None:
                with contextlib.suppress(OSError, ValueError):
                    (self.run_dir / f"{name}.log").write_bytes(w.proc.stdout.read())


# --------------------------------------------------------------------------------------------
# Dropping a worker's packets


def _zenoh_local_ports(pid: int, router_port: int) -> list[int]:
    """The local ports of `pid`'s TCP connections to the router (from ss)."""
    out = subprocess.run(["ss", "-tnpH", "state", "established"], capture_output=True,
                         text=True, check=True).stdout
    ports = []
    for line in out.splitlines():
        if f"pid={pid}," not in line:
            continue
        parts = line.split()
        local, peer = parts[2], parts[3]
        if peer.rsplit(":", 1)[-1] == str(router_port):
            ports.append(int(local.rsplit(":", 1)[-1]))
    return ports


@contextlib.contextmanager
def dropped(ports: list[int], tag: str) -> Generator[None, None, None]:
    """iptables DROP of every loopback packet from or to these ports, removed on the way out
    (rules tagged with a comment of this run, so only they are deleted)."""
    rules = [["INPUT", "-i", "lo", "-p", "tcp", flag, str(p), "-m", "comment", "--comment", tag,
              "-j", "DROP"] for p in ports for flag in ("--dport", "--sport")]
    added = []
    try:
        for r in rules:
            subprocess.run(["iptables", "-I", *r], check=True, capture_output=True)
            added.append(r)
        yield
    finally:
        for r in added:
            subprocess.run(["iptables", "-D", *r], check=False, capture_output=True)


def can_drop() -> bool:
    """Whether this process may add iptables rules (root, the binary, the netfilter module)."""
    if os.geteuid() != 0:
        return False
    try:
        return subprocess.run(["iptables", "-S", "INPUT"], capture_output=True,
                              timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


# --------------------------------------------------------------------------------------------
# Watching for the detection


class Detector:
    """When the victim was seen gone: its member token deleted (zenoh), or HAProxy's DOWN."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.gone: dict[str, float] = {}
        self._stop = threading.Event()
        self._session: Any = None
        self._thread: threading.Thread | None = None

    def start(self) -> Detector:
        if self.fleet.cfg.transport == "zenoh":
            import zenoh

            from clients.transport.zenoh import client_config

            self._session = zenoh.open(client_config([self.fleet.router.endpoint],
                                                     mode="client"))
            key = f"{fleet_prefix(self.fleet.cfg.fleet)}/member/*"

            def on(sample: Any) -> None:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self.gone.setdefault(str(sample.key_expr).rsplit("/", 1)[-1],
                                         time.perf_counter())

            self._sub = self._session.liveliness().declare_subscriber(key, on)
        else:
            self._thread = threading.Thread(target=self._poll, daemon=True)
            self._thread.start()
        return self

    def _poll(self) -> None:
        sock = self.fleet.proxy.run_dir / "haproxy.sock"
        while not self._stop.wait(0.005):
            try:
                with socket.socket(socket.AF_UNIX) as s:
                    s.settimeout(0.5)
                    s.connect(str(sock))
                    s.sendall(b"show stat\n")
                    data = b""
                    while chunk := s.recv(65536):
                        data += chunk
            except OSError:
                continue
            rows = csv.DictReader(io.StringIO(data.decode().lstrip("# ")))
            now = time.perf_counter()
            for row in rows:
                if row.get("pxname") == "skeptic_workers" and row.get("status", "").startswith(
                        "DOWN"):
                    self.gone.setdefault(row["svname"], now)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        if self._session is not None:
            self._session.close()


# --------------------------------------------------------------------------------------------
# The robots


@dataclass
class Executed:
    t: int
    at: float
    """When the tick's action was applied (the loop's return)."""
    missed: bool
    fenced: bool
    owner: str | None = None
    epoch: int | None = None
    restarted: bool = False
    radius: float | None = None
    error: str | None = None
    """A miss's cause (RateLoop's Tick.error): a refusal's code, `transport`, `fenced`, or
    None for an answer that came too late."""
    retries: int = 0


@dataclass
class Robot:
    name: str
    episode_id: str
    ticks: list[Executed] = field(default_factory=list)
    fenced_answers: int = 0
    error: str | None = None


def build_request(model: dict[str, Any], episode_id: str, rng: np.random.Generator
                  ) -> dict[str, Any]:
    """A valid step for the bundle /model describes (numpy arrays: the transport encodes)."""
    obs = {}
    for name, o in model["observation"].items():
        lo = 0.0 if o["low"] is None else o["low"]
        hi = lo + 1.0 if o["high"] is None else o["high"]
        if o["dtype"] == "uint8":
            obs[name] = rng.integers(int(lo), int(hi) + 1, size=o["shape"], dtype=np.uint8)
        else:
            obs[name] = rng.uniform(lo, hi, size=o["shape"]).astype(np.float32)
    a = model["action"]
    nominal = rng.uniform(np.asarray(a["low"]), np.asarray(a["high"])).reshape(a["shape"])
    return {"episode_id": episode_id, "t": 0, "observation": obs, "nominal_action": nominal}


def drive(robot: Robot, transport: Transport, request: dict[str, Any], rate: float,
          start: float, end: float, stop: threading.Event | None = None) -> None:
    """One robot's episode on a RateLoop from `start` until `end` (or `stop` is set)."""
    loop = RateLoop(transport, rate, fallback="hold", first_timeout=10.0)
    delay = start - time.perf_counter()
    if delay > 0:
        time.sleep(delay)
    t = 0
    try:
        for attempt in range(FIRST_TRIES):  # the first step waits for the fleet to settle
            try:
                tick = loop.step({**request, "t": 0})
                break
            except TransportError:
                if attempt == FIRST_TRIES - 1:
                    raise
                time.sleep(0.2)
        r = tick.response or {}
        robot.ticks.append(Executed(0, time.perf_counter(), False, False, r.get("owner"),
                                    r.get("epoch")))
        t = 1
        while time.perf_counter() < end and not (stop is not None and stop.is_set()):
            tick = loop.step({**request, "t": t})
            r = tick.response or {}
            robot.ticks.append(Executed(
                t, time.perf_counter(), tick.missed, tick.fenced, r.get("owner"), r.get("epoch"),
                bool(r.get("restarted")), (r.get("diagnostics") or {}).get("radius"),
                tick.error, tick.retries))
            t += 1
    except Exception as e:  # a robot that fails is reported, not hidden
        robot.error = f"{type(e).__name__}: {e}"
    robot.fenced_answers = loop.stats.fenced_answers


# --------------------------------------------------------------------------------------------
# One run


def run(cfg: FailoverConfig) -> dict[str, Any]:
    if cfg.fault == "drop" and not can_drop():
        raise RuntimeError("--fault drop needs root and iptables")
    with tempfile.TemporaryDirectory(prefix="skeptic-failover-") as tmp:
        run_dir = cfg.run_dir or Path(tmp)
        fleet = Fleet(cfg, run_dir)
        try:
            fleet.start()
            if fleet.proxy is not None:  # the stats socket for the detector
                _enable_stats(fleet)
            return _run(cfg, fleet)
        finally:
            fleet.stop()


def _enable_stats(fleet: Fleet) -> None:
    """Restart HAProxy with a stats socket in its run directory (read by Detector)."""
    from clients.proxy import render_haproxy

    p = fleet.proxy
    p.stop()
    p.conf.write_text(render_haproxy(
        p.workers, listen=f"127.0.0.1:{p.port}", run_dir=str(p.run_dir), checks=p.checks,
        global_lines=f"    stats socket {p.run_dir / 'haproxy.sock'} mode 600 level admin"))
    log = p.log_file.open("ab")
    p.proc = subprocess.Popen([p.binary, "-db", "-f", str(p.conf)], stdout=log,
                              stderr=subprocess.STDOUT)
    log.close()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", p.port), 0.5):
            return
        time.sleep(0.05)
    raise TimeoutError("haproxy did not come back")


def _transport(cfg: FailoverConfig, fleet: Fleet, robot: str) -> Transport:
    if cfg.transport == "zenoh":
        return ZenohTransport(fleet.router.endpoint, robot=robot, path="query", mode="client",
                              fleet=cfg.fleet, timeout=cfg.timeout, connect_timeout=20.0)
    return HttpTransport(fleet.proxy.url, timeout=cfg.timeout)


def _run(cfg: FailoverConfig, fleet: Fleet) -> dict[str, Any]:
    with HttpClient(fleet.workers[0].url) as c:
        model = c.model()
    q_max = float(model["effective"]["start_radius"] or model["effective"]["q_max"])
    tag = f"skeptic-failover-{os.getpid()}-{int(time.time())}"
    prefix = f"fo-{int(time.time() * 1000) % 36**6:x}"
    robots = [Robot(f"r{i}", f"{prefix}-r{i}") for i in range(cfg.robots)]
    transports = [_transport(cfg, fleet, r.name) for r in robots]
    detector = Detector(fleet).start()
    rng = np.random.default_rng(cfg.seed)
    period = 1.0 / cfg.rate
    start = time.perf_counter() + 0.5
    end = start + cfg.seconds
    threads = [threading.Thread(target=drive, args=(
        r, tr, build_request(model, r.episode_id, np.random.default_rng([cfg.seed, i])),
        cfg.rate, start + float(rng.uniform(0, period)), end), daemon=True)
        for i, (r, tr) in enumerate(zip(robots, transports, strict=True))]
    events: dict[str, float] = {}
    try:
        for th in threads:
            th.start()
        time.sleep(max(start + cfg.fault_at - time.perf_counter(), 0.0))
        owner_before = [_owner_at(r, time.perf_counter()) for r in robots]
        victim = owner_before[0] or fleet.names[0]
        vi = fleet.names.index(victim)
        pid = fleet.workers[vi].proc.pid  # type: ignore[union-attr]
        ports = ([fleet.workers[vi].port] if cfg.transport == "http"
                 else _zenoh_local_ports(pid, int(fleet.router.endpoint.rsplit(":", 1)[-1])))
        with contextlib.ExitStack() as stack:
            events["fault"] = time.perf_counter()
            if cfg.fault == "kill":
                os.kill(pid, signal.SIGKILL)
            elif cfg.fault == "stop":
                os.kill(pid, signal.SIGSTOP)
            else:
                stack.enter_context(dropped(ports, tag))
                events["fault"] = time.perf_counter()
            if cfg.fault == "stop":
                time.sleep(cfg.cont_after)
                os.kill(pid, signal.SIGCONT)
                events["cont"] = time.perf_counter()
            for th in threads:
                th.join(max(end - time.perf_counter(), 0.0) + 15)
    finally:
        detector.stop()
        for tr in transports:
            with contextlib.suppress(Exception):
                tr.close()
    return report(cfg, fleet, robots, owner_before, victim, events, detector, q_max, period,
                  start + cfg.warmup, ports)


def _owner_at(robot: Robot, at: float) -> str | None:
    ok = [x for x in robot.ticks if not x.missed and x.at < at]
    return ok[-1].owner if ok else None


def audit_check(robot: Robot, records: list[dict[str, Any]], q_max: float) -> dict[str, int]:
    """What the audit says of one robot's episode against what the robot executed: `lost`,
    executed steps whose counted record (service.engine.audit.counted) is missing or another
    owner's; `executed_stale`, answers executed with an epoch below one executed before;
    `twice`, steps written by two owners, and `twice_right` of them whose counted record is the
    executed one; `restarts`, and `restarts_at_q_max` of them at radius q_max."""
    out = dict.fromkeys(("lost", "executed_stale", "twice", "twice_right", "restarts",
                         "restarts_at_q_max"), 0)
    best = counted(records)
    executed = {x.t: x for x in robot.ticks if not x.missed}
    top = -1
    for x in robot.ticks:
        if x.missed or x.epoch is None:
            continue
        out["executed_stale"] += int(x.epoch < top)
        top = max(top, x.epoch)
        if x.restarted:
            out["restarts"] += 1
            out["restarts_at_q_max"] += int(x.radius is not None and math.isclose(
                x.radius, q_max, rel_tol=1e-6))
    for t, x in executed.items():
        rec = best.get(t)
        if rec is None or (rec.get("owner"), rec.get("epoch")) != (x.owner, x.epoch):
            out["lost"] += 1
    for t, rs in double_writes(records).items():
        out["twice"] += 1
        x = executed.get(t)
        out["twice_right"] += int(x is None or (rs[0].get("owner"), rs[0].get("epoch"))
                                  == (x.owner, x.epoch))
    return out


def report(cfg: FailoverConfig, fleet: Fleet, robots: list[Robot], owner_before: list[str | None],
           victim: str, events: dict[str, float], detector: Detector, q_max: float,
           period: float, counted_from: float, ports: list[int]) -> dict[str, Any]:
    fault = events["fault"]
    moved = [i for i, o in enumerate(owner_before) if o == victim]
    unmoved = [i for i, o in enumerate(owner_before) if o is not None and o != victim]
    # the load's own misses: a window before the fault as long as the one after it compared
    window = max(fault - counted_from, period)

    def missed(i: int, lo: float, hi: float) -> list[Executed]:
        return [x for x in robots[i].ticks if x.missed and lo <= x.at - period < hi]

    per_robot = []
    for i in moved:
        r = robots[i]
        after = [x for x in r.ticks if x.at > fault]
        back = next((x for x in after if not x.missed), None)
        # a serving worker again: its answer, or its admission refusing on a loaded host
        reached = next((x for x in after if not x.missed or x.error == "overloaded"), None)
        done = [x.at for x in r.ticks if not x.missed]
        gaps = [b - a for a, b in itertools.pairwise(done) if b > fault and a < fault + 5]
        per_robot.append({
            "robot": r.name,
            "answered_again_ms": None if back is None else round((back.at - fault) * 1e3, 1),
            "reached_again_ms": None if reached is None else round((reached.at - fault) * 1e3,
                                                                   1),
            "worst_stall_ms": round(max(gaps, default=math.nan) * 1e3, 1),
            "missed": sum(x.missed for x in after),
            "missed_until_back": sum(x.missed for x in after if back is None or x.at <= back.at),
            "missed_window": len(missed(i, fault, fault + window)),
            "missed_before": len(missed(i, fault - window, fault)),
            "retries": sum(x.retries for x in after if back is None or x.at <= back.at),
            "new_owner": None if back is None else back.owner,
        })
    # acknowledged (executed) steps: each must be in an audit log, as the record that counts
    checks: collections.Counter[str] = collections.Counter()
    victim_late_lines = 0
    for r in robots:
        records = [rec for w in range(cfg.workers) for rec in read_episode(fleet.audit_dir(w),
                                                                            r.episode_id)]
        checks.update(audit_check(r, records, q_max))
        victim_late_lines += sum(
            1 for rec in records if rec.get("owner") == victim
            and rec["logged_at"] > time.time() - (time.perf_counter() - fault))
    lost, executed_stale = checks["lost"], checks["executed_stale"]
    twice, twice_right = checks["twice"], checks["twice_right"]
    restarts, restarts_at_q_max = checks["restarts"], checks["restarts_at_q_max"]

    def misses(ix: list[int], lo: float = counted_from, hi: float = math.inf) -> list[int]:
        return [len(missed(i, lo, hi)) for i in ix]

    def causes(ix: list[int], lo: float, hi: float) -> dict[str, int]:
        c = collections.Counter(x.error or "late" for i in ix for x in missed(i, lo, hi))
        return dict(sorted(c.items()))
    detect = detector.gone.get(victim)  # HAProxy's server names are the workers' (w0, w1, ...)
    backs = [p["answered_again_ms"] for p in per_robot]
    reach = [p["reached_again_ms"] for p in per_robot]
    return {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "victim": victim,
        "dropped_ports": ports if cfg.fault == "drop" else [],
        "detect_ms": None if detect is None else round((detect - fault) * 1e3, 1),
        "moved_robots": len(moved),
        "moved": per_robot,
        "moved_answered_again_max_ms": None if None in backs else max(backs, default=None),
        "moved_reached_again_max_ms": None if None in reach else max(reach, default=None),
        "moved_worst_stall_max_ms": max((p["worst_stall_ms"] for p in per_robot), default=None),
        "moved_missed_max": max((p["missed"] for p in per_robot), default=0),
        "moved_missed_until_back_max": max((p["missed_until_back"] for p in per_robot),
                                           default=0),
        "moved_missed_window_max": max((p["missed_window"] for p in per_robot), default=0),
        "moved_missed_before_max": max((p["missed_before"] for p in per_robot), default=0),
        "window_s": round(window, 3),
        "unmoved_robots": len(unmoved),
        "unmoved_missed": sum(misses(unmoved)),
        "unmoved_missed_per_robot": misses(unmoved),
        "unmoved_missed_before": sum(misses(unmoved, fault - window, fault)),
        "unmoved_missed_after": sum(misses(unmoved, fault, fault + window)),
        "miss_causes_before": causes(list(range(len(robots))), fault - window, fault),
        "miss_causes_after": causes(list(range(len(robots))), fault, fault + window),
        "unmoved_miss_offsets_ms": sorted(
            round((x.at - fault) * 1e3) for i in unmoved for x in robots[i].ticks
            if x.missed and x.at - period >= counted_from)[:40],
        "executed_ticks": sum(not x.missed for r in robots for x in r.ticks),
        "acknowledged_lost": lost,
        "replaced_owner_answers_executed": executed_stale,
        "replaced_owner_answers_refused": sum(r.fenced_answers for r in robots),
        "written_twice": twice,
        "written_twice_counted_is_executed": twice_right,
        "victim_lines_after_fault": victim_late_lines,
        "restarts": restarts,
        "restarts_at_q_max": restarts_at_q_max,
        "robot_errors": [r.error for r in robots if r.error],
    }


def format_report(r: dict[str, Any]) -> str:
    c = r["config"]
    return "\n".join([
        f"{c['transport']} / {c['fault']}: {c['workers']} workers, {c['robots']} robots at "
        f"{c['rate']:g} Hz; victim {r['victim']} ({r['moved_robots']} robots moved)",
        f"  detected after {r['detect_ms']} ms; every moved robot executing answers again after "
        f"{r['moved_answered_again_max_ms']} ms, reaching a serving worker again (its answer "
        f"or its admission's refusal) after {r['moved_reached_again_max_ms']} ms (worst stall "
        f"{r['moved_worst_stall_max_ms']} ms,"
        f" at most {r['moved_missed_until_back_max']} missed deadlines a moved robot until then,"
        f" {r['moved_missed_window_max']} in the {r['window_s']:g} s from the fault against "
        f"{r['moved_missed_before_max']} in as long before it)",
        f"  unmoved robots ({r['unmoved_robots']}): {r['unmoved_missed_after']} missed deadlines "
        f"in the {r['window_s']:g} s from the fault, {r['unmoved_missed_before']} in as long "
        f"before it ({r['unmoved_missed']} from the warm-up to the end)",
        f"  why ticks were missed, before / after the fault: {r['miss_causes_before']} / "
        f"{r['miss_causes_after']}; load average {r.get('load_average_start')} -> "
        f"{r.get('load_average')}",
        f"  acknowledged steps lost: {r['acknowledged_lost']} of {r['executed_ticks']}; "
        f"replaced owner's answers executed: {r['replaced_owner_answers_executed']} "
        f"(refused by the robots: {r['replaced_owner_answers_refused']})",
        f"  steps written by two owners: {r['written_twice']}, the counted record is the "
        f"executed one in {r['written_twice_counted_is_executed']}; victim's audit lines after "
        f"the fault: {r['victim_lines_after_fault']}",
        f"  restarts {r['restarts']}, at q_max {r['restarts_at_q_max']}; errors: "
        f"{r['robot_errors'] or 'none'}",
    ])


SUMMARY = ("detect_ms", "moved_reached_again_max_ms", "moved_answered_again_max_ms",
           "moved_worst_stall_max_ms",
           "moved_missed_until_back_max", "moved_missed_window_max", "moved_missed_before_max",
           "unmoved_missed_after", "unmoved_missed_before", "acknowledged_lost",
           "replaced_owner_answers_executed")
"""The figures summarised over the runs of one transport and fault (median, worst)."""


def summarize(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per transport and fault: every SUMMARY figure's median and worst (the highest) over its
    runs, and the 1-minute load averages seen at their ends."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["config"]["transport"], r["config"]["fault"]), []).append(r)
    out = []
    for (transport, fault), rs in groups.items():
        row: dict[str, Any] = {"transport": transport, "fault": fault, "runs": len(rs)}
        for k in SUMMARY:
            xs = [float(r[k]) for r in rs if r.get(k) is not None]
            row[k] = None if not xs else {"median": round(float(np.median(xs)), 1),
                                          "worst": round(max(xs), 1)}
        row["load_average_1min"] = [r.get("load_average", [None])[0] for r in rs]
        out.append(row)
    return out


def format_summary(rows: list[dict[str, Any]]) -> str:
    def cell(v: dict[str, float] | None) -> str:
        return "-" if v is None else f"{v['median']:g} / {v['worst']:g}"

    lines = ["median / worst over the runs: " + ", ".join(SUMMARY)]
    for row in rows:
        lines.append(f"{row['transport']} / {row['fault']} ({row['runs']} runs, load "
                     f"{row['load_average_1min']}): "
                     + "; ".join(f"{k} {cell(row[k])}" for k in SUMMARY))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    d = FailoverConfig()
    p = argparse.ArgumentParser(prog="python -m benchmarks.failover", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, default=d.bundle)
    p.add_argument("--transport", choices=TRANSPORTS, default=d.transport)
    p.add_argument("--fault", choices=FAULTS, default=d.fault)
    p.add_argument("--all", action="store_true", help="every fault on both transports")
    p.add_argument("--repeat", type=int, default=1, help="runs of each combination")
    for name in ("workers", "robots", "lease_ms", "check_inter_ms", "check_fastinter_ms",
                 "check_timeout_ms", "fall", "connect_ms", "seed"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(d, name))
    for name in ("rate", "seconds", "fault_at", "cont_after", "warmup", "settle", "stall",
                 "rejoin_after", "timeout"):
        p.add_argument(f"--{name.replace('_', '-')}", type=float, default=getattr(d, name))
    p.add_argument("--run-dir", type=Path, default=None,
                   help="keep the audit logs, the workers' and HAProxy's logs here")
    p.add_argument("--json", type=Path, default=None)
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    combos = ([(t, f) for t in TRANSPORTS for f in FAULTS] if a.all
              else [(a.transport, a.fault)])
    results = []
    for transport, fault in combos:
        for k in range(a.repeat):
            if fault == "drop" and not can_drop():
                print(f"{transport} / drop: skipped (needs root and iptables)")
                continue
            cfg = FailoverConfig(
                bundle=a.bundle, transport=transport, fault=fault, workers=a.workers,
                robots=a.robots, rate=a.rate, seconds=a.seconds, fault_at=a.fault_at,
                cont_after=a.cont_after, warmup=a.warmup, lease_ms=a.lease_ms,
                settle=a.settle, stall=a.stall, rejoin_after=a.rejoin_after,
                check_inter_ms=a.check_inter_ms, check_fastinter_ms=a.check_fastinter_ms,
                check_timeout_ms=a.check_timeout_ms,
                fall=a.fall, connect_ms=a.connect_ms, timeout=a.timeout, seed=a.seed + k,
                run_dir=None if a.run_dir is None else a.run_dir / f"{transport}-{fault}-{k}")
            start_load = [round(x, 2) for x in os.getloadavg()]
            res = run(cfg)
            res["load_average_start"] = start_load
            res["load_average"] = [round(x, 2) for x in os.getloadavg()]
            results.append(res)
            print(format_report(res), flush=True)
    summary = summarize(results)
    if a.repeat > 1 or a.all:
        print(format_summary(summary), flush=True)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"summary": summary, "runs": results}, indent=2) + "\n")
        print(f"wrote {a.json}")
    bad = [r for r in results if r["acknowledged_lost"] or r["replaced_owner_answers_executed"]]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
