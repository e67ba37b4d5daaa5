"""``murso-edge quantize``: float checkpoint -> measured int8 ONNX artifact, in one atomic output folder.

What is measured is what is deployed: the float score comes from the float model, the int8 score from
``model_int8.onnx`` run by onnxruntime, on the same images with the same decoding. Everything is written into a
hidden staging folder first and renamed into place at the end, so a failed run leaves no partial output.
"""

from __future__ import annotations

import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from tqdm import tqdm

from murso_edge.compress.bias_correction import correct_bias
from murso_edge.compress.calibration import CalibrationSet, PoseCalibrationReader
from murso_edge.compress.equalize import equalize, range_spread
from murso_edge.compress.fold import fold_batchnorm
from murso_edge.compress.ptq import quantize_int8
from murso_edge.compress.recipe import QuantizeRecipe
from murso_edge.compress.report import write_reports
from murso_edge.config import load_config
from murso_edge.data.sources import open_dataset
from murso_edge.errors import UserError
from murso_edge.evaluate import evaluate_predictor, torch_predictor
from murso_edge.export.onnx_graph import export_onnx, get_meta, prune_unused, save_onnx_atomic, set_meta
from murso_edge.io import staged_dir
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.model.ursonet import count_parameters
from murso_edge.runtime.board import sha256_file
from murso_edge.runtime.ort import OrtPosePredictor, make_session
from murso_edge.runtime.timing import time_interleaved

METRIC_KEYS = ("esa", "e_q_deg", "e_q_deg_median", "e_t_rel", "e_t_m", "n_images")


def initializer_bytes(proto: onnx.ModelProto) -> int:
    """Bytes of every stored tensor (weights, biases, scales, zero points) at its stored precision."""
    total = 0
    for init in proto.graph.initializer:
        arr = onnx.numpy_helper.to_array(init)
        total += arr.nbytes
    return total


def versions() -> dict[str, str]:
    import onnxruntime

    from murso_edge import __version__

    return {
        "murso_edge": __version__,
        "torch": str(torch.__version__),
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }


def _metrics(res: dict[str, Any]) -> dict[str, Any]:
    out = {k: res[k] for k in METRIC_KEYS}
    out["by_distance"] = res["by_distance"]
    return out


def load_calibration(path: str) -> CalibrationSet:
    cs = load_config(CalibrationSet, path)
    if cs.size == 0:
        raise UserError(f"{path}: calibration set is empty (0 images)")
    return cs


def run_quantize(recipe: QuantizeRecipe) -> dict[str, Any]:
    """Run the stage and return the report (also written to ``<output>/report.json`` and ``report.md``)."""
    torch.manual_seed(recipe.seed)
    np.random.seed(recipe.seed)
    cal_set = load_calibration(recipe.calibration)
    model, meta = load_checkpoint(recipe.model.path, recipe.model.bins)
    eval_data = open_dataset(recipe.eval.data, recipe.eval.split, meta, recipe.eval.n)
    cal_data = cal_set.dataset(meta)
    pre = meta.preprocessing

    with staged_dir(recipe.output) as stage:
        report = _run_in(stage, recipe, model, meta, eval_data, cal_data, pre)
        write_reports(stage, report)
    return report


def _run_in(stage: Path, recipe: QuantizeRecipe, model, meta, eval_data, cal_data, pre) -> dict[str, Any]:
    q = recipe.quantize
    bs = recipe.eval.batch_size
    float_res, _ = evaluate_predictor(torch_predictor(model), eval_data, pre, bs, progress="evaluate float")

    folded = fold_batchnorm(model)
    prepared = folded
    steps: dict[str, Any] = {"fold_bn": True, "depthwise_range_spread_folded": range_spread(folded)}
    if q.equalize.enabled:
        prepared = equalize(prepared, q.equalize.iterations)
        steps["depthwise_range_spread_equalized"] = range_spread(prepared)
    if q.bias_correction:
        reader = PoseCalibrationReader(cal_data, pre, q.calibration.batch_size)
        prepared = correct_bias(prepared, (torch.from_numpy(x) for x in reader.batches()))
    prepared_res = None
    if q.equalize.enabled or q.bias_correction:
        prepared_res, _ = evaluate_predictor(
            torch_predictor(prepared), eval_data, pre, bs, progress="evaluate prepared float"
        )

    fp32_path, int8_path = stage / "model_fp32.onnx", stage / "model_int8.onnx"
    save_onnx_atomic(prune_unused(export_onnx(folded, meta, q.opset)), fp32_path)
    prep_path = stage / ".prepared_fp32.onnx"
    save_onnx_atomic(prune_unused(export_onnx(prepared, meta, q.opset)), prep_path)

    bar = tqdm(total=len(cal_data), desc="calibrate", unit="img", leave=False, disable=None)
    keep = quantize_int8(prep_path, int8_path, PoseCalibrationReader(cal_data, pre, q.calibration.batch_size, bar), q)
    bar.close()
    prep_path.unlink()
    int8_proto = prune_unused(onnx.load(str(int8_path)))
    if get_meta(int8_proto) is None:
        set_meta(int8_proto, meta)
    save_onnx_atomic(int8_proto, int8_path)

    fp32_onnx_res, _ = evaluate_predictor(
        OrtPosePredictor(fp32_path), eval_data, pre, bs, progress="evaluate fp32 onnx"
    )
    int8_res, _ = evaluate_predictor(OrtPosePredictor(int8_path), eval_data, pre, bs, progress="evaluate int8 onnx")

    lat = recipe.latency
    x1 = np.zeros((1, 3, pre.input_height, pre.input_width), np.float32)
    sessions = {"fp32_ort": make_session(fp32_path, lat.threads), "int8_ort": make_session(int8_path, lat.threads)}
    timings = time_interleaved(
        {k: (lambda s=s: s.run(None, {"image": x1})) for k, s in sessions.items()}, lat.runs, lat.warmup
    )

    f, i8 = float_res["esa"], int8_res["esa"]
    fp32_proto = onnx.load(str(fp32_path))
    report: dict[str, Any] = {
        "recipe": recipe.model_dump(mode="json"),
        "model": {
            "path": recipe.model.path,
            "bins": meta.model.bins,
            "input_size": [pre.input_width, pre.input_height],
            "position_encoding": meta.model.position_encoding,
        },
        "data": {
            "eval": f"{recipe.eval.data}:{recipe.eval.split}",
            "n_images": float_res["n_images"],
            "calibration": recipe.calibration,
            "calibration_images": len(cal_data),
        },
        "float": _metrics(float_res),
        "float_onnx": _metrics(fp32_onnx_res),
        "int8": _metrics(int8_res),
        "degradation": {
            "esa_rel": (i8 - f) / f,
            "esa_abs": i8 - f,
            "e_q_deg_abs": int8_res["e_q_deg"] - float_res["e_q_deg"],
            "e_t_rel_abs": int8_res["e_t_rel"] - float_res["e_t_rel"],
        },
        "steps": {
            **steps,
            "equalize": q.equalize.enabled,
            "bias_correction": q.bias_correction,
            "keep_float_nodes": keep,
        },
        "params": {
            "count": count_parameters(model),
            "bytes_fp32": initializer_bytes(fp32_proto),
            "bytes_int8": initializer_bytes(int8_proto),
        },
        "files": {p.name: {"bytes": p.stat().st_size, "sha256": sha256_file(p)} for p in (fp32_path, int8_path)},
        "latency_ms": {
            "fp32_ort": timings["fp32_ort"]["median_ms"],
            "int8_ort": timings["int8_ort"]["median_ms"],
            "ratio_int8_fp32": timings["int8_ort"]["median_ms"] / timings["fp32_ort"]["median_ms"],
            "threads": lat.threads,
            "batch": 1,
            "runs": lat.runs,
            "statistic": "median",
            "machine": platform.processor() or platform.machine(),
            "detail": timings,
        },
        "versions": versions(),
    }
    if prepared_res is not None:
        report["float_prepared"] = _metrics(prepared_res)
    return report
