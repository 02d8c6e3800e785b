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

from service.bundle.loader import Bundle
from tests.conftest import COMMITTED_BUNDLES
from training.graph_passes import (
    _affine_chain,
    centroids_channels_last,
    fuse_matvecs,
    main,
    rewrite_bundle,
)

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
    return _with_nodes(model, nodes)


def _with_nodes(model: onnx.ModelProto, nodes: list[onnx.NodeProto]) -> onnx.ModelProto:
    """The model's graph set to these nodes (copied first: clearing the field may reuse the
    messages a list points at), without the initializers nothing reads any more; checked."""
    g = model.graph
    nodes = [onnx.NodeProto.FromString(n.SerializeToString()) for n in nodes]
    del g.node[:]
    g.node.extend(nodes)
    used = {i for n in g.node for i in n.input}
    for t in [t for t in g.initializer if t.name not in used]:
        g.initializer.remove(t)
    onnx.checker.check_model(model)
    return model


def _channels_first(model: onnx.ModelProto) -> onnx.ModelProto:
    """The inverse of `centroids_channels_last`: the detector as a 1x1 Conv on the normalised
    NCHW image (the one the strided convolutions read), the products as `MatMul(maps, W)`."""
    g = model.graph
    inits = {t.name: t for t in g.initializer}
    gemm = next(n for n in g.node if n.name.endswith("/DetectGemm"))
    p = gemm.name[: -len("/DetectGemm")]
    conv1 = next(n for n in g.node if n.op_type == "Conv")
    _, a, c, _ = _affine_chain(g, conv1.input[0])
    wd = numpy_helper.to_array(inits[gemm.input[1]]).astype(np.float64) / a  # [C, K]
    b = numpy_helper.to_array(inits[gemm.input[2]]).astype(np.float64) - c * wd.sum(0)
    k = wd.shape[1]
    mats = sorted((n for n in g.node if n.name.startswith(f"{p}/ProductsMatMul_")),
                  key=lambda n: n.name)
    g.initializer.extend([
        numpy_helper.from_array(wd.T.reshape(k, -1, 1, 1).astype(np.float32), f"{p}/w"),
        numpy_helper.from_array(b.astype(np.float32), f"{p}/b"),
        numpy_helper.from_array(np.array([0, k, -1], np.int64), f"{p}/flat")])
    new = [helper.make_node("Conv", [conv1.input[0], f"{p}/w", f"{p}/b"], [f"{p}/conv"],
                            kernel_shape=[1, 1]),
           helper.make_node("Relu", [f"{p}/conv"], [f"{p}/relu"]),
           helper.make_node("Reshape", [f"{p}/relu", f"{p}/flat"], [f"{p}/flat_maps"])]
    for j, mm in enumerate(mats):
        tr = next(n for n in g.node if n.input and n.input[0] == mm.output[0])
        w = numpy_helper.to_array(inits[mm.input[0]]).T
        g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w), f"{p}/cols_{j}"))
        new.append(helper.make_node("MatMul", [f"{p}/flat_maps", f"{p}/cols_{j}"],
                                    [tr.output[0]], name=f"{p}/flat_maps/FusedMatMul"))
    ours = [n.name.startswith(f"{p}/") for n in g.node]
    at = ours.index(True)  # after the normalisation
    rest = [n for n, o in zip(g.node[at:], ours[at:], strict=True) if not o]
    return _with_nodes(model, [*g.node[:at], *new, *rest])


def _unfused_copy(tmp_path: Path) -> Path:
    """The shipped Dubins bundle with its encoder as the exporter writes it (no pass applied)."""
    import hashlib

    dst = tmp_path / "dubins"
    shutil.copytree(REPO / "exported_models" / "dubins", dst)
    model = _unfuse(_channels_first(onnx.load(str(dst / "encoder.onnx"))))
    raw = model.SerializeToString()
    (dst / "encoder.onnx").write_bytes(raw)
    m = json.loads((dst / "manifest.json").read_text())
    m["networks"]["encoder"]["sha256"] = hashlib.sha256(raw).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
    (dst / "manifest.sig").unlink(missing_ok=True)
    return dst


def test_the_shipped_bundles_are_already_rewritten(tmp_path: Path) -> None:
    assert {"dubins", "franka", "toy", "dubins_int8", "franka_int8", "stack_cube"} <= set(
        COMMITTED_BUNDLES)
    for name in COMMITTED_BUNDLES:
        dst = tmp_path / name
        shutil.copytree(REPO / "exported_models" / name, dst)
        manifest = (dst / "manifest.json").read_bytes()
        assert rewrite_bundle(dst, "9.9.9") == []
        assert (dst / "manifest.json").read_bytes() == manifest


def test_rewriting_a_bundle_keeps_its_outputs_and_updates_its_hashes(tmp_path: Path) -> None:
    src = REPO / "exported_models" / "dubins"
    dst = _unfused_copy(tmp_path)
    before = json.loads((dst / "manifest.json").read_text())
    ops = [n.op_type for n in onnx.load(str(dst / "encoder.onnx")).graph.node]
    assert ops.count("MatMul") == 2 and "Gemm" in ops and ops.count("Conv") == 4
    results = rewrite_bundle(dst, "9.9.9")
    ops = [n.op_type for n in onnx.load(str(dst / "encoder.onnx")).graph.node]
    assert ops.count("Conv") == 3 and ops.count("MatMul") == 1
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


H = W = 6
C, KD = 4, 5


def _image_encoder(stride: int = 1, extra_reader: bool = False,
                   cast_late: bool = False, detectors: int = 1) -> onnx.ModelProto:
    """The exporter's image prologue and `SpatialCentroid`: uint8 NHWC, cast, NCHW, x / 255 - 0.5,
    a 1x1 detector, relu, [B, K, H*W] by a shape computed from the maps, the fused products;
    beside it a strided convolution that reads the same normalised image."""
    rng = np.random.default_rng(2)
    f = np.float32
    inits = [
        numpy_helper.from_array(np.array(255.0, f), "scale"),
        numpy_helper.from_array(np.array(0.5, f), "shift"),
        numpy_helper.from_array(rng.standard_normal((KD, C, 1, 1)).astype(f), "dw"),
        numpy_helper.from_array(rng.standard_normal(KD).astype(f), "db"),
        numpy_helper.from_array(rng.standard_normal((H * W, 3)).astype(f), "coords"),
        numpy_helper.from_array(rng.standard_normal((3, C, 2, 2)).astype(f), "cw"),
        numpy_helper.from_array(np.array([0], np.int64), "zero"),
        numpy_helper.from_array(np.array([2], np.int64), "two"),
        numpy_helper.from_array(np.array([-1], np.int64), "minus_one"),
    ]
    head = [helper.make_node("Cast", ["image"], ["f"], to=TensorProto.FLOAT),
            helper.make_node("Transpose", ["f"], ["nchw"], perm=[0, 3, 1, 2])]
    if cast_late:  # the transpose on the uint8 image, the cast after it
        head = [helper.make_node("Transpose", ["image"], ["u8"], perm=[0, 3, 1, 2]),
                helper.make_node("Cast", ["u8"], ["nchw"], to=TensorProto.FLOAT)]
    nodes = [
        *head,
        helper.make_node("Div", ["nchw", "scale"], ["d"]),
        helper.make_node("Sub", ["d", "shift"], ["x"]),
        helper.make_node("Conv", ["x", "dw", "db"], ["det"], kernel_shape=[1, 1],
                         strides=[stride, stride]),
        helper.make_node("Relu", ["det"], ["maps"]),
        helper.make_node("Shape", ["maps"], ["shape"]),
        helper.make_node("Slice", ["shape", "zero", "two"], ["bk"]),
        helper.make_node("Concat", ["bk", "minus_one"], ["flat_shape"], axis=0),
        helper.make_node("Reshape", ["maps", "flat_shape"], ["flat"]),
        helper.make_node("MatMul", ["flat", "coords"], ["products"]),
        helper.make_node("Conv", ["x", "cw"], ["conv"], kernel_shape=[2, 2], strides=[2, 2]),
    ]
    outputs = [helper.make_tensor_value_info("products", TensorProto.FLOAT, ["batch", KD, 3]),
               helper.make_tensor_value_info("conv", TensorProto.FLOAT,
                                             ["batch", 3, H // 2, W // 2])]
    for d in range(1, detectors):  # more detectors on the same image, each its own products
        inits += [numpy_helper.from_array(rng.standard_normal((KD, C, 1, 1)).astype(f), f"dw{d}"),
                  numpy_helper.from_array(rng.standard_normal(KD).astype(f), f"db{d}"),
                  numpy_helper.from_array(rng.standard_normal((H * W, 2)).astype(f), f"co{d}"),
                  numpy_helper.from_array(np.array([0, KD, -1], np.int64), f"flat{d}")]
        nodes += [helper.make_node("Conv", ["x", f"dw{d}", f"db{d}"], [f"det{d}"],
                                   kernel_shape=[1, 1]),
                  helper.make_node("Relu", [f"det{d}"], [f"maps{d}"]),
                  helper.make_node("Reshape", [f"maps{d}", f"flat{d}"], [f"flat_maps{d}"]),
                  helper.make_node("MatMul", [f"flat_maps{d}", f"co{d}"], [f"products{d}"])]
        outputs.append(helper.make_tensor_value_info(f"products{d}", TensorProto.FLOAT,
                                                     ["batch", KD, 2]))
    if extra_reader:
        nodes.append(helper.make_node("ReduceMax", ["maps"], ["peak"], keepdims=0))
        outputs.append(helper.make_tensor_value_info("peak", TensorProto.FLOAT,
                                                     ["batch", KD, H]))
    if stride != 1:
        inits[4] = numpy_helper.from_array(
            rng.standard_normal(((H // stride) * (W // stride), 3)).astype(f), "coords")
    graph = helper.make_graph(
        nodes, "image_encoder",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, ["batch", H, W, C])],
        outputs, inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _run_image(model: onnx.ModelProto, x: np.ndarray) -> list[np.ndarray]:
    s = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return s.run(None, {"image": x})


@pytest.mark.parametrize("detectors", [1, 2])
def test_the_centroid_detector_becomes_a_gemm_on_the_channels_last_image(detectors: int) -> None:
    model = _image_encoder(detectors=detectors)
    out, n = centroids_channels_last(model)
    assert n == detectors
    ops = [node.op_type for node in out.graph.node]
    assert ops.count("Conv") == 1 and ops.count("Gemm") == detectors and "Shape" not in ops
    gemm = next(node for node in out.graph.node if node.op_type == "Gemm")
    pixels = next(node for node in out.graph.node if node.output[0] == gemm.input[0])
    assert pixels.op_type == "Reshape" and pixels.input[0] == "f"  # reads before the transpose
    x = np.random.default_rng(4).integers(0, 256, (9, H, W, C), dtype=np.uint8)
    for a, b in zip(_run_image(model, x), _run_image(out, x), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("variant", ["strided", "maps_read_elsewhere", "uint8_transpose"])
def test_a_detector_the_rewrite_cannot_express_is_left_alone(variant: str) -> None:
    model = {"strided": lambda: _image_encoder(stride=2),
             "maps_read_elsewhere": lambda: _image_encoder(extra_reader=True),
             "uint8_transpose": lambda: _image_encoder(cast_late=True)}[variant]()
    x = np.random.default_rng(5).integers(0, 256, (3, H, W, C), dtype=np.uint8)
    assert len(_run_image(model, x)) >= 2  # a valid model to begin with
    out, n = centroids_channels_last(model)
    assert n == 0
    assert [x.op_type for x in out.graph.node] == [x.op_type for x in model.graph.node]
