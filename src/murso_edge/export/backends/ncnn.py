"""The ncnn backend: ``model.ncnn.param`` + ``model.ncnn.bin`` (fp32, or int8 with the candidate's own integers and
scales) and ``ncnn.json``, for ``murso-run`` on a Cortex-A9 (armv7), a Cortex-A53 (aarch64) or x86_64.

How: the candidate's ONNX is turned into a float graph (each weight DequantizeLinear folded into its dequantized
float initializer, each activation QuantizeLinear -> DequantizeLinear pair bypassed, the scales noted), pnnx (the
registry's torch/ONNX -> ncnn converter) converts that graph, and each Convolution / ConvolutionDepthWise /
InnerProduct whose ONNX Conv/Gemm ran on integers is rewritten in ncnn's int8 layout: the candidate's int8 weight
codes (not re-quantized), its weight scales per output channel (a per-tensor scale repeated) and the input
activation scale, each as ncnn's reciprocal (ncnn quantizes ``q = round(x * s)``; ONNX ``q = round(x / s)``). The
layer an ncnn layer comes from is found by its float weights, which equal the ONNX node's dequantized weights bit
for bit. Layers the candidate keeps float stay fp32. No re-calibration: a candidate whose activations are not
symmetric int8 (onnxruntime's default uint8 with a zero point) is refused with the recipe setting that makes one.

The network ends at the raw heads (ncnn has no eigen solver for Markley averaging): the caller decodes, from
``decoding.json``. See docs/deploy.md, "ncnn bundle layout", for what the runner reads.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper

from murso_edge.errors import UserError
from murso_edge.export.artifacts import module_path
from murso_edge.export.backends import BackendFiles, ExportJob
from murso_edge.export.onnx_graph import INPUT_NAME, prune_unused

PARAM, BIN, CONFIG = "model.ncnn.param", "model.ncnn.bin", "ncnn.json"
PARAM_MAGIC = "7767517"
TAG_FP32, TAG_INT8 = 0x00000000, 0x000D4B38  # ncnn ModelBin: the 4-byte flag before a type-0 (tagged) weight blob
WEIGHTED = ("Convolution", "ConvolutionDepthWise", "InnerProduct")
WEIGHTLESS = (
    "Input",
    "Split",
    "BinaryOp",
    "Pooling",
    "Clip",
    "ReLU",
    "Flatten",
    "Reshape",
    "Concat",
    "Eltwise",
    "Noop",
    "Softmax",
    "Sigmoid",
    "HardSwish",
    "HardSigmoid",
    "Crop",
    "Padding",
    "Permute",
    "Reduction",
    "Squeeze",
    "ExpandDims",
    "UnaryOp",
)
SYMMETRIC_HINT = "activations: {dtype: int8, symmetric: true}"
# What the x86 parity (benchmarks/ncnn_parity.py) was measured with: fp32 storage and arithmetic everywhere.
NET_OPTIONS = {
    "use_fp16_packed": False,
    "use_fp16_storage": False,
    "use_fp16_arithmetic": False,
    "use_bf16_storage": False,
    "use_int8_inference": True,
}


# ----------------------------------------------------------------------------------------- reading the QDQ graph


@dataclass
class QuantizedLayer:
    """One ONNX Conv/Gemm that computes on integers in the candidate: its codes and scales, as ONNX writes them."""

    node: str
    module: str
    weight_codes: np.ndarray  # int8, in ncnn's order (out, in, kh, kw) / (out, in)
    weight_scales: np.ndarray  # (out,) float32: ONNX scales, a per-tensor one repeated
    input_scale: float  # ONNX scale of the layer's input activation (symmetric: zero point 0)
    per_channel: bool


@dataclass
class QdqPlan:
    """The candidate read: its float twin graph, and which layers run on which integers."""

    float_graph: onnx.ModelProto
    quantized: dict[str, QuantizedLayer] = field(default_factory=dict)  # by float weight digest
    float_weights: dict[str, str] = field(default_factory=dict)  # weight digest -> ONNX node name (every layer)
    outputs: dict[str, str] = field(default_factory=dict)  # ONNX node name -> graph output it ends in
    modules: dict[str, str] = field(default_factory=dict)  # ONNX node name -> torch module path


def _digest(w: np.ndarray) -> str:
    """A layer's identity across the conversion: its float weights' bytes, in ncnn's (out-channel-major) order."""
    return hashlib.sha256(np.ascontiguousarray(w, "<f4").tobytes()).hexdigest()


def _qparams(node: onnx.NodeProto, inits: dict[str, np.ndarray], where: str) -> tuple[np.ndarray, np.ndarray, int]:
    """``(scale, zero_point, axis)`` of a Quantize/DequantizeLinear whose parameters are initializers."""
    if node.input[1] not in inits or (len(node.input) > 2 and node.input[2] and node.input[2] not in inits):
        raise UserError(f"{where}: {node.op_type} {node.name!r} has non-constant scale or zero point")
    scale = inits[node.input[1]].astype(np.float32)
    zp = inits[node.input[2]] if len(node.input) > 2 and node.input[2] else np.zeros((), np.uint8)
    axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
    return scale, zp, axis


def _quantize(x: np.ndarray, scale: np.ndarray, zp: np.ndarray, axis: int) -> np.ndarray:
    """ONNX QuantizeLinear (round half to even, saturate) of a constant, for weights stored as Q -> DQ of floats."""
    shape = [1] * x.ndim
    if scale.ndim == 1:
        shape[axis] = -1
    info = np.iinfo(zp.dtype)
    q = np.rint(x / scale.reshape(shape)) + zp.astype(np.int64).reshape(shape if zp.ndim == 1 else ())
    return np.clip(q, info.min, info.max).astype(zp.dtype)


def _dequantize(q: np.ndarray, scale: np.ndarray, zp: np.ndarray, axis: int) -> np.ndarray:
    """ONNX DequantizeLinear in float32, as onnxruntime computes it."""
    shape = [1] * q.ndim
    if scale.ndim == 1:
        shape[axis] = -1
    zp_b = zp.astype(np.int64).reshape(shape if zp.ndim == 1 else ())
    return ((q.astype(np.int64) - zp_b).astype(np.float32) * scale.reshape(shape)).astype(np.float32)


def read_qdq(proto: onnx.ModelProto, where: str) -> QdqPlan:
    """Fold the QDQ candidate into its float twin and note each integer layer's codes and scales.

    Refuses (one line, naming the recipe setting) activations that are not symmetric int8 at a quantized layer's
    input and weights with a non-zero zero point: ncnn's int8 kernels have neither."""
    m = onnx.ModelProto.FromString(proto.SerializeToString())
    g = m.graph
    inits = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    # weights: DQ(int init) or DQ(Q(float init)) -> the integer codes and their parameters
    const_codes: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]] = {}
    folded: dict[str, np.ndarray] = {}
    act_scale: dict[str, tuple[np.ndarray, np.ndarray, str]] = {}  # DQ output -> (scale, zp, the Q's input)
    drop: set[str] = set()
    for n in g.node:
        if n.op_type != "DequantizeLinear":
            continue
        scale, zp, axis = _qparams(n, inits, where)
        src = n.input[0]
        if src in inits:
            codes = inits[src]
        elif src in producer and producer[src].op_type == "QuantizeLinear" and producer[src].input[0] in inits:
            q = producer[src]
            qs, qz, qa = _qparams(q, inits, where)
            codes = _quantize(inits[q.input[0]], qs, qz, qa)
            drop.add(q.name)
        elif src in producer and producer[src].op_type == "QuantizeLinear":
            act_scale[n.output[0]] = (scale, zp, producer[src].input[0])
            drop.update((n.name, producer[src].name))
            continue
        else:
            raise UserError(f"{where}: DequantizeLinear {n.name!r} reads {src!r}, neither a constant nor a Quantize")
        const_codes[n.output[0]] = (codes, scale, zp, axis)
        folded[n.output[0]] = _dequantize(codes, scale, zp, axis)
        drop.add(n.name)

    plan = QdqPlan(float_graph=m)
    graph_outputs = {o.name for o in g.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)

    def ends_in(t: str) -> str | None:
        """The graph output a layer's result reaches through Q/DQ/Identity only."""
        for _ in range(8):
            if t in graph_outputs:
                return t
            nxt = consumers.get(t, [])
            if len(nxt) != 1 or nxt[0].op_type not in ("QuantizeLinear", "DequantizeLinear", "Identity"):
                return None
            t = nxt[0].output[0]
        return None

    asymmetric: list[str] = []
    for n in g.node:
        if n.op_type not in ("Conv", "Gemm"):
            continue
        w_name = n.input[1]
        if w_name in folded:
            w = folded[w_name]
        elif w_name in inits:
            w = inits[w_name].astype(np.float32)
        else:
            raise UserError(f"{where}: {n.op_type} {n.name!r}: weight {w_name!r} is not a constant")
        trans_b = next((a.i for a in n.attribute if a.name == "transB"), 0)
        ncnn_w = w.T if n.op_type == "Gemm" and not trans_b else w
        key = _digest(ncnn_w)
        plan.float_weights[key] = n.name
        out_name = ends_in(n.output[0])
        if out_name is not None:
            plan.outputs[n.name] = out_name
        mod = plan.modules[n.name] = module_path(n)
        x = n.input[0]
        if w_name not in const_codes or x not in act_scale:  # a float layer (keep_float), or weight-only int8
            continue
        codes, ws, wz, waxis = const_codes[w_name]
        if codes.dtype != np.int8 or np.any(wz != 0):
            raise UserError(
                f"{where}: layer {mod}: weights are not symmetric int8 (zero point != 0); ncnn's int8 "
                "kernels need 'weights: {dtype: int8, symmetric: true}'"
            )
        s_in, z_in, _ = act_scale[x]
        sym = (z_in.dtype == np.int8 and np.all(z_in == 0)) or (z_in.dtype == np.uint8 and np.all(z_in == 128))
        if not sym or s_in.size != 1:
            asymmetric.append(mod)
            continue
        out_ch = ncnn_w.shape[0]
        if n.op_type == "Gemm" and not trans_b:
            codes = codes.T
        per_channel = ws.size > 1
        if per_channel and (waxis % codes.ndim) != (1 if n.op_type == "Gemm" and not trans_b else 0):
            raise UserError(f"{where}: layer {mod}: weight scales are per axis {waxis}, not per output channel")
        scales = np.broadcast_to(ws.reshape(-1), (out_ch,)).astype(np.float32)
        plan.quantized[key] = QuantizedLayer(
            n.name, mod, np.ascontiguousarray(codes, np.int8), scales.copy(), float(s_in.reshape(())), per_channel
        )
    if asymmetric:
        raise UserError(
            f"{where}: activations at {len(asymmetric)} int8 layer inputs (first {asymmetric[0]}) are asymmetric "
            f"uint8, which ncnn's symmetric int8 cannot carry exactly; quantize with '{SYMMETRIC_HINT}' in the ptq "
            "stage (recipes/int8-armv7.yaml) or a symmetric QAT scheme"
        )

    # the float twin: folded weights as initializers, activation Q -> DQ pairs bypassed
    rename = {dq_out: src for dq_out, (_, _, src) in act_scale.items()}
    for k in rename:  # a requantisation chain (Q -> DQ -> Q -> DQ) resolves to the float tensor it started from
        while rename[k] in rename:
            rename[k] = rename[rename[k]]
    for n in g.node:
        for i, name in enumerate(n.input):
            if name in rename:
                n.input[i] = rename[name]
    keep = [n for n in g.node if n.name not in drop]
    del g.node[:]
    g.node.extend(keep)
    g.initializer.extend(numpy_helper.from_array(v, k) for k, v in folded.items())
    for o in g.output:  # an output that was a DQ's result now comes from the Q's input
        if o.name in rename:
            g.node.append(onnx.helper.make_node("Identity", [rename[o.name]], [o.name], name=f"/ncnn/{o.name}"))
    prune_unused(m)
    onnx.checker.check_model(m)
    return plan


def check(job: ExportJob) -> None:
    """Refusals that need only the candidate (before anything is staged)."""
    read_qdq(job.proto, str(job.artifact))


# ---------------------------------------------------------------------------------------------- ncnn files


@dataclass
class Layer:
    type: str
    name: str
    bottoms: list[str]
    tops: list[str]
    params: list[tuple[str, str]]  # (key, value) as written, order kept

    def get(self, key: str, default: int = 0) -> int:
        return next((int(float(v)) for k, v in self.params if k == key), default)

    def line(self) -> str:
        head = f"{self.type:<24} {self.name:<24} {len(self.bottoms)} {len(self.tops)}"
        return " ".join([head, *self.bottoms, *self.tops, *(f"{k}={v}" for k, v in self.params)])


def read_param(text: str, where: str) -> list[Layer]:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or lines[0].strip() != PARAM_MAGIC:
        raise UserError(f"{where}: not an ncnn param file")
    layers = []
    for ln in lines[2:]:
        tok = ln.split()
        nb, nt = int(tok[2]), int(tok[3])
        params = [tuple(t.split("=", 1)) for t in tok[4 + nb + nt :]]
        layers.append(Layer(tok[0], tok[1], tok[4 : 4 + nb], tok[4 + nb : 4 + nb + nt], params))  # type: ignore[arg-type]
    return layers


def write_param(layers: list[Layer]) -> str:
    blobs = {b for ly in layers for b in ly.tops}
    return "\n".join([PARAM_MAGIC, f"{len(layers)} {len(blobs)}", *(ly.line() for ly in layers)]) + "\n"


class _BinReader:
    def __init__(self, data: bytes, where: str) -> None:
        self.data, self.pos, self.where = data, 0, where

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise UserError(f"{self.where}: ncnn bin ends early (pnnx wrote an unexpected layout)")
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def tagged_fp32(self, count: int) -> np.ndarray:
        (tag,) = struct.unpack("<I", self.take(4))
        if tag != TAG_FP32:
            raise UserError(f"{self.where}: weight blob tag {tag:#x}, expected fp32 (convert with fp16=0)")
        return np.frombuffer(self.take(4 * count), "<f4").copy()

    def raw_fp32(self, count: int) -> np.ndarray:
        return np.frombuffer(self.take(4 * count), "<f4").copy()


def _int8_blob(codes: np.ndarray) -> bytes:
    raw = np.ascontiguousarray(codes, np.int8).tobytes()
    return struct.pack("<I", TAG_INT8) + raw + b"\0" * (-len(raw) % 4)


def _f32(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, "<f4").tobytes()


def _set_param(layer: Layer, key: str, value: str) -> None:
    layer.params = [(k, v) for k, v in layer.params if k != key] + [(key, value)]


def rewrite_int8(layers: list[Layer], data: bytes, plan: QdqPlan, where: str) -> tuple[bytes, list[dict[str, Any]]]:
    """The bin with each integer layer in ncnn's int8 layout; returns it and what each weighted layer became."""
    rd, out, record = _BinReader(data, where), bytearray(), []
    for ly in layers:
        if ly.type not in WEIGHTED:
            if ly.type not in WEIGHTLESS:
                raise UserError(f"{where}: ncnn layer {ly.name} of type {ly.type}: not one this exporter writes")
            continue
        num_out, size, bias = (
            ly.get("0"),
            ly.get("6" if ly.type != "InnerProduct" else "2"),
            ly.get("5" if ly.type != "InnerProduct" else "1"),
        )
        w = rd.tagged_fp32(size)
        b = rd.raw_fp32(num_out) if bias else None
        if ly.get("8"):
            raise UserError(f"{where}: ncnn layer {ly.name} is already int8")
        key = _digest(w)
        q, node = plan.quantized.get(key), plan.float_weights.get(key)
        if node is None:
            raise UserError(f"{where}: ncnn layer {ly.name}: its weights match no Conv/Gemm of the candidate")
        if q is None:
            out += struct.pack("<I", TAG_FP32) + _f32(w) + (_f32(b) if b is not None else b"")
            record.append({"ncnn": ly.name, "onnx": node, "precision": "fp32", "module": plan.modules[node]})
            continue
        if q.weight_codes.size != size:
            raise UserError(
                f"{where}: ncnn layer {ly.name}: {size} weights, the candidate's layer has {q.weight_codes.size}"
            )
        out += _int8_blob(q.weight_codes.reshape(-1)) + (_f32(b) if b is not None else b"")
        out += _f32(1.0 / q.weight_scales.astype(np.float64)) + _f32(np.array([1.0 / q.input_scale]))
        _set_param(ly, "8", "1" if ly.type == "ConvolutionDepthWise" else "2")
        record.append({"ncnn": ly.name, "onnx": node, "precision": "int8", "module": q.module})
    if rd.pos != len(data):
        raise UserError(f"{where}: {len(data) - rd.pos} bytes of the ncnn bin belong to no layer")
    return bytes(out), record


def pnnx_convert(float_onnx: Path, shape: tuple[int, int, int, int], work: Path) -> tuple[str, bytes]:
    """pnnx (the wheel's executable) on a float ONNX: the ncnn param text and fp32 bin."""
    try:
        import pnnx
    except ImportError:
        raise UserError("--backend ncnn needs pnnx: pip install 'murso-edge[ncnn]'") from None
    exe = pnnx.EXEC_PATH
    param, binf = work / "m.ncnn.param", work / "m.ncnn.bin"
    cmd = [
        exe,
        str(float_onnx),
        "inputshape=[" + ",".join(map(str, shape)) + "]f32",
        "fp16=0",
        f"ncnnparam={param}",
        f"ncnnbin={binf}",
        f"ncnnpy={work / 'm_ncnn.py'}",
        f"pnnxparam={work / 'm.pnnx.param'}",
        f"pnnxbin={work / 'm.pnnx.bin'}",
        f"pnnxpy={work / 'm_pnnx.py'}",
        f"pnnxonnx={work / 'm.pnnx.onnx'}",
    ]
    res = subprocess.run(cmd, cwd=work, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if res.returncode != 0 or not param.is_file() or not binf.is_file():
        last = (res.stderr.strip().splitlines() or ["no output"])[-1]
        raise UserError(f"{float_onnx}: pnnx could not convert the candidate (exit {res.returncode}: {last})")
    return param.read_text(), binf.read_bytes()


RUNNER_FILE = "murso-run"


def _copy_runner(arch: str | None, stage: Path) -> str | None:
    """Put the board program built for ``arch`` (``murso-edge build-runner --arch A``) into the bundle, hashed with
    the rest, so that what is copied to the board is one folder; ``None`` when none is built (or no arch named):
    the bundle then runs through the ncnn wheel on a host and the CLI says how to add the program."""
    if arch is None:
        return None
    from murso_edge.runner_build import runner_binary

    binary = runner_binary(arch)
    if binary is None:
        return None
    dst = stage / RUNNER_FILE
    shutil.copyfile(binary, dst)
    dst.chmod(0o755)
    return RUNNER_FILE


def build(job: ExportJob, stage: Path) -> BackendFiles:
    where = str(job.artifact)
    plan = read_qdq(job.proto, where)
    pre, mcfg = job.meta.preprocessing, job.meta.model
    shape = (1, 3, pre.input_height, pre.input_width)
    with tempfile.TemporaryDirectory(prefix="murso-pnnx-") as tmp:
        work = Path(tmp)
        # pnnx reads a file; the float twin has no metadata it could choke on
        del plan.float_graph.metadata_props[:]
        onnx.save(plan.float_graph, str(work / "float.onnx"))
        param_text, bin_data = pnnx_convert(work / "float.onnx", shape, work)
    layers = read_param(param_text, where)
    new_bin, record = rewrite_int8(layers, bin_data, plan, where)
    inputs = [ly for ly in layers if ly.type == "Input"]
    if len(inputs) != 1:
        raise UserError(f"{where}: the ncnn graph has {len(inputs)} inputs, expected one")
    consumed = {b for ly in layers for b in ly.bottoms}
    made_by = {t: ly for ly in layers for t in ly.tops}
    by_node = {r["ncnn"]: r["onnx"] for r in record}
    outputs: dict[str, dict[str, Any]] = {}
    for blob, ly in made_by.items():
        if blob in consumed:
            continue
        onnx_out = plan.outputs.get(by_node.get(ly.name, ""))
        role = {"pos": "position", "ori": "orientation"}.get(onnx_out or "")
        if role is None or role in outputs:
            raise UserError(f"{where}: ncnn output blob {blob} (layer {ly.name}) is neither the pos nor the ori head")
        outputs[role] = {"blob": blob, "length": ly.get("0")}
    if set(outputs) != {"position", "orientation"}:
        raise UserError(
            f"{where}: the ncnn graph lacks the {'/'.join({'position', 'orientation'} - set(outputs))} head"
        )
    (stage / PARAM).write_text(write_param(layers))
    (stage / BIN).write_bytes(new_bin)
    n_int8 = sum(r["precision"] == "int8" for r in record)
    config = {
        "format": "murso-edge-ncnn",
        "format_version": 1,
        "param": PARAM,
        "bin": BIN,
        "precision": "int8" if n_int8 else "fp32",
        "input": {
            "blob": inputs[0].tops[0],
            "onnx_name": INPUT_NAME,
            "shape_chw": [3, pre.input_height, pre.input_width],
            "dtype": "float32",
            "order": "RGB",
            "mean": list(pre.mean),
            "std": list(pre.std),
            "scale": 1.0 / 255.0,
            "ncnn_mean_vals": [255.0 * m for m in pre.mean],
            "ncnn_norm_vals": [1.0 / (255.0 * s) for s in pre.std],
        },
        "outputs": outputs,
        "options": NET_OPTIONS,
        "int8": {
            "layers": n_int8,
            "float_layers": [r["module"] for r in record if r["precision"] == "fp32"],
            "activations": "symmetric int8, q = clamp(round(x * s), -127, 127), s = 1 / (the candidate's ONNX scale)",
            "weights": "the candidate's int8 codes; scales per output channel, 1 / (the ONNX scale)",
        },
        "decoding": {
            "in_graph": False,
            "file": "decoding.json",
            "bins": mcfg.bins,
            "kept_bins": list(mcfg.kept_bins) if mcfg.kept_bins is not None else None,
            "position_encoding": mcfg.position_encoding,
        },
        "layers": record,
    }
    (stage / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    runner = _copy_runner(job.arch, stage)
    return BackendFiles(
        manifest={
            "model": PARAM,
            "weights": BIN,
            "backend_config": CONFIG,
            "runtime": "murso-run",
            "runtime_file": runner,
            "inputs": {inputs[0].tops[0]: [3, pre.input_height, pre.input_width]},
            "outputs": {v["blob"]: [v["length"]] for v in outputs.values()},
        },
        decoding_in_graph=False,
        requirements=["murso-run (murso-edge build-runner), or the ncnn Python wheel"],
    )
