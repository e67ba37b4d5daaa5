"""Converted PT2E model -> the deployed ONNX QDQ artifact, with the learned scales and zero points, no re-calibration.

``torch.onnx.export(..., dynamo=True)`` turns ``quantized_decomposed`` quantize/dequantize ops into
QuantizeLinear / DequantizeLinear with the converted model's constants; onnxruntime then runs exactly the integer
arithmetic the converted torch model simulates. Three clean-ups make the file an artifact like the PTQ one:

- layer nodes (Conv, Gemm) are named the way the TorchScript exporter names them
  (``/features/features.1/conv/conv.0/conv.0.0/Conv``), so ``compress.ptq.module_path`` and every tool that
  attributes layers by node name read QAT artifacts as they read PTQ ones;
- a ReLU6 ``Clip(0, 6)`` feeding a QuantizeLinear whose codes for 0 and 6 are already the saturated ones (uint8,
  zero point 0, 6 / scale >= 254.5) is dropped: QuantizeLinear clips the same way, so the result is bit-identical
  and the graph has the PTQ artifact's Conv -> QuantizeLinear shape. With int8 symmetric activations (pow2 scheme)
  the lower bound 0 is not a saturated code, and the Clip stays;
- per-node exporter metadata (stack traces with local paths) and doc strings are removed, so the same model gives
  the same bytes on any machine.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from murso_edge.export.artifacts import scope_module_path
from murso_edge.export.onnx_graph import INPUT_NAME, OUTPUT_NAMES, prune_unused, save_onnx_atomic, set_meta
from murso_edge.export.onnx_index import GraphIndex
from murso_edge.model.checkpoint import CheckpointMeta

QAT_OPSET = 18  # the dynamo exporter's lowest; DequantizeLinear with int32 biases and per-axis scales needs >= 13
MAX_BATCH = 4096


def scoped_name(path: str, op: str) -> str:
    """TorchScript-style node name for a module path: ``features.1.conv.0.0`` -> ``/features/features.1/conv/
    conv.0/conv.0.0/Conv`` (a numeric component extends the scope before it, a named one opens a new scope)."""
    scopes: list[str] = []
    for comp in path.split("."):
        if scopes and comp.isdigit():
            scopes.append(scopes[-1] + "." + comp)
        else:
            scopes.append(comp)
    return "/" + "/".join(scopes) + "/" + op


def drop_redundant_clips(proto: onnx.ModelProto) -> int:
    """Remove ``Clip(lo, hi)`` nodes whose only consumer is a QuantizeLinear that already clips at least as tightly
    (uint8/int8 range mapped back through scale and zero point inside [lo, hi]); returns how many."""
    g = proto.graph
    idx = GraphIndex(g)
    graph_outputs = {o.name for o in g.output}
    dropped = 0
    for clip in [n for n in g.node if n.op_type == "Clip" and len(n.input) == 3]:
        users = idx.users(clip.output[0])
        if len(users) != 1 or users[0].op_type != "QuantizeLinear" or clip.output[0] in graph_outputs:
            continue
        lo, hi = idx.const(clip.input[1]), idx.const(clip.input[2])
        q = users[0]
        scale, zp = idx.const(q.input[1]), idx.const(q.input[2]) if len(q.input) > 2 else None
        if lo is None or hi is None or scale is None or zp is None or scale.size != 1:
            continue
        info = np.iinfo(zp.dtype)
        s, z = float(scale.reshape(-1)[0]), int(zp.reshape(-1)[0])
        # redundant when the clip bounds themselves already quantize to the saturated codes: then every value
        # beyond a bound gets the same code with or without the Clip (QuantizeLinear rounds half to even)
        code_lo = np.round(np.float32(lo) / np.float32(s)) + z
        code_hi = np.round(np.float32(hi) / np.float32(s)) + z
        if code_lo <= info.min and code_hi >= info.max:
            q.input[0] = clip.input[0]
            g.node.remove(clip)
            dropped += 1
    return dropped


def clean_qdq_proto(proto: onnx.ModelProto, meta: CheckpointMeta) -> onnx.ModelProto:
    """Name layers, drop redundant Clips and unused nodes, strip exporter metadata, attach murso-edge metadata."""
    used: set[str] = set()
    for n in proto.graph.node:
        if n.op_type in ("Conv", "Gemm"):
            path = scope_module_path(n)
            if path:
                name = scoped_name(path, n.op_type)
                n.name = name if name not in used else f"{name}_{len(used)}"
                used.add(n.name)
        del n.metadata_props[:]
        n.doc_string = ""
    drop_redundant_clips(proto)
    prune_unused(proto)
    proto.doc_string = ""
    del proto.graph.value_info[:]
    set_meta(proto, meta)
    onnx.checker.check_model(proto)
    return proto


def export_qdq(converted: torch.fx.GraphModule, meta: CheckpointMeta, path: Path | str) -> onnx.ModelProto:
    """Export a ``convert_pt2e`` model to ``path`` (input ``image``, dynamic batch; outputs ``pos``, ``ori``)."""
    pre = meta.preprocessing
    x = torch.zeros(2, 3, pre.input_height, pre.input_width)
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    with warnings.catch_warnings():
        # the exporter warns that torchvision is absent (its ops are not used here) and about deprecated helpers
        warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.onnx")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        # PT2E graphs refuse .eval(); this one has no mode-dependent op (no BatchNorm, no Dropout: prepare.py)
        warnings.filterwarnings("ignore", message="Exporting a model while it is in training mode")
        warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)
        prog = torch.onnx.export(
            converted,
            (x,),
            dynamo=True,
            input_names=[INPUT_NAME],
            output_names=list(OUTPUT_NAMES),
            dynamic_shapes=({0: batch},),
            opset_version=QAT_OPSET,
            verbose=False,
        )
    proto = clean_qdq_proto(prog.model_proto, meta)
    save_onnx_atomic(proto, path)
    return proto
