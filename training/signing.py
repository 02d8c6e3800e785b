"""The private half of bundle signing: ed25519 key pairs and manifest.sig
(service/bundle/signature.py).

`python -m training keygen --out DIR [--name skeptic-bundles]` writes NAME.pem (PKCS#8, mode
0600, never overwritten) and NAME.pub (SubjectPublicKeyInfo PEM, the file to commit and to give
`python -m service --trusted-key`). `python -m training sign --bundle DIR --key NAME.pem` writes
DIR/manifest.sig over the manifest as it is now; re-sign after any change to the manifest (a
rebuild that changes a hash or `created` changes the digest, and the old signature then fails).
Private keys belong outside the repository.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from service.bundle.loader import Bundle
from service.bundle.manifest import BundleError, bundle_digest
from service.bundle.signature import Signature, key_id, signed_message, write_signature

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey


@dataclass(frozen=True)
class KeyPair:
    private: Path
    public: Path
    key_id: str


def generate_keypair(out_dir: Path | str, name: str = "skeptic-bundles") -> KeyPair:
    """A fresh ed25519 pair in out_dir; refuses to overwrite either file."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    private, public = out / f"{name}.pem", out / f"{name}.pub"
    for p in (private, public):
        if p.exists():
            raise FileExistsError(f"{p} exists; keys are never overwritten")
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    # created 0600 from the start (not chmod after), so the key is never readable by others
    fd = os.open(private, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    public.write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return KeyPair(private=private, public=public, key_id=key_id(key.public_key()))


def load_private_key(path: Path | str) -> Ed25519PrivateKey:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"{path} is not an unencrypted PEM private key ({e})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ValueError(f"{path} is a {type(key).__name__}, not an ed25519 key")
    return key


def sign_bundle(bundle_dir: Path | str, private_key: Path | str) -> Signature:
    """Sign the bundle's manifest digest, write manifest.sig, and check it loads with the
    public key (so a signature is never written for a bundle that would then be refused)."""
    key = load_private_key(private_key)
    digest = bundle_digest(bundle_dir)
    public = key.public_key()
    sig = Signature(digest=digest, key_id=key_id(public),
                    signature=key.sign(signed_message(digest)))
    write_signature(bundle_dir, sig)
    loaded = Bundle.load(bundle_dir, trusted_key=public)
    if loaded.digest != digest:
        raise BundleError(f"{bundle_dir}: the manifest changed while it was being signed")
    return sig
