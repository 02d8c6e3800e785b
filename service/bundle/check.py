"""`python -m service.bundle check DIR [--key PUB]`: is this folder a bundle the service can filter
with? For bundles exported by training/ and, above all, by world models trained elsewhere
(docs/bundle.md is the contract).

Checks, each printed PASS, FAIL, WARN or SKIP with what was found, exit code 1 on any FAIL:

- manifest: manifest.json parses against the schema (service/bundle/manifest.py);
- signature: manifest.sig verifies over the manifest's digest with --key
  (service/bundle/signature.py); without --key a present signature is reported, not verified;
- files: every network file exists and has the manifest's sha256;
- signatures: every ONNX file's inputs and outputs are the names, dtypes and shapes the layout
  implies, with a dynamic batch axis (the loader's own check);
- run: every network runs at batch sizes 1 and 3 on inputs of the declared shapes and returns
  finite outputs of the declared shapes;
- latent: the filter's path (encoder -> posterior -> dynamics) is deterministic, its widths match
  the layout, and the compared and perturbed coordinates are where the layout says;
- gradient: the value graphs' dV/dfeat agrees with central finite differences of V, and V is
  finite over the ball of radius q_max on the perturbed coordinates;
- policy: safety actions are finite and inside the action bounds;
- quality: the manifest's held-out quality verdict (service/bundle/quality.py). A weak bundle
  FAILs, naming each metric, its value and its threshold; a bundle without the block is WARN
  (unknown: never judged, so not taken as good). `--allow-weak` turns a weak verdict into WARN,
  for an operator who serves it knowingly.

No torch: numpy and onnxruntime, like the service.
"""

from __future__ import annotations

import argparse
import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.bundle.loader import Bundle
from service.bundle.manifest import BundleError, Manifest, read_manifest, read_manifest_bytes
from service.bundle.quality import explain
from service.bundle.signature import (
    SIGNATURE_NAME,
    SignatureError,
    load_public_key,
    manifest_digest,
)
from service.bundle.signature import verify as verify_signature

FD_TOLERANCE = 0.05
"""Largest accepted |central differences - grad| / |central differences| at a latent state."""
FD_STEPS = (1e-2, 3e-2)
"""Central-difference steps; the better agreement counts (V is float32: a step of 1e-3 on a flat
V is mostly rounding)."""


@dataclass
class Check:
    name: str
    status: str  # PASS, FAIL, WARN, SKIP
    detail: str

    def line(self) -> str:
        return f"{self.status:<4}  {self.name:<10} {self.detail}"


@dataclass
class Report:
    checks: list[Check] = field(default_factory=list)

    def add(self, name: str, ok: bool | None, detail: str) -> None:
        self.checks.append(Check(name, "SKIP" if ok is None else "PASS" if ok else "FAIL",
                                 detail))

    def warn(self, name: str, detail: str) -> None:
        self.checks.append(Check(name, "WARN", detail))

    @property
    def ok(self) -> bool:
        return all(c.status != "FAIL" for c in self.checks)


def _inputs(m: Manifest, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
    """Observations of the declared shapes and dtypes, inside the declared ranges."""
    out = {}
    for o in m.observation:
        shape = (batch, *o.shape)
        if o.dtype == "uint8":
            lo = int(o.low) if o.low is not None else 0
            hi = int(o.high) if o.high is not None else 255
            out[o.name] = rng.integers(lo, hi + 1, shape).astype(np.uint8)
        else:
            lo = max(o.low, -1.0) if o.low is not None else -1.0
            hi = min(o.high, 1.0) if o.high is not None else 1.0
            out[o.name] = rng.uniform(lo, hi, shape).astype(np.float32)
    return out


def _actions(m: Manifest, rng: np.random.Generator, batch: int) -> np.ndarray:
    lo, hi = np.asarray(m.action.low), np.asarray(m.action.high)
    return rng.uniform(lo, hi, (batch, len(lo))).astype(np.float32)


def _latent_path(b: Bundle, obs: dict[str, np.ndarray],
                 act: np.ndarray) -> tuple[np.ndarray, ...]:
    """(embed, post, h_next, prior, feat') from h = 0, as the service's first two steps."""
    m = b.manifest
    (embed,) = b.run("encoder", obs)
    h0 = np.zeros((len(act), m.latent.deter_size), np.float32)
    (post,) = b.run("posterior", {"h": h0, "embed": embed})
    h1, prior = b.run("dynamics", {"h": h0, "s": post, "action": act})
    return embed, post, h1, prior, np.concatenate([h1, prior], -1).astype(np.float32)


def _feeds(b: Bundle, role: str, rng: np.random.Generator, batch: int,
           feat: np.ndarray | None) -> dict[str, np.ndarray]:
    m = b.manifest
    lat = m.latent
    act = _actions(m, rng, batch)
    if role == "encoder":
        return _inputs(m, rng, batch)
    f = feat[:batch] if feat is not None and len(feat) >= batch else rng.normal(
        0, 0.3, (batch, lat.feat_size)).astype(np.float32)
    h, s = f[:, : lat.deter_size], f[:, lat.deter_size :]
    by_name = {"feat": f, "h": np.ascontiguousarray(h), "s": np.ascontiguousarray(s),
               "action": act, "embed": rng.normal(0, 0.3, (batch, lat.embed_size)).astype(
                   np.float32)}
    net = m.networks[role]
    return {spec.name: by_name[spec.name] for spec in net.inputs}


def check_run(b: Bundle, rng: np.random.Generator, feat: np.ndarray | None, r: Report) -> None:
    expected = b.manifest.expected_signatures()
    for role in b.manifest.networks:
        problems = []
        for batch in (1, 3):
            try:
                outs = b.run(role, _feeds(b, role, rng, batch, feat))
            except Exception as e:  # onnxruntime's own exception types
                problems.append(f"batch {batch}: {type(e).__name__}: {str(e)[:200]}")
                continue
            for spec, out in zip(expected[role][1], outs, strict=False):
                want = [batch, *spec.shape[1:]]
                if list(out.shape) != want:
                    problems.append(f"output {spec.name!r} has shape {list(out.shape)} at batch "
                                    f"{batch}, {want} declared")
                elif not np.isfinite(out).all():
                    problems.append(f"output {spec.name!r} is not finite at batch {batch}")
        r.add("run", not problems, f"{role}: " + ("; ".join(problems) if problems else
                                                   "finite outputs of the declared shapes at "
                                                   "batch 1 and 3"))


def check_latent(b: Bundle, rng: np.random.Generator, r: Report) -> np.ndarray | None:
    m, lat = b.manifest, b.manifest.latent
    obs, act = _inputs(m, rng, 4), _actions(m, rng, 4)
    try:
        embed, post, h1, prior, feat = _latent_path(b, obs, act)
        again = _latent_path(b, obs, act)
    except Exception as e:
        r.add("latent", False, f"encoder -> posterior -> dynamics does not run: {e}")
        return None
    problems = []
    for name, x, width in (("embed", embed, lat.embed_size), ("post", post, lat.stoch_size),
                           ("h_next", h1, lat.deter_size), ("prior", prior, lat.stoch_size)):
        if x.shape != (4, width):
            problems.append(f"{name} is {list(x.shape)}, [4, {width}] from the layout")
        elif not np.isfinite(x).all():
            problems.append(f"{name} is not finite")
    if not all(np.array_equal(a, c) for a, c in zip((embed, post, h1, prior, feat), again,
                                                    strict=True)):
        problems.append("two identical calls differ: the summaries must be deterministic (means "
                        "or probabilities, not samples)")
    if problems:
        r.add("latent", False, "; ".join(problems))
        return None
    cmp_, per = lat.compared_slice, lat.perturbed_slice
    D = lat.deter_size
    e = (np.linalg.norm(post[:, cmp_.start - D : cmp_.stop - D]
                        - prior[:, cmp_.start - D : cmp_.stop - D], axis=-1)
         if cmp_.start >= D else None)
    where = (f"feat = [h {lat.deter_size} | s {lat.stoch_size} ({lat.stoch_kind})], compared "
             f"[{cmp_.start}, {cmp_.stop}), perturbed [{per.start}, {per.stop})")
    if e is not None:
        where += f"; e_t of a random step {float(np.median(e)):.4g} (median of 4)"
    r.add("latent", True, where)
    return feat


def finite_difference_gradient(value: Callable[[np.ndarray], np.ndarray], feat: np.ndarray,
                               eps: float = 3e-3) -> np.ndarray:
    """dV/dfeat [B, F] by central differences along every coordinate, in one batched call."""
    B, F = feat.shape
    steps = np.eye(F, dtype=np.float32) * eps
    pts = np.concatenate([feat[:, None, :] + steps[None], feat[:, None, :] - steps[None]], 1)
    v = np.asarray(value(pts.reshape(-1, F).astype(np.float32)), dtype=np.float64)
    v = v.reshape(B, 2, F)
    return (v[:, 0] - v[:, 1]) / (2 * eps)


def check_gradient(b: Bundle, feat: np.ndarray | None, rng: np.random.Generator,
                   r: Report) -> None:
    m = b.manifest
    lat = m.latent
    base = feat if feat is not None else rng.normal(0, 0.3, (4, lat.feat_size)).astype(np.float32)
    for role in ("value", "unisafe_value"):
        if role not in m.networks:
            continue
        _, grad = b.run(role, {"feat": base})
        errs = []
        for eps in FD_STEPS:  # float32 rounding dominates small steps where V is flat
            fd = finite_difference_gradient(lambda f, role=role: b.run(role, {"feat": f})[0],
                                            base, eps)
            errs.append(np.linalg.norm(fd - grad, axis=1)
                        / np.maximum(np.linalg.norm(fd, axis=1), 1e-3))
        worst = float(np.min(errs, axis=0).max())
        ok = worst <= FD_TOLERANCE
        r.add("gradient", ok, f"{role}: |central differences - grad| / |central differences| "
              f"= {worst:.3g} at worst over {len(base)} latent states (tolerance "
              f"{FD_TOLERANCE})" + ("" if ok else ": the exported grad is not dV/dfeat"))
        q = m.filter.q_max if m.filter.q_max > 0 else 0.1
        per = lat.perturbed_slice
        pts = np.repeat(base, 64, axis=0)
        off = rng.normal(size=(len(pts), per.stop - per.start))
        off *= (q * rng.uniform(0, 1, (len(pts), 1)) ** (1 / off.shape[1])
                / np.linalg.norm(off, axis=1, keepdims=True))
        pts[:, per] += off.astype(np.float32)
        vb, gb = b.run(role, {"feat": pts})
        finite = bool(np.isfinite(vb).all() and np.isfinite(gb).all())
        r.add("gradient", finite, f"{role}: V and dV/dfeat finite at {len(pts)} points of the "
              f"ball of radius {q:.4g} on the perturbed coordinates" if finite else
              f"{role}: V or its gradient is NaN or inf inside the ball of radius {q:.4g}")


def check_policy(b: Bundle, feat: np.ndarray | None, rng: np.random.Generator,
                 r: Report) -> None:
    m = b.manifest
    f = feat if feat is not None else rng.normal(0, 0.3, (4, m.latent.feat_size)).astype(
        np.float32)
    f = np.concatenate([f, f + rng.normal(0, 0.5, f.shape).astype(np.float32)])
    (a,) = b.run("policy", {"feat": f})
    lo, hi = np.asarray(m.action.low), np.asarray(m.action.high)
    inside = bool(np.isfinite(a).all() and (a >= lo - 1e-5).all() and (a <= hi + 1e-5).all())
    r.add("policy", inside, f"safety actions of {len(f)} latent states "
          + ("finite and inside the action bounds" if inside else
             f"leave the bounds [{lo.tolist()}, {hi.tolist()}]: min {a.min(0).tolist()}, max "
             f"{a.max(0).tolist()}"))


def check_quality(m: Manifest, r: Report, allow_weak: bool = False) -> None:
    """The held-out verdict: weak fails (or warns when allowed), unknown warns."""
    words = explain(m.name, m.quality)
    if m.quality is None:
        r.warn("quality", words)
    elif m.quality.verdict == "usable":
        r.add("quality", True, words)
    elif allow_weak:
        r.warn("quality", words + "; allowed by --allow-weak")
    else:
        r.add("quality", False, words)


def check(bundle_dir: Path, key: Path | None = None, seed: int = 0,
          allow_weak: bool = False) -> Report:
    r = Report()
    root = Path(bundle_dir)
    try:
        manifest = read_manifest(root)
    except BundleError as e:
        r.add("manifest", False, str(e))
        return r
    r.add("manifest", True, f"{manifest.name} {manifest.version}: {len(manifest.networks)} "
          f"networks ({', '.join(manifest.networks)})")
    check_quality(manifest, r, allow_weak)
    _, raw = read_manifest_bytes(root)
    digest = manifest_digest(raw)
    if key is not None:
        try:
            sig = verify_signature(root, digest, load_public_key(key))
            r.add("signature", True, f"manifest sha256 {digest[:16]}... signed by key "
                  f"{sig.key_id}")
        except SignatureError as e:
            r.add("signature", False, str(e))
    else:
        present = (root / SIGNATURE_NAME).is_file()
        r.add("signature", None, f"{SIGNATURE_NAME} {'present' if present else 'absent'}; "
              "give --key PUB to verify it")
    problems = []
    for role, net in manifest.networks.items():
        p = root / net.file
        if not p.is_file():
            problems.append(f"{role}: file {net.file} is missing")
        else:
            h = hashlib.sha256(p.read_bytes()).hexdigest()
            if h != net.sha256:
                problems.append(f"{role}: sha256 of {net.file} is {h[:12]}..., the manifest says "
                                f"{net.sha256[:12]}... (the file was changed after export)")
    r.add("files", not problems, "; ".join(problems) if problems else
          f"{len(manifest.networks)} files present, sha256 as in the manifest")
    if problems:
        return r
    try:
        b = Bundle.load(root)
    except BundleError as e:
        r.add("signatures", False, str(e).split(": ", 1)[-1])
        return r
    r.add("signatures", True, "every network's inputs and outputs match the layout")
    rng = np.random.default_rng(seed)
    feat = check_latent(b, rng, r)
    check_run(b, rng, feat, r)
    check_gradient(b, feat, rng, r)
    check_policy(b, feat, rng, r)
    return r


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m service.bundle",
                                 description="Bundle tools (docs/bundle.md is the contract).")
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="verify a bundle and run every network on declared shapes",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("bundle", type=Path, metavar="DIR")
    c.add_argument("--key", type=Path, default=None, metavar="PUB",
                   help="trusted public key (PEM): the signature must verify with it")
    c.add_argument("--seed", type=int, default=0, help="seed of the random test inputs")
    c.add_argument("--allow-weak", action="store_true",
                   help="report a weak quality verdict as WARN instead of FAIL")
    args = ap.parse_args(argv)
    if not args.bundle.is_dir():
        ap.error(f"{args.bundle} is not a folder")
    report = check(args.bundle, args.key, args.seed, args.allow_weak)
    for ch in report.checks:
        print(ch.line())
    failed = sum(ch.status == "FAIL" for ch in report.checks)
    warned = sum(ch.status == "WARN" for ch in report.checks)
    tail = f", {warned} warning(s)" if warned else ""
    print(f"{args.bundle}: " + ("PASS" + tail if report.ok else
                                f"FAIL ({failed} check(s) failed{tail})"))
    return 0 if report.ok else 1

