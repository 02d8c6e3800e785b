"""Bundle integrity against tampering: the manifest digest, and the loader given a trusted key
refusing every bundle whose detached signature is missing, malformed or wrong, naming why."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from service.bundle.loader import Bundle
from service.bundle.manifest import BundleError, bundle_digest
from service.bundle.signature import SIGNATURE_NAME, key_id, load_public_key
from tests.conftest import COMMITTED_BUNDLES
from training.cli import main as training_main
from training.export import copy_bundle
from training.signing import generate_keypair, sign_bundle

ROOT = Path(__file__).resolve().parents[1]
TOY = ROOT / "exported_models" / "toy"
COMMITTED_KEY = ROOT / "keys" / "skeptic-bundles.pub"


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("keys")
    ours, theirs = generate_keypair(d, "ours"), generate_keypair(d, "theirs")
    return {"private": ours.private, "public": ours.public,
            "other_private": theirs.private, "other_public": theirs.public}


@pytest.fixture
def signed(tmp_path: Path, keys: dict[str, Path]) -> Path:
    b = copy_bundle(TOY, tmp_path / "toy")
    sign_bundle(b, keys["private"])
    return b


def edit_manifest(b: Path, **filter_changes: float) -> None:
    path = b / "manifest.json"
    m = json.loads(path.read_text())
    m["filter"].update(filter_changes)
    path.write_text(json.dumps(m, indent=2) + "\n")


def refused(b: Path, key: object) -> str:
    with pytest.raises(BundleError) as e:
        Bundle.load(b, trusted_key=key)  # type: ignore[arg-type]
    return str(e.value)


def test_a_signed_bundle_loads_with_its_key(signed: Path, keys: dict[str, Path]) -> None:
    for key in (keys["public"], str(keys["public"]), load_public_key(keys["public"])):
        b = Bundle.load(signed, trusted_key=key)
        assert b.verified and b.signer == key_id(load_public_key(keys["public"]))
        assert b.digest == bundle_digest(signed)
        assert b.digest == hashlib.sha256((signed / "manifest.json").read_bytes()).hexdigest()
    (value,), _ = Bundle.load(signed, trusted_key=keys["public"]).run(
        "value", {"feat": np.array([[3.0, 4.0]], np.float32)})
    assert value == pytest.approx(4.0)


def test_a_tampered_manifest_is_refused(signed: Path, keys: dict[str, Path]) -> None:
    edit_manifest(signed, delta=-1000.0, q_max=0.0)
    msg = refused(signed, keys["public"])
    assert "manifest changed after it was signed" in msg
    # without a key it loads (the hashes still match), unverified, under another digest
    b = Bundle.load(signed)
    assert not b.verified and b.signer is None
    assert b.manifest.filter.q_max == 0.0 and b.manifest.filter.delta == -1000.0
    assert b.digest != bundle_digest(TOY)


def test_a_weight_edit_with_its_hash_updated_is_refused(
        signed: Path, keys: dict[str, Path]) -> None:
    """The edit a hash check alone cannot see: value = |s| - 0.1 instead of |s| - 1 (the
    obstacle shrinks), with the new sha256 written into the manifest."""
    model = onnx.load(signed / "value.onnx")
    changed = 0
    for node in model.graph.node:
        if node.op_type == "Constant":
            t = node.attribute[0].t
            arr = numpy_helper.to_array(t)
            if arr.size == 1 and float(arr.reshape(-1)[0]) == 1.0:
                t.CopyFrom(numpy_helper.from_array((arr * 0.1).astype(arr.dtype), t.name))
                changed += 1
    assert changed == 1
    onnx.save(model, signed / "value.onnx")
    path = signed / "manifest.json"
    m = json.loads(path.read_text())
    m["networks"]["value"]["sha256"] = hashlib.sha256(
        (signed / "value.onnx").read_bytes()).hexdigest()
    path.write_text(json.dumps(m, indent=2) + "\n")

    b = Bundle.load(signed)  # no key: the hash matches, the edit goes through
    (value,), _ = b.run("value", {"feat": np.array([[3.0, 4.0]], np.float32)})
    assert value == pytest.approx(4.9) and not b.verified
    assert "manifest changed after it was signed" in refused(signed, keys["public"])


def test_a_weight_edit_without_the_hash_is_refused_even_when_signed(
        signed: Path, keys: dict[str, Path]) -> None:
    with (signed / "value.onnx").open("ab") as f:
        f.write(b"\0")
    assert "sha256 of value.onnx" in refused(signed, keys["public"])


def test_a_missing_signature_is_refused(signed: Path, keys: dict[str, Path]) -> None:
    (signed / SIGNATURE_NAME).unlink()
    assert "no manifest.sig: the bundle is not signed" in refused(signed, keys["public"])
    assert not Bundle.load(signed).verified


def test_another_key_is_refused(signed: Path, keys: dict[str, Path]) -> None:
    other = key_id(load_public_key(keys["other_public"]))
    mine = key_id(load_public_key(keys["public"]))
    msg = refused(signed, keys["other_public"])
    assert f"names key {mine}, not the trusted key {other}" in msg
    # a tamperer who re-signs with their own key is refused by a service that trusts ours
    edit_manifest(signed, q_max=0.0)
    sign_bundle(signed, keys["other_private"])
    assert Bundle.load(signed, trusted_key=keys["other_public"]).verified
    assert f"names key {other}, not the trusted key {mine}" in refused(signed, keys["public"])


def _rewrite_sig(b: Path, **changes: object) -> None:
    path = b / SIGNATURE_NAME
    doc = json.loads(path.read_text())
    doc.update(changes)
    path.write_text(json.dumps(doc))


def test_garbage_signatures_are_refused(signed: Path, keys: dict[str, Path]) -> None:
    pub = keys["public"]
    good = (signed / SIGNATURE_NAME).read_bytes()
    cases: dict[str, tuple[bytes | None, dict[str, object], str]] = {
        "not-json": (b"\x00\xffgarbage", {}, "manifest.sig is malformed: not JSON"),
        "empty": (b"", {}, "manifest.sig is malformed: not JSON"),
        "a-list": (b"[1, 2]", {}, "manifest.sig is malformed: expected an object"),
        "extra-field": (None, {"comment": "x"}, "manifest.sig is malformed: expected an object"),
        "other-algorithm": (None, {"algorithm": "rsa"}, "manifest.sig is malformed: format"),
        "short-digest": (None, {"digest": "ab"}, "digest is not 64 lowercase hex digits"),
        "not-base64": (None, {"signature": "!!!"}, "signature is not base64"),
        "short-signature": (None, {"signature": base64.b64encode(b"x" * 63).decode()},
                            "an ed25519 signature has 64 bytes, this one 63"),
        "random-signature": (None, {"signature": base64.b64encode(
            random.Random(0).randbytes(64)).decode()}, "does not verify with the trusted key"),
    }
    for name, (raw, changes, reason) in cases.items():
        (signed / SIGNATURE_NAME).write_bytes(good if raw is None else raw)
        if changes:
            _rewrite_sig(signed, **changes)
        assert reason in refused(signed, pub), name
        assert not Bundle.load(signed).verified, name  # without a key: loads, unverified
    (signed / SIGNATURE_NAME).write_bytes(good)
    assert Bundle.load(signed, trusted_key=pub).verified


def test_a_signature_names_its_digest_but_is_checked_against_the_manifest(
        signed: Path, keys: dict[str, Path]) -> None:
    """Editing the digest field of manifest.sig to the tampered manifest's does not help."""
    edit_manifest(signed, q_max=0.0)
    _rewrite_sig(signed, digest=bundle_digest(signed))
    assert "does not verify with the trusted key" in refused(signed, keys["public"])


def test_bad_trusted_keys_are_named(signed: Path, keys: dict[str, Path], tmp_path: Path) -> None:
    assert "cannot read it" in refused(signed, tmp_path / "nope.pub")
    assert "is not a PEM public key" in refused(signed, keys["private"])


def test_the_digest_changes_with_any_manifest_byte(tmp_path: Path) -> None:
    b = copy_bundle(TOY, tmp_path / "toy")
    raw = (b / "manifest.json").read_bytes()
    base = bundle_digest(b)
    rng = random.Random(0)
    seen = {base}
    for i in [*rng.sample(range(len(raw)), 40), 0, len(raw) - 1]:
        mutated = bytearray(raw)
        mutated[i] ^= 1 << rng.randrange(8)
        (b / "manifest.json").write_bytes(bytes(mutated))
        seen.add(bundle_digest(b))
    (b / "manifest.json").write_bytes(raw + b" ")  # whitespace a JSON parser ignores
    seen.add(bundle_digest(b))
    assert len(seen) == 1 + 42 + 1  # the original, 42 one-bit flips, one more space
    (b / "manifest.json").write_bytes(raw)
    assert bundle_digest(b) == base == Bundle.load(b).digest


@pytest.mark.parametrize("name", COMMITTED_BUNDLES)
def test_the_committed_bundles_verify_against_the_committed_key(name: str) -> None:
    b = Bundle.load(ROOT / "exported_models" / name, trusted_key=COMMITTED_KEY)
    assert b.verified and b.signer == key_id(load_public_key(COMMITTED_KEY))


def test_keygen_and_sign_round_trip_through_the_cli(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert training_main(["keygen", "--out", str(tmp_path / "k")]) == 0
    private, public = tmp_path / "k" / "skeptic-bundles.pem", tmp_path / "k" / "skeptic-bundles.pub"
    assert stat.S_IMODE(os.stat(private).st_mode) == 0o600
    assert b"PRIVATE KEY" in private.read_bytes() and b"PUBLIC KEY" in public.read_bytes()
    kid = key_id(load_public_key(public))
    assert kid in capsys.readouterr().out
    with pytest.raises(SystemExit, match="never overwritten"):
        training_main(["keygen", "--out", str(tmp_path / "k")])

    b = copy_bundle(TOY, tmp_path / "toy")
    r = subprocess.run([sys.executable, "-m", "training", "sign", "--bundle", str(b),
                        "--key", str(private)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert bundle_digest(b) in r.stdout and kid in r.stdout
    assert Bundle.load(b, trusted_key=public).verified
    with pytest.raises(SystemExit, match="not an unencrypted PEM private key"):
        training_main(["sign", "--bundle", str(b), "--key", str(public)])
    # re-signing an unchanged manifest writes the same signature (ed25519 is deterministic)
    before = (b / SIGNATURE_NAME).read_bytes()
    assert training_main(["sign", "--bundle", str(b), "--key", str(private)]) == 0
    assert (b / SIGNATURE_NAME).read_bytes() == before
