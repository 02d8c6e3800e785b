"""Bundle integrity against tampering: the manifest digest and its detached ed25519 signature.

The manifest holds the sha256 of every ONNX file (the loader checks them), so one digest, the
sha256 of ``manifest.json`` exactly as stored, names everything a bundle computes with: an edited
threshold, or a weight edit with its hash updated in the manifest, gives another digest.

A signed bundle has ``manifest.sig`` beside the manifest: a small JSON document with an ed25519
signature over that digest. The signature is detached, a file of its own, so the manifest stays
byte-identical when a bundle is signed or re-signed: its digest (in GET /model, every step
response and the audit log) does not depend on whether or by whom it was signed, a bundle
exported before signing existed is signed without a rebuild, and a signature cannot be part of
what it signs. The signed message is ``SIGNED_CONTEXT + sha256(manifest.json)`` (32 raw bytes),
the context keeping this signature from meaning anything elsewhere.

Only the public half lives here (verification, for the service): making keys and signatures is
``python -m training keygen`` and ``python -m training sign`` (training/signing.py). The
``cryptography`` package is imported only when a key is used.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

MANIFEST_NAME = "manifest.json"
SIGNATURE_NAME = "manifest.sig"
SIGNATURE_FORMAT = "skeptic-bundle-signature/1"
SIGNED_CONTEXT = b"skeptic bundle manifest sha256\x00"
_HEX = frozenset("0123456789abcdef")


class SignatureError(ValueError):
    """A signature that is missing, malformed or does not verify; or a key that is not one."""


def manifest_digest(manifest_bytes: bytes) -> str:
    """sha256 of the manifest bytes as stored, hex: the bundle's digest."""
    return hashlib.sha256(manifest_bytes).hexdigest()


def signed_message(digest: str) -> bytes:
    return SIGNED_CONTEXT + bytes.fromhex(digest)


def key_id(public_key: Ed25519PublicKey) -> str:
    """Short name of a public key (sha256 of its 32 raw bytes, 16 hex digits), for messages."""
    from cryptography.hazmat.primitives import serialization

    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def load_public_key(key: Ed25519PublicKey | Path | str | bytes) -> Ed25519PublicKey:
    """An ed25519 public key from a PEM file (path), PEM bytes, or a key object."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    if isinstance(key, Ed25519PublicKey):
        return key
    if isinstance(key, bytes):
        pem, where = key, "the trusted key"
    else:
        where = f"trusted key {key}"
        try:
            pem = Path(key).read_bytes()
        except OSError as e:
            raise SignatureError(f"{where}: cannot read it ({e.strerror})") from None
    try:
        loaded = serialization.load_pem_public_key(pem)
    except ValueError as e:
        raise SignatureError(f"{where} is not a PEM public key ({e})") from None
    if not isinstance(loaded, Ed25519PublicKey):
        raise SignatureError(f"{where} is a {type(loaded).__name__}, not an ed25519 key")
    return loaded


@dataclass(frozen=True)
class Signature:
    """What manifest.sig says: which digest it signs, with which key, and the signature."""

    digest: str
    key_id: str
    signature: bytes

    def document(self) -> bytes:
        doc = {"format": SIGNATURE_FORMAT, "algorithm": "ed25519", "digest": self.digest,
               "key_id": self.key_id, "signature": base64.b64encode(self.signature).decode()}
        return (json.dumps(doc, indent=2) + "\n").encode()

    @classmethod
    def parse(cls, raw: bytes) -> Signature:
        """Strict: every field present, of its type and size, and nothing else."""
        try:
            doc: Any = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as e:
            raise SignatureError(f"{SIGNATURE_NAME} is malformed: not JSON ({e})") from None
        fields = {"format", "algorithm", "digest", "key_id", "signature"}
        if not isinstance(doc, dict) or set(doc) != fields:
            raise SignatureError(f"{SIGNATURE_NAME} is malformed: expected an object with "
                                 f"{sorted(fields)}")
        if doc["format"] != SIGNATURE_FORMAT or doc["algorithm"] != "ed25519":
            raise SignatureError(f"{SIGNATURE_NAME} is malformed: format {doc['format']!r}, "
                                 f"algorithm {doc['algorithm']!r} (reads {SIGNATURE_FORMAT}, "
                                 "ed25519)")
        for name, size in (("digest", 64), ("key_id", 16)):
            v = doc[name]
            if not isinstance(v, str) or len(v) != size or not set(v) <= _HEX:
                raise SignatureError(f"{SIGNATURE_NAME} is malformed: {name} is not {size} "
                                     "lowercase hex digits")
        try:
            sig = base64.b64decode(doc["signature"], validate=True)
        except (binascii.Error, TypeError, ValueError):
            raise SignatureError(f"{SIGNATURE_NAME} is malformed: signature is not "
                                 "base64") from None
        if len(sig) != 64:
            raise SignatureError(f"{SIGNATURE_NAME} is malformed: an ed25519 signature has 64 "
                                 f"bytes, this one {len(sig)}")
        return cls(digest=doc["digest"], key_id=doc["key_id"], signature=sig)


def read_signature(bundle_dir: Path | str) -> Signature:
    path = Path(bundle_dir) / SIGNATURE_NAME
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SignatureError(f"no {SIGNATURE_NAME}: the bundle is not signed") from None
    except OSError as e:
        raise SignatureError(f"{SIGNATURE_NAME} cannot be read ({e.strerror})") from None
    return Signature.parse(raw)


def verify(bundle_dir: Path | str, digest: str, trusted: Ed25519PublicKey) -> Signature:
    """Check the bundle's manifest.sig against the digest of the manifest as read and the
    trusted key; raise SignatureError naming why not (missing, malformed, signed for another
    manifest, signed by another key, or a signature that does not verify)."""
    from cryptography.exceptions import InvalidSignature

    sig = read_signature(bundle_dir)
    try:
        trusted.verify(sig.signature, signed_message(digest))
        return sig
    except InvalidSignature:
        pass
    # Refused whatever the document claims; its fields only choose the words.
    trusted_id = key_id(trusted)
    if sig.key_id != trusted_id:
        raise SignatureError(f"{SIGNATURE_NAME} names key {sig.key_id}, not the trusted key "
                             f"{trusted_id}, and does not verify with the trusted key")
    if sig.digest != digest:
        raise SignatureError(f"the manifest changed after it was signed: its digest is "
                             f"{digest[:16]}..., {SIGNATURE_NAME} signs {sig.digest[:16]}...")
    raise SignatureError(f"{SIGNATURE_NAME} does not verify with the trusted key {trusted_id}")


def write_signature(bundle_dir: Path | str, sig: Signature) -> Path:
    """Write manifest.sig atomically (a reader never sees half a signature)."""
    path = Path(bundle_dir) / SIGNATURE_NAME
    tmp = path.with_name(f".{SIGNATURE_NAME}.{os.getpid()}.tmp")
    tmp.write_bytes(sig.document())
    os.replace(tmp, path)
    return path
