"""Rewrites of exported ONNX graphs that compute the same function in fewer passes over memory.

The service runs the encoder once per robot per step, so its graph is worth tuning after export:

- `fuse_matvecs`: the spatial centroids of `training.rssm.SpatialCentroid` read the full-resolution
  weight maps three times, `MatMul(w, xs)`, `MatMul(w, ys)` (1-D coordinate vectors) and
  `ReduceSum(w, -1)`. onnxruntime runs a matrix-vector product at a few GB/s, so those three were a
  quarter of the Franka encoder's time. One `MatMul(w, [xs ys 1])` reads the maps once; a Split
  and a Squeeze give the three results back. Only the summation order changes (outputs agree to
  float32 rounding; `check` measures it).

- `centroids_channels_last`: the centroids' 1x1 detector ran as a Conv on the NCHW image, which
  onnxruntime computes in its blocked layout and then reorders back (the reorder alone cost as much
  as the convolution) before the products read the maps again. A 1x1 convolution is a matrix
  product over the pixels, so it becomes one `Gemm` on the channels-last image (the exporter's
  input, before its transpose), with the scalar normalisation before it (x / 255 - 0.5) folded
  into the detector's weights and bias, then `Relu`, and the coordinate products as one `MatMul`
  from the left over the pixels. The Franka int8 encoder ran 10 to 15 % faster a row. Outputs
  agree to float32 rounding.

`python -m training.graph_passes --bundle DIR --version V` applies the passes to a bundle's
networks, rewrites the manifest's hashes and version, and checks every rewritten network against
its original on random and, with `--data`, recorded inputs; sign the bundle again afterwards.
`training.export.export_onnx` applies them to every network it writes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper


def _initializers(graph: onnx.GraphProto) -> dict[str, onnx.TensorProto]:
    return {t.name: t for t in graph.initializer}


def _consumers(graph: onnx.GraphProto) -> dict[str, int]:
    n: dict[str, int] = defaultdict(int)
    for node in graph.node:
        for i in node.input:
            n[i] += 1
    for o in graph.output:
        n[o.name] += 1
    return n


def _const_axes(graph: onnx.GraphProto, node: onnx.NodeProto) -> list[int] | None:
    """The axes of a ReduceSum (attribute before opset 13, an input from 13 on)."""
    for a in node.attribute:
        if a.name == "axes":
            return list(a.ints)
    if len(node.input) < 2:
        return None
    name = node.input[1]
    inits = _initializers(graph)
    if name in inits:
        return [int(x) for x in numpy_helper.to_array(inits[name]).reshape(-1)]
    for c in graph.node:
        if c.op_type == "Constant" and c.output[0] == name:
            for a in c.attribute:
                if a.name == "value":
                    return [int(x) for x in numpy_helper.to_array(a.t).reshape(-1)]
    return None


def _keepdims(node: onnx.NodeProto) -> int:
    for a in node.attribute:
        if a.name == "keepdims":
            return int(a.i)
    return 1


def _rank(graph: onnx.GraphProto, name: str) -> int | None:
    for vi in (*graph.value_info, *graph.input, *graph.output):
        if vi.name == name and vi.type.tensor_type.HasField("shape"):
            return len(vi.type.tensor_type.shape.dim)
    return None


def fuse_matvecs(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Every tensor read by two or more `MatMul(x, v)` with 1-D float initializers v (and by a
    `ReduceSum(x, axes=[-1], keepdims=0)`, taken as a product with ones) becomes one MatMul with
    the stacked matrix. Returns the new model and how many groups were fused."""
    model = onnx.ModelProto.FromString(model.SerializeToString())
    g = model.graph
    inits = _initializers(g)
    groups: dict[str, list[tuple[onnx.NodeProto, np.ndarray]]] = defaultdict(list)
    for node in g.node:
        if node.op_type == "MatMul" and node.input[1] in inits:
            v = numpy_helper.to_array(inits[node.input[1]])
            if v.ndim == 1 and v.dtype == np.float32:
                groups[node.input[0]].append((node, v))
    fused = 0
    uses = _consumers(g)
    for x, mats in groups.items():
        n = len(mats[0][1])
        sums = [node for node in g.node if node.op_type == "ReduceSum" and node.input[0] == x
                and _keepdims(node) == 0 and _const_axes(g, node) in ([-1],)]
        columns = [v for _, v in mats if len(v) == n]
        if len(columns) + len(sums[:1]) < 2 or len(columns) != len(mats):
            continue
        outputs = [node.output[0] for node, _ in mats]
        if sums:
            columns.append(np.ones(n, dtype=np.float32))
            outputs.append(sums[0].output[0])
        if any(uses[o] == 0 for o in outputs):
            continue
        weight = np.stack(columns, axis=1).astype(np.float32)
        wname = f"{x}/fused_matvec_weight"
        g.initializer.append(numpy_helper.from_array(weight, wname))
        prod = f"{x}/fused_matvec"
        split = helper.make_tensor(f"{x}/fused_split", onnx.TensorProto.INT64, [len(columns)],
                                   [1] * len(columns))
        axes = helper.make_tensor(f"{x}/fused_axes", onnx.TensorProto.INT64, [1], [-1])
        g.initializer.extend([split, axes])
        parts = [f"{o}/column" for o in outputs]
        new = [helper.make_node("MatMul", [x, wname], [prod], name=f"{x}/FusedMatMul"),
               helper.make_node("Split", [prod, split.name], parts, axis=-1,
                                name=f"{x}/FusedSplit")]
        new += [helper.make_node("Squeeze", [p, axes.name], [o], name=f"{o}/FusedSqueeze")
                for p, o in zip(parts, outputs, strict=True)]
        drop = {id(node) for node, _ in mats} | ({id(sums[0])} if sums else set())
        first = min(i for i, node in enumerate(g.node) if id(node) in drop)
        kept = [node for node in g.node if id(node) not in drop]
        order = kept[:first] + new + kept[first:]
        del g.node[:]
        g.node.extend(order)
        _drop_dead_constants(g)
        fused += 1
    if fused:
        onnx.checker.check_model(model)
    return model, fused


def _drop_dead_constants(g: onnx.GraphProto) -> None:
    """Initializers and Constant nodes nothing reads any more."""
    used = {i for node in g.node for i in node.input} | {o.name for o in g.output}
    for t in [t for t in g.initializer if t.name not in used]:
        g.initializer.remove(t)
    for node in [n for n in g.node if n.op_type == "Constant" and n.output[0] not in used]:
        g.node.remove(node)


def _drop_dead_nodes(g: onnx.GraphProto) -> None:
    """Nodes none of whose outputs anything reads, until none is left, then dead initializers."""
    while True:
        used = {i for node in g.node for i in node.input} | {o.name for o in g.output}
        dead = [n for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
    _drop_dead_constants(g)


def _scalar(g: onnx.GraphProto, name: str) -> float | None:
    """The value of a one-element float initializer or Constant, else None."""
    inits = _initializers(g)
    arr = None
    if name in inits:
        arr = numpy_helper.to_array(inits[name])
    else:
        for c in g.node:
            if c.op_type == "Constant" and c.output[0] == name:
                arr = next((numpy_helper.to_array(a.t) for a in c.attribute if a.name == "value"),
                           None)
    if arr is None or arr.size != 1 or arr.dtype.kind != "f":
        return None
    return float(arr.reshape(-1)[0])


def _attr(node: onnx.NodeProto, name: str, default: object = None) -> object:
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def _affine_chain(g: onnx.GraphProto, name: str
                  ) -> tuple[str, float, float, list[onnx.NodeProto]] | None:
    """Walk back from `name` through float Casts and Div/Sub/Mul/Add by scalar constants to an
    NCHW `Transpose(perm=[0, 3, 1, 2])`: (its channels-last input, a, c, the nodes) with
    name = a * transpose(input) + c, or None where the chain is anything else."""
    producer = {o: n for n in g.node for o in n.output}
    steps: list[tuple[onnx.NodeProto, float]] = []  # each op and its scalar, last op first
    while True:
        node = producer.get(name)
        if node is None:
            return None
        if node.op_type == "Transpose":
            if list(_attr(node, "perm", [])) != [0, 3, 1, 2]:  # type: ignore[call-overload]
                return None
            source = node.input[0]
            break
        if node.op_type == "Cast" and _attr(node, "to") == onnx.TensorProto.FLOAT:
            steps.append((node, 0.0))
        elif node.op_type in ("Div", "Sub", "Mul", "Add"):
            v = _scalar(g, node.input[1])
            if v is None:
                return None
            steps.append((node, v))
        else:
            return None
        name = node.input[0]
    a, c = 1.0, 0.0
    for step, v in reversed(steps):  # forward order
        if step.op_type == "Div":
            a, c = a / v, c / v
        elif step.op_type == "Sub":
            c -= v
        elif step.op_type == "Mul":
            a, c = a * v, c * v
        elif step.op_type == "Add":
            c += v
    return source, a, c, [step for step, _ in steps]


def centroids_channels_last(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Each `MatMul(Reshape(Relu(Conv1x1(affine(Transpose(x))))), W)` with the reshape to
    [B, K, H*W] (the fused centroid products) becomes `Transpose(MatMul(W^T, Reshape(Relu(Gemm(
    Reshape(x, [-1, C]), a * Wd^T, bd + c * sum(Wd))), [-1, H*W, K])))` on the channels-last x.
    Returns the new model and how many detectors were rewritten."""
    original = model.SerializeToString()
    model = onnx.ModelProto.FromString(original)
    g = model.graph
    try:
        infos = (*onnx.shape_inference.infer_shapes(model).graph.value_info, *g.input)
    except Exception:  # a graph shape inference cannot read is left alone
        return model, 0
    shapes = {vi.name: [d.dim_value if d.HasField("dim_value") else None
                        for d in vi.type.tensor_type.shape.dim] for vi in infos}
    floats = {vi.name for vi in infos if vi.type.tensor_type.elem_type == onnx.TensorProto.FLOAT}
    done = 0
    gone: set[str] = set()
    while (rewritten := _rewrite_detector(g, shapes, floats)) is not None:
        gone |= rewritten  # one at a time: a rewrite replaces the graph's node messages
        done += 1
    if done:
        _drop_dead_nodes(g)
        if gone & {i for n in g.node for i in n.input}:  # the maps had another reader
            return onnx.ModelProto.FromString(original), 0
        onnx.checker.check_model(model)
    return model, done


def _rewrite_detector(g: onnx.GraphProto, shapes: dict[str, list[int | None]],
                      floats: set[str]) -> set[str] | None:
    """`centroids_channels_last` on the first detector it can express: the tensors it no longer
    computes, or None when there is none."""
    inits = _initializers(g)
    consumers: dict[str, list[onnx.NodeProto]] = defaultdict(list)
    for node in g.node:
        for i in node.input:
            consumers[i].append(node)
    outputs = {o.name for o in g.output}
    for det in [n for n in g.node if n.op_type == "Conv"]:
        if det.input[1] not in inits or (len(det.input) > 2 and det.input[2] not in inits):
            continue
        w = numpy_helper.to_array(inits[det.input[1]])
        if (w.ndim != 4 or w.shape[2:] != (1, 1) or _attr(det, "group", 1) != 1
                or any(int(x) != 1 for x in _attr(det, "strides", [1, 1]))  # type: ignore[attr-defined]
                or any(int(x) != 0 for x in _attr(det, "pads", [0, 0, 0, 0]))  # type: ignore[attr-defined]
                or any(int(x) != 1 for x in _attr(det, "dilations", [1, 1]))):  # type: ignore[attr-defined]
            continue
        k, ch = w.shape[:2]
        bias = (numpy_helper.to_array(inits[det.input[2]]) if len(det.input) > 2
                else np.zeros(k, np.float32))
        relus = consumers[det.output[0]]
        if len(relus) != 1 or relus[0].op_type != "Relu" or det.output[0] in outputs:
            continue
        relu = relus[0]
        reshapes = [n for n in consumers[relu.output[0]] if n.op_type == "Reshape"]
        others = [n for n in consumers[relu.output[0]] if n.op_type not in ("Reshape", "Shape")]
        if len(reshapes) != 1 or others or relu.output[0] in outputs:
            continue
        resh = reshapes[0]
        chain = _affine_chain(g, det.input[0])
        if chain is None:
            continue
        x, a, c, _ = chain
        hwc = shapes.get(x)
        if x not in floats:  # a Gemm reads float: the cast must come before the transpose
            continue
        if hwc is None or len(hwc) != 4 or None in hwc[1:] or hwc[3] != ch:
            continue
        hw = int(hwc[1] * hwc[2])  # type: ignore[operator]
        if shapes.get(resh.output[0], [None, None, None])[1:] not in ([k, hw], [None, None]):
            continue
        mms = consumers[resh.output[0]]
        if (not mms or resh.output[0] in outputs
                or any(m.op_type != "MatMul" or m.input[0] != resh.output[0]
                       or m.input[1] not in inits for m in mms)):
            continue
        cols = [numpy_helper.to_array(inits[m.input[1]]) for m in mms]
        if any(v.ndim != 2 or v.shape[0] != hw or v.dtype != np.float32 for v in cols):
            continue
        wd = w.reshape(k, ch).T.astype(np.float64)  # [C, K]
        p = det.output[0]
        new_inits = [
            numpy_helper.from_array(np.array([-1, ch], np.int64), f"{p}/pixels_shape"),
            numpy_helper.from_array(np.array([-1, hw, k], np.int64), f"{p}/maps_shape"),
            numpy_helper.from_array((a * wd).astype(np.float32), f"{p}/detect_weight"),
            numpy_helper.from_array((bias.astype(np.float64) + c * wd.sum(0)).astype(np.float32),
                                    f"{p}/detect_bias"),
        ]
        new = [
            helper.make_node("Reshape", [x, f"{p}/pixels_shape"], [f"{p}/pixels"],
                             name=f"{p}/PixelsReshape"),
            helper.make_node("Gemm", [f"{p}/pixels", f"{p}/detect_weight", f"{p}/detect_bias"],
                             [f"{p}/detect_linear"], name=f"{p}/DetectGemm"),
            helper.make_node("Relu", [f"{p}/detect_linear"], [f"{p}/detect_pixels"],
                             name=f"{p}/DetectRelu"),
            helper.make_node("Reshape", [f"{p}/detect_pixels", f"{p}/maps_shape"],
                             [f"{p}/maps"], name=f"{p}/MapsReshape"),
        ]
        for j, (m, v) in enumerate(zip(mms, cols, strict=True)):
            wt = f"{p}/products_{j}_weight"
            new_inits.append(numpy_helper.from_array(np.ascontiguousarray(v.T), wt))
            new += [helper.make_node("MatMul", [wt, f"{p}/maps"], [f"{p}/products_{j}"],
                                     name=f"{p}/ProductsMatMul_{j}"),
                    helper.make_node("Transpose", [f"{p}/products_{j}"], [m.output[0]],
                                     perm=[0, 2, 1], name=f"{p}/ProductsTranspose_{j}")]
        g.initializer.extend(new_inits)
        removed = {det.output[0], relu.output[0], resh.output[0]}
        drop = {id(det), id(relu), id(resh), *(id(m) for m in mms)}
        products = {id(m) for m in mms}
        first = min(i for i, n in enumerate(g.node) if id(n) in products)
        kept = [n for n in g.node[:first] if id(n) not in drop]
        order = [onnx.NodeProto.FromString(n.SerializeToString())  # copies: clearing the
                 for n in kept + new + [n for n in g.node[first:] if id(n) not in drop]]
        del g.node[:]  # field below may reuse the messages a list of references points at
        g.node.extend(order)
        return removed
    return None


PASSES = (fuse_matvecs, centroids_channels_last)


def optimize(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict[str, int]]:
    """Every pass in order; the count of rewrites each made."""
    done = {}
    for p in PASSES:
        model, n = p(model)
        done[p.__name__] = n
    return model, done


@dataclass
class Agreement:
    role: str
    rows: int
    max_abs: float
    max_rel: float


def _random_feed(session: object, rows: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    feed = {}
    for i in session.get_inputs():  # type: ignore[attr-defined]
        shape = [rows if not isinstance(d, int) else d for d in i.shape]
        if "uint8" in i.type:
            feed[i.name] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:
            feed[i.name] = rng.standard_normal(shape).astype(np.float32)
    return feed


def agreement(before: bytes, after: bytes, feeds: list[dict[str, np.ndarray]],
              role: str) -> Agreement:
    """Largest absolute and relative difference of every output over the feeds."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    a = ort.InferenceSession(before, so, providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(after, so, providers=["CPUExecutionProvider"])
    worst_abs = worst_rel = 0.0
    rows = 0
    for feed in feeds:
        for x, y in zip(a.run(None, feed), b.run(None, feed), strict=True):
            d = np.abs(x.astype(np.float64) - y.astype(np.float64))
            worst_abs = max(worst_abs, float(d.max(initial=0.0)))
            worst_rel = max(worst_rel, float((d / np.maximum(np.abs(x), 1e-3)).max(initial=0.0)))
        rows += len(next(iter(feed.values())))
    return Agreement(role, rows, worst_abs, worst_rel)


def recorded_feeds(path: Path, names: list[str], batch: int = 64) -> list[dict[str, np.ndarray]]:
    """Observations from a ManiSkill trajectory file (obs/sensor_data/<cam>/rgb per camera and
    obs/agent/qpos as proprio are not assumed: every dataset under obs/ whose last name matches
    an encoder input), in batches."""
    import h5py

    found: dict[str, list[np.ndarray]] = defaultdict(list)
    with h5py.File(path, "r") as f:
        def visit(name: str, obj: object) -> None:
            leaf = name.rsplit("/", 1)[-1]
            if isinstance(obj, h5py.Dataset) and leaf in names:
                found[leaf].append(np.asarray(obj))
        f.visititems(visit)
    if set(found) != set(names):
        return []
    arrays = {k: np.concatenate(v) for k, v in found.items()}
    n = min(len(v) for v in arrays.values())
    return [{k: v[i:i + batch] for k, v in arrays.items()} for i in range(0, n, batch)]


def rewrite_bundle(bundle: Path, version: str, data: Path | None = None, seed: int = 0,
                   tolerance: float = 1e-5) -> list[Agreement]:
    """Apply the passes to every network of a bundle in place (after checking agreement within
    `tolerance`, absolute, on every output); the manifest gets the new hashes and `version`."""
    import hashlib

    manifest_path = bundle / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    rng = np.random.default_rng(seed)
    results = []
    staged: dict[str, bytes] = {}
    for role, net in manifest["networks"].items():
        path = bundle / net["file"]
        before = path.read_bytes()
        model, done = optimize(onnx.load_from_string(before))
        if not any(done.values()):
            continue
        after = model.SerializeToString()
        import onnxruntime as ort

        probe = ort.InferenceSession(before, providers=["CPUExecutionProvider"])
        feeds = [_random_feed(probe, rows, rng) for rows in (1, 7, 64)]
        if data is not None:
            feeds += recorded_feeds(data, [i.name for i in probe.get_inputs()])
        res = agreement(before, after, feeds, role)
        if res.max_abs > tolerance:
            raise ValueError(f"{role}: the rewritten graph differs by {res.max_abs:.3g} "
                             f"(tolerance {tolerance:g}); bundle left unchanged")
        results.append(res)
        staged[role] = after
    if not staged:
        return results
    for role, after in staged.items():
        net = manifest["networks"][role]
        tmp = Path(tempfile.mkstemp(dir=bundle, suffix=".onnx")[1])
        tmp.write_bytes(after)
        shutil.move(tmp, bundle / net["file"])
        net["sha256"] = hashlib.sha256(after).hexdigest()
    manifest["version"] = version
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.graph_passes", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--version", required=True, help="the bundle's new manifest version")
    p.add_argument("--data", type=Path, default=None,
                   help="a ManiSkill trajectory .h5 whose observations are checked too")
    p.add_argument("--tolerance", type=float, default=1e-5)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    try:
        results = rewrite_bundle(a.bundle, a.version, a.data, a.seed, a.tolerance)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if not results:
        print(f"{a.bundle}: nothing to rewrite")
    for r in results:
        print(f"{r.role}: rewritten; {r.rows} rows agree within {r.max_abs:.2g} absolute, "
              f"{r.max_rel:.2g} relative")
    if results:
        print(f"manifest version {a.version}; sign the bundle again "
              "(python -m training sign --bundle ... --key ...)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
