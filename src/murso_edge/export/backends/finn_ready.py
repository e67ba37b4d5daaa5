"""Rewrite a QONNX graph (after qonnx's ``QCDQToQuant``) into what FINN's ``ConvertQONNXtoFINN`` takes, exactly.

Each rewrite changes no output bit on any input; where one would, the node stays and the reason is returned
(``finn_check`` names it as a violation):

- ``ReduceMean`` over H, W (the pool as the dynamo exporter writes it) -> ``GlobalAveragePool`` (+ ``Flatten``
  when ``keepdims = 0``): the same mean of the same values.
- A float ReLU6 ``Clip(0, hi)`` whose every consumer is an activation ``Quant`` that saturates at or below ``hi``
  (``round(hi / scale) >= q_max`` on every channel) -> ``Relu`` with the ``Quant`` unsigned (``signed = 0``,
  ``narrow = 0``, one bit fewer when it was signed): for x > hi the Clip gave ``hi`` and the Quant saturated, Relu
  gives x and the Quant saturates at the same code (rounding is monotone); for x <= hi nothing changes; the codes
  a signed b-bit Quant can give a non-negative input are 0 .. 2^(b-1) - 1, exactly an unsigned (b-1)-bit range.
  That is the form FINN's ``QuantReluHandler`` needs (unsigned, not narrow, zero point 0).
- A ``Quant`` after a ``Reshape``/``Flatten`` of a tensor that an identical ``Quant`` (same scale, zero point,
  bits, signedness, narrow, rounding) already produced -> removed: quantizing grid values again is the identity
  (one MultiThreshold fewer in FINN; not required by it).

qonnx has no transformation for any of these (qonnx 1.0.0: ``transformation/`` searched for ReduceMean and
Clip); qonnx's own ``InferShapes``, ``InferDataTypes``, ``RemoveUnusedTensors`` and ``SortGraph`` run after.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from onnx import helper

RESHAPES = ("Reshape", "Flatten")


def _attr(node, name: str, default: Any = None) -> Any:
    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def _set_attr(node, name: str, value: Any) -> None:
    for a in list(node.attribute):
        if a.name == name:
            node.attribute.remove(a)
    node.attribute.append(helper.make_attribute(name, value))


def quant_params(model, q) -> dict[str, Any]:
    """A Quant node's parameters (scale array, zero point, bits, signed, narrow, rounding mode)."""
    rounding = _attr(q, "rounding_mode", b"ROUND")
    return {
        "scale": model.get_initializer(q.input[1]),
        "zero_point": model.get_initializer(q.input[2]),
        "bits": int(model.get_initializer(q.input[3])),
        "signed": int(_attr(q, "signed", 1)),
        "narrow": int(_attr(q, "narrow", 0)),
        "rounding": rounding.decode() if isinstance(rounding, bytes) else rounding,
    }


def q_max(bits: int, signed: int, narrow: int) -> int:
    """Largest code of a qonnx ``Quant`` (qonnx ``max_int``)."""
    if signed:
        return 2 ** (bits - 1) - 1
    return 2**bits - 1 - int(narrow)


def relu6_fold(hi: float, scale: np.ndarray, bits: int, signed: int, narrow: int, rounding: str = "ROUND"):
    """(unsigned bits, None) when ``Clip(0, hi) -> Quant`` equals ``Relu -> Quant(unsigned)`` on every input, else
    (None, reason). Exact: the Quant saturates at ``hi`` already (module docstring)."""
    if rounding != "ROUND":
        return None, f"rounding mode {rounding} (only ROUND checked)"
    top = q_max(bits, signed, narrow)
    codes = np.round(np.float32(hi) / np.asarray(scale, np.float32))
    if np.any(codes < top):
        return None, (f"its upper bound {hi:g} lies inside the Quant's range (round({hi:g} / scale) = "
                      f"{int(codes.min())} < q_max {top}): a Relu would pass codes above it")  # fmt: skip
    return (bits - 1 if signed else bits), None


def _const(model, name: str) -> float | None:
    v = model.get_initializer(name) if name else None
    return None if v is None or v.size != 1 else float(v)


def reduce_mean_to_gap(model) -> list[str]:
    """ReduceMean over the spatial axes of a 4-D tensor -> GlobalAveragePool (+ Flatten). Returns the nodes done."""
    done = []
    for n in list(model.graph.node):
        if n.op_type != "ReduceMean":
            continue
        shape = model.get_tensor_shape(n.input[0])
        axes = _attr(n, "axes")
        if axes is None and len(n.input) > 1 and n.input[1]:
            init = model.get_initializer(n.input[1])
            axes = None if init is None else [int(a) for a in init.ravel()]
        if shape is None or len(shape) != 4 or axes is None or sorted(a % 4 for a in axes) != [2, 3]:
            continue
        keep = int(_attr(n, "keepdims", 1))
        out = n.output[0]
        pooled = out if keep else model.make_new_valueinfo_name()
        at = list(model.graph.node).index(n)
        model.graph.node.remove(n)
        new = [helper.make_node("GlobalAveragePool", [n.input[0]], [pooled], name=f"{n.name}_gap")]
        if not keep:
            model.set_tensor_shape(pooled, [*shape[:2], 1, 1])
            new.append(helper.make_node("Flatten", [pooled], [out], name=f"{n.name}_flatten", axis=1))
        for i, node in enumerate(new):
            model.graph.node.insert(at + i, node)
        done.append(n.name)
    return done


def fold_relu6_clips(model) -> tuple[list[dict], list[str]]:
    """Clip(0, hi) -> Relu with unsigned consumer Quants where exact; (rewrites, reasons a Clip was kept)."""
    folded, kept = [], []
    for clip in list(model.graph.node):
        if clip.op_type != "Clip":
            continue
        lo = _const(model, clip.input[1]) if len(clip.input) > 1 else None
        hi = _const(model, clip.input[2]) if len(clip.input) > 2 else None
        users = model.find_consumers(clip.output[0]) or []
        if lo != 0.0 or hi is None:
            kept.append(f"{clip.name}: Clip({lo}, {hi}) is not a ReLU6 with constant bounds")
            continue
        if not users or any(u.op_type != "Quant" for u in users):
            kept.append(f"{clip.name}: Clip(0, {hi:g}) feeds {sorted({u.op_type for u in users})}, not only Quants")
            continue
        plans, reason = [], None
        for q in users:
            p = quant_params(model, q)
            if p["zero_point"] is None or np.any(p["zero_point"] != 0):
                reason = f"{q.name} has a non-zero zero point"
                break
            bits, why = relu6_fold(hi, p["scale"], p["bits"], p["signed"], p["narrow"], p["rounding"])
            if bits is None:
                reason = f"{q.name}: {why}"
                break
            plans.append((q, p, bits))
        if reason:
            kept.append(f"{clip.name}: Clip(0, {hi:g}) kept: {reason}")
            continue
        relu = helper.make_node("Relu", [clip.input[0]], [clip.output[0]], name=f"{clip.name}_relu")
        at = list(model.graph.node).index(clip)
        model.graph.node.remove(clip)
        model.graph.node.insert(at, relu)
        for q, p, bits in plans:
            _set_attr(q, "signed", 0)
            _set_attr(q, "narrow", 0)
            name = f"{q.name}_bitwidth_unsigned"
            model.set_initializer(name, np.array(bits, np.float32))
            q.input[3] = name
            folded.append({"clip": clip.name, "quant": q.name, "bits": p["bits"], "signed": p["signed"],
                           "unsigned_bits": bits})  # fmt: skip
    return folded, kept


def drop_requant_after_reshape(model) -> list[str]:
    """Remove a Quant that re-quantizes a Reshape/Flatten of an identical Quant's output (idempotent)."""
    done = []
    for q in list(model.graph.node):
        if q.op_type != "Quant" or model.get_initializer(q.input[0]) is not None:
            continue
        r = model.find_producer(q.input[0])
        if r is None or r.op_type not in RESHAPES:
            continue
        q0 = model.find_producer(r.input[0])
        if q0 is None or q0.op_type != "Quant" or len(model.find_consumers(r.input[0]) or []) != 1:
            continue
        a, b = quant_params(model, q0), quant_params(model, q)
        same = all(a[k] == b[k] for k in ("bits", "signed", "narrow", "rounding")) and all(
            a[k] is not None and b[k] is not None and a[k].size == 1 and b[k].size == 1 and float(a[k]) == float(b[k])
            for k in ("scale", "zero_point")
        )
        if not same:
            continue
        for user in model.find_consumers(q.output[0]) or []:
            for j, name in enumerate(user.input):
                if name == q.output[0]:
                    user.input[j] = r.output[0]
        for o in model.graph.output:
            if o.name == q.output[0]:  # a graph output keeps its name: keep the node instead
                break
        else:
            model.graph.node.remove(q)
            done.append(q.name)
    return done


def finn_ready(model):
    """All rewrites of the module docstring on a qonnx ``ModelWrapper``; returns (model, record of what was done)."""
    from qonnx.transformation.general import RemoveUnusedTensors, SortGraph
    from qonnx.transformation.infer_datatypes import InferDataTypes
    from qonnx.transformation.infer_shapes import InferShapes

    model = model.transform(InferShapes())
    pools = reduce_mean_to_gap(model)
    folded, kept = fold_relu6_clips(model)
    requant = drop_requant_after_reshape(model)
    for t in (SortGraph(), RemoveUnusedTensors(), InferShapes(), InferDataTypes()):
        model = model.transform(t)
    record = {
        "reduce_mean_to_global_average_pool": pools,
        "relu6_clip_to_relu_unsigned_quant": folded,
        "clips_kept": kept,
        "requant_after_reshape_removed": requant,
        "qonnx_transformations": ["QCDQToQuant", "InferShapes", "SortGraph", "RemoveUnusedTensors", "InferDataTypes"],
    }
    return model, record
