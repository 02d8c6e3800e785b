"""The verifying loader: a bundle's networks as onnxruntime sessions, each checked first.

Every network file is hashed (sha256, against the manifest) and its ONNX input/output signature
compared with what the manifest's layout implies before a single inference runs; a bundle that
does not match is refused, naming every difference.

Against tampering (service/bundle/signature.py): the bundle's digest is the sha256 of the
manifest bytes as read, and with a trusted key the loader refuses a bundle whose detached
``manifest.sig`` is missing, malformed or does not verify over that digest. Without a key a
bundle loads as before, with ``verified`` False.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from service.bundle.manifest import (
    BATCH,
    BundleError,
    Manifest,
    TensorSpec,
    parse_manifest,
    read_manifest_bytes,
)
from service.bundle.signature import SignatureError, load_public_key, manifest_digest, verify

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

_ORT_TYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8"}


@dataclass(frozen=True)
class SessionOptions:
    """onnxruntime settings for small networks called at a high rate.

    One intra-op thread, sequential execution and no spinning: a 15 Hz loop with a few small
    calls per step gains nothing from a thread pool and loses a core to busy-waiting.
    """

    intra_op_threads: int = 1
    inter_op_threads: int = 1
    allow_spinning: bool = False
    optimization: Literal["all", "extended", "basic", "disabled"] = "all"
    role_threads: Mapping[str, int] = field(default_factory=dict)
    """Intra-op threads of some roles, where a network is big enough to gain from more (the
    encoder of a batch of camera frames)."""


def _ort_session(model: Path | bytes, opts: SessionOptions, role: str = "") -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = opts.role_threads.get(role, opts.intra_op_threads)
    so.inter_op_num_threads = opts.inter_op_threads
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = {
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    }[opts.optimization]
    spin = "1" if opts.allow_spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", spin)
    so.add_session_config_entry("session.inter_op.allow_spinning", spin)
    so.log_severity_level = 3
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, sess_options=so, providers=["CPUExecutionProvider"])


def _ort_specs(args: Sequence[Any]) -> list[TensorSpec]:
    specs = []
    for a in args:
        dims = list(a.shape or [])
        # A symbolic or unknown leading dim is the batch axis; unknown inner dims are unchecked.
        shape: list[int | str] = [
            (d if isinstance(d, int) else (BATCH if i == 0 else "?")) for i, d in enumerate(dims)
        ]
        dtype = _ORT_TYPES.get(a.type, a.type)
        specs.append(TensorSpec.model_construct(name=a.name, shape=shape, dtype=dtype))
    return specs


def _compare(role: str, kind: str, want: list[TensorSpec], got: list[TensorSpec]) -> list[str]:
    problems = []
    want_names, got_names = [w.name for w in want], [g.name for g in got]
    if want_names != got_names:
        problems.append(f"{role}: {kind} names {got_names} in the file, {want_names} expected")
        return problems
    for w, g in zip(want, got, strict=True):
        if w.dtype != g.dtype:
            problems.append(f"{role}: {kind} '{w.name}' is {g.dtype}, {w.dtype} expected")
        if len(w.shape) != len(g.shape) or any(
            a != b and b != "?" for a, b in zip(w.shape[1:], g.shape[1:], strict=False)
        ):
            problems.append(f"{role}: {kind} '{w.name}' has shape {g.shape}, {w.shape} expected")
        elif g.shape[:1] != [BATCH]:
            problems.append(f"{role}: {kind} '{w.name}' has no dynamic batch axis ({g.shape})")
    return problems


class Bundle:
    """A verified bundle: its manifest and one onnxruntime session per network role.

    ``digest`` is the sha256 of the manifest bytes it was loaded from (hex); ``verified`` says
    whether its signature was checked against a trusted key (``signer``: that key's id)."""

    def __init__(self, root: Path, manifest: Manifest, sessions: Mapping[str, Any], *,
                 digest: str, verified: bool = False, signer: str | None = None) -> None:
        self.root = root
        self.manifest = manifest
        self.sessions = dict(sessions)
        self.digest = digest
        self.verified = verified
        self.signer = signer

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def version(self) -> str:
        return self.manifest.version

    def has(self, role: str) -> bool:
        return role in self.sessions

    def run(self, role: str, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        return self.sessions[role].run(None, feeds)

    @classmethod
    def load(
        cls,
        bundle_dir: Path | str,
        options: SessionOptions | None = None,
        trusted_key: Ed25519PublicKey | Path | str | None = None,
    ) -> Bundle:
        """Load and verify: the signature (with a trusted key: a PEM path or a key), then
        hashes, then IO signatures; refuse naming every difference."""
        root = Path(bundle_dir).resolve()
        path, raw = read_manifest_bytes(root)
        digest = manifest_digest(raw)
        signer = None
        if trusted_key is not None:
            try:
                signer = verify(root, digest, load_public_key(trusted_key)).key_id
            except SignatureError as e:
                raise BundleError(f"bundle {root} is refused: {e}") from None
        manifest = parse_manifest(path, raw)
        opts = options or SessionOptions()
        problems: list[str] = []
        blobs: dict[str, bytes] = {}  # hashed and handed to onnxruntime: one read, no swap between
        for role, net in manifest.networks.items():
            path = root / net.file
            if not path.is_file():
                problems.append(f"{role}: file {net.file} is missing")
                continue
            blobs[role] = path.read_bytes()
            file_hash = hashlib.sha256(blobs[role]).hexdigest()
            if file_hash != net.sha256:
                problems.append(
                    f"{role}: sha256 of {net.file} is {file_hash[:12]}..., manifest says "
                    f"{net.sha256[:12]}..."
                )
        if problems:
            raise BundleError(f"bundle {root} does not match its manifest: " + "; ".join(problems))

        expected = manifest.expected_signatures()
        sessions: dict[str, Any] = {}
        for role, net in manifest.networks.items():
            want_in, want_out = expected[role]
            pairs = (("input", net.inputs, want_in), ("output", net.outputs, want_out))
            for kind, listed, want in pairs:
                problems += [f"manifest {p}" for p in _compare(role, kind, want, listed)]
            try:
                sess = _ort_session(blobs.pop(role), opts, role)
            except Exception as e:  # onnxruntime raises its own exception types
                problems.append(f"{role}: onnxruntime cannot load {net.file}: {e}")
                continue
            problems += _compare(role, "input", net.inputs, _ort_specs(sess.get_inputs()))
            problems += _compare(role, "output", net.outputs, _ort_specs(sess.get_outputs()))
            sessions[role] = sess
        if problems:
            raise BundleError(f"bundle {root} does not match its manifest: " + "; ".join(problems))
        return cls(root, manifest, sessions, digest=digest, verified=signer is not None,
                   signer=signer)
