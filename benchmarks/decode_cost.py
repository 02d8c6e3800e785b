"""What the service's body decoder costs per request, alone: bytes in, checked step out.

`python -m benchmarks.decode_cost --bundle PATH [--reps 2000] [--seed 0] [--baseline REV]
[--forms packed|all] [--clock cpu|wall] [--hostile REPS] [--json OUT]`

Times, on one valid random request of the bundle in four forms (JSON with base64-packed arrays,
msgpack with raw bytes, and both with nested lists; `--forms packed`: the first two only):
`decode_body` (the clients' strict untyped parse, service/wire/codec.py), `parse_step_request`
(the service's msgspec decode into its structs, service/wire/step_codec.py), and what the
service runs for a step: `StepCodec`, the decode and the bundle's checks. All calls run
interleaved, in a fresh seeded order every round, so machine noise and garbage collection land
on all of them alike. With --baseline, the service's step decoder as of a git revision is timed
in the same loop (before the msgspec codec: `QuickStep`, else parse_step_request and
`StepChecker`), so a change to the decoder is measured against the previous one under the same
machine load. --hostile times 4 MB bodies of tiny items (the most work per byte), orjson alone
against decode_body.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import random
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.step_latency import random_action, random_observation, stats
from service.bundle.manifest import Manifest, read_manifest
from service.wire.codec import decode_body, encode_body
from service.wire.names import JSON_TYPE, MSGPACK_TYPE
from service.wire.schema import MAX_BODY_BYTES, encode_array
from service.wire.step_codec import StepCodec, parse_step_request


@dataclass(frozen=True)
class DecodeCostConfig:
    bundle: Path
    reps: int = 2000
    seed: int = 0
    baseline: str | None = None
    """A git revision whose decoder is timed beside the current one."""
    clock: str = "cpu"
    json_out: Path | None = None
    forms: str = "all"
    """all, or packed (the two forms with packed arrays: nested lists take milliseconds)."""


def service_decoder_at(rev: str, manifest: Manifest) -> Callable[[bytes, str], object]:
    """The service's step decoder as of a git revision, `(body, content type) -> checked step`,
    from that revision's wire modules (each importing the others of its revision)."""
    wire = "service/wire"
    if _source_at(rev, f"{wire}/codec.py") is None:
        raise SystemExit(f"{rev} has no {wire}/codec.py (a revision before the wire package)")
    codec = _module_at(rev, f"{wire}/codec.py", "codec")
    with _module_as("service.wire.codec", codec):
        schema = _module_at(rev, f"{wire}/schema.py", "schema")
        with _module_as("service.wire.schema", schema):
            validation = _module_at(rev, f"{wire}/validation.py", "validation")
            with _module_as("service.wire.validation", validation):
                if _source_at(rev, f"{wire}/step_codec.py") is not None:
                    return _module_at(rev, f"{wire}/step_codec.py", "step_codec").StepCodec(
                        manifest, MAX_BODY_BYTES)
                checker = validation.StepChecker(manifest)
                if _source_at(rev, f"{wire}/quick_step.py") is None:
                    return lambda raw, ctype: checker(schema.parse_step_request(raw, ctype))
                quick = _module_at(rev, f"{wire}/quick_step.py", "quick_step").QuickStep(
                    manifest)
    return lambda raw, ctype: (quick(raw, ctype, MAX_BODY_BYTES)
                               or checker(schema.parse_step_request(raw, ctype)))


@contextlib.contextmanager
def _module_as(name: str, module: types.ModuleType) -> Iterator[None]:
    """`import name` gives `module` meanwhile (only while a revision's source is executed)."""
    current = sys.modules.get(name)
    sys.modules[name] = module
    try:
        yield
    finally:
        if current is None:
            del sys.modules[name]
        else:
            sys.modules[name] = current


def _source_at(rev: str, path: str) -> str | None:
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=root, capture_output=True,
                       text=True)
    return r.stdout if r.returncode == 0 else None


def _module_at(rev: str, path: str, name: str) -> types.ModuleType:
    src = _source_at(rev, path)
    if src is None:
        raise SystemExit(f"{rev} has no {path}")
    spec = importlib.util.spec_from_loader(f"{name}_at_{rev}", loader=None)
    assert spec is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # pydantic resolves the module's annotations through it
    exec(compile(src, f"{rev}:{path}", "exec"), mod.__dict__)
    return mod


def bodies(manifest: Manifest, seed: int) -> dict[str, tuple[bytes, str]]:
    """One valid request in the four forms a client may send, with its content type."""
    rng = np.random.default_rng(seed)
    obs = random_observation(manifest, rng)
    nominal = random_action(manifest, rng).astype(float).tolist()

    def doc(packed: bool, binary: bool) -> dict[str, Any]:
        o = {k: encode_array(v, binary=binary) if packed else v.tolist() for k, v in obs.items()}
        return {"episode_id": "bench", "t": 1, "filter": "pessimistic", "observation": o,
                "nominal_action": nominal}

    return {
        "JSON, base64 arrays": (encode_body(doc(True, False)), JSON_TYPE),
        "msgpack, raw-byte arrays": (encode_body(doc(True, True), MSGPACK_TYPE), MSGPACK_TYPE),
        "JSON, nested lists": (encode_body(doc(False, False)), JSON_TYPE),
        "msgpack, nested lists": (encode_body(doc(False, True), MSGPACK_TYPE), MSGPACK_TYPE),
    }


CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.process_time, "wall": time.perf_counter}
"""cpu (the default): this process's CPU time, which on a shared machine leaves out the time
slices other processes take in the middle of a call; wall: elapsed time."""


def measure(cfg: DecodeCostConfig) -> dict[str, Any]:
    clock = CLOCKS[cfg.clock]
    manifest = read_manifest(cfg.bundle)
    forms = bodies(manifest, cfg.seed)
    calls: dict[str, Callable[[], object]] = {}
    old = service_decoder_at(cfg.baseline, manifest) if cfg.baseline else None
    codec = StepCodec(manifest, MAX_BODY_BYTES)
    if cfg.forms == "packed":
        forms = {form: v for form, v in forms.items() if "nested" not in form}
    for form, (raw, ctype) in forms.items():
        calls[f"decode_body ({form})"] = lambda raw=raw, ctype=ctype: decode_body(raw, ctype)
        calls[f"parse_step_request ({form})"] = (
            lambda raw=raw, ctype=ctype: parse_step_request(raw, ctype))
        calls[f"the service's StepCodec ({form})"] = (
            lambda raw=raw, ctype=ctype: codec(raw, ctype))
        if old is not None:
            calls[f"the service's at {cfg.baseline} ({form})"] = (
                lambda raw=raw, ctype=ctype: old(raw, ctype))
    names = list(calls)
    times: dict[str, list[float]] = {n: [] for n in names}
    for fn in calls.values():
        for _ in range(20):
            fn()
    rng = random.Random(cfg.seed)
    for _ in range(cfg.reps):
        # a fresh order every round: a call never always follows the same one, and so never
        # always pays for the garbage collection a heavy predecessor's allocations trigger
        rng.shuffle(names)
        for name in names:
            t0 = clock()
            calls[name]()
            times[name].append((clock() - t0) * 1e6)
    return {
        "bundle": f"{manifest.name} {manifest.version}",
        "reps": cfg.reps,
        "baseline": cfg.baseline,
        "clock": cfg.clock,
        "unit": "us",
        "body_bytes": {form: len(raw) for form, (raw, _) in forms.items()},
        "timings": {n: stats(v) for n, v in times.items()},
    }


def hostile_bodies(size: int = MAX_BODY_BYTES) -> dict[str, bytes]:
    """Bodies of the largest accepted size made of the smallest items: what an attacker sends to
    make the decoder work hardest per byte."""
    return {
        "list of {}": b"[" + b"{}," * (size // 3 - 1) + b"{}]",
        "list of {} and 1": b"[" + b"{},1," * (size // 5 - 1) + b"{}]",
        "list of []": b"[" + b"[]," * (size // 3 - 1) + b"[]]",
        "list of 0": b"[" + b"0," * (size // 2 - 1) + b"0]",
        "list of {\"a\":0}": b"[" + b'{"a":0},' * (size // 8 - 1) + b'{"a":0}]',
        "object of 340k keys": b"{" + b",".join(b'"k%d":0' % i for i in range(size // 12)) + b"}",
        "strings with ':'": b"[" + b'":",' * (size // 4 - 1) + b'":"]',
    }


def measure_hostile(reps: int, clock: Callable[[], float]) -> dict[str, dict[str, float]]:
    """orjson.loads alone against decode_body (orjson plus the checks), ms, interleaved."""
    import orjson

    from service.wire.errors import ProtocolError

    def decode(raw: bytes) -> None:
        with contextlib.suppress(ProtocolError):
            decode_body(raw, JSON_TYPE)

    bodies_ = hostile_bodies()
    times: dict[str, list[float]] = {}
    for _ in range(reps):
        for name, raw in bodies_.items():
            for what, fn in (("orjson.loads", orjson.loads), ("decode_body", decode)):
                t0 = clock()
                fn(raw)
                times.setdefault(f"{what} ({name})", []).append((clock() - t0) * 1e3)
    return {n: stats(v) for n, v in times.items()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.decode_cost",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--reps", type=int, default=DecodeCostConfig.reps)
    p.add_argument("--seed", type=int, default=DecodeCostConfig.seed)
    p.add_argument("--baseline", default=None, metavar="REV",
                   help="also time the decoder as of this git revision")
    p.add_argument("--forms", choices=("all", "packed"), default="all",
                   help="packed: only the two forms with packed arrays")
    p.add_argument("--clock", choices=sorted(CLOCKS), default=DecodeCostConfig.clock,
                   help="cpu: process CPU time (default; robust to a shared machine); wall")
    p.add_argument("--hostile", type=int, default=0, metavar="REPS",
                   help="also time 4 MB JSON bodies of tiny items, REPS times each")
    p.add_argument("--json", type=Path, default=None, dest="json_out")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    res = measure(DecodeCostConfig(bundle=a.bundle, reps=a.reps, seed=a.seed,
                                   baseline=a.baseline, clock=a.clock, json_out=a.json_out,
                                   forms=a.forms))
    print(f"{res['bundle']}: {res['reps']} reps each, microseconds ({a.clock} time)")
    for form, n in res["body_bytes"].items():
        print(f"  body {form}: {n:,d} B")
    for name, s in res["timings"].items():
        print(f"  {name:<62} p50 {s['p50']:8.1f}  p99 {s['p99']:8.1f}  min {s['min']:8.1f}")
    if a.hostile:
        res["hostile_ms"] = measure_hostile(a.hostile, CLOCKS[a.clock])
        print(f"hostile bodies of {MAX_BODY_BYTES:,d} B, {a.hostile} reps each, milliseconds "
              f"({a.clock} time)")
        for name, s in res["hostile_ms"].items():
            print(f"  {name:<62} p50 {s['p50']:8.1f}  max {s['max']:8.1f}")
    if a.json_out:
        a.json_out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
