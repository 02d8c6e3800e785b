"""V and dV/dfeat as one hand-built ONNX graph, for value MLPs of Linear, LayerNorm and activations.

Why not trace ``ValueAndGrad``: the traced analytic backward recomputes what the forward pass
already has (each LayerNorm's mean and standard deviation, each sigmoid), and multiplies by
constants that can be folded into the weights. For the Franka value network (160 -> 256 -> 256 ->
256 -> 1, LayerNorm and SiLU) that is 99 nodes against 58 here, and the service calls this graph
K + 1 times per pessimistic step. Here:

- the forward LayerNormalization node also returns its mean and inverse standard deviation (its
  optional outputs), from which x_hat is rebuilt once;
- SiLU's derivative reuses the forward sigmoid: s + a (1 - s) with a = y s;
- each LayerNorm's scale is folded into the columns of the backward matrix of the layer after it
  (an elementwise factor commutes with the activation's), and the head's weight row, a constant,
  into the first backward factor.

Supported: one or more blocks Linear, [LayerNorm], SiLU | Tanh | ReLU, then a Linear with one
output. Anything else returns None from ``build_value_and_grad`` and is traced as before.
``training.export.parity_check`` compares the result with torch like every other export.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from torch import nn

__all__ = ["build_value_and_grad", "parse_blocks"]

_ACTS = (nn.SiLU, nn.Tanh, nn.ReLU)


@dataclass
class _Block:
    linear: nn.Linear
    norm: nn.LayerNorm | None
    act: nn.Module


def parse_blocks(layers: Sequence[nn.Module]) -> tuple[list[_Block], nn.Linear] | None:
    """The hidden blocks and the scalar head, or None when the layout is not one supported."""
    blocks: list[_Block] = []
    i, n = 0, len(layers)
    while i < n - 1:
        lin = layers[i]
        if not isinstance(lin, nn.Linear) or lin.bias is None:
            return None
        i += 1
        norm = None
        if i < n and isinstance(layers[i], nn.LayerNorm):
            norm = layers[i]
            if norm.weight is None or norm.bias is None or len(norm.normalized_shape) != 1:
                return None
            i += 1
        if i >= n or not isinstance(layers[i], _ACTS):
            return None
        blocks.append(_Block(lin, norm, layers[i]))
        i += 1
    head = layers[-1] if layers else None
    if (not blocks or i != n - 1 or not isinstance(head, nn.Linear) or head.out_features != 1
            or head.bias is None):
        return None
    return blocks, head


class _Graph:
    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._k = 0

    def const(self, name: str, value: np.ndarray | float, dtype: type = np.float32) -> str:
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op: str, inputs: Sequence[str], n_out: int = 1, name: str | None = None,
           **attrs: object) -> list[str]:
        self._k += 1
        outs = [name] if name is not None and n_out == 1 else [
            f"{op.lower()}_{self._k}_{j}" for j in range(n_out)]
        self.nodes.append(helper.make_node(op, list(inputs), outs, **attrs))
        return outs

    def one(self, op: str, inputs: Sequence[str], name: str | None = None, **attrs: object) -> str:
        return self.op(op, inputs, 1, name, **attrs)[0]


def _np(t: nn.Parameter | None) -> np.ndarray:
    assert t is not None
    return t.detach().cpu().double().numpy()


def build_value_and_grad(
    layers: Sequence[nn.Module],
    input_name: str = "feat",
    output_names: tuple[str, str] = ("value", "grad"),
    opset: int = 17,
) -> onnx.ModelProto | None:
    """feat [B, F] -> (V [B], dV/dfeat [B, F]) for the supported layouts (module docstring)."""
    parsed = parse_blocks(layers)
    if parsed is None:
        return None
    blocks, head = parsed
    g = _Graph()
    one = g.const("one", 1.0)
    zero = g.const("zero", 0.0)
    x = input_name
    cache: list[tuple[str | None, str | None, str]] = []  # (x_hat, rstd, activation's slope)
    for i, b in enumerate(blocks):
        z = g.one("Gemm", [x, g.const(f"w{i}", _np(b.linear.weight)),
                           g.const(f"b{i}", _np(b.linear.bias))], transB=1)
        xh = rs = None
        y = z
        if b.norm is not None:
            y, mu, rs = g.op("LayerNormalization",
                             [z, g.const(f"ln_w{i}", _np(b.norm.weight)),
                              g.const(f"ln_b{i}", _np(b.norm.bias))], 3,
                             axis=-1, epsilon=float(b.norm.eps))
            xh = g.one("Mul", [g.one("Sub", [z, mu]), rs])
        if isinstance(b.act, nn.SiLU):
            s = g.one("Sigmoid", [y])
            a = g.one("Mul", [y, s])
            d = g.one("Add", [s, g.one("Mul", [a, g.one("Sub", [one, s])])])
        elif isinstance(b.act, nn.Tanh):
            a = g.one("Tanh", [y])
            d = g.one("Sub", [one, g.one("Mul", [a, a])])
        else:
            a = g.one("Relu", [y])
            d = g.one("Cast", [g.one("Greater", [y, zero])], to=TensorProto.FLOAT)
        cache.append((xh, rs, d))
        x = a
    v = g.one("Gemm", [x, g.const("w_head", _np(head.weight)), g.const("b_head", _np(head.bias))],
              transB=1)
    g.one("Squeeze", [v, g.const("axis1", np.array([1]), np.int64)], name=output_names[0])

    # Backward. `up` is dV/d(act_i) times the LayerNorm scale of block i folded in (None: the
    # head's constant row, kept as a constant factor instead).
    up: str | None = None
    const_row = _np(head.weight)[0]
    for i in range(len(blocks) - 1, -1, -1):
        b = blocks[i]
        xh, rs, d = cache[i]
        scale = _np(b.norm.weight) if b.norm is not None else None
        if up is None:
            row = const_row * (scale if scale is not None else 1.0)
            gh = g.one("Mul", [d, g.const(f"row{i}", row)])
        else:
            gh = g.one("Mul", [up, d])
        if b.norm is not None:
            assert xh is not None and rs is not None
            m1 = g.one("ReduceMean", [gh], axes=[-1], keepdims=1)
            m2 = g.one("ReduceMean", [g.one("Mul", [gh, xh])], axes=[-1], keepdims=1)
            r = g.one("Sub", [g.one("Sub", [gh, m1]), g.one("Mul", [xh, m2])])
            gh = g.one("Mul", [r, rs])
        w = _np(b.linear.weight)  # [out, in]: dV/d(in) = dV/d(out) @ w
        if i > 0:
            prev = blocks[i - 1].norm
            if prev is not None:
                w = w * _np(prev.weight)[None, :]
            up = g.one("MatMul", [gh, g.const(f"wt{i}", w)])
        else:
            g.one("MatMul", [gh, g.const(f"wt{i}", w)], name=output_names[1])

    F = blocks[0].linear.in_features
    graph = helper.make_graph(
        g.nodes, "value_and_grad",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["batch", F])],
        [helper.make_tensor_value_info(output_names[0], TensorProto.FLOAT, ["batch"]),
         helper.make_tensor_value_info(output_names[1], TensorProto.FLOAT, ["batch", F])],
        g.inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)],
                              producer_name="skeptic.training.value_graph")
    model.ir_version = min(model.ir_version, 8)
    onnx.checker.check_model(model)
    return model
