"""Latency of the deploy backends on this host: ncnn vs onnxruntime, int8 and fp32, batch 1, interleaved in one run.

    python benchmarks/deploy_latency.py --make-ncnn /tmp/ncnn --checkpoint models/reference-8bins.pt \
        --calibration calibration/synthetic-256.yaml
    python benchmarks/deploy_latency.py --threads 1 2 --runs 200 \
        --model ort-fp32=out/int8/model_fp32.onnx --model ort-int8=out/int8/model_int8.onnx \
        --model ncnn-fp32=/tmp/ncnn/fp32.param --model ncnn-int8=/tmp/ncnn/int8.param

``--model LABEL=PATH`` takes a model file (``.onnx``: onnxruntime with every host rewrite, as ``quantize`` times it;
``.param`` with its ``.bin`` beside it: ncnn) or a bundle folder (an onnxruntime bundle's ``model.onnx``, the
pre-optimised graph, opened as ``run.py`` opens it; an ncnn bundle's one ``*.param``), so the same command times
the bundles ``export`` writes. All sessions are called in turn, one inference each, round after round, the order
rotated every round, so drift and background load reach every one alike. Each call's wall time and the process's
CPU time are recorded: on a loaded host the wall time includes waiting for a core, and a 1-thread session's CPU time
does not (it is the steadier figure there). The figures are this host's, never a board's.

``--make-ncnn DIR`` converts the float checkpoint with pnnx (``DIR/fp32.param``) and derives a **timing-only** int8
ncnn model from it (``DIR/int8.param``): every Convolution, ConvolutionDepthWise and InnerProduct but the stem (kept
float, as ``recipes/int8.yaml`` keeps ``features.0.0``) gets ncnn's ``int8_scale_term``, per-output-channel weight
scales 127 / max|w| and an input scale 127 / max|x| over the calibration images; ncnn quantizes the float weights
at load. Its scales are ncnn's own, not a candidate's: it shows how fast ncnn's int8 kernels run this network, not
what it predicts (``murso-edge export --backend ncnn`` writes the deploy artifact with the candidate's scales).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import struct
from pathlib import Path

import numpy as np

INT8_LAYERS = ("Convolution", "ConvolutionDepthWise", "InnerProduct")


def _params(fields: list[str]) -> dict[str, str]:
    return dict(f.split("=", 1) for f in fields if "=" in f)


def _parse_param(path: Path) -> tuple[list[str], list[dict]]:
    """The .param file's header lines and its layers (type, name, blobs, key=value fields)."""
    lines = path.read_text().splitlines()
    layers = []
    for line in lines[2:]:
        f = line.split()
        n_in, n_out = int(f[2]), int(f[3])
        layers.append(
            {"type": f[0], "name": f[1], "inputs": f[4 : 4 + n_in], "outputs": f[4 + n_in : 4 + n_in + n_out],
             "fields": f[4 + n_in + n_out :]}
        )  # fmt: skip
    return lines[:2], layers


def _weight_chunks(layers: list[dict], blob: bytes) -> list[tuple[int, int, int]]:
    """(layer index, offset, length) of each weighted layer's data in the .bin: a 4-byte tag (0: float32) then the
    weights, then the raw float32 bias. pnnx writes only the three layer types in INT8_LAYERS with weights here."""
    out, off = [], 0
    for i, layer in enumerate(layers):
        if layer["type"] not in INT8_LAYERS:
            continue
        p = _params(layer["fields"])
        size_key = "2" if layer["type"] == "InnerProduct" else "6"
        bias_key = "1" if layer["type"] == "InnerProduct" else "5"
        n = int(p[size_key]) + (int(p["0"]) if p.get(bias_key, "0") != "0" else 0)
        (tag,) = struct.unpack_from("<I", blob, off)
        if tag != 0:
            raise SystemExit(f"{layer['name']}: weight tag {tag:#x}, expected 0 (float32 from pnnx)")
        out.append((i, off, 4 + 4 * n))
        off += 4 + 4 * n
    if off != len(blob):
        raise SystemExit(f".bin holds {len(blob)} bytes, the layers account for {off}: a layer type with weights?")
    return out


def make_ncnn(out: Path, checkpoint: Path, calibration: Path, n_cal: int) -> None:
    """fp32.param/.bin by pnnx from the checkpoint, and the timing-only int8.param/.bin derived from it."""
    import ncnn
    import pnnx
    import torch

    from murso_edge.compress.fold import fold_batchnorm
    from murso_edge.data.preprocess import to_input
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.pipeline.runner import load_calibration

    out.mkdir(parents=True, exist_ok=True)
    model, meta = load_checkpoint(checkpoint)
    pre = meta.preprocessing
    x = torch.zeros(1, 3, pre.input_height, pre.input_width)
    # fp16=False: pnnx stores ncnn weights as fp16 by default, which is not the fp32 model
    pnnx.export(fold_batchnorm(model).eval(), str(out / "net.pt"), (x,), fp16=False)
    (out / "net.ncnn.param").replace(out / "fp32.param")
    (out / "net.ncnn.bin").replace(out / "fp32.bin")
    head, layers = _parse_param(out / "fp32.param")
    blob = (out / "fp32.bin").read_bytes()
    chunks = _weight_chunks(layers, blob)
    stem = chunks[0][0]  # the first convolution sees the normalised image: kept float, as in recipes/int8.yaml

    cal = load_calibration(str(calibration)).dataset(meta)
    images = [to_input(cal[i].image, pre) for i in range(min(n_cal, len(cal)))]
    net = ncnn.Net()
    net.opt.use_fp16_storage = net.opt.use_fp16_packed = net.opt.use_fp16_arithmetic = False
    net.load_param(str(out / "fp32.param"))
    net.load_model(str(out / "fp32.bin"))
    absmax: dict[str, float] = {}
    for img in images:
        ex = net.create_extractor()  # one pass per image: blobs extracted in layer order, each computed once
        ex.input("in0", ncnn.Mat(np.ascontiguousarray(img)))
        for i, _, _ in chunks:
            name = layers[i]["inputs"][0]
            _, m = ex.extract(name)
            absmax[name] = max(absmax.get(name, 0.0), float(np.abs(np.array(m)).max()))

    new_bin = bytearray()
    for i, off, length in chunks:
        layer = layers[i]
        new_bin += blob[off : off + length]
        if i == stem:
            continue
        p = _params(layer["fields"])
        w_count = int(p["2" if layer["type"] == "InnerProduct" else "6"])
        w = np.frombuffer(blob, np.float32, w_count, off + 4)
        per = int(p["7"]) if layer["type"] == "ConvolutionDepthWise" else int(p["0"])
        wmax = np.abs(w.reshape(per, -1)).max(axis=1)
        scales = np.where(wmax > 0, 127.0 / np.maximum(wmax, 1e-30), 1.0).astype(np.float32)
        amax = absmax[layer["inputs"][0]]
        new_bin += scales.tobytes() + np.float32(127.0 / amax if amax > 0 else 1.0).tobytes()
        layer["fields"].append("8=1" if layer["type"] == "ConvolutionDepthWise" else "8=2")
    text = [*head]
    for layer in layers:
        blobs = [layer["type"], layer["name"], str(len(layer["inputs"])), str(len(layer["outputs"]))]
        text.append(" ".join([*blobs, *layer["inputs"], *layer["outputs"], *layer["fields"]]))
    (out / "int8.param").write_text("\n".join(text) + "\n")
    (out / "int8.bin").write_bytes(bytes(new_bin))
    # how far the timing-only int8 model is from the float one (so a broken conversion does not pass for fast)
    f32, i8 = _ncnn_runner(out / "fp32.param", 1), _ncnn_runner(out / "int8.param", 1)
    d = [np.abs(np.asarray(i8(img)[0]) - np.asarray(f32(img)[0])).max() for img in images[:8]]
    print(
        f"wrote {out}/fp32.param, {out}/int8.param ({len(chunks) - 1} int8 layers, stem float; input scales from "
        f"{len(images)} calibration images); int8 vs fp32 position head, max |diff| over 8 images: {max(d):.4f}"
    )


def _ncnn_runner(param: Path, threads: int):
    import ncnn

    net = ncnn.Net()
    net.opt.num_threads = threads
    # fp32 means fp32: no fp16 storage or arithmetic (ncnn's default where the CPU has them)
    net.opt.use_fp16_storage = net.opt.use_fp16_packed = net.opt.use_fp16_arithmetic = False
    net.opt.use_bf16_storage = False
    net.opt.use_int8_inference = True
    if net.load_param(str(param)) or net.load_model(str(param.with_suffix(".bin"))):
        raise SystemExit(f"{param}: ncnn could not load it (or its .bin)")
    _, layers = _parse_param(param)
    inp = next(x["outputs"][0] for x in layers if x["type"] == "Input")
    produced = {o for x in layers for o in x["outputs"]}
    consumed = {i for x in layers for i in x["inputs"]}
    outs = sorted(produced - consumed)

    def run(x: np.ndarray):
        ex = net.create_extractor()
        ex.input(inp, ncnn.Mat(x))
        return [np.array(ex.extract(o)[1]) for o in outs]

    run.net = net  # keep the Net alive with the closure
    return run


def _ort_runner(path: Path, threads: int, bundle: bool):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if bundle:  # run.py opens the pre-optimised bundle graph with rewrites off
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    name = s.get_inputs()[0].name
    return lambda x: s.run(None, {name: x[None]})


def _runner(spec: Path, threads: int):
    """(kind, callable on one (3, H, W) input) for a model file or a bundle folder."""
    if spec.is_dir():
        params = sorted(spec.glob("*.param"))
        if (spec / "model.onnx").is_file():
            return "onnxruntime", _ort_runner(spec / "model.onnx", threads, bundle=True)
        if len(params) == 1:
            return "ncnn", _ncnn_runner(params[0], threads)
        raise SystemExit(f"{spec}: neither an onnxruntime bundle (model.onnx) nor an ncnn one (one *.param)")
    if spec.suffix == ".onnx":
        return "onnxruntime", _ort_runner(spec, threads, bundle=False)
    if spec.suffix == ".param":
        return "ncnn", _ncnn_runner(spec, threads)
    raise SystemExit(f"{spec}: expected a .onnx, a .param or a bundle folder")


def _interleaved(fns: dict, runs: int, warmup: int) -> dict[str, dict]:
    """Each callable once per round, round after round, the order rotated every round (so no session always follows
    the same one): wall time (perf_counter) and this process's CPU time (process_time) of every call. On a loaded
    host the wall time includes waiting for a core; the CPU time of a 1-thread session does not."""
    import time

    names = list(fns)
    for _ in range(warmup):
        for k in names:
            fns[k]()
    wall: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}
    for r in range(runs):
        for k in names[r % len(names) :] + names[: r % len(names)]:
            c0, t0 = time.process_time(), time.perf_counter()
            fns[k]()
            t1, c1 = time.perf_counter(), time.process_time()
            wall[k].append((t1 - t0) * 1e3)
            cpu[k].append((c1 - c0) * 1e3)
    return {
        k: {"median_ms": float(np.median(wall[k])), "p90_ms": float(np.percentile(wall[k], 90)),
            "cpu_median_ms": float(np.median(cpu[k])), "cpu_p90_ms": float(np.percentile(cpu[k], 90)), "runs": runs}
        for k in names
    }  # fmt: skip


def benchmark(models: dict[str, Path], threads: list[int], runs: int, warmup: int, size: tuple[int, int]) -> dict:
    import ncnn
    import onnxruntime as ort

    w, h = size
    x = np.random.default_rng(0).normal(size=(3, h, w)).astype(np.float32)
    results = {}
    for t in threads:
        fns = {}
        for label, path in models.items():
            _, run = _runner(path, t)
            fns[label] = lambda run=run: run(x)
        load0 = os.getloadavg()[0]
        results[t] = _interleaved(fns, runs, warmup)
        print(
            f"batch 1, input {w}x{h}, {t} thread(s), {runs} interleaved runs after {warmup} warm-up rounds, "
            f"onnxruntime {ort.__version__}, ncnn {ncnn.__version__}, {platform.processor() or platform.machine()} "
            f"({os.cpu_count()} cores; 1-minute load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after)",
            flush=True,
        )
        for k, v in results[t].items():
            print(
                f"  {k:12s} wall median {v['median_ms']:8.2f} ms  p90 {v['p90_ms']:8.2f} ms   "
                f"CPU median {v['cpu_median_ms']:7.2f} ms  p90 {v['cpu_p90_ms']:7.2f} ms   n {v['runs']}",
                flush=True,
            )
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", default=[], metavar="LABEL=PATH", help="model file or bundle")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--size", default="192x120", help="input WxH (the shipped models: 192x120)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--make-ncnn", type=Path, metavar="DIR", help="write DIR/fp32.param and DIR/int8.param, then exit")
    ap.add_argument("--checkpoint", type=Path, default=Path("models/reference-8bins.pt"))
    ap.add_argument("--calibration", type=Path, default=Path("calibration/synthetic-256.yaml"))
    ap.add_argument("--calibration-images", type=int, default=32)
    a = ap.parse_args()
    if a.make_ncnn:
        make_ncnn(a.make_ncnn, a.checkpoint, a.calibration, a.calibration_images)
        return
    if a.runs < 30:
        ap.error("--runs must be >= 30")
    models = {}
    for item in a.model:
        label, _, path = item.partition("=")
        if not path or not Path(path).exists():
            ap.error(f"--model {item!r}: expected LABEL=PATH of an existing file or folder")
        models[label] = Path(path)
    if not models:
        ap.error("name at least one --model LABEL=PATH")
    w, h = (int(v) for v in a.size.lower().split("x"))
    res = benchmark(models, a.threads, a.runs, a.warmup, (w, h))
    if a.json:
        a.json.write_text(json.dumps({"size": [w, h], "models": {k: str(v) for k, v in models.items()},
                                      "results": res}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
