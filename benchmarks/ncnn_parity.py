"""ncnn bundle vs onnxruntime on the same candidate: ESA, paired SE, pose-by-pose agreement, per-layer differences.

For each candidate named, the ncnn bundle is exported (``murso_edge.export.bundle.export_bundle --backend ncnn``) and
run on this host through the ``ncnn`` wheel (``export/backends/ncnn_run.py``, the decoding the board program does);
the candidate's own ONNX runs in onnxruntime as the quantize report scores it (``runtime/ort.py``). Both see the
same images (the synthetic test split, seed 3, rendered once). Pass: ``|ESA_ncnn / ESA_ort - 1| <= max(0.5 %,
2 paired SE)`` (issue 24). With ``--layers K``, the first K images also give each integer layer's output
difference, in units of that layer's output quantization step, between ncnn (which keeps a conv's output in float
up to the next layer's input quantization, and adds residuals in float) and the QDQ graph (which rounds every
conv output and every Add to int8), evaluated without graph rewrites.

    nice python benchmarks/ncnn_parity.py --report out/int8-armv7/report.json --candidate int8 --candidate fp32 \\
        --n 2000 --layers 4 --json out/ncnn-parity.json
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort

from murso_edge.data.preprocess import to_input
from murso_edge.data.sources import open_dataset
from murso_edge.evaluate import score_predictions
from murso_edge.export.backends.ncnn import read_param
from murso_edge.export.backends.ncnn_run import NcnnPosePredictor
from murso_edge.export.bundle import export_bundle
from murso_edge.pipeline.report import load_report, paired_se_rel, select_candidate
from murso_edge.runtime.ort import OrtPosePredictor


def angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    d = np.abs(
        np.sum(q1 / np.linalg.norm(q1, axis=1, keepdims=True) * q2 / np.linalg.norm(q2, axis=1, keepdims=True), 1)
    )
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


def layer_steps(art: Path, bundle: Path, pred: NcnnPosePredictor, x: np.ndarray) -> list[dict[str, Any]]:
    """Each int8 layer: max and median |ncnn - QDQ| of its output, in output-quantization steps of the QDQ graph."""
    cfg = json.loads((bundle / "ncnn.json").read_text())
    layers = {ly.name: ly for ly in read_param((bundle / "model.ncnn.param").read_text(), "param")}
    proto = onnx.load(str(art))
    g = proto.graph
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    inits = {i.name: onnx.numpy_helper.to_array(i) for i in g.initializer}
    nodes = {n.name: n for n in g.node}
    probes: list[tuple[str, str, str, float]] = []  # ncnn blob, pre-Q tensor, post-DQ tensor, output scale

    def only(t: str, op: str) -> onnx.NodeProto | None:
        c = consumers.get(t, [])
        return c[0] if len(c) == 1 and c[0].op_type == op else None

    for rec in cfg["layers"]:
        # the tensor ncnn's layer output stands for: past the fused ReLU6, whether the QDQ graph quantizes the conv
        # output before the Clip (Conv -> Q -> DQ -> Clip -> Q -> DQ) or not (Conv -> Clip -> Q -> DQ)
        t, last = nodes[rec["onnx"]].output[0], None
        for _ in range(4):
            if (clip := only(t, "Clip") or only(t, "Relu")) is not None:
                t = clip.output[0]
            elif (q := only(t, "QuantizeLinear")) is not None and (dq := only(q.output[0], "DequantizeLinear")):
                last = (t, dq.output[0], float(inits[q.input[1]].reshape(-1)[0]))
                if only(dq.output[0], "Clip") is None and only(dq.output[0], "Relu") is None:
                    break
                t = dq.output[0]
            else:
                break
        if last is not None:
            probes.append((layers[rec["ncnn"]].tops[0], *last))
    for _, pre, post, _ in probes:
        for name in (pre, post):
            if name not in {o.name for o in g.output}:
                g.output.append(onnx.helper.make_empty_tensor_value_info(name))
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # the QDQ graph's own arithmetic
    sess = ort.InferenceSession(proto.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    names = [p[1] for p in probes] + [p[2] for p in probes]
    rows = []
    for i in range(len(x)):
        outs = dict(zip(names, sess.run(names, {"image": x[i : i + 1]}), strict=True))
        for k, (blob, pre, post, scale) in enumerate(probes):
            mine = pred.extract(x[i], blob).reshape(-1)
            d_post = np.abs(mine - outs[post].reshape(-1)) / scale
            d_pre = np.abs(mine - outs[pre].reshape(-1)) / scale
            if i == 0:
                rows.append(
                    {
                        "blob": blob,
                        "onnx": pre,
                        "scale": scale,
                        "max_vs_qdq": [],
                        "med_vs_qdq": [],
                        "max_vs_unrounded": [],
                    }
                )
            rows[k]["max_vs_qdq"].append(float(d_post.max()))
            rows[k]["med_vs_qdq"].append(float(np.median(d_post)))
            rows[k]["max_vs_unrounded"].append(float(d_pre.max()))
    for r in rows:
        r["max_vs_qdq"] = max(r["max_vs_qdq"])
        r["med_vs_qdq"] = float(np.median(r["med_vs_qdq"]))
        r["max_vs_unrounded"] = max(r["max_vs_unrounded"])
    return rows


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="ncnn-parity-"))
    try:
        run(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run(tmp: Path) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", type=Path, required=True)
    ap.add_argument("--candidate", action="append", help="candidate name (repeatable; default: the final one)")
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=50)
    ap.add_argument("--layers", type=int, default=0, help="per-layer differences on the first K images")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    report = load_report(a.report)
    names = a.candidate or [report.get("final")]
    runs = []
    for name in names:
        cand = select_candidate(report, a.report, name)
        art = a.report.parent / cand["file"]
        bundle = tmp / f"bundle-{name}"
        t0 = time.perf_counter()
        export_bundle(a.report, bundle, candidate=name, backend="ncnn", arch="x86_64")
        print(f"{name}: ncnn bundle exported in {time.perf_counter() - t0:.1f} s", flush=True)
        o = OrtPosePredictor(art, threads=1)
        runs.append({"name": name, "art": art, "bundle": bundle, "ort": o, "ncnn": NcnnPosePredictor(bundle, 1)})
    meta = runs[0]["ort"].meta
    data = open_dataset("synthetic", "test", meta, a.n)
    preds: dict[str, dict[str, list]] = {r["name"]: {"q_o": [], "t_o": [], "q_n": [], "t_n": []} for r in runs}
    truth: dict[str, list] = {"q": [], "t": []}
    first: np.ndarray | None = None
    t0 = time.perf_counter()
    for start in range(0, a.n, a.batch):
        samples = [data[i] for i in range(start, min(a.n, start + a.batch))]
        x = np.stack([to_input(s.image, meta.preprocessing) for s in samples])
        if first is None:
            first = x[: a.layers]
        truth["q"].append(np.stack([s.q for s in samples]))
        truth["t"].append(np.stack([s.t for s in samples]))
        for r in runs:
            p = preds[r["name"]]
            q, t = r["ort"](x)
            p["q_o"].append(q), p["t_o"].append(t)
            q, t = r["ncnn"](x)
            p["q_n"].append(q), p["t_n"].append(t)
        print(f"{start + len(samples)}/{a.n} images, {time.perf_counter() - t0:.0f} s", flush=True)
    q_true, t_true = np.concatenate(truth["q"]), np.concatenate(truth["t"])
    out = []
    for r in runs:
        p = {k: np.concatenate(v).astype(np.float64) for k, v in preds[r["name"]].items()}
        so = score_predictions({"q_pred": p["q_o"], "t_pred": p["t_o"], "q_true": q_true, "t_true": t_true})
        sn = score_predictions({"q_pred": p["q_n"], "t_pred": p["t_n"], "q_true": q_true, "t_true": t_true})
        rel = (sn["esa"] - so["esa"]) / so["esa"]
        se = paired_se_rel(sn["per_image"]["score"], so["per_image"]["score"])
        ang = angle_deg(p["q_o"], p["q_n"])
        dt = np.abs(p["t_o"] - p["t_n"])
        row = {
            "candidate": r["name"],
            "precision": json.loads((r["bundle"] / "ncnn.json").read_text())["precision"],
            "n_images": int(len(q_true)),
            "esa_onnxruntime": so["esa"],
            "esa_ncnn": sn["esa"],
            "esa_rel": rel,
            "esa_rel_se": se,
            "tolerance": max(0.005, 2 * (se or 0.0)),
            "within": abs(rel) <= max(0.005, 2 * (se or 0.0)),
            "angle_deg_median": float(np.median(ang)),
            "angle_deg_p99": float(np.percentile(ang, 99)),
            "angle_deg_max": float(ang.max()),
            "position_abs_max_m": float(dt.max()),
            "position_rel_max": float(
                (np.linalg.norm(p["t_o"] - p["t_n"], axis=1) / np.linalg.norm(t_true, axis=1)).max()
            ),
            "e_q_deg": {"onnxruntime": so["e_q_deg"], "ncnn": sn["e_q_deg"]},
            "e_t_rel": {"onnxruntime": so["e_t_rel"], "ncnn": sn["e_t_rel"]},
        }
        if a.layers and first is not None and row["precision"] == "int8":
            row["layers"] = layer_steps(r["art"], r["bundle"], r["ncnn"], first)
        print(json.dumps({k: v for k, v in row.items() if k != "layers"}), flush=True)
        for ly in row.get("layers", []):
            print(
                f"  {ly['blob']:>6} {ly['onnx'][:60]:<60} max {ly['max_vs_qdq']:6.2f} median {ly['med_vs_qdq']:5.2f}"
                f" steps vs QDQ, max {ly['max_vs_unrounded']:6.2f} vs its unrounded output",
                flush=True,
            )
        out.append(row)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    if not all(r["within"] for r in out) or any(math.isnan(r["esa_rel"]) for r in out):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
