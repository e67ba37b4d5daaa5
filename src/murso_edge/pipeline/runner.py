"""Run a recipe v2: the stages in order, every artifact measured where it is deployed (onnxruntime), report v3.

The runner owns the judging: the input float model is scored once (``baseline``); after each stage that changes
the working model the runner scores it in torch; every candidate an artifact stage writes, and the final float
model exported as the ``fp32`` candidate, is scored in onnxruntime on the same images with the same decoding,
and timed interleaved; the baseline and every candidate are then scored on each shifted set of ``eval.shift``
(``pipeline/shift.py``), checked with the recipe before any stage runs. Everything is written into a staging
folder that replaces the output only when the whole run succeeded (``murso_edge.io.staged_dir``).
"""

from __future__ import annotations

import dataclasses
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

from murso_edge.budget.graph import analyse
from murso_edge.compress.calibration import CalibrationSet
from murso_edge.config import load_config
from murso_edge.data.sources import open_dataset
from murso_edge.distributed import join_process_group
from murso_edge.errors import UserError
from murso_edge.evaluate import evaluate_predictor, torch_predictor
from murso_edge.export.artifacts import (
    FP32_CANDIDATE,
    artifact_filename,
    file_record,
    initializer_bytes,
    versions,
)
from murso_edge.export.onnx_graph import export_onnx, prune_unused, save_onnx_atomic
from murso_edge.io import staged_dir
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.model.ursonet import MobileURSONet, count_parameters
from murso_edge.pipeline.base import Candidate, StageContext
from murso_edge.pipeline.preflight import check_recipe_against
from murso_edge.pipeline.recipe import Recipe, input_paths
from murso_edge.pipeline.registry import stage_function
from murso_edge.pipeline.report import REPORT_FORMAT, REPORT_VERSION, degradation, metrics_of, write_reports
from murso_edge.pipeline.report_shift import shift_section
from murso_edge.pipeline.shift import ShiftSet, open_shift_sets, resolve_shift_sets, shift_input_paths
from murso_edge.pipeline.shift_eval import score_many
from murso_edge.precision import FP32
from murso_edge.runtime.ort import OrtPosePredictor, make_session
from murso_edge.runtime.timing import time_interleaved

MODEL_FILE = "model.pt"
V1_INT8_CANDIDATE = "int8"  # report v1's candidate (model_int8.onnx), described by its ``int8`` section
DEFAULT_OPSET = 17  # the fp32 candidate's opset when no stage declares one (``StageSettings.export_opset``)


def load_calibration(path: str) -> CalibrationSet:
    cs = load_config(CalibrationSet, path)
    if cs.size == 0:
        raise UserError(f"{path}: calibration set is empty (0 images)")
    return cs


def _param_bytes_fp32(model: torch.nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in model.parameters())


def run_recipe(recipe: Recipe, recipe_path: Path | str | None = None) -> dict[str, Any] | None:
    """Run every stage and return report v3 (also written to ``<output>/report.json`` and ``report.md``).

    Under ``torchrun --nproc_per_node N`` rank 0 does all of that; the other ranks (which return None) follow the
    stages that change the working model or train (``StageSettings.runs_on_followers``), taking part in the
    training ones with DistributedDataParallel, each rendering its own shard of every global batch."""
    gpu = torch.cuda.is_available() and any(getattr(s, "device", "cpu") != "cpu" for s in recipe.stages)
    rank, size = join_process_group(cuda=gpu)
    torch.manual_seed(recipe.seed)
    np.random.seed(recipe.seed)
    cal_set = load_calibration(recipe.calibration) if recipe.calibration else None
    shift_sets = resolve_shift_sets(recipe, recipe_path)  # includes, presets, names: before the model loads
    model, meta = load_checkpoint(recipe.model.path, recipe.model.bins)
    check_recipe_against(recipe, model, recipe_path)  # fail before hours of work, not at the stage
    eval_data = open_dataset(recipe.eval.data, recipe.eval.split, meta, recipe.eval.n, recipe.eval.seed)
    cal_data = cal_set.dataset(meta) if cal_set is not None else None
    # SPEED folders and their labels, before any stage runs; on every rank, so that a bad set stops all of them
    # before training starts (rank 0 alone failing would leave the others waiting in DistributedDataParallel)
    shift_data = open_shift_sets(shift_sets, meta)
    if rank != 0:
        _follow(recipe, model, meta, eval_data, cal_data, rank, size)
        return None
    inputs = [*input_paths(recipe, recipe_path), *shift_input_paths(shift_sets, recipe)]
    with staged_dir(recipe.output, inputs=inputs, kind="quantize") as stage:
        report = _run_in(stage, recipe, model, meta, eval_data, cal_data, size, shift_data)
        write_reports(stage, report)
    return report


def _follow(recipe: Recipe, model: MobileURSONet, meta, eval_data, cal_data, rank: int, size: int) -> None:
    """A rank > 0: run the stages that change the working model or train (not the ones that only write an
    artifact), without scoring anything, in a scratch folder that is removed afterwards."""

    def skip(*_args) -> None:
        return None

    with tempfile.TemporaryDirectory(prefix=f"murso-edge-rank{rank}-") as scratch:
        ctx = StageContext(
            meta=meta,
            seed=recipe.seed,
            stage_dir=Path(scratch),
            baseline=model,
            eval_data=eval_data,
            eval_batch_size=recipe.eval.batch_size,
            calibration_data=cal_data,
            evaluate_torch=skip,
            evaluate_onnx=skip,
            rank=rank,
            world_size=size,
        )
        working = model
        for cfg in recipe.stages:
            if cfg.runs_on_followers:
                working = stage_function(cfg.kind)(cfg, working, ctx).model


def _run_in(
    stage: Path,
    recipe: Recipe,
    model: MobileURSONet,
    meta,
    eval_data,
    cal_data,
    size: int = 1,
    shift_data: list[tuple[ShiftSet, Any]] | None = None,
) -> dict[str, Any]:
    pre, bs = meta.preprocessing, recipe.eval.batch_size

    scores: dict[str, np.ndarray] = {}  # per-image scores of each artifact file, for the degradation's SE

    def score(predict, label: str) -> tuple[dict[str, Any], np.ndarray]:
        res, _ = evaluate_predictor(predict, eval_data, pre, bs, progress=f"evaluate {label}")
        return metrics_of(res), np.asarray(res["per_image"]["score"], np.float64)

    def evaluate_torch(m: torch.nn.Module, label: str) -> dict[str, Any]:
        return score(torch_predictor(m), label)[0]

    def evaluate_onnx(path: Path, label: str) -> dict[str, Any]:
        metrics, scores[str(path)] = score(OrtPosePredictor(path), label)
        return metrics

    baseline_model = model
    baseline, base_scores = score(torch_predictor(model), "float")
    ctx = StageContext(
        meta=meta,
        seed=recipe.seed,
        stage_dir=stage,
        baseline=baseline_model,
        eval_data=eval_data,
        eval_batch_size=bs,
        calibration_data=cal_data,
        evaluate_torch=evaluate_torch,
        evaluate_onnx=evaluate_onnx,
        world_size=size,
    )
    ctx.claim_name(FP32_CANDIDATE)
    working = model
    stages: list[dict[str, Any]] = []
    candidates: list[tuple[Candidate, int]] = []
    for i, cfg in enumerate(recipe.stages):
        t0 = time.time()
        outcome = stage_function(cfg.kind)(cfg, working, ctx)
        working = outcome.model
        entry: dict[str, Any] = {
            "index": i,
            "kind": cfg.kind,
            "name": cfg.name or cfg.kind,
            "params": count_parameters(working),
            "param_bytes": _param_bytes_fp32(working),
            "precision": FP32.label,  # the working model between stages is float
            "seconds": None,
            "changed": outcome.changed,
            "metrics": evaluate_torch(working, f"after {cfg.kind}")
            if outcome.changed and recipe.eval.after_stages
            else None,
            "candidates": [c.name for c in outcome.candidates],
            "details": outcome.details,
        }
        entry["seconds"] = round(time.time() - t0, 2)
        stages.append(entry)
        candidates += [(c, i) for c in outcome.candidates]

    saved = None
    if recipe.save_model:
        from murso_edge.model.checkpoint import save_checkpoint

        saved = stage / MODEL_FILE
        training = {**meta.training, "compressed_by": {"recipe": recipe.name, "stages": [s["kind"] for s in stages]}}
        save_checkpoint(working, dataclasses.replace(meta, model=working.config, training=training), saved)

    fp32_path = stage / artifact_filename(FP32_CANDIDATE)
    fp32_meta = dataclasses.replace(meta, model=working.config)
    save_onnx_atomic(prune_unused(export_onnx(working, fp32_meta, fp32_opset(recipe))), fp32_path)
    fp32 = Candidate(FP32_CANDIDATE, FP32, fp32_path, {"engine": "torch.onnx (TorchScript) export, float32"})
    all_cands = [(fp32, len(recipe.stages) - 1), *candidates]
    final = recipe.final or (candidates[-1][0].name if candidates else FP32_CANDIDATE)

    lat = recipe.latency
    x1 = np.zeros((1, 3, pre.input_height, pre.input_width), np.float32)
    sessions = {c.name: make_session(c.path, lat.threads) for c, _ in all_cands}
    timings = time_interleaved(
        {k: (lambda s=s: s.run(None, {"image": x1})) for k, s in sessions.items()}, lat.runs, lat.warmup
    )
    cand_report: dict[str, Any] = {}
    for c, idx in all_cands:
        m = evaluate_onnx(c.path, f"{c.name} onnx")
        proto = onnx.load(str(c.path))
        entry = {
            "name": c.name,
            "precision": c.precision.label,  # "fp32", "int8": what users' scripts read
            "numerics": c.precision.record(),  # the typed precision (murso_edge.precision), for gate and export
            "stage": idx,
            "file": c.path.name,
            **file_record(c.path),
            "param_bytes": initializer_bytes(proto),
            # at the bits the weights really take (QCDQ: ceil(n * bits / 8)), as the gate counts them (issue 26)
            "param_bytes_packed": analyse(proto).param_bytes_packed,
            "metrics": m,
            "degradation": degradation(m, baseline, scores.get(str(c.path)), base_scores),
            "latency_ms": timings[c.name]["median_ms"],
            "scheme": c.scheme,
        }
        if c.torch_metrics is not None:
            entry["torch_metrics"] = c.torch_metrics
            entry["parity_esa_rel"] = (m["esa"] - c.torch_metrics["esa"]) / c.torch_metrics["esa"]
        cand_report[c.name] = entry
    v1_int8 = _v1_int8_candidate([c for c, _ in all_cands])
    report = _assemble(recipe, meta, model, eval_data, cal_data, baseline, stages, cand_report, final, timings, v1_int8)
    results = []
    base_key = "(baseline)"  # no candidate is named so (candidate names are file-name characters)
    predictors = {c.name: OrtPosePredictor(c.path) for c, _ in all_cands} if shift_data else {}
    predictors = {base_key: torch_predictor(model), **predictors}
    for s, data in shift_data or []:  # one pass per set: each image rendered once for every model
        res = score_many(predictors, data, pre, bs, progress=f"shift {s.name} ({len(predictors)} models)")
        results.append((s, res.pop(base_key), res))
    in_domain = {c.name: (cand_report[c.name]["metrics"]["esa"], scores.get(str(c.path))) for c, _ in all_cands}
    report["shift"], report["shift_summary"] = shift_section(results, in_domain, (baseline["esa"], base_scores))
    if saved is not None:
        report["saved_model"] = {"file": saved.name, **file_record(saved), "params": count_parameters(working)}
    return report


def fp32_opset(recipe: Recipe) -> int:
    """The ``fp32`` candidate's ONNX opset: the first a stage declares (``export_opset``), so the float twin of an
    int8 candidate is exported alike; else :data:`DEFAULT_OPSET`."""
    return next((o for o in (s.export_opset() for s in recipe.stages) if o is not None), DEFAULT_OPSET)


def _v1_int8_candidate(cands: list[Candidate]) -> str | None:
    """The candidate report v1's ``int8`` section describes: the integer-compute candidate named like v1's
    artifact (``int8``) if there is one, else the first integer-compute one; None without any."""
    integer = [c.name for c in cands if c.precision.integer_compute and c.precision.weights == 8]
    return V1_INT8_CANDIDATE if V1_INT8_CANDIDATE in integer else next(iter(integer), None)


def _assemble(
    recipe, meta, model, eval_data, cal_data, baseline, stages, cands, final, timings, v1_int8: str | None
) -> dict[str, Any]:
    pre, lat = meta.preprocessing, recipe.latency
    fin = cands[final]
    int8 = cands[v1_int8] if v1_int8 is not None else None
    fp32 = cands[FP32_CANDIDATE]
    report: dict[str, Any] = {
        "format": REPORT_FORMAT,
        "format_version": REPORT_VERSION,
        "recipe": recipe.model_dump(mode="json"),
        "model": {
            "path": recipe.model.path,
            "bins": meta.model.bins,
            "input_size": [pre.input_width, pre.input_height],
            "position_encoding": meta.model.position_encoding,
        },
        "data": {
            "eval": f"{recipe.eval.data}:{recipe.eval.split}"
            + (f" (seed {recipe.eval.seed})" if recipe.eval.seed is not None else ""),
            "eval_n": recipe.eval.n,
            "n_images": baseline["n_images"],
            "calibration": recipe.calibration,
            "calibration_images": len(cal_data) if cal_data is not None else 0,
        },
        "baseline": baseline,
        "stages": stages,
        "candidates": cands,
        "final": final,
        # the final candidate's figures at the top level, under the keys users' scripts read
        **{k: fin["metrics"][k] for k in ("esa", "e_q_deg", "e_q_deg_median", "e_t_rel", "e_t_m", "n_images")},
        "degradation": fin["degradation"],
        # report v1 sections, kept for existing scripts: float = baseline, float_onnx = fp32 candidate
        "float": baseline,
        "float_onnx": fp32["metrics"],
        "params": {
            "count": count_parameters(model),
            "bytes_fp32": fp32["param_bytes"],
            **({"bytes_int8": int8["param_bytes"]} if int8 else {}),
        },
        "files": {c["file"]: {"bytes": c["bytes"], "sha256": c["sha256"]} for c in cands.values()},
        "latency_ms": {
            **{f"{name}_ort": c["latency_ms"] for name, c in cands.items()},
            "threads": lat.threads,
            "batch": 1,
            "runs": lat.runs,
            "statistic": "median",
            "machine": platform.processor() or platform.machine(),
            "detail": timings,
        },
        "versions": versions(),
    }
    if int8 is not None:
        report["int8"] = int8["metrics"]
        report["latency_ms"]["ratio_int8_fp32"] = int8["latency_ms"] / fp32["latency_ms"]
    return report
