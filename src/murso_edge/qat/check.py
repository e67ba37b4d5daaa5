"""What a QDQ artifact really is: every Q/DQ scale, whether it is 2^k, per-tensor or not, and any float layer.

An accelerator scheme is a claim about the file (every layer int8, per-tensor weights, power-of-two scales); this
module reads the file and lists the evidence, so a test, a reviewer or CI can check the claim:

    python -m murso_edge.qat.check out/qat-int8-pow2/model_qat_pow2.onnx            # summary (JSON)
    python -m murso_edge.qat.check MODEL.onnx --scales                              # ... and every scale

A Conv / Gemm "runs in float" when its activation input or its weight is not the output of a DequantizeLinear
(``keep_float`` layers in the PTQ artifact look like that).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from murso_edge.export.onnx_index import LAYER_OPS, GraphIndex


def is_pow2(values: np.ndarray) -> bool:
    """True when every value is an exact positive power of two (mantissa exactly 0.5 in ``frexp``)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0 or not np.all(np.isfinite(v)) or np.any(v <= 0):
        return False
    return bool(np.all(np.frexp(v)[0] == 0.5))


def describe_proto(proto: onnx.ModelProto) -> dict[str, Any]:
    """:func:`describe_qdq` on a loaded model."""
    g = proto.graph
    idx = GraphIndex(g)
    consts, producer = idx.constants(), idx.producer

    def role(n: onnx.NodeProto) -> str:
        if n.op_type == "DequantizeLinear" and n.input[0] in consts:
            uses = idx.users(n.output[0])
            slots = {list(u.input).index(n.output[0]) for u in uses if u.op_type in LAYER_OPS}
            if consts[n.input[0]].dtype == np.int32 or slots == {2}:
                return "bias"
            return "weight"
        return "activation"

    scales: list[dict[str, Any]] = []
    for n in g.node:
        if n.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            continue
        s = consts.get(n.input[1])
        zp = consts.get(n.input[2]) if len(n.input) > 2 else None
        if s is None:
            scales.append({"node": n.name, "op": n.op_type, "role": role(n), "scale": None, "pow2": False})
            continue
        dtype = str(zp.dtype) if zp is not None else (str(consts[n.input[0]].dtype) if n.input[0] in consts else "")
        scales.append(
            {
                "node": n.name,
                "op": n.op_type,
                "tensor": n.input[0] if n.op_type == "QuantizeLinear" else n.output[0],
                "role": role(n),
                "dtype": dtype,
                "scalar": int(s.size) == 1,
                "scale": float(s.reshape(-1)[0]) if s.size == 1 else [float(v) for v in s.reshape(-1)],
                "zero_point": None if zp is None else (int(zp.reshape(-1)[0]) if zp.size == 1 else "per-channel"),
                "pow2": is_pow2(s),
            }
        )

    layers, float_layers = [], []
    for n in g.node:
        if n.op_type not in LAYER_OPS:
            continue
        srcs = [producer.get(i) for i in n.input[:2]]
        int8 = all(s is not None and s.op_type == "DequantizeLinear" for s in srcs)
        out_q = any(c.op_type == "QuantizeLinear" for c in idx.users(n.output[0]))
        layers.append({"node": n.name, "op": n.op_type, "int8": int8, "output_quantized": out_q})
        if not int8:
            float_layers.append(n.name)
    weights = [s for s in scales if s["role"] == "weight"]
    return {
        "ops": dict(sorted(Counter(n.op_type for n in g.node).items())),
        "n_quantize": sum(s["op"] == "QuantizeLinear" for s in scales),
        "n_dequantize": sum(s["op"] == "DequantizeLinear" for s in scales),
        "n_scales": len(scales),
        "all_pow2": bool(scales) and all(s["pow2"] for s in scales),
        "not_pow2": [s["node"] for s in scales if not s["pow2"]],
        "weight_scales_scalar": bool(weights) and all(s.get("scalar") for s in weights),
        "per_channel_weights": [s["node"] for s in weights if not s.get("scalar")],
        "activation_dtypes": sorted({s.get("dtype", "") for s in scales if s["role"] == "activation"}),
        "layers": layers,
        "float_layers": float_layers,
        "scales": scales,
    }


def describe_qdq(path: Path | str) -> dict[str, Any]:
    """Summary of the QDQ model at ``path``: Q/DQ counts, every scale with its role (activation / weight / bias),
    ``all_pow2``, ``weight_scales_scalar``, and ``float_layers`` (Conv/Gemm not fed by DequantizeLinear).

    Example::

        >>> d = describe_qdq("out/qat-int8-pow2/model_qat_pow2.onnx")   # doctest: +SKIP
        >>> d["all_pow2"], d["weight_scales_scalar"], d["float_layers"]  # doctest: +SKIP
        (True, True, [])
    """
    return describe_proto(onnx.load(str(path)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m murso_edge.qat.check", description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--scales", action="store_true", help="also list every Q/DQ scale")
    args = ap.parse_args(argv)
    if not args.model.is_file():
        print(f"{args.model}: model file not found", file=sys.stderr)
        return 2
    d = describe_qdq(args.model)
    if not args.scales:
        d["n_layers"] = len(d["layers"])
        d["not_pow2"] = d["not_pow2"][:5] + ([f"... {len(d['not_pow2']) - 5} more"] if len(d["not_pow2"]) > 5 else [])
        d = {k: v for k, v in d.items() if k not in ("scales", "layers")}
    json.dump(d, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
