"""Bits below 8 in the ONNX artifact: int8 containers whose ranges are narrowed by a Clip (the QCDQ form).

ONNX QuantizeLinear saturates at its dtype's range (int8 -128..127, uint8 0..255) and knows no ``quant_min`` /
``quant_max``; the dynamo exporter drops them (torchlib's ``quantize_per_tensor`` ignores both). A 4-bit
activation or a 3-bit weight therefore needs the form qonnx's ``QCDQToQuant`` reads back as a ``Quant`` node of
that bit width: ``QuantizeLinear -> Clip(q_min, q_max) -> DequantizeLinear`` with constant integer bounds
(bit width ``ceil(log2(q_max - q_min + 1))``, ``narrow`` when ``q_min == -q_max``). onnxruntime runs the same
graph, so every ESA figure is measured on exactly the integers the torch fake-quantized model computes.

- Activations: after ``convert_pt2e`` each ``quantize_per_tensor`` whose range is narrower than its dtype gets an
  ``aten.clamp`` on its integer output (:func:`clamp_narrow_quantize`); the exporter writes it as the Clip.
- Weights: ``convert_pt2e`` folds them into int8 constants read by a lone DequantizeLinear, which qonnx reads as
  8 bits whatever the values. :func:`weights_to_qcdq` rewrites a narrow layer's weight as
  ``float W = q * s -> QuantizeLinear(s) -> Clip -> DequantizeLinear(s)``: the float constant holds exactly the
  dequantized values, so QuantizeLinear gives back ``q`` bit for bit (checked here), at the price of a float32
  container in the file; the packed size (``packed_param_bytes``) is what a target stores.
"""

from __future__ import annotations

import numpy as np
import onnx
import torch
from onnx import helper, numpy_helper

from murso_edge.export.artifacts import module_path
from murso_edge.export.onnx_index import GraphIndex

QUANTIZE_OPS = ("quantize_per_tensor", "quantize_per_channel")
DTYPE_RANGE = {torch.int8: (-128, 127), torch.uint8: (0, 255)}


def clamp_narrow_quantize(gm: torch.fx.GraphModule) -> int:
    """Insert ``clamp(q_min, q_max)`` after every quantize op of a converted graph whose range is narrower than its
    dtype (a no-op in torch, where quantize already clamps; the Clip the ONNX graph needs). Returns how many."""
    n = 0
    for node in list(gm.graph.nodes):
        # ``quantized_decomposed.quantize_per_tensor.default``: the op's own name, not a substring (dequantize_*)
        parts = str(node.target).split(".")
        if node.op != "call_function" or len(parts) < 2 or parts[1] not in QUANTIZE_OPS:
            continue
        qmin, qmax, dtype = node.args[-3:]
        if (qmin, qmax) == DTYPE_RANGE.get(dtype, (qmin, qmax)):
            continue
        with gm.graph.inserting_after(node):
            clamp = gm.graph.call_function(torch.ops.aten.clamp.default, (node, qmin, qmax))
        node.replace_all_uses_with(clamp, delete_user_cb=lambda user, c=clamp: user is not c)
        n += 1
    gm.graph.lint()
    gm.recompile()
    return n


def weights_to_qcdq(proto: onnx.ModelProto, ranges: dict[str, tuple[int, int]], full: bool = False) -> int:
    """Rewrite the weight of each Conv/Gemm whose module path has a narrow range in ``ranges`` (path -> (q_min,
    q_max)) from ``int8 -> DequantizeLinear`` to ``float -> QuantizeLinear -> Clip -> DequantizeLinear``. Raises
    when a weight holds codes outside its range (the artifact would not be what the stage trained). Returns how
    many weights were rewritten. ``full``: rewrite 8-bit ([-127, 127]) weights too (the QONNX export: qonnx 1.0.0's
    ``QCDQToQuant`` cannot read a per-channel scale on a lone DequantizeLinear)."""
    g = proto.graph
    idx = GraphIndex(g)
    inits = {i.name: i for i in g.initializer}
    new_nodes: list[onnx.NodeProto] = []
    done = 0
    for node in list(g.node):
        if node.op_type not in ("Conv", "Gemm"):
            continue
        qrange = ranges.get(module_path(node))
        if qrange is None or (qrange == (-127, 127) and not full):
            continue
        dq = idx.producer.get(node.input[1])
        if dq is None or dq.op_type != "DequantizeLinear" or dq.input[0] not in inits:
            raise ValueError(f"{node.name}: weight is not an int8 constant read by a DequantizeLinear")
        q = numpy_helper.to_array(inits[dq.input[0]])
        scale = idx.const(dq.input[1])
        zp = idx.const(dq.input[2]) if len(dq.input) > 2 else None
        if q.dtype != np.int8 or scale is None or (zp is not None and np.any(zp != 0)):
            raise ValueError(f"{node.name}: weight is not symmetric int8 (zero point 0)")
        lo, hi = qrange
        if q.min() < lo or q.max() > hi:
            raise ValueError(f"{node.name}: weight codes {q.min()}..{q.max()} outside its range {lo}..{hi}")
        axis = next((a.i for a in dq.attribute if a.name == "axis"), 1)
        shape = [1] * q.ndim
        if scale.size > 1:
            shape[axis] = scale.size
        w = (q.astype(np.float32) * scale.astype(np.float32).reshape(shape)).astype(np.float32)
        back = np.clip(np.round(w / scale.astype(np.float32).reshape(shape)), lo, hi).astype(np.int8)
        if not np.array_equal(back, q):  # QuantizeLinear must recover the trained codes exactly
            raise ValueError(f"{node.name}: float container does not round back to its int8 codes")
        base = dq.input[0]
        g.initializer.remove(inits[base])
        g.initializer.extend([
            numpy_helper.from_array(w, f"{base}_float"),
            numpy_helper.from_array(np.array(lo, np.int8), f"{base}_qmin"),
            numpy_helper.from_array(np.array(hi, np.int8), f"{base}_qmax"),
        ])  # fmt: skip
        attrs = {"axis": axis} if scale.size > 1 else {}
        zp_name = dq.input[2] if len(dq.input) > 2 else ""
        new_nodes += [
            helper.make_node("QuantizeLinear", [f"{base}_float", dq.input[1], zp_name], [f"{base}_q"],
                             name=f"{base}_QuantizeLinear", **attrs),
            helper.make_node("Clip", [f"{base}_q", f"{base}_qmin", f"{base}_qmax"], [f"{base}_clip"],
                             name=f"{base}_Clip"),
        ]  # fmt: skip
        dq.input[0] = f"{base}_clip"
        done += 1
    # the new nodes read initializers only: placing them first keeps the graph topologically sorted
    nodes = new_nodes + list(g.node)
    del g.node[:]
    g.node.extend(nodes)
    return done


def clip_range(idx: GraphIndex, dq: onnx.NodeProto) -> tuple[int, int] | None:
    """The (q_min, q_max) of a QCDQ chain ending in ``dq`` (a DequantizeLinear fed by a Clip of a QuantizeLinear
    with constant bounds), None for a plain Q -> DQ or a constant -> DQ."""
    clip = idx.producer.get(dq.input[0])
    if clip is None or clip.op_type != "Clip" or len(clip.input) < 3:
        return None
    q = idx.producer.get(clip.input[0])
    lo, hi = idx.const(clip.input[1]), idx.const(clip.input[2])
    if q is None or q.op_type != "QuantizeLinear" or lo is None or hi is None:
        return None
    return int(lo), int(hi)


def export_qcdq(prepared: torch.fx.GraphModule, scheme, layers: list[str], meta, path) -> onnx.ModelProto:
    """Convert a prepared (fake-quantized) graph and write its QCDQ ONNX artifact to ``path``: the int8 QDQ export
    of ``qat.export`` with Clips where ``scheme`` narrows a range (``layers``: the quantized Conv/Linear paths)."""
    from murso_edge.export.onnx_graph import save_onnx_atomic
    from murso_edge.qat.export import export_qdq
    from murso_edge.qat.prepare import convert

    converted = convert(prepared)
    clamp_narrow_quantize(converted)
    proto = export_qdq(converted, meta, path)
    weights_to_qcdq(proto, {p: scheme.weight_range(p) for p in layers})
    onnx.checker.check_model(proto)
    save_onnx_atomic(proto, path)
    return proto
