"""Graph rewrites after export: the same outputs from fewer passes over the encoder's maps."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from service.bundle import Bundle
from training.graph_passes import fuse_matvecs, main, rewrite_bundle

pytestmark = pytest.mark.train

REPO = Path(__file__).resolve().parents[1]
K, N = 5, 48


def _centroid_model(extra_matvec: bool = False, length: int = N) -> onnx.ModelProto:
    """The shape of `SpatialCentroid`: sum(w x) / sum(w), the same for y, and log sum(w)."""
    rng = np.random.default_rng(0)
    inits = [numpy_helper.from_array(rng.standard_normal(N).astype(np.float32), "xs"),
             numpy_helper.from_array(rng.standard_normal(length).astype(np.float32), "ys"),
             numpy_helper.from_array(np.array([-1], dtype=np.int64), "axes"),
             numpy_helper.from_array(np.array(1e-3, dtype=np.float32), "eps")]
    nodes = [
        helper.make_node("Relu", ["x"], ["w"]),
        helper.make_node("ReduceSum", ["w", "axes"], ["s"], keepdims=0),
        helper.make_node("Add", ["s", "eps"], ["se"]),
        helper.make_node("MatMul", ["w", "xs"], ["mx"]),
        helper.make_node("Div", ["mx", "se"], ["cx"]),
        helper.make_node("Log", ["se"], ["ls"]),
    ]
    outputs = ["cx", "ls"]
    if length == N:
        nodes += [helper.make_node("MatMul", ["w", "ys"], ["my"]),
                  helper.make_node("Div", ["my", "se"], ["cy"])]
        outputs.append("cy")
    if extra_matvec:
        inits.append(numpy_helper.from_array(rng.standard_normal(N).astype(np.float32), "zs"))
        nodes.append(helper.make_node("MatMul", ["w", "zs"], ["mz"]))
        outputs.append("mz")
    graph = helper.make_graph(
        nodes, "centroids",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", K, N])],
        [helper.make_tensor_value_info(o, TensorProto.FLOAT, ["batch", K]) for o in outputs],
        inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _run(model: onnx.ModelProto, x: np.ndarray) -> list[np.ndarray]:
    s = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return s.run(None, {"x": x})


@pytest.mark.parametrize("extra", [False, True])
def test_the_matvecs_and_the_sum_become_one_matmul_with_the_same_outputs(extra: bool) -> None:
    model = _centroid_model(extra_matvec=extra)
    fused, n = fuse_matvecs(model)
    assert n == 1
    ops = [node.op_type for node in fused.graph.node]
    assert ops.count("MatMul") == 1 and "ReduceSum" not in ops
    w = next(t for t in fused.graph.initializer if t.name.endswith("fused_matvec_weight"))
    assert list(w.dims) == [N, 4 if extra else 3]
    x = np.random.default_rng(1).standard_normal((7, K, N)).astype(np.float32)
    for a, b in zip(_run(model, x), _run(fused, x), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


def test_a_graph_without_the_pattern_is_left_alone() -> None:
    model = _centroid_model(length=N + 1)  # one matvec, a sum over another length: no group
    model.graph.node.remove(next(n for n in model.graph.node if n.op_type == "ReduceSum"))
    model.graph.node.insert(1, helper.make_node("Identity", ["w"], ["s0"]))
    model.graph.node.insert(2, helper.make_node("ReduceMax", ["s0"], ["s"], keepdims=0,
                                                axes=[-1]))
    model.opset_import[0].version = 17
    fused, n = fuse_matvecs(model)
    assert n == 0
    assert [x.op_type for x in fused.graph.node] == [x.op_type for x in model.graph.node]


def _unfuse(model: onnx.ModelProto) -> onnx.ModelProto:
    """The inverse of `fuse_matvecs` on one group: the centroid products as exported."""
    g = model.graph
    mm = next(n for n in g.node if n.name.endswith("/FusedMatMul"))
    x, wname = mm.input
    inits = {t.name: t for t in g.initializer}
    w = numpy_helper.to_array(inits[wname])
    split = next(n for n in g.node if n.name.endswith("/FusedSplit"))
    squeezes = {n.input[0]: n for n in g.node if n.op_type == "Squeeze"
                and n.input[0] in split.output}
    outs = [squeezes[p].output[0] for p in split.output]
    new = []
    for j, o in enumerate(outs):
        col = w[:, j].astype(np.float32)
        if np.all(col == 1.0):
            g.initializer.append(numpy_helper.from_array(np.array([-1], dtype=np.int64),
                                                         f"{o}/axes"))
            new.append(helper.make_node("ReduceSum", [x, f"{o}/axes"], [o], keepdims=0))
        else:
            g.initializer.append(numpy_helper.from_array(col, f"{o}/vector"))
            new.append(helper.make_node("MatMul", [x, f"{o}/vector"], [o]))
    gone = {id(mm), id(split), *(id(n) for n in squeezes.values())}
    at = next(i for i, n in enumerate(g.node) if id(n) == id(mm))
    nodes = [n for n in g.node if id(n) not in gone]
    nodes[at:at] = new
    del g.node[:]
    g.node.extend(nodes)
    used = {i for n in g.node for i in n.input}
    for t in [t for t in g.initializer if t.name not in used]:
        g.initializer.remove(t)
    onnx.checker.check_model(model)
    return model


def _unfused_copy(tmp_path: Path) -> Path:
    """The shipped Dubins bundle with its encoder as the exporter writes it (unfused)."""
    import hashlib

    dst = tmp_path / "dubins"
    shutil.copytree(REPO / "exported_models" / "dubins", dst)
    model = _unfuse(onnx.load(str(dst / "encoder.onnx")))
    raw = model.SerializeToString()
    (dst / "encoder.onnx").write_bytes(raw)
    m = json.loads((dst / "manifest.json").read_text())
    m["networks"]["encoder"]["sha256"] = hashlib.sha256(raw).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
    (dst / "manifest.sig").unlink(missing_ok=True)
    return dst


def test_the_shipped_bundles_are_already_rewritten(tmp_path: Path) -> None:
    for name in ("dubins", "franka", "toy", "dubins_int8", "franka_int8"):
        dst = tmp_path / name
        shutil.copytree(REPO / "exported_models" / name, dst)
        manifest = (dst / "manifest.json").read_bytes()
        assert rewrite_bundle(dst, "9.9.9") == []
        assert (dst / "manifest.json").read_bytes() == manifest


def test_rewriting_a_bundle_keeps_its_outputs_and_updates_its_hashes(tmp_path: Path) -> None:
    src = REPO / "exported_models" / "dubins"
    dst = _unfused_copy(tmp_path)
    before = json.loads((dst / "manifest.json").read_text())
    assert [n.op_type for n in onnx.load(str(dst / "encoder.onnx")).graph.node].count(
        "MatMul") == 2
    results = rewrite_bundle(dst, "9.9.9")
    assert [r.role for r in results] == ["encoder"] and results[0].max_abs < 1e-5
    after = json.loads((dst / "manifest.json").read_text())
    assert after["version"] == "9.9.9"
    assert after["networks"]["encoder"]["sha256"] != before["networks"]["encoder"]["sha256"]
    assert after["networks"]["value"] == before["networks"]["value"]
    b_old, b_new = Bundle.load(src), Bundle.load(dst)  # the loader checks every hash (the
    # shipped bundle is the fused one: the rewrite must give back its function)
    spec = b_old.sessions["encoder"].get_inputs()
    rng = np.random.default_rng(3)
    feed = {i.name: (rng.integers(0, 256, [16, *i.shape[1:]], dtype=np.uint8) if "uint8" in i.type
                     else rng.standard_normal([16, *i.shape[1:]]).astype(np.float32))
            for i in spec}
    np.testing.assert_allclose(b_new.sessions["encoder"].run(None, feed)[0],
                               b_old.sessions["encoder"].run(None, feed)[0], atol=1e-5)


def test_a_rewrite_outside_the_tolerance_leaves_the_bundle_unchanged(tmp_path: Path,
                                                                    capsys) -> None:
    dst = _unfused_copy(tmp_path)
    manifest = (dst / "manifest.json").read_bytes()
    encoder = (dst / "encoder.onnx").read_bytes()
    assert main(["--bundle", str(dst), "--version", "9.9.9", "--tolerance", "-1"]) == 1
    assert "bundle left unchanged" in capsys.readouterr().err
    assert (dst / "manifest.json").read_bytes() == manifest
    assert (dst / "encoder.onnx").read_bytes() == encoder
