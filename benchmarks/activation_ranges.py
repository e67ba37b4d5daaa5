"""Do a QDQ int8 artifact's calibrated activation ranges clip on shifted images? (docs/robustness.md, broad models)

A PTQ activation range is fixed by the calibration images; images brighter or of another texture than those can
push an activation past it, where int8 saturates. For every activation ``QuantizeLinear`` of the artifact this
reads the representable range ``[(0 - zp) s, (qmax - zp) s]`` and runs the graph with quantization left in place
(no onnxruntime rewrites, so the float tensor that enters each ``QuantizeLinear`` is an output) on each image
folder (SPEED layout, e.g. written by ``murso-edge synth``), counting the values outside the range. A ReLU6 that the
quantizer fused into its range (the tensor keeps the name ``.../Clip_output_0`` but is the conv's output) is applied
first: its cut at 0 and 6 is the activation function, not clipping.

    python benchmarks/activation_ranges.py out/robustness/int8-broad-8bins/model_int8.onnx 100 \\
        calib=/tmp/robust-data/broad-calib test=/tmp/robust-data/broad-test glare=/tmp/robust-data/shift-glare ...

Prints one JSON line per folder: the fraction of clipped activation values over all quantized activations, the
worst layers (fraction clipped, the folder's 99.99th percentile / the range's top), and the mean over layers.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

from murso_edge.data.preprocess import to_input
from murso_edge.data.speed import SpeedDataset
from murso_edge.export.onnx_graph import get_meta

QMAX = {onnx.TensorProto.UINT8: (0, 255), onnx.TensorProto.INT8: (-128, 127)}


def activation_ranges(proto: onnx.ModelProto) -> dict[str, tuple[float, float]]:
    """Representable float range of each activation tensor that enters a QuantizeLinear (weights excluded)."""
    inits = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    out = {}
    for n in proto.graph.node:
        if n.op_type != "QuantizeLinear" or n.input[0] in inits:
            continue
        s = float(np.asarray(inits[n.input[1]]).reshape(-1)[0])
        zp_init = next(i for i in proto.graph.initializer if i.name == n.input[2])
        zp = float(np.asarray(inits[n.input[2]]).reshape(-1)[0])
        lo, hi = QMAX[zp_init.data_type]
        out[n.input[0]] = ((lo - zp) * s, (hi - zp) * s)
    return out


def main() -> None:
    path, n, folders = Path(sys.argv[1]), int(sys.argv[2]), [a.split("=", 1) for a in sys.argv[3:]]
    proto = onnx.load(str(path))
    pre = get_meta(proto).preprocessing
    ranges = activation_ranges(proto)
    known = {o.name for o in proto.graph.output}
    for t in ranges:
        if t not in known:
            proto.graph.output.append(onnx.ValueInfoProto(name=t))
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(proto.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    names = list(ranges)
    for label, folder in folders:
        ds = SpeedDataset(Path(folder), "test" if (Path(folder) / "test.json").is_file() else "calib")
        count = min(n, len(ds))
        clipped = dict.fromkeys(names, 0)
        total = dict.fromkeys(names, 0)
        tops: dict[str, list[float]] = {t: [] for t in names}
        for start in range(0, count, 16):
            x = np.stack([to_input(ds[i].image, pre) for i in range(start, min(start + 16, count))])
            outs = dict(zip(names, sess.run(names, {"image": x.astype(np.float32)}), strict=True))
            for t, v in outs.items():
                lo, hi = ranges[t]
                if t.endswith("Clip_output_0"):
                    v = np.clip(v, 0.0, 6.0)
                clipped[t] += int(np.count_nonzero((v < lo) | (v > hi)))
                total[t] += v.size
                tops[t].append(float(np.quantile(v, 0.9999)))
        frac = {t: clipped[t] / total[t] for t in names}
        worst = sorted(names, key=lambda t: -frac[t])[:5]
        print(
            json.dumps(
                {
                    "set": label,
                    "images": count,
                    "layers": len(names),
                    "clipped_fraction_all": sum(clipped.values()) / sum(total.values()),
                    "clipped_fraction_mean_layer": float(np.mean(list(frac.values()))),
                    "layers_clipping_over_1e-4": sum(f > 1e-4 for f in frac.values()),
                    "worst": [
                        {"tensor": t, "clipped": frac[t], "p99.99_over_range_top": max(tops[t]) / ranges[t][1]}
                        for t in worst
                    ],
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
