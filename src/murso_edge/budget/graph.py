"""Static analysis of an ONNX model (float or QDQ int8) at its deployed precision.

Per layer and in total: parameters, parameter bytes (int8 weights, int32 biases, fp32 scales, zero points, or fp32
everything in a float graph), multiply-accumulates at batch 1, and the peak activation memory of one inference:
walking the nodes in their (topological) order, the largest total size of tensors alive at once, each at the
precision it is stored in on the target (1 byte where the QDQ graph quantizes it, else 4).

Quantize/Dequantize pairs are looked through: in a QDQ graph the runtime fuses them into QLinear* kernels, so the
logical tensors are the float ones between compute nodes, stored as int8/uint8 where a QuantizeLinear consumes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from murso_edge.errors import UserError
from murso_edge.export.artifacts import module_path
from murso_edge.export.onnx_index import GraphIndex

PARAM_OPS = ("Conv", "Gemm", "MatMul", "BatchNormalization")
PASS_THROUGH = ("Identity",)
FUSED_ACTIVATIONS = ("Relu", "Clip")


@dataclass
class LayerInfo:
    name: str
    op: str
    module: str
    params: int
    param_bytes: int
    macs: int
    out_shape: tuple[int, ...]
    precision: str  # "int8" (quantized weights) or "fp32"
    param_bytes_packed: int = 0  # weights at their bits + weight scales + int32 biases (issue 26; see analyse)
    line_buffer_bits: int = 0  # FINN sliding-window buffer of a KxK/strided Conv (budget.line_buffers), else 0


@dataclass
class GraphReport:
    layers: list[LayerInfo] = field(default_factory=list)
    params: int = 0
    param_bytes: int = 0
    param_bytes_packed: int = 0
    macs: int = 0
    peak_activation_bytes: int = 0
    peak_at: str = ""
    quantized: bool = False
    input_shape: tuple[int, ...] = ()
    line_buffer_bits: int = 0  # FINN dataflow: all sliding-window line buffers (see input_activation_bits)

    @property
    def pl_memory_bytes(self) -> int:
        """What a FINN dataflow design keeps in PL block RAM, as counted here: the packed parameters and the line
        buffers of its sliding-window generators (bits rounded up to bytes). FIFOs are not counted."""
        return self.param_bytes_packed + -(-self.line_buffer_bits // 8)

    def to_dict(self) -> dict:
        return {
            "params": self.params,
            "param_bytes": self.param_bytes,
            "param_bytes_packed": self.param_bytes_packed,
            "macs": self.macs,
            "peak_activation_bytes": self.peak_activation_bytes,
            "peak_at": self.peak_at,
            "quantized": self.quantized,
            "input_shape": list(self.input_shape),
            "line_buffer_bits": self.line_buffer_bits,
            "pl_memory_bytes": self.pl_memory_bytes,
            "layers": [vars(x) | {"out_shape": list(x.out_shape)} for x in self.layers],
        }


def _with_batch_one(proto: onnx.ModelProto) -> onnx.ModelProto:
    proto = onnx.ModelProto.FromString(proto.SerializeToString())
    for vi in list(proto.graph.input) + list(proto.graph.output):
        dims = vi.type.tensor_type.shape.dim
        if dims and not dims[0].HasField("dim_value"):
            dims[0].dim_value = 1
    return onnx.shape_inference.infer_shapes(proto, strict_mode=False)


def _shapes(proto: onnx.ModelProto) -> dict[str, tuple[int, ...]]:
    out = {}
    for vi in list(proto.graph.value_info) + list(proto.graph.input) + list(proto.graph.output):
        t = vi.type.tensor_type
        if t.HasField("shape"):
            out[vi.name] = tuple(d.dim_value if d.HasField("dim_value") else 1 for d in t.shape.dim)
    return out


def _elem_size(elem_type: int) -> int:
    return int(np.dtype(onnx.helper.tensor_dtype_to_np_dtype(elem_type)).itemsize)


def analyse(model: onnx.ModelProto | Path | str) -> GraphReport:
    """Analyse ``model`` (a path or a ModelProto) at batch 1."""
    proto = onnx.load(str(model)) if not isinstance(model, onnx.ModelProto) else model
    fused = sorted({n.op_type for n in proto.graph.node if n.domain.startswith("com.microsoft")})
    if fused:
        # An onnxruntime-optimised graph (a bundle's model.onnx): its fused contrib ops hide the layers.
        raise UserError(
            f"onnxruntime-optimised graph ({', '.join(fused)}); analyse the QDQ model (a bundle's model.qdq.onnx)"
        )
    proto = _with_batch_one(proto)
    g = proto.graph
    shapes = _shapes(proto)
    idx = GraphIndex(g)
    consts, producer = idx.constants(), idx.producer

    # alias: a tensor name -> the logical tensor it stands for (through Identity and Q->DQ pairs)
    alias: dict[str, str] = {}
    quantized_acts: set[str] = set()
    dq_weight: dict[str, tuple[str, str, str | None]] = {}  # DQ output -> (int weight, scale, zero point)
    packed_bits: dict[str, int] = {}  # QCDQ weights (issue 26): constant -> bits it is stored at, packed
    for n in g.node:
        if n.op_type in FUSED_ACTIVATIONS and len(idx.users(n.input[0])) == 1:
            # runtimes fuse ReLU/Clip into the producing conv: no separate tensor is stored
            alias[n.output[0]] = alias.get(n.input[0], n.input[0])
        elif n.op_type in PASS_THROUGH:
            alias[n.output[0]] = alias.get(n.input[0], n.input[0])
        elif n.op_type == "DequantizeLinear":
            src = n.input[0]
            zp = n.input[2] if len(n.input) > 2 else None
            if src in consts or alias.get(src, src) in consts:
                dq_weight[n.output[0]] = (alias.get(src, src), n.input[1], zp)
            else:
                p = producer.get(alias.get(src, src))  # through a QCDQ Clip between Q and DQ (aliased above)
                bits = qcdq_bits(idx, n)
                if p is not None and p.op_type == "QuantizeLinear" and bits and p.input[0] in consts:
                    dq_weight[n.output[0]] = (p.input[0], n.input[1], zp)  # float container, stored at `bits`
                    packed_bits[p.input[0]] = bits
                elif p is not None and p.op_type == "QuantizeLinear":
                    real = alias.get(p.input[0], p.input[0])
                    alias[n.output[0]] = real
                    quantized_acts.add(real)

    def resolve(name: str) -> str:
        return alias.get(name, name)

    def const_of(name: str) -> np.ndarray | None:
        name = resolve(name)
        if name in consts:
            return consts[name]
        if name in dq_weight:
            return consts.get(dq_weight[name][0])
        return None

    def param_cost(name: str) -> tuple[int, int, bool, int]:
        """(parameter count, stored bytes, quantized?, packed bytes) of one weight/bias input. Packed (issue 26):
        what a target must hold at the least: weights at their bits, ceil(n * bits / 8), with their scales, an int32
        bias as 4 bytes an element; zero points only when not all 0, no bias scale (it is s_in * s_w)."""
        name = resolve(name)
        if name in dq_weight:
            w, s, z = dq_weight[name]
            wbytes = -(-consts[w].size * packed_bits[w] // 8) if w in packed_bits else consts[w].nbytes
            zbytes = consts[resolve(z)].nbytes if z else 0
            nbytes = wbytes + consts[resolve(s)].nbytes + zbytes
            if consts[w].dtype == np.int32:
                packed = consts[w].nbytes
            else:
                packed = wbytes + consts[resolve(s)].nbytes + (zbytes if z and np.any(consts[resolve(z)]) else 0)
            return int(consts[w].size), int(nbytes), True, int(packed)
        if name in consts:
            return int(consts[name].size), int(consts[name].nbytes), False, int(consts[name].nbytes)
        return 0, 0, False, 0

    rep = GraphReport()
    first_in = g.input[0].name
    rep.input_shape = shapes.get(first_in, ())
    rep.quantized = any(n.op_type == "QuantizeLinear" for n in g.node)
    compute = [n for n in g.node if n.op_type not in ("Constant", "QuantizeLinear", "DequantizeLinear", *PASS_THROUGH)]

    for n in compute:
        if n.op_type not in PARAM_OPS:
            continue
        inputs = list(n.input[1:])
        if n.op_type == "MatMul" and const_of(n.input[1]) is None:
            continue
        counts = [param_cost(i) for i in inputs if i]
        # BatchNormalization: scale and B are parameters; mean and var are stored state
        params = sum(c[0] for c in (counts[:2] if n.op_type == "BatchNormalization" else counts))
        nbytes = sum(c[1] for c in counts)
        out_shape = shapes.get(n.output[0], ())
        macs = _macs(n, out_shape, const_of(n.input[1]))
        q = any(c[2] for c in counts)
        packed = sum(c[3] for c in counts)
        lb = _line_buffer_bits(n, shapes.get(n.input[0]), input_activation_bits(idx, n.input[0]))
        info = LayerInfo(n.name, n.op_type, module_path(n), params, nbytes, macs, out_shape, "int8" if q else "fp32",
                         packed, lb)  # fmt: skip
        rep.layers.append(info)
    rep.params = sum(x.params for x in rep.layers)
    rep.param_bytes = sum(x.param_bytes for x in rep.layers)
    rep.param_bytes_packed = sum(x.param_bytes_packed for x in rep.layers)
    rep.macs = sum(x.macs for x in rep.layers)
    rep.line_buffer_bits = sum(x.line_buffer_bits for x in rep.layers)

    def act_bytes(name: str) -> int:
        shp = shapes.get(name)
        if shp is None:
            return 0
        elems = int(np.prod(shp)) if shp else 1
        if name in quantized_acts:
            return elems
        vi_type = next(
            (v.type.tensor_type.elem_type for v in [*g.value_info, *g.input, *g.output] if v.name == name),
            onnx.TensorProto.FLOAT,
        )
        return elems * _elem_size(vi_type)

    rep.peak_activation_bytes, rep.peak_at = _peak_memory(
        compute, resolve, set(consts) | set(dq_weight), act_bytes, [o.name for o in g.output], first_in
    )
    return rep


def qcdq_bits(idx: GraphIndex, dq: onnx.NodeProto) -> int | None:
    """Bit width of a ``QuantizeLinear -> Clip(lo, hi) -> DequantizeLinear`` chain ending in ``dq`` (qonnx's
    QCDQ rule: ceil(log2(hi - lo + 1))), None for any other producer."""
    clip = idx.producer.get(dq.input[0])
    if clip is None or clip.op_type != "Clip" or len(clip.input) < 3:
        return None
    q = idx.producer.get(clip.input[0])
    lo, hi = idx.const(clip.input[1]), idx.const(clip.input[2])
    if q is None or q.op_type != "QuantizeLinear" or lo is None or hi is None or lo.size != 1 or hi.size != 1:
        return None
    return int(np.ceil(np.log2(int(hi) - int(lo) + 1)))


def input_activation_bits(idx: GraphIndex, name: str) -> int:
    """Bits of the activation tensor ``name`` as the QONNX export gives it to FINN: a QCDQ chain's bit width, 8 for
    a plain int8/uint8 Q/DQ, 32 for a float tensor; one bit fewer for a signed quantization of a ReLU6 that the
    export turns into Relu + an unsigned Quant (export.backends.finn_ready.relu6_fold: the same rule)."""
    from murso_edge.export.backends.finn_ready import relu6_fold

    dq = idx.producer.get(name)
    if dq is None or dq.op_type != "DequantizeLinear":
        return 32
    src = idx.producer.get(dq.input[0])
    q = idx.producer.get(src.input[0]) if src is not None and src.op_type == "Clip" else src
    if q is None or q.op_type != "QuantizeLinear":
        return 32
    zp = idx.const(q.input[2]) if len(q.input) > 2 and q.input[2] else None
    bits, signed, narrow = 8, zp is not None and zp.dtype == np.int8, 0
    if src is not q:
        narrowed = qcdq_bits(idx, dq)  # None: a Clip with no constant scalar bounds (the container's 8 bits then)
        if narrowed is not None:
            lo, hi = int(idx.const(src.input[1])), int(idx.const(src.input[2]))
            bits, signed, narrow = narrowed, lo < 0, int(lo == -hi)
    relu6 = idx.producer.get(q.input[0])
    scale = idx.const(q.input[1])
    only_quants = relu6 is not None and all(u.op_type == "QuantizeLinear" for u in idx.users(relu6.output[0]))
    if only_quants and relu6.op_type == "Clip" and len(relu6.input) > 2 and scale is not None:
        lo6, hi6 = idx.const(relu6.input[1]), idx.const(relu6.input[2])
        if lo6 is not None and hi6 is not None and lo6.size == 1 and float(lo6) == 0.0:
            folded, _ = relu6_fold(float(hi6), scale, bits, int(signed), narrow)
            bits = folded if folded is not None else bits
    return bits


def _line_buffer_bits(n: onnx.NodeProto, in_shape: tuple[int, ...] | None, bits: int) -> int:
    """FINN's sliding-window line buffer of Conv ``n`` (budget.line_buffers), 0 for other ops or no window."""
    from murso_edge.budget.line_buffers import line_buffer

    if n.op_type != "Conv" or not in_shape or len(in_shape) != 4:
        return 0
    attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
    lb = line_buffer(n.name, attrs.get("kernel_shape", [1, 1]), attrs.get("strides", [1, 1]),
                     attrs.get("pads", [0, 0, 0, 0]), tuple(in_shape[1:]), bits)  # fmt: skip
    return 0 if lb is None else lb.line_buffer_bits


def _macs(n: onnx.NodeProto, out_shape: tuple[int, ...], w: np.ndarray | None) -> int:
    if w is None or not out_shape:
        return 0
    if n.op_type == "Conv":
        # each output element needs (C_in / groups) * kh * kw multiply-accumulates = weight elements per filter
        return int(np.prod(out_shape)) * int(np.prod(w.shape[1:]))
    if n.op_type == "Gemm":
        trans_b = next((a.i for a in n.attribute if a.name == "transB"), 0)
        k = w.shape[1] if trans_b else w.shape[0]
        return int(np.prod(out_shape)) * int(k)
    if n.op_type == "MatMul":
        return int(np.prod(out_shape)) * int(w.shape[-2])
    return 0


def _peak_memory(compute, resolve, params: set[str], size, outputs: list[str], graph_input: str) -> tuple[int, str]:
    """Largest sum of live activation tensors while executing nodes in order (inputs + outputs of the running
    node, plus everything produced earlier and still needed later)."""
    last_use: dict[str, int] = {}
    for i, n in enumerate(compute):
        for t in n.input:
            if t:
                last_use[resolve(t)] = i
    for o in outputs:
        last_use[resolve(o)] = len(compute)
    live = {resolve(graph_input)}
    peak, peak_at = 0, ""
    for i, n in enumerate(compute):
        live |= {resolve(o) for o in n.output if o}
        current = sum(size(t) for t in live if t not in params)
        if current > peak:
            peak, peak_at = current, n.name
        live = {t for t in live if last_use.get(t, -1) > i}
    return int(peak), peak_at


def estimate_int8(rep: GraphReport) -> tuple[int, int]:
    """(parameter bytes, peak activation bytes) that a float graph would take once quantized like murso-edge's
    QDQ artifacts (int8 weights, int32 biases, per-channel scales and zero points) with 1-byte activations.
    For planning (which variants fit L2) without calibrating each one."""
    total = 0
    for layer in rep.layers:
        if layer.op == "BatchNormalization":
            total += layer.param_bytes
            continue
        out_ch = layer.out_shape[1] if len(layer.out_shape) > 1 else 1
        weights = layer.params - out_ch  # conv/gemm: weights + one bias per output channel
        # onnxruntime's QDQ layout: int8 weights; per output channel a fp32 weight scale and int8 zero point,
        # an int32 bias with its own fp32 scale and int32 zero point (17 bytes per channel)
        total += weights + out_ch * (4 + 1 + 4 + 4 + 4)
    act = rep.peak_activation_bytes // 4
    return total, act
