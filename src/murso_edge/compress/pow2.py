"""Power-of-two scales for a PTQ QDQ model: the PTQ twin of the pow2 QAT scheme, from onnxruntime's calibration.

An accelerator with shift-based requantisation (AMD's DPU) needs every scale 2^k. onnxruntime's calibrator gives
arbitrary scales; this rewrites them on the ``onnx.ModelProto``, consistently:

- **activations** (QuantizeLinear / DequantizeLinear pairs sharing one scale initializer): s' = 2^ceil(log2 s) by
  default ("up": the calibrated range still fits, so nothing new clips; at most one bit of resolution is lost),
  or to the nearest power in log2 ("nearest"), or ("mse", Vitis AI's rule for its fix position) to whichever of
  2^ceil .. 2^(ceil - 3) gives the smallest squared quantization error on the calibration images: the QDQ model
  runs once over them with every quantized activation exposed (values as this model computes them, upstream
  quantization included). An asymmetric (uint8) zero point is recomputed so the range's lower end stays where it
  was: z' = round(z s / s').
- **weights** (DequantizeLinear of an int8 initializer): the scale is rounded the same way (``mse``: the error is
  measured on the weights themselves) and the stored integers are re-quantized from the float weights they
  encode, w' = clip(round((w - z) s / s'), -127, 127).
- **biases** (DequantizeLinear of an int32 initializer): the scale must stay s_in' * s_w' (the accumulator's
  scale, a power of two again), so it is recomputed from the rounded input and weight scales, and the integers
  re-quantized.

The rounding rules themselves (:func:`pow2_array`, and the ``mse`` rule's candidate errors :func:`offset_errors`
/ :func:`best_offset`) are the ones QAT's observers use (``murso_edge.qat.observers``), so a PTQ twin and a QAT
candidate of one scheme round alike. This module is numpy and onnx only: no torch, no torchao.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, Literal

import numpy as np
import onnx
from onnx import numpy_helper

from murso_edge.export.onnx_index import LAYER_OPS, GraphIndex

Pow2Rounding = Literal["up", "nearest", "mse"]
MSE_OFFSETS = (0, -1, -2, -3)  # exponents tried by the ``mse`` rule, relative to 2^ceil(log2 s)


def pow2_array(scale: np.ndarray | float, rounding: Pow2Rounding = "up") -> np.ndarray:
    """Round positive scales to exact powers of two, keeping the dtype: ``up`` (2^ceil(log2 s), never clips the
    range the scale was made for, at most one bit of resolution lost) or ``nearest`` in log2 (may clip up to ~29 %
    of the range, keeps more resolution); ``mse`` starts from ``up`` (its offset comes from :func:`best_offset`).
    ``np.ldexp`` builds 2^k without rounding error.

        >>> float(pow2_array(0.3)), float(pow2_array(0.3, "nearest")), float(pow2_array(0.25))
        (0.5, 0.25, 0.25)
    """
    s = np.asarray(scale)
    e = np.log2(s.astype(np.float64))
    k = np.round(e) if rounding == "nearest" else np.ceil(e - 1e-9)  # 1e-9: an exact 2^k stays itself
    return np.asarray(np.ldexp(1.0, k.astype(np.int32))).astype(s.dtype)


def squared_error(x: np.ndarray, s: float, z: int, lo: int, hi: int) -> float:
    """Sum of squared errors of quantizing ``x`` with scale ``s`` and zero point ``z`` to codes [lo, hi]."""
    q = np.clip(np.round(x / s) + z, lo, hi)
    return float(np.square((q - z) * s - x, dtype=np.float64).sum())


def offset_errors(
    x: np.ndarray, scale_up: float, lo: int, hi: int, zero_point: Callable[[float], int] | None = None
) -> np.ndarray:
    """The ``mse`` rule's candidates: the squared error of ``x`` at each scale ``scale_up * 2^off`` (``off`` in
    :data:`MSE_OFFSETS`, ``scale_up`` the ``up`` rounding). ``zero_point(s)`` is the zero point that goes with a
    candidate scale (None: 0, symmetric). Errors of several tensors or batches add up before :func:`best_offset`."""
    out = np.empty(len(MSE_OFFSETS))
    for i, off in enumerate(MSE_OFFSETS):
        s = scale_up * 2.0**off
        out[i] = squared_error(x, s, 0 if zero_point is None else zero_point(s), lo, hi)
    return out


def best_offset(errors: np.ndarray) -> int:
    """The offset of :data:`MSE_OFFSETS` with the smallest error (the first of equal ones: the widest range)."""
    return MSE_OFFSETS[int(np.argmin(errors))]


def _scaled_zero_point(z_old: int, s_old: float, lo: int, hi: int) -> Callable[[float], int]:
    """An asymmetric zero point follows a rounded scale so the range's lower end stays put: z' = round(z s / s')."""
    return lambda s: int(np.clip(np.round(z_old * s_old / s), lo, hi)) if z_old else 0


def activation_offsets(proto: onnx.ModelProto, batches: Iterable[np.ndarray]) -> dict[str, int]:
    """For every activation scale initializer of a QDQ model: the ``mse`` offset, from the float values its
    QuantizeLinear nodes receive over ``batches`` (one onnxruntime pass with those tensors as extra outputs)."""
    import onnxruntime as ort

    g = proto.graph
    idx = GraphIndex(g)
    inits = {name: idx.const(name) for name in idx.initializers}  # scales are initializers in onnxruntime's QDQ
    groups: dict[str, list[str]] = {}  # scale initializer -> tensors quantized with it
    zp: dict[str, tuple[int, int, int]] = {}
    for n in g.node:
        if n.op_type == "QuantizeLinear" and n.input[0] not in inits:
            groups.setdefault(n.input[1], []).append(n.input[0])
            z = inits[n.input[2]] if len(n.input) > 2 else np.zeros((), np.uint8)
            info = np.iinfo(z.dtype)
            lo, hi = info.min, info.max  # where QuantizeLinear saturates
            zp[n.input[1]] = (int(z), lo, hi)
    probe = onnx.ModelProto()
    probe.CopyFrom(proto)
    have = {o.name for o in probe.graph.output}
    for name in sorted({t for ts in groups.values() for t in ts} - have):
        probe.graph.output.append(onnx.helper.make_empty_tensor_value_info(name))
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # the tensors must stay visible
    sess = ort.InferenceSession(probe.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    errs = {k: np.zeros(len(MSE_OFFSETS)) for k in groups}
    feed = sess.get_inputs()[0].name
    seen = 0
    for x in batches:
        out = dict(zip(names, sess.run(names, {feed: x}), strict=True))
        seen += len(x)
        for s_name, tensors in groups.items():
            s_old = float(inits[s_name])
            s_up = float(pow2_array(np.asarray(s_old, np.float64), "up"))
            z_old, lo, hi = zp[s_name]
            z_of = _scaled_zero_point(z_old, s_old, lo, hi)
            errs[s_name] += sum(offset_errors(out[t], s_up, lo, hi, z_of) for t in tensors)
    if seen == 0:
        raise ValueError("pow2 'mse' rounding needs calibration images; none were given")
    return {k: best_offset(e) for k, e in errs.items()}


def _bypass_identities(g: onnx.GraphProto) -> int:
    """Rewire consumers of Identity nodes to the Identity's input (onnxruntime's quantizer dedups equal biases that
    way); returns how many were removed. Graph outputs produced by an Identity are kept."""
    outputs = {o.name for o in g.output}
    removed = 0
    for n in [n for n in g.node if n.op_type == "Identity" and n.output[0] not in outputs]:
        src, dst = n.input[0], n.output[0]
        for m in g.node:
            for i, name in enumerate(m.input):
                if name == dst:
                    m.input[i] = src
        g.node.remove(n)
        removed += 1
    return removed


def _unshare_biases(g: onnx.GraphProto) -> int:
    """Give every layer its own bias DequantizeLinear: a bias shared by several layers (equal biases deduplicated by
    the quantizer) needs one scale per layer once scales are rounded. Returns how many copies were made."""
    idx = GraphIndex(g)
    inits = idx.initializers
    copies = 0
    for dq in [n for n in g.node if n.op_type == "DequantizeLinear" and n.input[0] in inits]:
        if inits[dq.input[0]].data_type != onnx.TensorProto.INT32:
            continue
        layers = [c for c in idx.users(dq.output[0]) if c.op_type in LAYER_OPS]
        for k, layer in enumerate(layers[1:], start=1):
            names = [f"{i}_copy{k}" for i in dq.input]
            for src, dst in zip(dq.input, names):
                t = onnx.TensorProto()
                t.CopyFrom(inits[src])
                t.name = dst
                g.initializer.append(t)
            out = f"{dq.output[0]}_copy{k}"
            at = list(g.node).index(dq) + 1  # keep the graph topologically sorted
            g.node.insert(at, onnx.helper.make_node("DequantizeLinear", names, [out], name=f"{dq.name}_copy{k}"))
            layer.input[list(layer.input).index(dq.output[0])] = out
            copies += 1
    return copies


def round_qdq_scales_pow2(
    proto: onnx.ModelProto, rounding: Pow2Rounding = "up", batches: Iterable[np.ndarray] | None = None
) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """Rewrite every Q/DQ scale of ``proto`` (in place) to a power of two; returns ``proto`` and counts of what
    was rewritten. ``rounding="mse"`` needs ``batches`` (pre-processed calibration images) for the activations.

    Example::

        >>> proto, counts = round_qdq_scales_pow2(onnx.load("out/int8/model_int8.onnx"))  # doctest: +SKIP
        >>> counts                                                                          # doctest: +SKIP
        {'activations': 65, 'weights': 54, 'biases': 54, 'identities_removed': 39, 'rounding': 'up'}
    """
    g = proto.graph
    offsets: dict[str, int] = {}
    if rounding == "mse":
        if batches is None:
            raise ValueError("pow2 'mse' rounding needs calibration batches")
        offsets = activation_offsets(proto, batches)
    removed = _bypass_identities(g)
    _unshare_biases(g)
    idx = GraphIndex(g)
    inits = idx.initializers

    def arr(name: str) -> np.ndarray:
        if name not in inits:
            raise ValueError(f"scale or zero point {name!r} is not an initializer; cannot rewrite it")
        return numpy_helper.to_array(inits[name])

    def put(name: str, value: np.ndarray) -> None:
        inits[name].CopyFrom(numpy_helper.from_array(value, name))

    qdq = [n for n in g.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    const_dq = [n for n in qdq if n.op_type == "DequantizeLinear" and n.input[0] in inits]
    # 1. activations: group every Q/DQ by its scale initializer, round once per group
    act_groups: dict[str, set[str]] = {}
    const_scales = {n.input[1] for n in const_dq}
    for n in qdq:
        if n.input[1] in const_scales:
            continue
        act_groups.setdefault(n.input[1], set()).add(n.input[2] if len(n.input) > 2 else "")
    new_scale: dict[str, np.ndarray] = {}
    for s_name, zps in act_groups.items():
        if len(zps) != 1:
            raise ValueError(f"activation scale {s_name!r} is used with several zero points {sorted(zps)}")
        s_old = arr(s_name)
        s_new = pow2_array(s_old, rounding) * np.asarray(2.0 ** offsets.get(s_name, 0), s_old.dtype)
        (z_name,) = zps
        if z_name:
            z_old = arr(z_name)
            info = np.iinfo(z_old.dtype)
            z_new = np.clip(np.round(z_old.astype(np.float64) * s_old / s_new), info.min, info.max)
            put(z_name, z_new.astype(z_old.dtype))
        put(s_name, s_new)
        new_scale[s_name] = s_new
    # 2. weights (int8/uint8 constants), then 3. biases (int32 constants, scale = s_in * s_w)
    n_w = n_b = 0
    for n in sorted(const_dq, key=lambda d: arr(d.input[0]).dtype == np.int32):
        q_name, s_name = n.input[0], n.input[1]
        z_name = n.input[2] if len(n.input) > 2 else None
        q_old, s_old = arr(q_name), arr(s_name)
        z_old = arr(z_name) if z_name else np.zeros_like(s_old, dtype=q_old.dtype)
        axis = next((a.i for a in n.attribute if a.name == "axis"), 1)
        shape = [1] * q_old.ndim
        if s_old.size > 1:
            shape[axis] = -1
        real = (q_old.astype(np.float64) - z_old.reshape(shape)) * s_old.reshape(shape).astype(np.float64)
        if q_old.dtype == np.int32:
            s_new = _bias_scale(n, idx, new_scale, arr)
            n_b += 1
            lo, hi = np.iinfo(np.int32).min, np.iinfo(np.int32).max
        else:
            s_new = pow2_array(s_old, rounding)
            if rounding == "mse" and s_old.size == 1:
                lo_w, hi_w = (-127, 127) if q_old.dtype == np.int8 else (0, 255)
                z_w = int(z_old.reshape(-1)[0])
                s_up = float(pow2_array(np.asarray(float(s_old), np.float64), "up"))
                errs = offset_errors(real, s_up, lo_w, hi_w, _scaled_zero_point(z_w, float(s_old), lo_w, hi_w))
                s_new = s_new * np.asarray(2.0 ** best_offset(errs), s_old.dtype)
            n_w += 1
            lo, hi = (-127, 127) if q_old.dtype == np.int8 else (0, 255)
        if s_new.size != s_old.size:
            raise ValueError(f"{s_name!r}: bias scale has {s_old.size} entries, its layer {s_new.size}")
        s_new = s_new.reshape(s_old.shape)
        q_new = np.clip(np.round(real / s_new.reshape(shape) + z_old.reshape(shape)), lo, hi).astype(q_old.dtype)
        put(q_name, q_new)
        put(s_name, s_new.astype(s_old.dtype))
        new_scale[s_name] = s_new.astype(s_old.dtype)
    counts = {"activations": len(act_groups), "weights": n_w, "biases": n_b, "identities_removed": removed}
    if offsets:
        counts["activation_offsets"] = {str(k): sum(1 for v in offsets.values() if v == k) for k in MSE_OFFSETS}
    return proto, {**counts, "rounding": rounding}


def _bias_scale(dq: onnx.NodeProto, idx: GraphIndex, new_scale: dict[str, np.ndarray], arr) -> np.ndarray:
    """s_in' * s_w' of the one layer this bias feeds (already rounded scales)."""
    layers = [c for c in idx.users(dq.output[0]) if c.op_type in LAYER_OPS]
    if len(layers) != 1:
        raise ValueError(f"bias {dq.input[0]!r} feeds {len(layers)} layers; expected exactly one")
    layer = layers[0]
    scales = []
    for inp in layer.input[:2]:
        src = idx.producer.get(inp)
        if src is None or src.op_type != "DequantizeLinear":
            raise ValueError(f"layer {layer.name!r} has an int32 bias but input {inp!r} is not dequantized")
        scales.append(new_scale.get(src.input[1], arr(src.input[1])))
    return (scales[0].reshape(-1)[:1].astype(np.float64) * scales[1].reshape(-1).astype(np.float64)).astype(np.float32)
