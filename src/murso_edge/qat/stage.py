"""The ``qat`` stage of recipe v2: float model in -> one int8 QDQ candidate trained with fake quantization.

prepare (fold BatchNorm, ``torch.export``, :class:`MursoQuantizer`) -> calibrate (observer ranges from the recipe's
calibration images, fake quantization off) -> fine-tune through the training engine on on-the-fly synthetic
images, with distillation from the float baseline by default, observers frozen on the recipe's schedule ->
``convert_pt2e`` -> ONNX QDQ (``model_<name>.onnx``). The working model is left unchanged (an artifact stage).

The candidate's ``torch_metrics`` are the fake-quantized torch model's scores on the evaluation images, so the
report can show torch-vs-onnxruntime parity for the same artifact.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, model_validator

from murso_edge.distributed import ranks_weight_sha256
from murso_edge.export.artifacts import artifact_filename
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.pipeline.base import Candidate, StageContext, StageOutcome, StageSettings
from murso_edge.pipeline.registry import register_stage
from murso_edge.progress import say
from murso_edge.qat.exponent_search import ExponentSearch
from murso_edge.qat.scheme import QatScheme
from murso_edge.train.finetune import FinetuneOptim, FitSettings, after_the_end, check_end_state, finetune_model
from murso_edge.train.keep_best import BestKeeper, KeepBest
from murso_edge.train.losses import DistillSettings, distill_loss


class QatSettings(FitSettings, StageSettings):
    """A QAT run: the scheme, its calibration, and the fine-tuning (``images``, ``optim``, ``data``, ``distill``
    from :class:`FitSettings`; distillation from the float baseline is on by default)."""

    default_candidate = "qat"
    changes_model = False  # an artifact stage that trains: torchrun's followers run it for their shards
    trains = True

    kind: Literal["qat"] = "qat"
    scheme: QatScheme = QatScheme()
    # Defaults measured on the reference model (docs/qat.md): the converged model ended its training at lr 2e-5, and
    # fine-tuning at 1e-4 cost +2.8 % ESA in float alone; at 1e-5 fine-tuning helps. Quantization noise hurts the
    # position (e_t) more than the orientation, and the label loss is mostly orientation cross-entropy, so the
    # distillation weights the position head's L1 by 10.
    optim: FinetuneOptim = FinetuneOptim(lr=1e-5)
    distill: DistillSettings | None = DistillSettings(pos_weight=10.0)
    calibration_images: int | None = Field(None, ge=1)  # None: the recipe's whole calibration set
    calibration_batch_size: int = Field(16, ge=1)
    observer_ema: float = Field(0.01, gt=0, le=1)  # moving-average constant of activation ranges while training
    # None: observers follow the training until its end; N: frozen from N images on (then weights adapt to them)
    freeze_observers_after_images: int | None = Field(None, ge=0)
    # best state on validation images (train/keep_best.py); None (default): the state at the end. Off by default:
    # with 300 validation images the choice disagreed with the 500 test images by up to 3 % ESA (docs/qat.md)
    keep_best: KeepBest | None = None
    # peak learning rate of learned scales (scheme.learn_scales; log2 units, AdamW, same schedule as the weights):
    # a scale needs steps of ~1e-2 in log2 to move at all over a few hundred steps, weights ~1e-5
    scale_lr: float = Field(1e-2, gt=0, le=1)
    # pow2 + learned scales: choose each activation exponent on the distillation loss before fine-tuning
    # (qat/exponent_search.py); None: the calibrated (mse) exponents
    exponent_search: ExponentSearch | None = None

    @model_validator(mode="after")
    def _check(self) -> QatSettings:
        if self.freeze_bn_after_images is not None:
            raise ValueError(
                "freeze_bn_after_images: qat folds BatchNorm into the convolutions before training (docs/qat.md), "
                "so there are no BatchNorm statistics to freeze"
            )
        check_end_state(self)
        if self.distill is not None and self.distill.feature_weight:
            raise ValueError(
                "distill.feature_weight: qat trains an exported graph, which has no backbone module to read "
                "features from; distil the outputs (ori_weight, pos_weight) instead"
            )
        f = self.freeze_observers_after_images
        if f is not None and f > self.images:
            raise ValueError(after_the_end("freeze_observers_after_images", f, self.images))
        if self.exponent_search is not None and (not self.scheme.pow2 or self.scheme.learn_scales == "off"):
            raise ValueError(
                "exponent_search: needs scheme.pow2: true and scheme.learn_scales (it moves the exponents of the "
                "learned power-of-two activation scales)"
            )
        if "scale_lr" in self.model_fields_set and self.scheme.learn_scales == "off":
            raise ValueError("scale_lr is set but scheme.learn_scales is off: set scheme.learn_scales: activations")
        a, f = self.average, self.freeze_observers_after_images
        if a is not None and (f is None or a.start_images < f):
            where = "needs freeze_observers_after_images" if f is None else (
                f"start_images {a.start_images} is before the observers freeze at {f}"
            )  # fmt: skip
            raise ValueError(
                f"average: {where}; weights averaged across changing quantization grids would be quantized on a "
                "grid none of them was trained on"
            )
        return self

    def uses_calibration(self) -> bool:
        return True  # the observers' ranges are calibrated before training

    def layer_patterns(self) -> tuple[str, list[str]]:
        return "scheme.keep_float", list(self.scheme.keep_float)


def _calibration(ctx: StageContext, cfg: QatSettings):
    """The recipe's calibration batches, the first ``calibration_images`` of them when set."""
    left = cfg.calibration_images
    for batch in ctx.calibration_arrays(cfg.calibration_batch_size, "qat"):
        if left is not None:
            if left <= 0:
                return
            batch = batch[:left]
            left -= len(batch)
        yield batch


def search_loss(settings: DistillSettings, student: MobileURSONet, teacher: MobileURSONet, batches: list[np.ndarray]):
    """The exponent search's score of one batch: the distillation term training optimises (the same function
    and settings, margin term included), against the teacher's outputs on ``batches`` computed once here."""
    with torch.no_grad():
        targets = [teacher(torch.from_numpy(np.ascontiguousarray(b, dtype=np.float32))) for b in batches]

    def loss(out, i: int) -> float:
        return float(distill_loss(settings, out, targets[i], student.config, teacher.config))

    return loss


def _search(
    cfg: QatSettings, prepared, model: MobileURSONet, ctx: StageContext, calibration: list[np.ndarray]
) -> dict[str, Any]:
    """The exponent search on the first ``exponent_search.images`` calibration images, scored by the stage's
    distillation loss (its defaults when distillation is off) against the float baseline."""
    from murso_edge.qat.exponent_search import search_exponents

    images = np.concatenate(calibration)
    if cfg.exponent_search.images is not None:
        images = images[: cfg.exponent_search.images]
    batches = [images[i : i + 64] for i in range(0, len(images), 64)]
    loss = search_loss(cfg.distill or DistillSettings(pos_weight=10.0), model, ctx.baseline, batches)
    t0 = time.time()
    record = search_exponents(prepared, batches, loss, cfg.exponent_search)
    record["wall_s"] = round(time.time() - t0, 1)
    return record


def train_qat(cfg: QatSettings, model: MobileURSONet, ctx: StageContext) -> tuple[Any, dict[str, Any]]:
    """Prepare, calibrate and fine-tune; returns the fake-quantized model (observers frozen) and run details."""
    # torchao is imported here, not at module level: parsing a recipe must not pay for (or print warnings of) it
    from murso_edge.qat.learned import SCALE_PARAM, learned_record
    from murso_edge.qat.prepare import (
        FakeQuantPose,
        FreezeObservers,
        calibrate,
        copy_graph,
        freeze_observers,
        no_mode_switch,
        observers_paused,
        prepare_qat_model,
    )

    torch.manual_seed(ctx.seed)
    np.random.seed(ctx.seed)
    t0 = time.time()
    say("qat: preparing the model (BatchNorm fold, torch.export, quantizer annotation)")
    prepared, quantizer = prepare_qat_model(model, cfg.scheme, (ctx.pre.input_height, ctx.pre.input_width))
    cal = list(_calibration(ctx, cfg))  # read once: the exponent search scores on the same images
    n_cal = calibrate(prepared, cal, cfg.observer_ema)
    t_cal = time.time() - t0
    search = _search(cfg, prepared, model, ctx, cal) if cfg.exponent_search is not None else None  # own wall_s
    callbacks = []
    if cfg.freeze_observers_after_images is not None:
        callbacks.append(FreezeObservers(cfg.freeze_observers_after_images))
    state = None
    keeper = None
    if cfg.keep_best and ctx.writes and cfg.images:
        keeper = BestKeeper(cfg.keep_best, ctx, lambda m: FakeQuantPose(m, model.config), copy_graph, observers_paused)
    hooks = keeper.hooks(prepared) if keeper is not None else None
    ratios = {SCALE_PARAM: cfg.scale_lr / cfg.optim.lr} if cfg.scheme.learn_scales != "off" else None
    if cfg.images > 0:
        state = finetune_model(
            cfg, prepared, ctx, model.config, callbacks=callbacks, train_mode=no_mode_switch, progress="qat",
            hooks=hooks, lr_ratios=ratios,
        )  # fmt: skip
    distributed = ranks_weight_sha256(prepared)  # every rank's trained weights, before rank 0 picks a state
    if keeper is not None:
        prepared = keeper.best
    freeze_observers(prepared)
    details = {
        "distributed": distributed,
        "keep_best": keeper.record() if keeper is not None else None,
        "average": state.average if state else None,
        "scheme": cfg.scheme.describe(),
        "batchnorm": "folded before export",
        "quantized_layers": len(quantizer.quantized),
        "float_layers": quantizer.float_layers,
        "calibration_images": n_cal,
        "images": state.images_seen if state else 0,
        "batch_size": cfg.batch_size,
        "distill": cfg.distill is not None,
        "learned_scales": learned_record(prepared),
        "exponent_search": search,
        "observers_frozen_at": next((c.frozen_at for c in callbacks if c.frozen_at is not None), None),
        "threads": torch.get_num_threads(),
        "calibration_s": round(t_cal, 1),
        "train_s": round(state.wall_s, 1) if state else 0.0,
    }
    return FakeQuantPose(prepared, model.config), details


def run_qat(cfg: QatSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    from murso_edge.qat.check import describe_qdq
    from murso_edge.qat.export import export_qdq
    from murso_edge.qat.prepare import convert
    from murso_edge.qat.qcdq import export_qcdq
    from murso_edge.qat.qcdq_layers import layer_shapes

    name = ctx.claim_name(cfg.candidate_names()[0])
    fq, details = train_qat(cfg, model, ctx)
    if not ctx.writes:  # a torchrun follower: it trained its shard; rank 0 scores and writes the artifact
        return StageOutcome(model=model, details=details, changed=False)
    torch_metrics = ctx.evaluate_torch(fq, f"{name} (torch fake-quant)")
    meta = dataclasses.replace(ctx.meta, model=model.config)
    path = ctx.stage_dir / artifact_filename(name)
    if cfg.scheme.narrowed:  # bits below 8: only the Clips of the QCDQ form make ONNX compute them (qat/qcdq.py)
        say(f"qat: converting and exporting {path.name} (QCDQ: narrowed int8 ranges)")
        export_qcdq(fq.graph, cfg.scheme, list(layer_shapes(model, cfg.scheme.keep_float)), meta, path)
    else:
        say(f"qat: converting and exporting {path.name} (convert_pt2e, dynamo ONNX exporter)")
        export_qdq(convert(fq.graph), meta, path)
    check = describe_qdq(path)
    details["artifact"] = {
        k: check[k] for k in ("n_quantize", "n_dequantize", "all_pow2", "weight_scales_scalar", "float_layers")
    }
    if cfg.scheme.every_layer and check["float_layers"]:
        raise RuntimeError(f"{path.name}: layers left in float in an every-layer scheme: {check['float_layers']}")
    if cfg.scheme.pow2 and not check["all_pow2"]:
        raise RuntimeError(f"{path.name}: scales that are not powers of two: {check['not_pow2'][:5]}")
    engine = "QCDQ export (Clip-narrowed int8 containers)" if cfg.scheme.narrowed else "dynamo ONNX export"
    scheme = {"engine": f"torchao PT2E QAT (prepare_qat_pt2e / convert_pt2e), {engine}"}
    scheme.update(cfg.scheme.describe())
    precision = cfg.scheme.precision()
    cand = Candidate(name, precision, path, scheme=scheme, torch_metrics=torch_metrics)
    return StageOutcome(model=model, candidates=[cand], details=details, changed=False)


register_stage(QatSettings, run_qat)
