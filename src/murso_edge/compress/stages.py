"""The post-training stages of recipe v2: ``fold_bn``, ``equalize``, ``bias_correction`` (model -> model) and
``ptq`` (model -> an int8 ONNX QDQ candidate, measured by the runner in onnxruntime).

Each is configured by one typed object, which is exactly what the recipe's ``stages:`` entry parses into, and
declares on it what the pipeline needs to know (``pipeline/base.py``); each registers itself at the bottom.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import onnx
import torch
from pydantic import Field, model_validator

from murso_edge.compress.bias_correction import correct_bias
from murso_edge.compress.calibration import PoseCalibrationReader
from murso_edge.compress.equalize import equalize, per_tensor_step_ratio, range_spread
from murso_edge.compress.fold import DEAD_VARIANCE, fold_batchnorm, zero_dead_channels
from murso_edge.compress.ptq import quantize_int8
from murso_edge.compress.ptq_settings import ActivationSettings, CalibrationSettings, WeightSettings
from murso_edge.export.artifacts import artifact_filename
from murso_edge.export.onnx_graph import export_onnx, get_meta, prune_unused, save_onnx_atomic, set_meta
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.pipeline.base import Candidate, StageContext, StageOutcome, StageSettings
from murso_edge.pipeline.registry import register_stage
from murso_edge.precision import int8
from murso_edge.progress import Progress


class FoldBnSettings(StageSettings):
    """Fold every Conv -> BatchNorm pair (exact in eval mode): the first step of every int8 path.

    ``zero_dead_channels``: first zero the weights of channels whose BatchNorm variance is ~0 (constant in
    training; compress/fold.py), which otherwise set per-tensor weight scales 10-70x too coarse."""

    checkpointable = False  # a folded model has no BatchNorm: it does not load as a Mobile-URSONet

    kind: Literal["fold_bn"] = "fold_bn"
    zero_dead_channels: bool = False
    dead_variance: float = Field(DEAD_VARIANCE, gt=0, le=1)  # dead: running variance < dead_variance * eps


class EqualizeSettings(StageSettings):
    """Cross-layer equalisation (Nagel et al. 2019) over depthwise-separable chains (compress/equalize.py).

    ``relu6: keep`` bounds the scales so that ReLU6 clips every calibration image's values as before (needs the
    recipe's calibration images); ``to_relu`` is the DFQ paper's ReLU6 -> ReLU swap (v1 ``quantize.equalize``)."""

    checkpointable = False  # equalisation works on the folded model

    kind: Literal["equalize"] = "equalize"
    iterations: int = Field(20, ge=1)
    relu6: Literal["keep", "to_relu"] = "keep"
    batch_size: int = Field(16, ge=1)

    def uses_calibration(self) -> bool:
        return self.relu6 == "keep"


class BiasCorrectionSettings(StageSettings):
    """Empirical bias correction against the int8 weight rounding that the following ``ptq`` applies."""

    kind: Literal["bias_correction"] = "bias_correction"
    per_channel: bool = True  # must match the ptq stage's weights.per_channel
    batch_size: int = Field(16, ge=1)

    def uses_calibration(self) -> bool:
        return True


class PtqSettings(StageSettings):
    """onnxruntime static quantization of the working model to a QDQ int8 candidate (``model_<name>.onnx``)."""

    default_candidate = "int8"
    changes_model = False  # an artifact stage: followers under torchrun skip it

    kind: Literal["ptq"] = "ptq"
    weights: WeightSettings = WeightSettings()
    activations: ActivationSettings = ActivationSettings()
    calibration: CalibrationSettings = CalibrationSettings()
    power_of_two: bool = False  # round every Q/DQ scale to a power of two afterwards (DPU-style fixed point)
    # up: 2^ceil (never clips), nearest: in log2, mse: the exponent with the least error on the calibration images
    pow2_rounding: Literal["up", "nearest", "mse"] = "up"
    float_head_outputs: bool = True  # int8 head Gemms with float outputs (no 8-bit step on the pose)
    keep_float: list[str] = []  # module paths or glob patterns (e.g. "ori.*", "features.0.0")
    opset: int = Field(17, ge=13, le=21)

    @model_validator(mode="after")
    def _rounding_needs_pow2(self) -> PtqSettings:
        if self.pow2_rounding != "up" and not self.power_of_two:
            raise ValueError("pow2_rounding is set but power_of_two is not: set power_of_two: true")
        return self

    def uses_calibration(self) -> bool:
        return True

    def layer_patterns(self) -> tuple[str, list[str]]:
        return "keep_float", list(self.keep_float)

    def export_opset(self) -> int | None:
        return self.opset


def run_fold_bn(cfg: FoldBnSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    details: dict = {}
    if cfg.zero_dead_channels:
        from murso_edge.errors import UserError

        try:
            model, dead = zero_dead_channels(model, cfg.dead_variance)
        except ValueError as exc:
            raise UserError(f"field 'zero_dead_channels': {exc}") from None
        details["dead_channels"] = {"count": sum(len(v) for v in dead.values()), "layers": dead}
    folded = fold_batchnorm(model)
    details["depthwise_range_spread"] = range_spread(folded)
    return StageOutcome(model=folded, details=details)


def run_equalize(cfg: EqualizeSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    batches = None
    if cfg.relu6 == "keep":
        batches = (torch.from_numpy(x) for x in ctx.calibration_arrays(cfg.batch_size, "equalize"))
    out = equalize(model, cfg.iterations, relu6=cfg.relu6, batches=batches)
    details = {
        "depthwise_range_spread": range_spread(out),
        "iterations": cfg.iterations,
        "relu6": cfg.relu6,
        "median_weight_step_ratio": per_tensor_step_ratio(model, out),
    }
    return StageOutcome(model=out, details=details)


def run_bias_correction(cfg: BiasCorrectionSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    batches = (torch.from_numpy(x) for x in ctx.calibration_arrays(cfg.batch_size, "bias_correction"))
    out = correct_bias(model, batches, per_channel=cfg.per_channel)
    return StageOutcome(model=out, details={"per_channel": cfg.per_channel})


def run_ptq(cfg: PtqSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    name = ctx.claim_name(cfg.candidate_names()[0])
    cal_data = ctx.require_calibration(cfg.kind)
    meta = dataclasses.replace(ctx.meta, model=model.config)
    out_path = ctx.stage_dir / artifact_filename(name)
    src_path = ctx.stage_dir / f".{name}.prepared_fp32.onnx"
    save_onnx_atomic(prune_unused(export_onnx(model, meta, cfg.opset)), src_path)
    bar = Progress(f"calibrate {name}", len(cal_data))
    try:
        keep = quantize_int8(
            src_path, out_path, PoseCalibrationReader(cal_data, ctx.pre, cfg.calibration.batch_size, bar), cfg
        )
    finally:
        bar.close()
        src_path.unlink(missing_ok=True)
    proto = prune_unused(onnx.load(str(out_path)))
    if get_meta(proto) is None:
        set_meta(proto, meta)
    details: dict = {"keep_float_nodes": keep}
    if cfg.power_of_two:
        from murso_edge.compress.pow2 import round_qdq_scales_pow2

        batches = ctx.calibration_arrays(cfg.calibration.batch_size, cfg.kind) if cfg.pow2_rounding == "mse" else None
        proto, details["power_of_two"] = round_qdq_scales_pow2(proto, cfg.pow2_rounding, batches)
    save_onnx_atomic(proto, out_path)
    scheme = {
        "engine": "onnxruntime.quantization (static, QDQ)",
        "weights": "per-channel" if cfg.weights.per_channel else "per-tensor",
        "activations": f"{cfg.activations.dtype} {'symmetric' if cfg.activations.symmetric else 'asymmetric'}",
        "calibration": cfg.calibration.method,
        "power_of_two": cfg.power_of_two,
        "pow2_rounding": cfg.pow2_rounding if cfg.power_of_two else None,
        "keep_float": cfg.keep_float,
    }
    cand = Candidate(name, int8(cfg.power_of_two, cfg.keep_float), out_path, scheme)
    return StageOutcome(model=model, candidates=[cand], details=details, changed=False)


register_stage(FoldBnSettings, run_fold_bn)
register_stage(EqualizeSettings, run_equalize)
register_stage(BiasCorrectionSettings, run_bias_correction)
register_stage(PtqSettings, run_ptq)
