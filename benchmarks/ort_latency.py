"""Latency of fp32 vs int8 onnxruntime (and torch eager fp32) at batch 1, interleaved, median of N runs.

"int8 onnxruntime" is the QDQ model with every host rewrite; "int8 bundle graph" is the pre-optimised graph that a
deploy bundle carries (no x86-only layouts, residual adds un-fused so that ARM and x86 agree bit for bit).

    python benchmarks/ort_latency.py --model out/int8 [--checkpoint models/reference-8bins.pt] [--threads 1]

Prints one line per candidate and the int8 / fp32 ratio. Figures are for this machine's CPU, not a board.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from murso_edge.export.ort_optimize import portable_session
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.runtime.ort import OrtPosePredictor, make_session
from murso_edge.runtime.timing import time_interleaved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=Path("out/int8"), help="quantize output folder")
    ap.add_argument("--checkpoint", type=Path, help="float checkpoint for the torch eager baseline")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    if a.runs < 30:
        ap.error("--runs must be >= 30")

    fp32, int8 = a.model / "model_fp32.onnx", a.model / "model_int8.onnx"
    meta = OrtPosePredictor(int8).meta
    x = (
        np.random.default_rng(0)
        .normal(size=(1, 3, meta.preprocessing.input_height, meta.preprocessing.input_width))
        .astype(np.float32)
    )
    s32, s8 = make_session(fp32, a.threads), make_session(int8, a.threads)
    s8b = portable_session(int8, a.threads)  # the graph a deploy bundle runs (ISA-neutral, residual adds un-fused)
    fns = {
        "fp32 onnxruntime": lambda: s32.run(None, {"image": x}),
        "int8 onnxruntime": lambda: s8.run(None, {"image": x}),
        "int8 bundle graph": lambda: s8b.run(None, {"image": x}),
    }
    if a.checkpoint:
        torch.set_num_threads(a.threads)
        model, _ = load_checkpoint(a.checkpoint)
        xt = torch.from_numpy(x)

        def eager():
            with torch.inference_mode():
                model(xt)

        fns["fp32 torch eager"] = eager
    res = time_interleaved(fns, a.runs, a.warmup)
    print(
        f"batch 1, input {x.shape[3]}x{x.shape[2]}, {a.threads} thread(s), {a.runs} interleaved runs, "
        f"onnxruntime {ort.__version__}, torch {torch.__version__}, CPU {platform.processor() or platform.machine()}"
        f" ({os.cpu_count()} cores)"
    )
    for k, v in res.items():
        print(f"  {k:18s} median {v['median_ms']:7.3f} ms   p90 {v['p90_ms']:7.3f} ms   min {v['min_ms']:7.3f} ms")
    ratio = res["int8 onnxruntime"]["median_ms"] / res["fp32 onnxruntime"]["median_ms"]
    bundle_ratio = res["int8 bundle graph"]["median_ms"] / res["fp32 onnxruntime"]["median_ms"]
    print(f"  ratio int8 / fp32 (onnxruntime, medians): {ratio:.3f}; bundle graph / fp32: {bundle_ratio:.3f}")
    if a.json:
        summary = {"threads": a.threads, "runs": a.runs, "results": res, "ratio": ratio, "bundle_ratio": bundle_ratio}
        a.json.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
