"""The hand-built value-and-gradient graph: same function as ValueAndGrad, fewer nodes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from training.export import MLP, ValueAndGrad, export_onnx, parity_check
from training.value_graph import build_value_and_grad, parse_blocks

pytestmark = pytest.mark.train

F = 10
LAYOUTS = {
    "layernorm-silu": {"activation": "silu", "layer_norm": True},
    "layernorm-tanh": {"activation": "tanh", "layer_norm": True},
    "relu": {"activation": "relu"},
    "silu": {"activation": "silu"},
}


def _mlp(seed: int, cfg: dict) -> MLP:
    torch.manual_seed(seed)
    mlp = MLP(F, [24, 16, 12], 1, **cfg)
    for m in mlp.modules():  # non-default LayerNorm affine: the folded scale must matter
        if isinstance(m, nn.LayerNorm):
            with torch.no_grad():
                m.weight.uniform_(0.3, 2.0)
                m.bias.uniform_(-0.5, 0.5)
    return mlp


def _run(model: onnx.ModelProto, x: np.ndarray) -> list[np.ndarray]:
    so = ort.SessionOptions()
    so.log_severity_level = 3
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    return sess.run(None, {"feat": x})


@pytest.mark.parametrize("cfg", LAYOUTS.values(), ids=LAYOUTS.keys())
@pytest.mark.parametrize("seed", (0, 1))
def test_compact_graph_matches_autograd(cfg: dict, seed: int) -> None:
    mlp = _mlp(seed, cfg)
    model = build_value_and_grad(ValueAndGrad(mlp).layers)
    assert model is not None
    x = torch.randn(13, F, generator=torch.Generator().manual_seed(seed + 7))
    xr = x.clone().requires_grad_(True)
    v_ref = mlp(xr).squeeze(-1)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), xr)
    v, g = _run(model, x.numpy())
    assert v.shape == (13,) and g.shape == (13, F)
    np.testing.assert_allclose(v, v_ref.detach().numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g, g_ref.numpy(), rtol=1e-4, atol=1e-5)


def test_export_writes_the_compact_graph_with_fewer_nodes(tmp_path: Path) -> None:
    """export_onnx picks the hand-built graph; it passes the bundle's parity check and is
    smaller than the traced analytic backward of the same module."""
    mlp = _mlp(0, LAYOUTS["layernorm-silu"])
    vg = ValueAndGrad(mlp)
    ex = (torch.randn(4, F),)
    path = export_onnx(vg, ex, tmp_path / "value.onnx", ["feat"], ["value", "grad"])
    compact = onnx.load(str(path))
    assert compact.producer_name == "skeptic.training.value_graph"
    assert parity_check(vg, path, ex) < 1e-4
    traced = tmp_path / "traced.onnx"
    torch.onnx.export(vg.eval(), ex, str(traced), dynamo=False, opset_version=17,
                      input_names=["feat"], output_names=["value", "grad"],
                      dynamic_axes={"feat": {0: "batch"}})
    assert len(compact.graph.node) < len(onnx.load(str(traced)).graph.node)
    assert [o.name for o in compact.graph.output] == ["value", "grad"]


def test_unsupported_layouts_fall_back_to_tracing(tmp_path: Path) -> None:
    final_tanh = MLP(F, [8], 1, activation="silu", final_activation="tanh")
    two_outputs = nn.Sequential(nn.Linear(F, 8), nn.SiLU(), nn.Linear(8, 2))
    no_hidden = nn.Sequential(nn.Linear(F, 1))
    for m in (final_tanh.net, no_hidden):
        assert parse_blocks(list(m)) is None
    assert parse_blocks(list(two_outputs)) is None
    vg = ValueAndGrad(final_tanh)
    path = export_onnx(vg, (torch.randn(3, F),), tmp_path / "v.onnx", ["feat"],
                       ["value", "grad"])
    assert onnx.load(str(path)).producer_name != "skeptic.training.value_graph"
    assert parity_check(vg, path, (torch.randn(3, F),)) < 1e-4
