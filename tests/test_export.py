"""Analytic gradients, ONNX export/parity, bundle writing and the verifying loader, toy bundle."""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import Tensor, nn

from service.bundle.loader import Bundle
from service.bundle.manifest import BundleError, read_manifest
from training.export import (
    MLP,
    Affine,
    ParityError,
    QOfPolicyAndGrad,
    ValueAndGrad,
    copy_bundle,
    export_onnx,
    flatten_layers,
    forward_cached,
    parity_check,
    write_bundle,
)
from training.toy import build_toy

pytestmark = pytest.mark.train

ROOT = Path(__file__).resolve().parents[1]
TOY = ROOT / "exported_models" / "toy"
F, A = 6, 2
SEEDS = (0, 1, 2)

# Every supported layer type appears in at least one configuration.
CONFIGS: dict[str, dict] = {
    "layernorm-silu": {"activation": "silu", "layer_norm": True},
    "tanh": {"activation": "tanh"},
    "relu": {"activation": "relu"},
    "identity-final-tanh": {"activation": "identity", "final_activation": "tanh"},
}


def _value_mlp(seed: int, cfg: dict, in_size: int = F) -> MLP:
    torch.manual_seed(seed)
    mlp = MLP(in_size, [16, 12], 1, **cfg)
    _randomise_layernorm(mlp)
    return mlp


def _policy(seed: int, cfg: dict) -> nn.Module:
    """A tanh-squashed policy onto a non-symmetric box, so scale and offset both matter."""
    torch.manual_seed(100 + seed)
    mlp = MLP(F, [10], A, **{**cfg, "final_activation": "tanh"})
    _randomise_layernorm(mlp)
    return nn.Sequential(mlp, Affine.from_bounds([-2.0, 0.0], [1.0, 3.0]))


def _randomise_layernorm(module: nn.Module) -> None:
    """Default LayerNorm affine is (1, 0); random values exercise the weight term of the VJP."""
    for m in module.modules():
        if isinstance(m, nn.LayerNorm):
            with torch.no_grad():
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)


def _inputs(seed: int, n: int = 9, dtype: torch.dtype = torch.float32) -> Tensor:
    return torch.randn(n, F, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _autograd(f: Callable[[Tensor], Tensor], x: Tensor) -> tuple[Tensor, Tensor]:
    x = x.clone().requires_grad_(True)
    y = f(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    return y.detach(), g


def _central_fd(f: Callable[[Tensor], Tensor], x: Tensor, eps: float = 1e-6) -> Tensor:
    g = torch.zeros_like(x)
    for j in range(x.shape[1]):
        e = torch.zeros_like(x)
        e[:, j] = eps
        g[:, j] = (f(x + e) - f(x - e)) / (2 * eps)
    return g


def _relu_margin(module: nn.Module, x: Tensor) -> Tensor:
    """Per row, the smallest |pre-activation| at any ReLU: FD is only valid away from kinks."""
    layers = flatten_layers(module)
    _, acts = forward_cached(layers, x)
    margin = torch.full((x.shape[0],), float("inf"), dtype=x.dtype)
    for i, layer in enumerate(layers):
        if isinstance(layer, nn.ReLU):
            margin = torch.minimum(margin, acts[i].abs().min(dim=-1).values)
    return margin


def _ort_run(path: Path, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    so = ort.SessionOptions()
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]).run(None, feeds)


# ---------------------------------------------------------------------------------------------
# ValueAndGrad


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("cfg", CONFIGS.values(), ids=CONFIGS.keys())
def test_value_grad_matches_autograd(seed: int, cfg: dict) -> None:
    mlp = _value_mlp(seed, cfg)
    vg = ValueAndGrad(mlp)
    x = _inputs(seed)
    value, grad = vg(x)
    v_ref, g_ref = _autograd(lambda z: mlp(z).squeeze(-1), x)
    assert value.shape == (x.shape[0],) and grad.shape == x.shape
    torch.testing.assert_close(value, v_ref, rtol=0, atol=0)
    torch.testing.assert_close(grad, g_ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("cfg", CONFIGS.values(), ids=CONFIGS.keys())
def test_value_grad_matches_finite_differences(seed: int, cfg: dict) -> None:
    mlp = _value_mlp(seed, cfg).double()
    vg = ValueAndGrad(mlp)
    x = _inputs(seed, n=32, dtype=torch.float64)
    keep = _relu_margin(mlp, x) > 1e-4
    assert keep.sum() >= 16
    x = x[keep]
    _, grad = vg(x)
    fd = _central_fd(lambda z: mlp(z).squeeze(-1), x)
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("seed", SEEDS[:2])
@pytest.mark.parametrize("cfg", CONFIGS.values(), ids=CONFIGS.keys())
def test_value_grad_onnx_matches_autograd(tmp_path: Path, seed: int, cfg: dict) -> None:
    mlp = _value_mlp(seed, cfg)
    path = export_onnx(
        ValueAndGrad(mlp), (_inputs(seed),), tmp_path / "v.onnx", ["feat"], ["value", "grad"]
    )
    x = _inputs(seed + 50, n=13)
    value, grad = _ort_run(path, {"feat": x.numpy()})
    v_ref, g_ref = _autograd(lambda z: mlp(z).squeeze(-1), x)
    np.testing.assert_allclose(value, v_ref.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(grad, g_ref.numpy(), rtol=1e-4, atol=1e-5)


def test_layernorm_eps_is_in_the_gradient() -> None:
    """A large eps changes the derivative; a VJP that ignored it would fail here."""
    torch.manual_seed(0)
    mlp = nn.Sequential(nn.Linear(F, 8), nn.LayerNorm(8, eps=0.5), nn.SiLU(), nn.Linear(8, 1))
    _randomise_layernorm(mlp)
    x = _inputs(3) * 0.3
    _, grad = ValueAndGrad(mlp)(x)
    _, g_ref = _autograd(lambda z: mlp(z).squeeze(-1), x)
    torch.testing.assert_close(grad, g_ref, rtol=1e-5, atol=1e-6)


def test_unsupported_layers_and_heads_are_refused() -> None:
    with pytest.raises(TypeError, match="GELU"):
        ValueAndGrad(nn.Sequential(nn.Linear(F, 4), nn.GELU(), nn.Linear(4, 1)))
    with pytest.raises(ValueError, match="one output"):
        ValueAndGrad(MLP(F, [4], 3))
    with pytest.raises(ValueError, match="activation"):
        MLP(F, [4], 1, activation="gelu")


# ---------------------------------------------------------------------------------------------
# QOfPolicyAndGrad


def _q_and_pi(seed: int, cfg: dict) -> tuple[MLP, nn.Module]:
    return _value_mlp(seed, cfg, in_size=F + A), _policy(seed, cfg)


def _v_of_pi(q: nn.Module, pi: nn.Module) -> Callable[[Tensor], Tensor]:
    return lambda z: q(torch.cat([z, pi(z)], dim=-1)).squeeze(-1)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("cfg", CONFIGS.values(), ids=CONFIGS.keys())
def test_q_of_policy_matches_autograd_and_fd(seed: int, cfg: dict) -> None:
    q, pi = _q_and_pi(seed, cfg)
    x = _inputs(seed)
    value, grad = QOfPolicyAndGrad(q, pi)(x)
    v_ref, g_ref = _autograd(_v_of_pi(q, pi), x)
    torch.testing.assert_close(value, v_ref, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grad, g_ref, rtol=1e-5, atol=1e-6)

    q64, pi64 = q.double(), pi.double()
    x64 = _inputs(seed, n=32, dtype=torch.float64)
    keep = (
        torch.minimum(
            _relu_margin(pi64, x64), _relu_margin(q64, torch.cat([x64, pi64(x64)], dim=-1))
        )
        > 1e-4
    )
    assert keep.sum() >= 16
    x64 = x64[keep]
    _, grad64 = QOfPolicyAndGrad(q64, pi64)(x64)
    torch.testing.assert_close(grad64, _central_fd(_v_of_pi(q64, pi64), x64), rtol=1e-6, atol=1e-8)


def test_q_of_policy_includes_the_chain_through_pi() -> None:
    """The direct path alone differs from the full gradient: the policy term is really there."""
    q, pi = _q_and_pi(0, CONFIGS["tanh"])
    x = _inputs(0)
    _, grad = QOfPolicyAndGrad(q, pi)(x)
    _, direct = _autograd(lambda z: q(torch.cat([z, pi(z).detach()], dim=-1)).squeeze(-1), x)
    assert (grad - direct).abs().max() > 1e-3


@pytest.mark.parametrize("cfg", CONFIGS.values(), ids=CONFIGS.keys())
def test_q_of_policy_onnx_matches_autograd(tmp_path: Path, cfg: dict) -> None:
    q, pi = _q_and_pi(1, cfg)
    path = export_onnx(
        QOfPolicyAndGrad(q, pi), (_inputs(1),), tmp_path / "q.onnx", ["feat"], ["value", "grad"]
    )
    x = _inputs(77, n=11)
    value, grad = _ort_run(path, {"feat": x.numpy()})
    v_ref, g_ref = _autograd(_v_of_pi(q, pi), x)
    np.testing.assert_allclose(value, v_ref.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(grad, g_ref.numpy(), rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Export and parity


def test_parity_check_passes_and_catches_a_mismatch(tmp_path: Path) -> None:
    mlp = _value_mlp(0, CONFIGS["layernorm-silu"])
    vg = ValueAndGrad(mlp)
    example = (_inputs(0),)
    path = export_onnx(vg, example, tmp_path / "v.onnx", ["feat"], ["value", "grad"])
    assert parity_check(vg, path, example) < 1e-4

    other = copy.deepcopy(mlp)
    with torch.no_grad():
        # Not a uniform shift of the first layer: the LayerNorm after it would cancel that.
        other.net[-1].weight.add_(0.05 * torch.randn_like(other.net[-1].weight))
    with pytest.raises(ParityError, match=r"'value'.*max abs error"):
        parity_check(ValueAndGrad(other), path, example)


def test_export_is_deterministic(tmp_path: Path) -> None:
    vg = ValueAndGrad(_value_mlp(0, CONFIGS["layernorm-silu"]))
    a = export_onnx(vg, (_inputs(0),), tmp_path / "a.onnx", ["feat"], ["value", "grad"])
    b = export_onnx(vg, (_inputs(1),), tmp_path / "b.onnx", ["feat"], ["value", "grad"])
    assert a.read_bytes() == b.read_bytes()


def test_export_keeps_unused_inputs_and_dynamic_batch(tmp_path: Path) -> None:
    class Posterior(nn.Module):
        def forward(self, h: Tensor, embed: Tensor) -> Tensor:
            return embed * 2.0

    example = (torch.zeros(3, 0), torch.randn(3, 4))
    path = export_onnx(Posterior(), example, tmp_path / "p.onnx", ["h", "embed"], ["post"])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [(i.name, i.shape) for i in sess.get_inputs()] == [
        ("h", ["batch", 0]),
        ("embed", ["batch", 4]),
    ]
    assert [(o.name, o.shape) for o in sess.get_outputs()] == [("post", ["batch", 4])]
    (post,) = sess.run(
        None, {"h": np.zeros((5, 0), np.float32), "embed": np.ones((5, 4), np.float32)}
    )
    assert post.shape == (5, 4)


# ---------------------------------------------------------------------------------------------
# write_bundle and the loader


def _small_bundle(out: Path, seed: int = 0) -> None:
    D, S, E = 3, 2, 4
    torch.manual_seed(seed)

    class Encoder(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = MLP(5, [8], E)

        def forward(self, obs: Tensor) -> Tensor:
            return self.net(obs)

    class Dynamics(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.gru = nn.GRUCell(S + A, D)
            self.prior = nn.Linear(D, S)

        def forward(self, h: Tensor, s: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
            h2 = self.gru(torch.cat([s, action], dim=-1), h)
            return h2, self.prior(h2)

    class Posterior(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = nn.Linear(D + E, S)

        def forward(self, h: Tensor, embed: Tensor) -> Tensor:
            return self.net(torch.cat([h, embed], dim=-1))

    B = 4
    feat = torch.randn(B, D + S)
    policy = nn.Sequential(
        MLP(D + S, [8], A, final_activation="tanh"), Affine.from_bounds([-1.0, -1.0], [1.0, 1.0])
    )
    write_bundle(
        out,
        name="small",
        version="0.0.1",
        observation=[{"name": "obs", "shape": [5]}],
        action={"shape": [A], "low": [-1.0, -1.0], "high": [1.0, 1.0]},
        latent={"deter_size": D, "stoch_size": S, "embed_size": E},
        filter={"q_max": 0.3},
        networks={
            "encoder": (Encoder(), (torch.randn(B, 5),)),
            "dynamics": (Dynamics(), (torch.randn(B, D), torch.randn(B, S), torch.rand(B, A))),
            "posterior": (Posterior(), (torch.randn(B, D), torch.randn(B, E))),
            "value": (ValueAndGrad(MLP(D + S, [8], 1, layer_norm=True)), (feat,)),
            "policy": (policy, (feat,)),
        },
        training={"dataset": "random", "seed": seed},
    )


def test_write_bundle_round_trip(tmp_path: Path) -> None:
    _small_bundle(tmp_path / "b")
    bundle = Bundle.load(tmp_path / "b")
    m = bundle.manifest
    assert sorted(m.networks) == ["dynamics", "encoder", "policy", "posterior", "value"]
    assert m.training.dataset == "random" and m.filter.q_max == 0.3
    feat = np.random.default_rng(0).standard_normal((6, 5)).astype(np.float32)
    value, grad = bundle.run("value", {"feat": feat})
    assert value.shape == (6,) and grad.shape == (6, 5)
    h_next, prior = bundle.run(
        "dynamics", {"h": feat[:, :3], "s": feat[:, 3:], "action": np.zeros((6, 2), np.float32)}
    )
    assert h_next.shape == (6, 3) and prior.shape == (6, 2)

    # Rebuilding unchanged networks leaves every byte alone (created and git revision kept).
    before = {p.name: p.read_bytes() for p in (tmp_path / "b").iterdir()}
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    manifest["created"] = "2000-01-01T00:00:00+00:00"
    (tmp_path / "b" / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    _small_bundle(tmp_path / "b")
    after = {p.name: p.read_bytes() for p in (tmp_path / "b").iterdir()}
    assert read_manifest(tmp_path / "b").created == "2000-01-01T00:00:00+00:00"
    assert {k: v for k, v in after.items() if k != "manifest.json"} == {
        k: v for k, v in before.items() if k != "manifest.json"
    }

    # Different weights: new hashes, so a fresh `created`.
    _small_bundle(tmp_path / "b", seed=1)
    assert read_manifest(tmp_path / "b").created != "2000-01-01T00:00:00+00:00"


def test_write_bundle_rejects_wrong_example_shape(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'feat'"):
        write_bundle(
            tmp_path / "bad",
            name="bad",
            version="0",
            observation=[{"name": "obs", "shape": [2]}],
            action={"shape": [2], "low": [-1, -1], "high": [1, 1]},
            latent={"deter_size": 0, "stoch_size": 2, "embed_size": 2},
            filter={"q_max": 0.1},
            networks={
                "encoder": (nn.Identity(), (torch.zeros(2, 2),)),
                "dynamics": (
                    nn.Identity(),
                    (torch.zeros(2, 0), torch.zeros(2, 2), torch.zeros(2, 2)),
                ),
                "posterior": (nn.Identity(), (torch.zeros(2, 0), torch.zeros(2, 2))),
                "value": (ValueAndGrad(MLP(3, [], 1)), (torch.zeros(2, 3),)),
                "policy": (nn.Identity(), (torch.zeros(2, 2),)),
            },
        )


def test_load_refuses_modified_onnx(tmp_path: Path) -> None:
    b = copy_bundle(TOY, tmp_path / "toy")
    Bundle.load(b)
    with (b / "value.onnx").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match=r"value: sha256 of value\.onnx"):
        Bundle.load(b)


@pytest.mark.parametrize(
    ("role", "io", "index", "field", "bad", "message"),
    [
        ("value", "outputs", 1, "shape", ["batch", 3], r"value: output 'grad' has shape"),
        ("policy", "inputs", 0, "name", "features", r"policy: input names \['features'\]"),
        ("dynamics", "outputs", 0, "name", "h_out", r"dynamics: output names \['h_out'"),
    ],
)
def test_load_refuses_manifest_with_wrong_tensor(
    tmp_path: Path, role: str, io: str, index: int, field: str, bad: object, message: str
) -> None:
    b = copy_bundle(TOY, tmp_path / "toy")
    path = b / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["networks"][role][io][index][field] = bad
    path.write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=message):
        Bundle.load(b)


# ---------------------------------------------------------------------------------------------
# The committed toy bundle


def test_toy_bundle_computes_the_analytic_functions() -> None:
    bundle = Bundle.load(TOY)
    m = bundle.manifest
    assert m.latent.feat_size == 2 and m.filter.q_max == 0.5 and m.filter.delta == 0.0
    assert m.filter.window is None and m.training.dataset == "analytic"
    rng = np.random.default_rng(0)
    s = rng.uniform(-5, 5, (64, 2)).astype(np.float32)
    s[0] = 0.0  # the origin: gradient and policy are 0, not NaN
    a = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    n = np.linalg.norm(s, axis=1)
    unit = s / np.maximum(n, 1e-12)[:, None]

    (embed,) = bundle.run("encoder", {"state": s})
    np.testing.assert_array_equal(embed, s)
    h_next, prior = bundle.run(
        "dynamics", {"h": np.zeros((64, 0), np.float32), "s": s, "action": a}
    )
    assert h_next.shape == (64, 0)
    np.testing.assert_allclose(prior, s + 0.1 * a, rtol=1e-6, atol=1e-6)
    (post,) = bundle.run("posterior", {"h": np.zeros((64, 0), np.float32), "embed": s})
    np.testing.assert_array_equal(post, s)
    value, grad = bundle.run("value", {"feat": s})
    np.testing.assert_allclose(value, n - 1, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(grad, unit, rtol=1e-6, atol=1e-6)
    (action,) = bundle.run("policy", {"feat": s})
    np.testing.assert_allclose(action, unit, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(action[0], [0.0, 0.0])
    (margin,) = bundle.run("margin", {"feat": s})
    np.testing.assert_allclose(margin, n - 1, rtol=1e-6, atol=1e-6)


def test_toy_rebuild_matches_committed_hashes(tmp_path: Path) -> None:
    committed = read_manifest(TOY)
    rebuilt = build_toy(tmp_path / "toy")
    assert {r: n.sha256 for r, n in rebuilt.networks.items()} == {
        r: n.sha256 for r, n in committed.networks.items()
    }
    assert rebuilt.model_dump(exclude={"created", "git_revision"}) == committed.model_dump(
        exclude={"created", "git_revision"}
    )


def test_cli_builds_toy_and_rejects_unknown(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from training.cli import main

    assert main(["toy", "--out", str(tmp_path / "t")]) == 0
    out = capsys.readouterr().out
    assert "value.onnx" in out and read_manifest(tmp_path / "t").networks["value"].sha256 in out
    with pytest.raises(SystemExit):
        main(["nosuchbundle"])
    assert "invalid choice" in capsys.readouterr().err
