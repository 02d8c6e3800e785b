"""Step latency of every filter, in process and over HTTP, measured side by side in one run.

`python -m benchmarks.step_latency --bundle PATH [--steps 300] [--warmup 30] [--episodes-len 50]
[--seed 0] [--json OUT] [--threads 1] [--no-audit-log]`

Nine lanes run round robin, one step of each per round in a fresh random order every round (so
no lane always follows the same one and inherits its cache state), so machine noise lands on all
of them alike: the three filters in process (`SafetyFilter.step`
driven the way the service's episode store drives it: state carried across steps, a fresh
episode every --episodes-len steps) and the three filters over HTTP to a real `python -m service`
subprocess, once as JSON with base64-packed arrays and once as msgpack. Every lane sees the same
random (valid) observation and nominal action in a round. HTTP times are client-measured round
trips of `HttpClient.step` (encode, send, serve, decode); the server's own `latency_ms` (parse,
validate, filter; not the audit write) is kept beside them, and a tenth lane times `GET
/health/live` as the floor of the HTTP stack. Afterwards every network call on the step path, and
the wire encode/parse work, is timed on its own (interleaved too), so a missed target can be
attributed.

The targets checked (docs/design.md, Targets): pessimistic p50 <= 10 ms in process, HTTP adds
<= 2 ms p50 (HTTP p50 - in-process p50, every filter), pessimistic / latentsafe <= 1.5 (p50, in
process).
"""

from __future__ import annotations

import abc
import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.bundle.loader import Bundle, SessionOptions
from service.bundle.manifest import Manifest
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from service.core.state import FilterState
from service.wire.schema import FILTERS

__all__ = [
    "TARGETS",
    "InProcessLane",
    "Lane",
    "cpu_info",
    "load_filter",
    "machine_info",
    "main",
    "measure_in_process",
    "profile_networks",
    "random_action",
    "random_observation",
    "run_lanes",
    "stats",
]

MODES: tuple[str, ...] = tuple(FILTERS)
"""Every filter the runtime knows; a run measures the ones its bundle supports."""
TARGETS = {"pessimistic_p50_ms": 10.0, "http_adds_p50_ms": 2.0, "ratio_p50": 1.5}


# --------------------------------------------------------------------------------------------
# Inputs


def random_observation(manifest: Manifest, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A valid observation: uint8 images uniform in [0, 255], floats uniform in [low, high]."""
    obs: dict[str, np.ndarray] = {}
    for o in manifest.observation:
        if o.dtype == "uint8":
            obs[o.name] = rng.integers(0, 256, size=o.shape, dtype=np.uint8)
        else:
            lo = -1.0 if o.low is None else o.low
            hi = 1.0 if o.high is None else o.high
            obs[o.name] = rng.uniform(lo, hi, size=o.shape).astype(np.float32)
    return obs


def random_action(manifest: Manifest, rng: np.random.Generator) -> np.ndarray:
    a = manifest.action
    lo, hi = np.asarray(a.low, dtype=np.float64), np.asarray(a.high, dtype=np.float64)
    # float32 rounding of a uniform draw can land a hair outside the box; clip so it is valid.
    x = np.clip(rng.uniform(lo, hi).astype(np.float32), lo, hi).astype(np.float32)
    return x.reshape(a.shape)


# --------------------------------------------------------------------------------------------
# Lanes: one (filter, transport) pair each, stepped round robin


@dataclass
class Sample:
    ms: float
    server_ms: float | None
    intervened: bool


class Lane(abc.ABC):
    """One filter over one transport; `step` returns the wall time it took."""

    mode: str
    transport: str

    @abc.abstractmethod
    def step(self, t: int, obs: dict[str, np.ndarray], nominal: np.ndarray) -> Sample:
        """Send one step and time it."""

    def close(self) -> None:  # noqa: B027 - optional hook, most lanes have nothing to close
        """Untimed clean-up (ending open episodes)."""


class InProcessLane(Lane):
    """`SafetyFilter.step` as the episode store calls it: anchor at t = 0, executed = None."""

    transport = "in_process"

    def __init__(self, safety: SafetyFilter, mode: str) -> None:
        self.safety = safety
        self.mode = mode
        self.state: FilterState | None = None

    def step(self, t: int, obs: dict[str, np.ndarray], nominal: np.ndarray) -> Sample:
        state = None if t == 0 else self.state
        t0 = time.perf_counter()
        decision, self.state = self.safety.step(state, obs, nominal, self.mode, anchor=t == 0)
        ms = (time.perf_counter() - t0) * 1e3
        return Sample(ms, None, decision.intervened)


class HttpLane(Lane):
    """`HttpClient.step` round trips to the service; a new episode id every episode."""

    def __init__(self, client: Any, mode: str, transport: str, prefix: str) -> None:
        self.client = client
        self.mode = mode
        self.transport = transport
        self.prefix = prefix
        self.episode = -1
        self.open: str | None = None

    def step(self, t: int, obs: dict[str, np.ndarray], nominal: np.ndarray) -> Sample:
        if t == 0:
            self.close()
            self.episode += 1
            self.open = f"{self.prefix}-{self.mode}-{self.transport}-{self.episode}"
        assert self.open is not None
        t0 = time.perf_counter()
        r = self.client.step(self.open, t, obs, nominal, filter=self.mode)
        ms = (time.perf_counter() - t0) * 1e3
        return Sample(ms, float(r["latency_ms"]), bool(r["intervened"]))

    def close(self) -> None:
        if self.open is not None:
            self.client.end(self.open)
            self.open = None


class FloorLane(Lane):
    """`GET /health/live`: what the HTTP stack costs with no body and no filter behind it."""

    mode = "floor"
    transport = "http_floor"

    def __init__(self, client: Any) -> None:
        self.client = client

    def step(self, t: int, obs: dict[str, np.ndarray], nominal: np.ndarray) -> Sample:
        t0 = time.perf_counter()
        r = self.client.http.get("/health/live")
        ms = (time.perf_counter() - t0) * 1e3
        r.raise_for_status()
        return Sample(ms, None, False)


@dataclass
class LaneResult:
    mode: str
    transport: str
    ms: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    interventions: int = 0


def _progress(iterable: Iterable[int], total: int, desc: str, show: bool) -> Iterator[int]:
    if not show:
        yield from iterable
        return
    try:
        from tqdm import tqdm
    except ImportError:
        for i in iterable:
            if i % 50 == 0:
                print(f"{desc}: {i}/{total}", file=sys.stderr, flush=True)
            yield i
        return
    yield from tqdm(iterable, total=total, desc=desc, file=sys.stderr, leave=False,
                    mininterval=2.0)


def run_lanes(
    lanes: Sequence[Lane],
    manifest: Manifest,
    *,
    steps: int,
    warmup: int,
    episode_len: int,
    seed: int = 0,
    progress: bool = False,
) -> list[LaneResult]:
    """Step every lane once per round in a random order; keep the rounds after the warm-up."""
    if episode_len < 1:
        raise ValueError("episode_len must be >= 1")
    rng = np.random.default_rng(seed)
    order_rng = np.random.default_rng(seed + 1)
    results = [LaneResult(lane.mode, lane.transport) for lane in lanes]
    total = warmup + steps
    try:
        for i in _progress(range(total), total, "steps", progress):
            t = i % episode_len
            obs = random_observation(manifest, rng)
            nominal = random_action(manifest, rng)
            for k in order_rng.permutation(len(lanes)):
                s = lanes[k].step(t, obs, nominal)
                if i >= warmup:
                    res = results[k]
                    res.ms.append(s.ms)
                    if s.server_ms is not None:
                        res.server_ms.append(s.server_ms)
                    res.interventions += int(s.intervened)
    finally:
        for lane in lanes:
            lane.close()
    return results


def load_filter(bundle_dir: Path | str, threads: int = 1) -> tuple[Bundle, SafetyFilter]:
    """The bundle and filter with the settings `python -m service` uses by default."""
    bundle = Bundle.load(bundle_dir, SessionOptions(intra_op_threads=threads))
    settings = FilterSettings.from_defaults(bundle.manifest.filter)
    return bundle, SafetyFilter(LatentModel(bundle), settings)


def stats(xs: Sequence[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=np.float64)
    if a.size == 0:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "mean": float("nan"),
                "min": float("nan"), "max": float("nan")}
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def measure_in_process(
    bundle_dir: Path | str,
    *,
    steps: int = 300,
    warmup: int = 30,
    episode_len: int = 50,
    seed: int = 0,
    threads: int = 1,
) -> dict[str, dict[str, float]]:
    """In-process step latency only (no service): {filter: stats in ms, plus intervention rate}."""
    bundle, safety = load_filter(bundle_dir, threads)
    lanes = [InProcessLane(safety, m) for m in safety.available()]
    res = run_lanes(lanes, bundle.manifest, steps=steps, warmup=warmup,
                    episode_len=episode_len, seed=seed)
    return {r.mode: {**stats(r.ms), "intervention_rate": r.interventions / max(len(r.ms), 1)}
            for r in res}


# --------------------------------------------------------------------------------------------
# Per-network profile


def _call_specs(bundle: Bundle, rng: np.random.Generator) -> dict[str, Callable[[], object]]:
    """Every network call a step makes, with random inputs of the right shapes."""
    m = bundle.manifest
    D, S, E, F = (m.latent.deter_size, m.latent.stoch_size, m.latent.embed_size,
                  m.latent.feat_size)
    R = m.filter.pgd_restarts
    obs = {k: v[None] for k, v in random_observation(m, rng).items()}

    def f32(*shape: int) -> np.ndarray:
        return rng.standard_normal(shape).astype(np.float32)

    a = random_action(m, rng).reshape(1, -1)
    dyn = {"h": f32(1, D), "s": f32(1, S), "action": a}
    post = {"h": f32(1, D), "embed": f32(1, E)}
    v1, vR, pol = {"feat": f32(1, F)}, {"feat": f32(R, F)}, {"feat": f32(1, F)}
    v4R = {"feat": f32(4 * R, F)}
    s = bundle.sessions
    return {
        "encoder": lambda: s["encoder"].run(None, obs),
        "dynamics": lambda: s["dynamics"].run(None, dyn),
        "posterior": lambda: s["posterior"].run(None, post),
        "value (batch 1)": lambda: s["value"].run(None, v1),
        f"value (batch {R})": lambda: s["value"].run(None, vR),
        "policy": lambda: s["policy"].run(None, pol),
        f"value (batch {4 * R}, what-if: 4x the restarts)": lambda: s["value"].run(None, v4R),
    }


def profile_networks(
    bundle: Bundle, safety: SafetyFilter, *, reps: int = 300, seed: int = 0,
    progress: bool = False,
) -> dict[str, dict[str, float]]:
    """p50/p99 of each network call alone, and of one whole PGD solve at r = q_max."""
    rng = np.random.default_rng(seed + 7)
    calls = _call_specs(bundle, rng)
    F = bundle.manifest.latent.feat_size
    center = rng.standard_normal(F).astype(np.float32)
    q_max = bundle.manifest.filter.q_max
    calls["PGD solve (r = q_max)"] = lambda: safety.pgd(center, q_max)
    names = list(calls)
    times: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(10):
        for fn in calls.values():
            fn()
    for i in _progress(range(reps), reps, "profile", progress):
        for j in range(len(names)):
            name = names[(i + j) % len(names)]
            t0 = time.perf_counter()
            calls[name]()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {n: stats(v) for n, v in times.items()}


def profile_wire(
    manifest: Manifest, *, reps: int = 300, seed: int = 0
) -> dict[str, dict[str, float]]:
    """The serialisation work around a step, alone: client encode, server parse + validate,
    response encode, audit line. Separates what HTTP adds in Python from transport and framework.
    """
    from service.wire.codec import encode_body
    from service.wire.names import MSGPACK_TYPE
    from service.wire.schema import encode_array
    from service.wire.step_codec import parse_step_request
    from service.wire.validation import check_step

    rng = np.random.default_rng(seed + 11)
    obs = random_observation(manifest, rng)
    nominal = random_action(manifest, rng)
    A = manifest.action.size

    def body(binary: bool) -> dict[str, Any]:
        return {"episode_id": "bench", "t": 1, "filter": "pessimistic",
                "observation": {k: encode_array(v, binary=binary) for k, v in obs.items()},
                "nominal_action": nominal.astype(float).tolist()}

    raw = {"json": encode_body(body(False)), "msgpack": encode_body(body(True), MSGPACK_TYPE)}
    response = {
        "episode_id": "bench", "t": 1, "action": [0.1] * A, "intervened": True,
        "source": "safety", "restarted": False, "gap": False, "latency_ms": 1.234,
        "bundle": manifest.name, "bundle_version": manifest.version,
        "diagnostics": {"prediction_error": 1.2, "alpha": 0.2, "quantile": None, "radius": 2.0,
                        "value": 0.5, "pessimistic_value": 0.4, "threshold": 0.5,
                        "filter": "pessimistic", "pgd_iterations": 20},
    }
    audit = {"logged_at": time.time(), "t": 1, "nominal_action": [0.1] * A,
             "executed_action": None, "err": 0, "response": response}
    calls: dict[str, Callable[[], object]] = {
        "client encode (JSON, base64)": lambda: encode_body(body(False)),
        "client encode (msgpack)": lambda: encode_body(body(True), MSGPACK_TYPE),
        "server parse + validate (JSON)": lambda: check_step(
            parse_step_request(raw["json"], "application/json"), manifest),
        "server parse + validate (msgpack)": lambda: check_step(
            parse_step_request(raw["msgpack"], MSGPACK_TYPE), manifest),
        "response encode (JSON)": lambda: encode_body(response),
        "audit line (json.dumps)": lambda: json.dumps(audit, allow_nan=False),
    }
    names = list(calls)
    times: dict[str, list[float]] = {n: [] for n in names}
    for fn in calls.values():
        fn()
    for i in range(reps):
        for j in range(len(names)):
            name = names[(i + j) % len(names)]
            t0 = time.perf_counter()
            calls[name]()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {n: stats(v) for n, v in times.items()}


def predicted_steps(profile: dict[str, dict[str, float]], manifest: Manifest,
                    rates: dict[str, float]) -> dict[str, float]:
    """Sum of the calls a non-anchor step makes (p50s): what the step costs without Python."""
    R, K = manifest.filter.pgd_restarts, manifest.filter.pgd_steps
    p = {k: v["p50"] for k, v in profile.items()}
    common = p["encoder"] + 2 * p["dynamics"] + p["posterior"]
    return {
        "none": common + p["value (batch 1)"],
        "latentsafe": common + p["value (batch 1)"] + rates.get("latentsafe", 0.0) * p["policy"],
        "pessimistic": common + (K + 1) * p[f"value (batch {R})"]
        + rates.get("pessimistic", 0.0) * p["policy"],
    }


# --------------------------------------------------------------------------------------------
# The whole benchmark


SIMD_LEVELS = (("amx_tile", "amx"), ("avx512f", "avx512"), ("avx2", "avx2"), ("sse4_2", "sse4.2"))
"""cpuinfo flag -> the name a result gives the widest vector unit: the same model name
("AMD EPYC") covers hosts whose encoders differ twofold in speed."""


def cpu_info(cpuinfo: str) -> dict[str, Any]:
    """The first processor's model name, family and model numbers and SIMD level, from the
    text of /proc/cpuinfo (fields absent: "unknown" / None)."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor's block is enough
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags = set(fields.get("flags", "").split())
    simd = next((name for flag, name in SIMD_LEVELS if flag in flags), None)

    def number(key: str) -> int | None:
        value = fields.get(key, "")
        return int(value) if value.isdigit() else None

    return {"cpu": fields.get("model name", "unknown"), "cpu_family": number("cpu family"),
            "cpu_model": number("model"), "simd": simd}


def machine_info() -> dict[str, Any]:
    import onnxruntime

    try:
        cpu = cpu_info(Path("/proc/cpuinfo").read_text())
    except OSError:
        cpu = cpu_info("")
    return {
        "nproc": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        **cpu,
        "python": platform.python_version(),
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def run_benchmark(
    bundle_dir: Path,
    *,
    steps: int,
    warmup: int,
    episode_len: int,
    seed: int,
    threads: int,
    audit_log: bool,
    http: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    machine = machine_info()
    bundle, safety = load_filter(bundle_dir, threads)
    m = bundle.manifest
    modes = safety.available()
    lanes: list[Lane] = [InProcessLane(safety, mode) for mode in modes]
    service = None
    clients: list[Any] = []
    with tempfile.TemporaryDirectory(prefix="skeptic-bench-") as logs:
        try:
            if http:
                from clients.http import HttpClient
                from clients.launch import ServiceProcess

                extra = ["--threads", str(threads), "--max-episodes", "1024"]
                service = ServiceProcess(bundle_dir, log_dir=logs if audit_log else None,
                                         extra_args=extra).start()
                for transport, kw in (("http_json", {"packed_arrays": True}),
                                      ("http_msgpack", {"msgpack": True})):
                    c = HttpClient(service.url, **kw)
                    clients.append(c)
                    lanes += [HttpLane(c, mode, transport, f"bench{seed}") for mode in modes]
                lanes.append(FloorLane(clients[0]))
            results = run_lanes(lanes, m, steps=steps, warmup=warmup, episode_len=episode_len,
                                seed=seed, progress=progress)
        finally:
            for c in clients:
                c.close()
            if service is not None:
                service.stop()
    profile = profile_networks(bundle, safety, reps=steps, seed=seed, progress=progress)
    wire = profile_wire(m, reps=steps, seed=seed)

    table: dict[str, dict[str, Any]] = {}
    floor = None
    for r in results:
        if r.transport == "http_floor":
            floor = stats(r.ms)
            continue
        entry = table.setdefault(r.mode, {})
        entry[r.transport] = stats(r.ms)
        entry[r.transport]["intervention_rate"] = r.interventions / max(len(r.ms), 1)
        if r.server_ms:
            entry[r.transport]["server_latency_ms"] = stats(r.server_ms)
    for entry in table.values():
        base = entry["in_process"]["p50"]
        entry["http_adds_p50_ms"] = {t: entry[t]["p50"] - base for t in entry
                                     if t.startswith("http_")}
    rates = {mode: table[mode]["in_process"]["intervention_rate"] for mode in modes}
    ratio = table["pessimistic"]["in_process"]["p50"] / table["latentsafe"]["in_process"]["p50"]
    adds = [v for mode in modes for v in table[mode]["http_adds_p50_ms"].values()]
    adds_json = [table[mode]["http_adds_p50_ms"].get("http_json", float("nan")) for mode in modes]
    pess = table["pessimistic"]["in_process"]["p50"]
    targets = {
        "pessimistic_p50_ms": {"value": pess, "target": TARGETS["pessimistic_p50_ms"],
                               "holds": pess <= TARGETS["pessimistic_p50_ms"]},
        "ratio_p50": {"value": ratio, "target": TARGETS["ratio_p50"],
                      "holds": ratio <= TARGETS["ratio_p50"]},
    }
    if http:
        targets["http_adds_p50_ms"] = {
            "value": max(adds), "value_json": max(adds_json), "target": TARGETS["http_adds_p50_ms"],
            "holds": max(adds) <= TARGETS["http_adds_p50_ms"],
        }
    return {
        "bundle": {"path": str(bundle_dir), "name": m.name, "version": m.version,
                   "feat_size": m.latent.feat_size, "pgd_steps": m.filter.pgd_steps,
                   "pgd_restarts": m.filter.pgd_restarts, "q_max": m.filter.q_max,
                   "delta": m.filter.delta,
                   "bytes": sum(f.stat().st_size for f in Path(bundle_dir).iterdir()
                                if f.is_file())},
        "config": {"steps": steps, "warmup": warmup, "episode_len": episode_len, "seed": seed,
                   "threads": threads, "audit_log": audit_log, "http": http},
        "machine": machine | {"loadavg_end": machine_info()["loadavg"]},
        "filters": table,
        "ratio_pessimistic_latentsafe_p50": ratio,
        "targets": targets,
        "http_floor_ms": floor,
        "profile": profile,
        "wire_profile": wire,
        "predicted_step_p50_ms": predicted_steps(profile, m, rates),
    }


def _load(x: list[float] | None) -> str:
    return "?" if not x else f"{x[0]:.2f}"


def _ms(s: dict[str, float] | None) -> str:
    return "-" if s is None else f"{s['p50']:.2f} / {s['p99']:.2f}"


def render_markdown(res: dict[str, Any]) -> str:
    b, out = res["bundle"], []
    out.append(f"Bundle `{b['name']}` ({b['bytes'] / 1e6:.2f} MB, feat {b['feat_size']}, "
               f"PGD {b['pgd_steps']} steps x {b['pgd_restarts']} restarts, q_max {b['q_max']}, "
               f"delta {b['delta']:.4g}); {res['config']['steps']} steps per lane after "
               f"{res['config']['warmup']} warm-up, episodes of {res['config']['episode_len']}, "
               f"{res['config']['threads']} onnxruntime thread(s), audit log "
               f"{'on' if res['config']['audit_log'] else 'off'}; load average "
               f"{_load(res['machine'].get('loadavg'))} at the start, "
               f"{_load(res['machine'].get('loadavg_end'))} at the end.\n")
    out.append("| filter | in-process p50 / p99 ms | HTTP JSON p50 / p99 | HTTP msgpack p50 / p99 "
               "| HTTP adds (p50) JSON / msgpack | interventions |")
    out.append("| --- | --- | --- | --- | --- | --- |")
    for mode in res["filters"]:
        e = res["filters"][mode]
        adds = e["http_adds_p50_ms"]
        add_s = " / ".join(f"{adds[t]:+.2f}" for t in ("http_json", "http_msgpack") if t in adds)
        out.append(f"| {mode} | {_ms(e['in_process'])} | {_ms(e.get('http_json'))} | "
                   f"{_ms(e.get('http_msgpack'))} | {add_s or '-'} | "
                   f"{100 * e['in_process']['intervention_rate']:.0f}% |")
    if res["config"]["http"]:
        out.append("\nServer-side `latency_ms` (parse, validate, filter) vs the client round "
                   "trip:\n")
        out.append("| filter | server p50 JSON / msgpack | round trip - server (p50) "
                   "JSON / msgpack |")
        out.append("| --- | --- | --- |")
        for mode in res["filters"]:
            e = res["filters"][mode]
            srv = [e[t]["server_latency_ms"]["p50"] for t in ("http_json", "http_msgpack")]
            rt = [e[t]["p50"] for t in ("http_json", "http_msgpack")]
            out.append(f"| {mode} | {srv[0]:.2f} / {srv[1]:.2f} | "
                       f"{rt[0] - srv[0]:.2f} / {rt[1] - srv[1]:.2f} |")
    if res.get("http_floor_ms"):
        out.append(f"\nHTTP floor, `GET /health/live` round trip: "
                   f"{_ms(res['http_floor_ms'])} ms (p50 / p99).")
    out.append(f"\npessimistic / latentsafe (p50, in process): "
               f"{res['ratio_pessimistic_latentsafe_p50']:.2f}x\n")
    out.append("| target (docs/design.md, Targets) | measured | holds |")
    out.append("| --- | --- | --- |")
    t = res["targets"]
    out.append(f"| pessimistic p50 <= 10 ms in process | {t['pessimistic_p50_ms']['value']:.2f} ms "
               f"| {'yes' if t['pessimistic_p50_ms']['holds'] else 'NO'} |")
    if "http_adds_p50_ms" in t:
        h = t["http_adds_p50_ms"]
        out.append(f"| HTTP adds <= 2 ms p50 (worst filter) | {h['value']:.2f} ms (JSON "
                   f"{h['value_json']:.2f}) | {'yes' if h['holds'] else 'NO'} |")
    out.append(f"| pessimistic / latentsafe <= 1.5x | {t['ratio_p50']['value']:.2f}x | "
               f"{'yes' if t['ratio_p50']['holds'] else 'NO'} |")
    out.append("\nPer-network profile (each call alone, interleaved; ms):\n")
    out.append("| call | p50 | p99 |")
    out.append("| --- | --- | --- |")
    for name, s in res["profile"].items():
        out.append(f"| {name} | {s['p50']:.3f} | {s['p99']:.3f} |")
    out.append("\nWire work around a step (each alone; ms):\n")
    out.append("| work | p50 | p99 |")
    out.append("| --- | --- | --- |")
    for name, s in res["wire_profile"].items():
        out.append(f"| {name} | {s['p50']:.3f} | {s['p99']:.3f} |")
    pred = res["predicted_step_p50_ms"]
    out.append("\nSum of a non-anchor step's calls (p50s) vs the measured in-process p50:\n")
    out.append("| filter | sum of calls | measured | rest (Python, numpy, cache effects) |")
    out.append("| --- | --- | --- | --- |")
    for mode in res["filters"]:
        meas = res["filters"][mode]["in_process"]["p50"]
        if mode not in pred:  # the baselines' calls are not in the method's call model
            out.append(f"| {mode} | - | {meas:.2f} | - |")
            continue
        out.append(f"| {mode} | {pred[mode]:.2f} | {meas:.2f} | {meas - pred[mode]:+.2f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.step_latency",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=300, help="measured steps per lane")
    ap.add_argument("--warmup", type=int, default=30, help="discarded rounds first")
    ap.add_argument("--episodes-len", type=int, default=50, dest="episode_len",
                    help="steps per episode before a fresh one starts")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="write the full result here")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    ap.add_argument("--no-audit-log", action="store_true",
                    help="run the service without --log-dir (default: audit log in a temp dir)")
    ap.add_argument("--no-http", action="store_true", help="in-process lanes only")
    a = ap.parse_args(argv)
    if not (a.bundle / "manifest.json").is_file():
        ap.error(f"{a.bundle} is not a bundle folder (no manifest.json)")
    if a.steps < 1 or a.warmup < 0 or a.episode_len < 1 or a.threads < 1:
        ap.error("--steps, --episodes-len and --threads must be >= 1, --warmup >= 0")
    res = run_benchmark(a.bundle, steps=a.steps, warmup=a.warmup, episode_len=a.episode_len,
                        seed=a.seed, threads=a.threads, audit_log=not a.no_audit_log,
                        http=not a.no_http)
    print(render_markdown(res))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
