"""The QONNX deploy backend (FINN's input): a candidate's QCDQ ONNX -> QONNX ``Quant`` nodes through qonnx's own
``QCDQToQuant``, FINN's constraints checked and named, and the weights' block RAM counted per layer.

Entry point for the export seam: :func:`write_qonnx` ``(candidate_onnx, staging) -> [file names]``, writing
``model.qonnx.onnx`` and ``finn_check.json`` into ``staging``. Parity is the caller's to assert with
:func:`execute_qonnx` (qonnx's executor, ``qonnx.core.onnx_exec.execute_onnx``) against onnxruntime on the QCDQ file.

Before the transformation the graph is put in the form qonnx 1.0.0 reads without error:
- every weight becomes ``float -> QuantizeLinear -> Clip -> DequantizeLinear`` (8-bit ones too, range
  [-127, 127]): its ``QCDQToQuant`` multiplies a lone per-channel DequantizeLinear's int8 constant by its scale
  without broadcasting along ``axis`` and fails;
- an ``axis`` attribute on a per-tensor (scalar-scale) Q/DQ is dropped (same transformation indexes the scale);
- the batch dimension is fixed to 1 (FINN builds for static shapes; qonnx's executor checks them).

FINN's constraints (what a dataflow build needs from a QONNX graph, checked here, each violation named):
zero point 0 on every ``Quant`` (a non-zero one refuses the export: exit 2, as issue 26 item 5 asks), a positive
finite per-tensor or per-channel scale, weight/activation bit widths <= 8 (int32 bias ``Quant`` nodes are noted,
FINN folds biases into thresholds), and only ops FINN's streamlining knows.

Block RAM (``bram18``): FINN-plus is not installed (see docs/mixed-precision.md for why),
so the weights' RAM is counted here: each layer's weights held in one memory of width ``PE * SIMD * bits`` and depth
``weights / (PE * SIMD)`` (fully folded: PE = SIMD = 1), mapped onto Xilinx 18 Kb block RAMs in the aspect ratio
that needs the fewest: 1x16384, 2x8192, 4x4096, 9x2048, 18x1024, 36x512 (UG573, RAMB18E2 widths).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from murso_edge.budget.line_buffers import BRAM18_SHAPES, bram18, line_buffer
from murso_edge.errors import UserError

__all__ = ["BRAM18_SHAPES", "bram18", "build", "execute_qonnx", "finn_check", "to_qonnx", "write_qonnx"]

QONNX_FILE = "model.qonnx.onnx"
CHECK_FILE = "finn_check.json"
# ops a FINN build flow converts (Quant -> MultiThreshold / weight datatypes; Conv -> Im2Col + MatMul; ...)
FINN_OPS = {"Quant", "Conv", "Gemm", "MatMul", "Add", "Mul", "Relu", "Reshape", "Flatten", "Transpose",
            "GlobalAveragePool", "MaxPool", "Identity", "Concat"}  # fmt: skip
FINN_MAX_ACT_BITS = 8  # its default filter leaves wider Quant nodes unconverted (int32 biases are weights)


def _zero_points(proto: onnx.ModelProto) -> list[str]:
    from murso_edge.export.onnx_index import GraphIndex

    idx = GraphIndex(proto.graph)
    bad = []
    for n in proto.graph.node:
        if n.op_type in ("QuantizeLinear", "DequantizeLinear") and len(n.input) > 2 and n.input[2]:
            zp = idx.const(n.input[2])
            if zp is not None and np.any(zp != 0):
                bad.append(n.name or n.output[0])
    return bad


def to_qcdq_everywhere(proto: onnx.ModelProto) -> onnx.ModelProto:
    """The pre-pass of the module docstring, on a copy: every weight QCDQ, scalar-scale axes dropped, batch 1."""
    from murso_edge.export.artifacts import module_path
    from murso_edge.export.onnx_index import GraphIndex
    from murso_edge.qat.qcdq import weights_to_qcdq

    proto = onnx.ModelProto.FromString(proto.SerializeToString())
    idx = GraphIndex(proto.graph)
    ranges = {}
    for n in proto.graph.node:
        if n.op_type in ("Conv", "Gemm"):
            dq = idx.producer.get(n.input[1])
            if dq is not None and dq.op_type == "DequantizeLinear" and dq.input[0] in idx.initializers:
                ranges[module_path(n)] = (-127, 127)
    weights_to_qcdq(proto, ranges, full=True)
    idx = GraphIndex(proto.graph)
    for n in proto.graph.node:
        if n.op_type in ("QuantizeLinear", "DequantizeLinear"):
            scale = idx.const(n.input[1])
            axis = [a for a in n.attribute if a.name == "axis"]
            if axis and scale is not None and scale.size == 1:
                n.attribute.remove(axis[0])
    for vi in [*proto.graph.input, *proto.graph.output]:
        dim = vi.type.tensor_type.shape.dim[0]
        dim.Clear()
        dim.dim_value = 1
    del proto.graph.value_info[:]
    return proto


def to_qonnx(proto: onnx.ModelProto):
    """A qonnx ``ModelWrapper`` of the QCDQ graph after ``QCDQToQuant`` (shapes inferred)."""
    try:
        from qonnx.core.modelwrapper import ModelWrapper
        from qonnx.transformation.infer_shapes import InferShapes
        from qonnx.transformation.qcdq_to_qonnx import QCDQToQuant
    except ImportError:
        raise UserError("--backend qonnx needs the qonnx package: pip install 'murso-edge[fpga]'") from None

    model = ModelWrapper(to_qcdq_everywhere(proto))
    model = model.transform(InferShapes())
    return model.transform(QCDQToQuant())


def _activation_rules(model) -> list[str]:
    """FINN's rule for an activation Quant after a Relu (``QuantReluHandler``: unsigned, not narrow). Any other
    predecessor falls back to its ``QuantIdentityHandler`` (FINN ``ConvertQuantActToMultiThreshold``, main branch),
    which needs only the zero point 0 checked above."""
    from murso_edge.export.backends.finn_ready import quant_params

    bad = []
    for n in model.graph.node:
        if n.op_type != "Quant" or model.get_initializer(n.input[0]) is not None:
            continue
        p = quant_params(model, n)
        pred = model.find_producer(n.input[0])
        after_relu = pred is not None and pred.op_type == "Relu"
        if p["bits"] <= FINN_MAX_ACT_BITS and after_relu and (p["signed"] or p["narrow"]):
            bad.append(f"{n.name}: Quant after a Relu is signed or narrow (FINN's QuantReluHandler needs neither)")
    return bad


def line_buffers(model) -> list[dict[str, Any]]:
    """The sliding-window line buffer of every Conv FINN gives one (``budget.line_buffers``), at the bits of the
    activation Quant feeding it (32 for a float input: FINN would refuse that, named elsewhere)."""
    from murso_edge.export.backends.finn_ready import _attr

    out = []
    for n in model.graph.node:
        if n.op_type != "Conv":
            continue
        shape = model.get_tensor_shape(n.input[0])
        q = model.find_producer(n.input[0])
        bits = int(model.get_initializer(q.input[3])) if q is not None and q.op_type == "Quant" else 32
        kernel = _attr(n, "kernel_shape") or list(model.get_tensor_shape(n.input[1])[2:])
        lb = line_buffer(n.name, kernel, _attr(n, "strides", [1, 1]), _attr(n, "pads", [0, 0, 0, 0]),
                         tuple(shape[1:]), bits)  # fmt: skip
        if lb is not None:
            out.append(lb.record())
    return out


def finn_check(model, rewrites: dict[str, Any] | None = None) -> dict[str, Any]:
    """FINN's constraints on a QONNX model: violations named (node and rule), per-layer weight bits and BRAM, the
    sliding windows' line buffers. ``rewrites``: what :func:`finn_ready.finn_ready` did (recorded as is)."""
    violations: list[str] = []
    notes: list[str] = []
    quant_of: dict[str, tuple[int, bool]] = {}  # Quant output -> (bits, from a constant)
    inits = {i.name for i in model.graph.initializer}
    for n in model.graph.node:
        if n.op_type != "Quant":
            continue
        scale, zp, bits = (model.get_initializer(n.input[i]) for i in (1, 2, 3))
        bits = int(bits)
        if zp is None or np.any(zp != 0):
            violations.append(f"{n.name}: zero point is not 0")
        if scale is None or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            violations.append(f"{n.name}: scale is not positive and finite")
        elif scale.size > 1 and sum(d > 1 for d in scale.shape) > 1:
            violations.append(f"{n.name}: scale is neither per-tensor nor per-channel (shape {scale.shape})")
        if bits > 8:
            (notes if bits == 32 else violations).append(
                f"{n.name}: {bits}-bit" + (" (an int32 bias: FINN folds it into thresholds)" if bits == 32 else "")
            )
        quant_of[n.output[0]] = (bits, n.input[0] in inits)
    ops = sorted({n.op_type for n in model.graph.node} - FINN_OPS)
    for op in ops:
        names = [n.name for n in model.graph.node if n.op_type == op]
        violations.append(f"op {op} ({len(names)}x, e.g. {names[0]}): not in FINN's supported set")
    for reason in (rewrites or {}).get("clips_kept", []):  # a float Clip left because no exact rewrite exists
        violations.append(reason)
    violations += _activation_rules(model)
    layers = []
    for n in model.graph.node:
        if n.op_type in ("Conv", "Gemm", "MatMul") and n.input[1] in quant_of:
            bits, _ = quant_of[n.input[1]]
            w = model.get_initializer(model.find_producer(n.input[1]).input[0])
            layers.append({"node": n.name, "weights": int(w.size), "weight_bits": bits,
                           "weight_bits_total": int(w.size) * bits, "bram18": bram18(int(w.size), bits)})  # fmt: skip
    lbs = line_buffers(model)
    weights_b18, lb_b18 = sum(x["bram18"] for x in layers), sum(x["bram18"] for x in lbs)
    return {
        "format_version": 2,  # v2: the graph is the FINN-ready rewrite; line buffers added (v1 keys kept)
        "violations": violations,
        "notes": notes,
        "rewrites": rewrites or {},
        "layers": layers,
        "bram18_total": weights_b18,
        "bram18_rules": "PE = SIMD = 1; RAMB18 aspect ratios " + ", ".join(f"{w}x{d}" for w, d in BRAM18_SHAPES),
        "weight_bits_total": sum(x["weight_bits_total"] for x in layers),
        "line_buffers": lbs,
        "line_buffer_bits_total": sum(x["line_buffer_bits"] for x in lbs),
        "line_buffer_bram18_total": lb_b18,
        "line_buffer_bram18_finn_total": sum(x["bram18_finn"] for x in lbs),
        "bram18_total_with_line_buffers": weights_b18 + lb_b18,
        "line_buffer_model": "FINN RTL ConvolutionInputGenerator (default style, SIMD = 1): ((K_h-1)*W_pad + K_w)"
        " * C words of the input's activation bits, + the stride pre-load; see murso_edge.budget.line_buffers",
    }


def write_qonnx(candidate_onnx: Path, staging: Path) -> list[str]:
    """Write ``model.qonnx.onnx`` (the FINN-ready rewrite, :mod:`finn_ready`) and ``finn_check.json`` for the QCDQ
    candidate into ``staging``; returns the file names. A candidate with a non-zero zero point is refused
    (UserError, exit 2): FINN has no zero points."""
    from murso_edge.export.backends.finn_ready import finn_ready
    from murso_edge.io import atomic_write

    proto = onnx.load(str(candidate_onnx))
    bad = _zero_points(proto)
    if bad:
        raise UserError(
            f"{candidate_onnx}: field 'zero_point' of {bad[0]} is not 0 ({len(bad)} Q/DQ nodes): FINN needs zero "
            "points of 0; train with scheme.activations: int8 (symmetric)"
        )
    model, record = finn_ready(to_qonnx(proto))
    check = finn_check(model, record)
    staging.mkdir(parents=True, exist_ok=True)
    with atomic_write(staging / QONNX_FILE, "wb") as f:
        f.write(model.model.SerializeToString())
    with atomic_write(staging / CHECK_FILE) as f:
        f.write(json.dumps(check, indent=1) + "\n")
    return [QONNX_FILE, CHECK_FILE]


def execute_qonnx(path: Path, x: np.ndarray) -> dict[str, np.ndarray]:
    """Run a QONNX file with qonnx's own executor, one image at a time (its graph has batch 1)."""
    from qonnx.core.modelwrapper import ModelWrapper
    from qonnx.core.onnx_exec import execute_onnx

    model = ModelWrapper(str(path))
    outs = [execute_onnx(model, {model.graph.input[0].name: x[i : i + 1]}) for i in range(len(x))]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def build(job: Any, stage: Path) -> Any:
    """The export seam's entry (``murso-edge export --backend qonnx``): the candidate's QCDQ graph as QONNX for
    FINN, with its FINN-constraint check beside it; pose decoding stays on the ARM (decoding.json)."""
    from murso_edge.export.backends import BackendFiles

    write_qonnx(job.artifact, stage)
    check = json.loads((stage / CHECK_FILE).read_text())
    summary = {  # the bundle manifest's one-look summary of finn_check.json
        "violations": len(check["violations"]),
        "bram18_weights": check["bram18_total"],
        "line_buffer_bits": check["line_buffer_bits_total"],
        "bram18_line_buffers": check["line_buffer_bram18_total"],
        "bram18_total": check["bram18_total_with_line_buffers"],
    }
    return BackendFiles(
        manifest={
            "model": QONNX_FILE,
            "finn_check": CHECK_FILE,
            "runtime": "FINN (qonnx QONNX graph)",
            "finn": summary,
        },  # fmt: skip
        decoding_in_graph=False,
        requirements=["qonnx (pip install qonnx) to execute it; FINN to build the programmable-logic design"],
    )
