"""A real-size stand-in for the FINN-ready QONNX export (docs/mixed-precision.md, "FINN"): a checkpoint prepared
with a mixed scheme, calibrated on a few random images (no QAT: the graph, not the accuracy, is what is checked),
exported as QCDQ, then ``write_qonnx``; prints finn_check's verdict, the BRAM counts, and the executors' agreement
on one input: qonnx on the rewritten graph vs qonnx on the graph before the rewrite, vs onnxruntime without graph
optimizations, vs onnxruntime's default session (which fuses Q/DQ into QLinear kernels).

    PYTHONPATH=src python benchmarks/finn_ready_standin.py --model models/reference-8bins.pt --out /tmp/finn-standin
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch


def main() -> None:
    from qonnx.core.onnx_exec import execute_onnx

    from murso_edge.budget.graph import analyse
    from murso_edge.export.backends.qonnx import CHECK_FILE, QONNX_FILE, execute_qonnx, to_qonnx, write_qonnx
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.qat.prepare import calibrate, freeze_observers, prepare_qat_model
    from murso_edge.qat.qcdq import export_qcdq
    from murso_edge.qat.scheme import QatScheme

    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path, default=Path("models/reference-8bins.pt"))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--bits", default='{"features.*": 3, "ori.*": 2, "pos.*": 4}', help="scheme.weight_bits (JSON)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, meta = load_checkpoint(args.model)
    h, w = meta.preprocessing.input_height, meta.preprocessing.input_width
    scheme = QatScheme(weights="per_channel", activations="int8", weight_bits=json.loads(args.bits))
    prepared, quantizer = prepare_qat_model(model, scheme, (h, w))
    rng = np.random.default_rng(0)
    calibrate(prepared, [rng.uniform(-2, 2, (4, 3, h, w)).astype(np.float32) for _ in range(2)])
    freeze_observers(prepared)
    args.out.mkdir(parents=True, exist_ok=True)
    qcdq = args.out / "model_mixed.onnx"
    export_qcdq(prepared, scheme, quantizer.quantized, meta, qcdq)
    t = time.perf_counter()
    write_qonnx(qcdq, args.out / "qonnx")
    print(f"input {h}x{w}; write_qonnx {time.perf_counter() - t:.1f} s")
    check = json.loads((args.out / "qonnx" / CHECK_FILE).read_text())
    rw = check["rewrites"]
    print("violations:", check["violations"])
    print(f"rewrites: {len(rw['reduce_mean_to_global_average_pool'])} pool, "
          f"{len(rw['relu6_clip_to_relu_unsigned_quant'])} ReLU6 folded, {len(rw['clips_kept'])} kept, "
          f"requant removed {rw['requant_after_reshape_removed']}")  # fmt: skip
    keys = ("bram18_total", "line_buffer_bits_total", "line_buffer_bram18_total", "line_buffer_bram18_finn_total",
            "bram18_total_with_line_buffers")  # fmt: skip
    print({k: check[k] for k in keys})
    g = analyse(qcdq)
    print(f"gate analysis: packed {g.param_bytes_packed:,} B + line buffers {g.line_buffer_bits:,} bits = "
          f"pl_memory {g.pl_memory_bytes:,} B")  # fmt: skip
    x = rng.uniform(-2, 2, (1, 3, h, w)).astype(np.float32)
    got = execute_qonnx(args.out / "qonnx" / QONNX_FILE, x)
    before = execute_onnx(to_qonnx(onnx.load(str(qcdq))), {"image": x})
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    plain = ort.InferenceSession(str(qcdq), so, providers=["CPUExecutionProvider"]).run(["pos", "ori"], {"image": x})
    fused = ort.InferenceSession(str(qcdq), providers=["CPUExecutionProvider"]).run(["pos", "ori"], {"image": x})
    for label, ref in (
        ("qonnx before the rewrite", (before["pos"], before["ori"])),
        ("onnxruntime, no graph optimizations", plain),
        ("onnxruntime, default session", fused),
    ):
        print(f"max |rewritten - {label}|: pos {np.abs(got['pos'] - ref[0]).max():.3g}, "
              f"ori {np.abs(got['ori'] - ref[1]).max():.3g}")  # fmt: skip


if __name__ == "__main__":
    main()
