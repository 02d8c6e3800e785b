"""The tools every bundle is made with: analytic value gradients, ONNX export, parity, manifests.

The service needs dV/dfeat inside the value graph (PGD calls it many times per step), but
torch 2.13's exporters cannot trace ``torch.autograd.grad``. So networks are built from a small set
of layers whose derivatives are written out here by hand, and the exported forward pass computes
the value and its vector-Jacobian product explicitly. Every export is checked against torch on
onnxruntime, and every bundle is reloaded through the same verifying loader the service uses.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import onnx
import torch
from pydantic import BaseModel
from torch import Tensor, nn

from service.bundle.loader import Bundle
from service.bundle.manifest import (
    ALL_ROLES,
    BATCH,
    ActionSpec,
    BundleError,
    CalibrationRecord,
    FilterDefaults,
    LatentLayout,
    Manifest,
    NetworkFile,
    ObservationInput,
    TensorSpec,
    TrainingRecord,
    read_manifest,
    sha256_file,
    write_manifest,
)
from service.bundle.quality import QualityRecord
from service.bundle.signature import MANIFEST_NAME, SIGNATURE_NAME
from training.graph_passes import optimize
from training.value_graph import build_value_and_grad

__all__ = [
    "ACTIVATIONS",
    "MLP",
    "Affine",
    "ParityError",
    "QOfPolicyAndGrad",
    "ValueAndGrad",
    "copy_bundle",
    "export_onnx",
    "flatten_layers",
    "forward_cached",
    "git_revision",
    "parity_check",
    "vjp",
    "write_bundle",
]

OPSET = 17
_REPO_ROOT = Path(__file__).resolve().parents[1]

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "silu": nn.SiLU,
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "identity": nn.Identity,
}


# --------------------------------------------------------------------------------------------
# Layers with analytic derivatives


class Affine(nn.Module):
    """y = x * scale + offset with fixed buffers: maps a tanh output onto the action box."""

    scale: Tensor
    offset: Tensor

    def __init__(self, scale: Tensor | Sequence[float], offset: Tensor | Sequence[float]) -> None:
        super().__init__()
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32).clone())
        self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float32).clone())
        if self.scale.shape != self.offset.shape:
            raise ValueError(f"scale {tuple(self.scale.shape)} and offset shapes differ")

    @classmethod
    def from_bounds(cls, low: Sequence[float], high: Sequence[float]) -> Affine:
        """The map from [-1, 1] onto [low, high], so a tanh-squashed policy respects the box."""
        lo = torch.as_tensor(low, dtype=torch.float32)
        hi = torch.as_tensor(high, dtype=torch.float32)
        return cls((hi - lo) / 2, (hi + lo) / 2)

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale + self.offset


_LEAVES = (nn.Linear, nn.LayerNorm, nn.SiLU, nn.Tanh, nn.ReLU, nn.Identity, Affine)


class MLP(nn.Module):
    """Linear layers with optional LayerNorm and an activation between: a layout vjp() knows.

    Per hidden layer: Linear, [LayerNorm], activation. Then a final Linear and an optional final
    activation. ``self.net`` is a plain ``nn.Sequential`` of supported leaves.
    """

    def __init__(
        self,
        in_size: int,
        hidden: Sequence[int],
        out_size: int,
        *,
        activation: str = "silu",
        layer_norm: bool = False,
        final_activation: str | None = None,
        ln_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        act = _activation(activation)
        layers: list[nn.Module] = []
        width = in_size
        for h in hidden:
            layers.append(nn.Linear(width, h))
            if layer_norm:
                layers.append(nn.LayerNorm(h, eps=ln_eps))
            layers.append(act())
            width = h
        layers.append(nn.Linear(width, out_size))
        if final_activation is not None:
            layers.append(_activation(final_activation)())
        self.net = nn.Sequential(*layers)
        self.in_size, self.out_size = in_size, out_size

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def _activation(name: str) -> type[nn.Module]:
    try:
        return ACTIVATIONS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; known: {sorted(ACTIVATIONS)}") from None


def flatten_layers(module: nn.Module) -> list[nn.Module]:
    """The leaf layers of an MLP / Sequential / leaf, refusing anything without a known VJP."""
    if isinstance(module, MLP):
        return flatten_layers(module.net)
    if isinstance(module, nn.Sequential):
        return [leaf for child in module for leaf in flatten_layers(child)]
    if isinstance(module, _LEAVES):
        if isinstance(module, nn.LayerNorm) and len(module.normalized_shape) != 1:
            raise TypeError("LayerNorm over more than the last axis has no analytic VJP here")
        return [module]
    raise TypeError(
        f"{type(module).__name__} has no analytic VJP; supported: "
        + ", ".join(t.__name__ for t in _LEAVES)
        + " (and MLP / nn.Sequential of them)"
    )


def forward_cached(layers: Sequence[nn.Module], x: Tensor) -> tuple[Tensor, list[Tensor]]:
    """Run the layers, keeping every intermediate (acts[i] enters layers[i], acts[-1] is out)."""
    acts = [x]
    for layer in layers:
        acts.append(layer(acts[-1]))
    return acts[-1], acts


def vjp(layers: Sequence[nn.Module], acts: Sequence[Tensor], grad_out: Tensor) -> Tensor:
    """Vector-Jacobian product g^T d(out)/d(in), layer by layer in reverse, all analytic."""
    if len(acts) != len(layers) + 1:
        raise ValueError("acts must come from forward_cached over the same layers")
    g = grad_out
    for i in range(len(layers) - 1, -1, -1):
        g = _layer_vjp(layers[i], acts[i], acts[i + 1], g)
    return g


def _layer_vjp(layer: nn.Module, x: Tensor, y: Tensor, g: Tensor) -> Tensor:
    if isinstance(layer, nn.Linear):
        return g @ layer.weight
    if isinstance(layer, nn.LayerNorm):
        return _layer_norm_vjp(layer, x, g)
    if isinstance(layer, nn.SiLU):
        sig = torch.sigmoid(x)
        return g * (sig * (1 + x * (1 - sig)))
    if isinstance(layer, nn.Tanh):
        return g * (1 - y * y)
    if isinstance(layer, nn.ReLU):
        return g * (x > 0).to(g.dtype)
    if isinstance(layer, nn.Identity):
        return g
    if isinstance(layer, Affine):
        return g * layer.scale
    raise TypeError(f"{type(layer).__name__} has no analytic VJP")


def _layer_norm_vjp(layer: nn.LayerNorm, x: Tensor, g: Tensor) -> Tensor:
    """dL/dx = (gh - mean(gh) - xhat * mean(gh * xhat)) / sigma, gh = g * w, sigma with eps."""
    mu = x.mean(dim=-1, keepdim=True)
    xc = x - mu
    var = (xc * xc).mean(dim=-1, keepdim=True)
    rstd = torch.rsqrt(var + layer.eps)
    xhat = xc * rstd
    gh = g * layer.weight if layer.weight is not None else g
    return rstd * (
        gh - gh.mean(dim=-1, keepdim=True) - xhat * (gh * xhat).mean(dim=-1, keepdim=True)
    )


class ValueAndGrad(nn.Module):
    """feat [B, F] -> (V [B], dV/dfeat [B, F]), the backward pass written into the graph."""

    def __init__(self, value_mlp: nn.Module) -> None:
        super().__init__()
        self.layers = nn.ModuleList(flatten_layers(value_mlp))
        _check_scalar_head(self.layers, "value")

    def forward(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        out, acts = forward_cached(self.layers, feat)
        grad = vjp(self.layers, acts, torch.ones_like(out))
        return out.squeeze(-1), grad


class QOfPolicyAndGrad(nn.Module):
    """V(z) = Q(concat(z, pi(z))) and its full gradient: dQ/dz + (dpi/dz)^T dQ/da."""

    def __init__(self, q_mlp: nn.Module, policy_mlp: nn.Module) -> None:
        super().__init__()
        self.q_layers = nn.ModuleList(flatten_layers(q_mlp))
        self.pi_layers = nn.ModuleList(flatten_layers(policy_mlp))
        _check_scalar_head(self.q_layers, "Q")

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor]:
        a, pi_acts = forward_cached(self.pi_layers, z)
        q, q_acts = forward_cached(self.q_layers, torch.cat([z, a], dim=-1))
        gx = vjp(self.q_layers, q_acts, torch.ones_like(q))
        F = z.shape[-1]
        gz = gx[:, :F] + vjp(self.pi_layers, pi_acts, gx[:, F:])
        return q.squeeze(-1), gz


def _check_scalar_head(layers: Sequence[nn.Module], what: str) -> None:
    linears = [m for m in layers if isinstance(m, nn.Linear)]
    if not linears or linears[-1].out_features != 1:
        raise ValueError(f"the {what} network must end in a Linear with one output")


# --------------------------------------------------------------------------------------------
# ONNX export and parity


class ParityError(ValueError):
    """The exported ONNX graph and the torch module disagree beyond tolerance."""


def export_onnx(
    module: nn.Module,
    example_inputs: tuple[Tensor, ...],
    path: Path | str,
    input_names: Sequence[str],
    output_names: Sequence[str],
) -> Path:
    """Export with the legacy exporter (fast), batch axis dynamic, bytes deterministic.

    Traced graphs then go through ``training.graph_passes`` (the encoder's centroid products
    fused into one, its 1x1 detector as a Gemm on the channels-last image). A ``ValueAndGrad``
    of a supported MLP is written by ``training.value_graph`` instead: the same function in
    fewer nodes (the service calls it K + 1 times per pessimistic step).

    The tracer drops inputs the graph never reads (e.g. the posterior's h in a bundle without a
    deterministic state); the service feeds every role's full signature, so they are put back.
    """
    path = Path(path)
    if len(example_inputs) != len(input_names):
        raise ValueError(f"{len(example_inputs)} example inputs for {len(input_names)} names")
    if isinstance(module, ValueAndGrad) and len(input_names) == 1 and len(output_names) == 2:
        compact = build_value_and_grad(module.layers, input_names[0],
                                       (output_names[0], output_names[1]), OPSET)
        if compact is not None:  # the hand-built graph (training/value_graph.py), else traced
            onnx.save_model(compact, str(path))
            return path
    dynamic = {n: {0: BATCH} for n in (*input_names, *output_names)}
    was_training = module.training
    module.eval()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", FutureWarning)
            warnings.filterwarnings("ignore", message=".*dynamic axes.*", category=UserWarning)
            torch.onnx.export(
                module,
                tuple(example_inputs),
                str(path),
                dynamo=False,
                opset_version=OPSET,
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_axes=dynamic,
                do_constant_folding=True,
            )
    finally:
        module.train(was_training)
    model = onnx.load(str(path))
    _restore_inputs(model, example_inputs, input_names)
    model, _ = optimize(model)  # training/graph_passes.py: the same function, fewer passes
    model.doc_string = ""
    for node in model.graph.node:
        node.doc_string = ""
    onnx.checker.check_model(model)
    onnx.save_model(model, str(path))
    return path


_ONNX_TYPES = {torch.float32: onnx.TensorProto.FLOAT, torch.uint8: onnx.TensorProto.UINT8}


def _restore_inputs(
    model: onnx.ModelProto, example_inputs: Sequence[Tensor], input_names: Sequence[str]
) -> None:
    """Re-add inputs the tracer pruned, in the declared order, with a dynamic batch axis."""
    graph = model.graph
    present = {vi.name: vi for vi in graph.input}
    if all(n in present for n in input_names) and [vi.name for vi in graph.input] == list(
        input_names
    ):
        return
    ordered = []
    for name, x in zip(input_names, example_inputs, strict=True):
        if name in present:
            ordered.append(present.pop(name))
            continue
        if x.dtype not in _ONNX_TYPES:
            raise TypeError(f"input {name!r}: dtype {x.dtype} is not float32 or uint8")
        shape: list[int | str] = [BATCH, *x.shape[1:]]
        ordered.append(onnx.helper.make_tensor_value_info(name, _ONNX_TYPES[x.dtype], shape))
    ordered.extend(present.values())
    del graph.input[:]
    graph.input.extend(ordered)


def _ort_session(path: Path) -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def _batches(example_inputs: Sequence[Tensor], sizes: Sequence[int]) -> list[tuple[Tensor, ...]]:
    """The example batch, then each size built from its rows (extra rows jittered, seeded)."""
    gen = torch.Generator().manual_seed(0)
    B = example_inputs[0].shape[0]
    out = [tuple(example_inputs)]
    for n in sizes:
        batch = []
        for x in example_inputs:
            idx = torch.arange(n) % x.shape[0]
            y = x[idx].clone()
            if y.is_floating_point() and n > x.shape[0] and y.numel():
                noise = torch.randn(y[B:].shape, generator=gen, dtype=y.dtype)
                y[B:] += 0.05 * noise
            batch.append(y)
        out.append(tuple(batch))
    return out


PARITY_ATOL: dict[str, float] = {"ood": 1e-4}
"""Per-role absolute tolerance where float32 cannot do 1e-5: the JRD is a difference of two
entropies of several hundred nats each (128 dimensions), so its float32 rounding is about 2e-5
on a score of order 1; its threshold sits at 0.75 to 1.0."""


def parity_check(
    module: nn.Module,
    onnx_path: Path | str,
    example_inputs: tuple[Tensor, ...],
    rtol: float = 1e-4,
    atol: float = 1e-5,
    batch_sizes: Sequence[int] = (1, 7),
) -> float:
    """Run torch and onnxruntime on the same inputs at several batch sizes; max abs error."""
    sess = _ort_session(Path(onnx_path))
    in_names = [i.name for i in sess.get_inputs()]
    out_names = [o.name for o in sess.get_outputs()]
    worst = 0.0
    was_training = module.training
    module.eval()
    try:
        for inputs in _batches(example_inputs, batch_sizes):
            with torch.no_grad():
                ref = module(*inputs)
            refs = ref if isinstance(ref, tuple | list) else (ref,)
            feeds = {n: x.detach().cpu().numpy() for n, x in zip(in_names, inputs, strict=True)}
            got = sess.run(None, feeds)
            if len(got) != len(refs):
                raise ParityError(f"{len(got)} ONNX outputs, torch gives {len(refs)}")
            B = inputs[0].shape[0]
            for name, r, o in zip(out_names, refs, got, strict=True):
                want = r.detach().cpu().numpy()
                if want.shape != o.shape:
                    raise ParityError(
                        f"output {name!r} at batch {B}: shape {o.shape}, torch {want.shape}"
                    )
                if want.size == 0:
                    continue
                err = np.abs(want.astype(np.float64) - o.astype(np.float64))
                worst = max(worst, float(err.max()))
                if not np.all(err <= atol + rtol * np.abs(want)):
                    raise ParityError(
                        f"output {name!r} at batch {B}: max abs error {float(err.max()):.3g} "
                        f"exceeds atol={atol:g}, rtol={rtol:g} ({onnx_path})"
                    )
    finally:
        module.train(was_training)
    return worst


# --------------------------------------------------------------------------------------------
# Bundles


def git_revision() -> str:
    """Short HEAD of the repository this code lives in, or "unknown"."""
    try:
        res = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=_REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return res.stdout.strip() or "unknown"


_M = TypeVar("_M", bound=BaseModel)


def _as(cls: type[_M], value: Any) -> _M:
    """Accept a manifest part as its model or as a plain mapping."""
    return value if isinstance(value, cls) else cls.model_validate(value)


def write_bundle(
    out_dir: Path | str,
    *,
    name: str,
    version: str,
    observation: Sequence[ObservationInput | Mapping[str, Any]],
    action: ActionSpec | Mapping[str, Any],
    latent: LatentLayout | Mapping[str, Any],
    filter: FilterDefaults | Mapping[str, Any],
    networks: Mapping[str, tuple[nn.Module, tuple[Tensor, ...]]],
    calibration: CalibrationRecord | Mapping[str, Any] | None = None,
    training: Any = None,
    description: str = "",
    decoder_outputs: Sequence[str] | None = None,
    quality: QualityRecord | None = None,
) -> Manifest:
    """Export every role with the loader's exact IO names, parity-check, write and verify.

    If out_dir already holds a manifest with the same network hashes, its ``created`` and
    ``git_revision`` are kept, so rebuilding an unchanged bundle leaves every byte as it was.
    ``decoder_outputs`` names the decoder's image outputs (default: observations of rank 3).
    """
    out = Path(out_dir)
    obs = [_as(ObservationInput, o) for o in observation]
    unknown = [r for r in networks if r not in ALL_ROLES]
    if unknown:
        raise ValueError(f"unknown network roles {unknown}; known: {list(ALL_ROLES)}")
    roles = [r for r in ALL_ROLES if r in networks]
    if "decoder" in networks and decoder_outputs is None:
        decoder_outputs = [o.name for o in obs if len(o.shape) == 3]
    placeholder = {
        r: NetworkFile(
            file=f"{r}.onnx",
            sha256="0" * 64,
            inputs=[],
            outputs=[TensorSpec(name=n, shape=[BATCH]) for n in (decoder_outputs or [])]
            if r == "decoder"
            else [],
        )
        for r in roles
    }
    draft = Manifest(
        name=name,
        version=version,
        description=description,
        observation=obs,
        action=_as(ActionSpec, action),
        latent=_as(LatentLayout, latent),
        networks=placeholder,
        filter=_as(FilterDefaults, filter),
        calibration=_as(CalibrationRecord, calibration or {}),
        training=_as(TrainingRecord, training or {}),
        quality=quality,
    )
    expected = draft.expected_signatures()

    for role in roles:
        _check_example(role, networks[role][1], expected[role][0])
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, NetworkFile] = {}
    with tempfile.TemporaryDirectory(prefix=f".{name}-", dir=out) as tmp:
        for role in roles:
            module, example = networks[role]
            ins, outs = expected[role]
            path = export_onnx(
                module,
                example,
                Path(tmp) / f"{role}.onnx",
                [s.name for s in ins],
                [s.name for s in outs],
            )
            try:
                parity_check(module, path, example, atol=PARITY_ATOL.get(role, 1e-5))
            except ParityError as e:
                raise ParityError(f"{role}: {e}") from e
            files[role] = NetworkFile(
                file=f"{role}.onnx", sha256=sha256_file(path), inputs=ins, outputs=outs
            )
        for role in roles:
            os.replace(Path(tmp) / f"{role}.onnx", out / f"{role}.onnx")
    for stale in ALL_ROLES:
        if stale not in networks and (out / f"{stale}.onnx").is_file():
            (out / f"{stale}.onnx").unlink()

    keep: dict[str, str] = {"git_revision": git_revision()}
    previous = _previous_manifest(out)
    if previous is not None and {r: n.sha256 for r, n in previous.networks.items()} == {
        r: n.sha256 for r, n in files.items()
    }:
        keep = {"created": previous.created, "git_revision": previous.git_revision}
    manifest = draft.model_copy(update={"networks": files, **keep})
    manifest = Manifest.model_validate(manifest.model_dump())
    write_manifest(out, manifest)
    Bundle.load(out)
    return manifest


def _previous_manifest(out: Path) -> Manifest | None:
    if not (out / MANIFEST_NAME).is_file():
        return None
    try:
        return read_manifest(out)
    except BundleError:
        return None


def _check_example(role: str, example: Sequence[Tensor], specs: Sequence[TensorSpec]) -> None:
    """Catch a wrong example shape here, with the role and tensor named, not in the tracer."""
    if len(example) != len(specs):
        names = [s.name for s in specs]
        raise ValueError(f"{role}: {len(example)} example inputs, the role takes {names}")
    for x, s in zip(example, specs, strict=True):
        if list(x.shape[1:]) != list(s.shape[1:]) or x.ndim != len(s.shape):
            raise ValueError(f"{role}: example '{s.name}' is {list(x.shape)}, want {s.shape}")
        if str(x.dtype).removeprefix("torch.") != s.dtype:
            raise ValueError(f"{role}: example '{s.name}' is {x.dtype}, want {s.dtype}")


def copy_bundle(src: Path | str, dst: Path | str) -> Path:
    """Copy a bundle folder (manifest, its signature if any, and ONNX files only), e.g. to
    tamper with it in a test."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for p in src.iterdir():
        if p.is_file() and (p.name in (MANIFEST_NAME, SIGNATURE_NAME) or p.suffix == ".onnx"):
            shutil.copy2(p, dst / p.name)
    return dst
