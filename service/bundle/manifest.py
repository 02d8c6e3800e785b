"""The bundle contract: the manifest schema and the network IO conventions, defined once.

A bundle is a folder with `manifest.json` and ONNX files. The manifest is the only thing read
first; everything else is checked against it (service/bundle/loader.py), so a service never
filters with networks it was not told about. `training.export` writes this schema; the service
reads it. The manifest is read once (`read_manifest_bytes`), and the bytes the loader and the
checker hash for the bundle's digest are the bytes parsed.

Network roles and their tensors (every tensor has a leading batch axis named ``batch``):

- ``encoder``:   one input per observation name  -> ``embed`` [B, E]
- ``dynamics``:  ``h`` [B, D], ``s`` [B, S], ``action`` [B, A]
                 -> ``h_next`` [B, D], ``prior`` [B, S]
- ``posterior``: ``h`` [B, D], ``embed`` [B, E] -> ``post`` [B, S]
- ``value``:     ``feat`` [B, F] -> ``value`` [B], ``grad`` [B, F]   (dV/dfeat, written in-graph)
- ``policy``:    ``feat`` [B, F] -> ``action`` [B, A]
- ``margin``:    ``feat`` [B, F] -> ``margin`` [B]
- ``decoder``:   ``feat`` [B, F] -> one output per image observation (optional)
- ``critic``:    ``feat`` [B, F], ``action`` [B, A] -> ``q`` [B]   (optional; ACoFi's Q(z, a))
- ``ood``:       ``h`` [B, D], ``s`` [B, S], ``action`` [B, A] -> ``score`` [B]
                 (optional; UNISafe's ensemble divergence, computed in-graph)
- ``unisafe_value``: as ``value`` (optional; UNISafe's own value, trained on the OOD margin)

``prior`` and ``post`` are deterministic summaries of the stochastic state (means for Gaussian
latents, probabilities for categorical ones), and ``feat = concat(h, s)`` with F = D + S.
"""

from __future__ import annotations

import hashlib
import json
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from service.bundle.quality import QualityRecord, Verdict, verdict_of
from service.bundle.signature import MANIFEST_NAME, manifest_digest

FORMAT_VERSION = 1
BATCH = "batch"

REQUIRED_ROLES = ("encoder", "dynamics", "posterior", "value", "policy")
OPTIONAL_ROLES = ("margin", "decoder", "critic", "ood", "unisafe_value")
ALL_ROLES = REQUIRED_ROLES + OPTIONAL_ROLES

DType = Literal["float32", "uint8"]


class BundleError(ValueError):
    """A bundle that does not match its manifest, or a manifest that contradicts itself."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TensorSpec(_Model):
    """One ONNX input or output: name, shape (``batch`` first, then ints), element type."""

    name: str
    shape: list[int | str]
    dtype: DType = "float32"


class NetworkFile(_Model):
    file: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]

    @field_validator("file")
    @classmethod
    def _relative(cls, v: str) -> str:
        p = Path(v)
        if p.is_absolute() or ".." in p.parts:
            raise ValueError("network files must be plain paths inside the bundle")
        return v


class ObservationInput(_Model):
    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    shape: list[int]
    dtype: DType = "float32"
    low: float | None = None
    high: float | None = None


class ActionSpec(_Model):
    shape: list[int]
    low: list[float]
    high: list[float]

    @model_validator(mode="after")
    def _bounds(self) -> ActionSpec:
        n = math.prod(self.shape)
        if len(self.low) != n or len(self.high) != n:
            raise ValueError(f"action low/high need {n} entries")
        if any(lo > hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError("action low exceeds high")
        return self

    @property
    def size(self) -> int:
        return math.prod(self.shape)


class LatentLayout(_Model):
    """Where the deterministic and stochastic parts sit in feat, and which coordinates count.

    ``compared`` and ``perturbed`` are half-open [start, stop) ranges into feat; by default both
    are the stochastic part, since h is shared by prior and posterior at the same step.
    """

    deter_size: int = Field(ge=0)
    stoch_size: int = Field(ge=1)
    stoch_kind: Literal["gaussian", "categorical", "identity"] = "gaussian"
    embed_size: int = Field(ge=1)
    compared: tuple[int, int] | None = None
    perturbed: tuple[int, int] | None = None

    @property
    def feat_size(self) -> int:
        return self.deter_size + self.stoch_size

    @property
    def compared_slice(self) -> slice:
        lo, hi = self.compared or (self.deter_size, self.feat_size)
        return slice(lo, hi)

    @property
    def perturbed_slice(self) -> slice:
        lo, hi = self.perturbed or (self.deter_size, self.feat_size)
        return slice(lo, hi)

    @model_validator(mode="after")
    def _ranges(self) -> LatentLayout:
        for name in ("compared", "perturbed"):
            rng = getattr(self, name)
            if rng is not None and not 0 <= rng[0] < rng[1] <= self.feat_size:
                raise ValueError(f"{name} range {rng} is not inside feat [0, {self.feat_size})")
        return self


class FilterDefaults(_Model):
    delta: float = 0.0
    gamma: float = 0.9999
    aci_alpha: float = Field(0.2, gt=0.0, lt=1.0)
    aci_lambda: float = Field(0.05, gt=0.0)
    window: int | None = Field(None, ge=1)
    q_max: float = Field(..., ge=0.0)
    pgd_steps: int = Field(20, ge=0)
    pgd_restarts: int = Field(4, ge=1)
    pgd_step_scale: float = Field(2.5, gt=0.0)
    """Step size is pgd_step_scale * r / pgd_steps (normalised-gradient steps)."""
    pgd_warm_start: bool = False
    """One restart starts at the previous step's worst-case offset, scaled to the new radius:
    consecutive feat' are close, so a few steps a control step add up across the episode."""
    default_filter: Literal["none", "latentsafe", "pessimistic", "acofi", "unisafe"] = (
        "pessimistic")
    acofi_q_max: float | None = Field(None, ge=0.0)
    """Cap of ACoFi's conformal quantile (calibrated like q_max on its Bellman residuals)."""
    ood_threshold: float | None = None
    """UNISafe: above this ensemble divergence a transition is out of distribution."""
    ood_penalty: float = Field(1.0, gt=0.0)
    """UNISafe: the margin (and so the value) is -ood_penalty for an OOD transition."""
    k_step_q_max: dict[int, float] = Field(default_factory=dict)
    """q_max of the k-step prediction error, by k >= 2, each calibrated like q_max on its own
    score (`python -m training.calibrate_score`): a service started with `--error-steps K`
    needs K here, since the radius is in that score's units."""

    @field_validator("k_step_q_max")
    @classmethod
    def _k_steps(cls, v: dict[int, float]) -> dict[int, float]:
        for k, q in v.items():
            if k < 2:
                raise ValueError(f"k_step_q_max: k must be >= 2 (1 is q_max itself), got {k}")
            if not (math.isfinite(q) and q >= 0):
                raise ValueError(f"k_step_q_max[{k}] must be a finite number >= 0, got {q}")
        return v

    @field_validator("q_max")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("q_max must be finite")
        return v


class CalibrationRecord(_Model):
    alpha_cal: float | None = None
    alpha_traj: float | None = None
    n_cal: int = 0
    trajectory_quantiles: list[float] = Field(default_factory=list)
    method: str = ""


class TrainingRecord(_Model):
    dataset: str = ""
    seed: int | None = None
    steps: dict[str, int] = Field(default_factory=dict)
    metrics: dict[str, Any] = Field(default_factory=dict)


class Manifest(_Model):
    format_version: int = FORMAT_VERSION
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    version: str
    created: str = Field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    git_revision: str = "unknown"
    description: str = ""
    observation: list[ObservationInput]
    action: ActionSpec
    latent: LatentLayout
    networks: dict[str, NetworkFile]
    filter: FilterDefaults
    calibration: CalibrationRecord = Field(default_factory=CalibrationRecord)
    training: TrainingRecord = Field(default_factory=TrainingRecord)
    quality: QualityRecord | None = None
    """Held-out quality and its verdict (service/bundle/quality.py); None: unknown."""

    @property
    def quality_verdict(self) -> Verdict:
        return verdict_of(self.quality)

    @field_validator("format_version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != FORMAT_VERSION:
            raise ValueError(f"format_version {v} is not supported (reads {FORMAT_VERSION})")
        return v

    @model_validator(mode="after")
    def _roles(self) -> Manifest:
        missing = [r for r in REQUIRED_ROLES if r not in self.networks]
        unknown = [r for r in self.networks if r not in ALL_ROLES]
        if missing:
            raise ValueError(f"networks missing required roles: {missing}")
        if unknown:
            raise ValueError(f"unknown network roles: {unknown}")
        names = [o.name for o in self.observation]
        if len(set(names)) != len(names):
            raise ValueError("observation input names must be unique")
        return self

    def expected_signatures(self) -> dict[str, tuple[list[TensorSpec], list[TensorSpec]]]:
        """The IO each role must have given the layout: what the loader holds the files to."""
        D, S, E = self.latent.deter_size, self.latent.stoch_size, self.latent.embed_size
        F, A = self.latent.feat_size, self.action.size

        def t(name: str, *dims: int, dtype: DType = "float32") -> TensorSpec:
            return TensorSpec(name=name, shape=[BATCH, *dims], dtype=dtype)

        sig: dict[str, tuple[list[TensorSpec], list[TensorSpec]]] = {
            "encoder": (
                [t(o.name, *o.shape, dtype=o.dtype) for o in self.observation],
                [t("embed", E)],
            ),
            "dynamics": ([t("h", D), t("s", S), t("action", A)], [t("h_next", D), t("prior", S)]),
            "posterior": ([t("h", D), t("embed", E)], [t("post", S)]),
            "value": ([t("feat", F)], [t("value"), t("grad", F)]),
            "policy": ([t("feat", F)], [t("action", A)]),
            "margin": ([t("feat", F)], [t("margin")]),
            "critic": ([t("feat", F), t("action", A)], [t("q")]),
            "ood": ([t("h", D), t("s", S), t("action", A)], [t("score")]),
            "unisafe_value": ([t("feat", F)], [t("value"), t("grad", F)]),
        }
        if "decoder" in self.networks:
            outs = [o.name for o in self.networks["decoder"].outputs]
            images = {o.name: o for o in self.observation}
            sig["decoder"] = (
                [t("feat", F)],
                [t(n, *images[n].shape, dtype="float32") for n in outs if n in images],
            )
        return sig


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(bundle_dir: Path | str) -> Manifest:
    return parse_manifest(*read_manifest_bytes(bundle_dir))


def read_manifest_bytes(bundle_dir: Path | str) -> tuple[Path, bytes]:
    path = Path(bundle_dir) / MANIFEST_NAME
    if not path.is_file():
        raise BundleError(f"{path}: no manifest.json in the bundle folder")
    return path, path.read_bytes()


def parse_manifest(path: Path, raw: bytes) -> Manifest:
    try:
        return Manifest.model_validate_json(raw)
    except ValueError as e:
        raise BundleError(f"{path}: invalid manifest: {e}") from e


def bundle_digest(bundle_dir: Path | str) -> str:
    """The digest a loaded Bundle reports, from a folder: sha256 of manifest.json as stored."""
    return manifest_digest(read_manifest_bytes(bundle_dir)[1])


def write_manifest(bundle_dir: Path | str, manifest: Manifest) -> Path:
    path = Path(bundle_dir) / MANIFEST_NAME
    data = manifest.model_dump(mode="json")
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    return path
