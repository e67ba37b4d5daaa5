"""The ``mixed_precision`` stage: per-layer weight bits in {2, 3, 4, 8} (and input activations in {4, 8}) chosen from
measured sensitivity under a packed-bytes budget and/or an ESA limit, then recovered with the QAT stage's engine
(torchao PT2E, narrow ``quant_min``/``quant_max``, distillation from the float baseline) and written as QCDQ ONNX.

1. Sensitivity (``murso_edge.sensitivity``) of the model this stage receives (after ``prune_bins`` / ``low_rank``
   when the recipe runs them first), on validation images, or read from ``sensitivity_file`` (the output of
   ``murso-edge sensitivity`` on the same model: its layers must be this model's).
2. Greedy choice (``mixed.select``): lower the layer with the least predicted ESA per byte saved, until the
   packed parameter bytes fit ``param_bytes``; without a budget, while the predicted change stays <= max_esa_rel.
3. QAT with the chosen bits (``qat.stage.train_qat`` with ``scheme.weight_bits`` / ``input_bits`` set), export
   (``qat.qcdq.export_qcdq``).
4. Accuracy control (``accuracy_control``, with ``max_esa_rel``): the fake-quantized model's ESA change (against
   ``validation.reference``: the model this stage receives, or the recipe's float model; both recorded) on
   ``validation.n`` validation images (never the test images; 500 by default, not the sensitivity's few: the
   paired standard error of 64 images is ~2.5 %, as large as a 3 % limit; by default the ones after the
   sensitivity's, which chose the plan) is measured; while it exceeds
   ``max_esa_rel``, the lowered layers with the highest measured sensitivity are raised one step and QAT runs
   again, at most ``rounds`` times. When the limit still does not hold, the stage says so in one line and the report's
   ``details.accuracy_control.met`` is false. A verdict closer to the limit than two standard errors is
   recorded as ``conclusive: false`` and said in one line, so a "met" that the images cannot carry is not read
   as one.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from murso_edge.errors import UserError
from murso_edge.export.artifacts import artifact_filename
from murso_edge.pipeline.base import Candidate, ModelShape, SettingError, StageContext, StageOutcome
from murso_edge.pipeline.registry import register_stage
from murso_edge.progress import say
from murso_edge.qat.qcdq_layers import layer_shapes
from murso_edge.qat.scheme import INPUT_BITS, WEIGHT_BITS
from murso_edge.qat.stage import QatSettings
from murso_edge.sensitivity import SensitivitySettings


class AccuracyControl(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    rounds: int = Field(2, ge=1)  # QAT runs after the first, each raising ``raise_per_round`` layers one step
    raise_per_round: int = Field(2, ge=1)


class ValidationCheck(BaseModel):
    """The images ``max_esa_rel`` is checked on after QAT: the validation split, sized to the limit's precision."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    seed: int | None = 1
    n: int = Field(500, ge=8)
    # the split's first image the check scores. None: right after the sensitivity's images when those come from
    # the same seed (the default: both val, seed 1), else 0. The plan was chosen on the sensitivity's
    # images, so a check that shares them scores the plan partly on its own training data: on run 4 of
    # docs/mixed-precision.md the first 500 validation images said +0.1 %, 2,000 said +5.1 %.
    first_image: int | None = Field(None, ge=0)
    # what max_esa_rel is measured against: ``input``, the model this stage receives (after any pruning: what
    # raising bits can win back), or ``float``, the recipe's float model (what the report's degradation and the
    # gate read). Both changes are recorded in every round either way.
    reference: Literal["input", "float"] = "input"


class MixedPrecisionSettings(QatSettings):
    """A ``qat`` stage whose per-layer bits are searched: ``param_bytes`` (a number, or a memory of the target
    profile named ``target.memory``, e.g. ``zu3eg.bram``) and/or ``max_esa_rel``."""

    default_candidate = "mixed"

    kind: Literal["mixed_precision"] = "mixed_precision"
    max_esa_rel: float | None = Field(None, gt=0)
    param_bytes: int | str | None = None
    weight_choices: list[int] = [8, 4, 3, 2]
    input_choices: list[int] = [8, 4]
    keep_8bit: list[str] = []  # layer patterns never lowered
    # a layer's input activation goes to 4 bits when its measured 4-bit sensitivity score is at most this
    input_4bit_max: float | None = Field(None, ge=0)
    sensitivity: SensitivitySettings = SensitivitySettings()
    sensitivity_file: str | None = None
    accuracy_control: AccuracyControl | None = None
    validation: ValidationCheck = ValidationCheck()

    @field_validator("weight_choices", "input_choices")
    @classmethod
    def _bits(cls, values: list[int], info) -> list[int]:
        allowed = WEIGHT_BITS if info.field_name == "weight_choices" else INPUT_BITS
        bad = [b for b in values if isinstance(b, bool) or b not in allowed]
        if bad or 8 not in values:
            raise ValueError(f"{bad or values}: bits must be in {sorted(allowed)}, 8 among them")
        return values

    @field_validator("param_bytes")
    @classmethod
    def _budget(cls, v: int | str | None) -> int | str | None:
        if isinstance(v, bool) or (isinstance(v, int) and v <= 0):
            raise ValueError(f"{v!r} is not a positive number of bytes")
        if isinstance(v, str) and v.count(".") != 1:
            raise ValueError(f"{v!r}: expected bytes or target.memory (zu3eg.bram)")
        return v

    @model_validator(mode="after")
    def _check_mixed(self) -> MixedPrecisionSettings:
        if 4 not in self.input_choices and self.input_4bit_max is not None:
            raise ValueError("input_4bit_max: input_choices does not allow 4 bits")
        if self.max_esa_rel is None and self.param_bytes is None:
            raise ValueError("set param_bytes (a budget) and/or max_esa_rel")
        if self.accuracy_control is not None and self.max_esa_rel is None:
            raise ValueError("accuracy_control: needs max_esa_rel (the limit it enforces)")
        if self.scheme.weight_bits or self.scheme.input_bits:
            raise ValueError("scheme.weight_bits / scheme.input_bits: chosen by this stage; leave them unset")
        return self

    def layer_patterns(self) -> tuple[str, list[str]]:
        return "keep_8bit", list(self.keep_8bit)

    def preflight(self, shape: ModelShape) -> ModelShape:
        self.budget_bytes()  # an unknown target or memory is refused before any stage runs
        return shape

    def budget_bytes(self) -> int | None:
        if self.param_bytes is None or isinstance(self.param_bytes, int):
            return self.param_bytes
        from murso_edge.budget.targets import load_target

        target, memory = self.param_bytes.split(".")
        try:
            return int(load_target(target).memory(memory))
        except UserError as exc:
            raise SettingError("param_bytes", str(exc)) from None


def _images(ctx: StageContext, split: str, n: int, seed: int | None, offset: int = 0):
    from murso_edge.data.sources import open_dataset
    from murso_edge.sensitivity import load_images

    return load_images(open_dataset("synthetic", split, ctx.meta, n, seed, offset=offset), ctx.pre, n)


def validation_offset(check: ValidationCheck, sensitivity: dict[str, Any]) -> int:
    """The first validation image the ``max_esa_rel`` check scores: ``first_image`` when set; otherwise the first
    one after the images the sensitivity (so the plan) was measured on, when they are rendered from the same seed."""
    from murso_edge.data.synthetic import SPLIT_SEEDS

    if check.first_image is not None:
        return check.first_image
    sens = sensitivity.get("settings") or {}

    def rendered_from(split: object, seed: object) -> object:  # a synthetic split's images depend on its seed only
        return SPLIT_SEEDS.get(str(split)) if seed is None else seed

    if rendered_from(sens.get("split", "val"), sens.get("seed")) == rendered_from("val", check.seed):
        return int(sensitivity.get("n_images", sens.get("n", 0)))
    return 0


def _sensitivity(cfg: MixedPrecisionSettings, model, ctx: StageContext) -> dict[str, Any]:
    """The sensitivity result, measured here on validation images or read from ``sensitivity_file``."""
    from murso_edge.sensitivity import measure

    if cfg.sensitivity_file is None:
        return measure(model, _images(ctx, cfg.sensitivity.split, cfg.sensitivity.n, cfg.sensitivity.seed),
                       cfg.sensitivity)  # fmt: skip
    path = Path(cfg.sensitivity_file)
    try:
        result = json.loads(path.read_text())
        rows = result["rows"]
        layers = {r["layer"] for r in rows}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{path}: field 'sensitivity_file': not a sensitivity result ({exc})") from None
    missing = sorted(set(layer_shapes(model, [])) - layers)
    if missing:
        raise UserError(f"{path}: field 'sensitivity_file': no rows for layer {missing[0]!r} of this model")
    return result


def per_image_scores(m, images, batch_size: int) -> np.ndarray:
    """Per-image ESA scores of ``m`` (a model with ``predict``) on the validation images."""
    from murso_edge.metrics.esa import esa_score

    qs, ts = [], []
    with torch.no_grad():
        for i in range(0, len(images.x), batch_size):
            q, t = m.predict(torch.from_numpy(images.x[i : i + batch_size]))
            qs.append(q.numpy())
            ts.append(t.numpy())
    return esa_score(images.q, images.t, np.concatenate(qs), np.concatenate(ts))["per_image"]["score"]


class _ValidationCheck:
    """The fake-quantized model's paired ESA change on the validation images against the stage's input model and
    against the recipe's float model; the two references are scored once, the candidate every round."""

    def __init__(self, cfg: MixedPrecisionSettings, model, ctx: StageContext, first_image: int = 0) -> None:
        from murso_edge.qat.prepare import deployable_float

        self.first_image = first_image
        self.images = _images(ctx, "val", cfg.validation.n, cfg.validation.seed, first_image)
        self.batch_size = cfg.sensitivity.batch_size
        self.reference = cfg.validation.reference
        self.base = {"input": per_image_scores(deployable_float(model), self.images, self.batch_size)}
        if ctx.baseline is not None:
            self.base["float"] = per_image_scores(deployable_float(ctx.baseline), self.images, self.batch_size)
        elif self.reference == "float":
            raise UserError("field 'validation.reference': float needs the recipe's float model, which is absent")

    def changes(self, fq) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
        """(the change max_esa_rel is checked on, {reference: change} for every reference)."""
        from murso_edge.sensitivity import paired

        new = per_image_scores(fq, self.images, self.batch_size)
        every = {ref: paired(base, new) for ref, base in self.base.items()}
        return every[self.reference], every


def verdict(change: dict[str, float] | None, limit: float | None) -> tuple[bool, bool]:
    """(met, conclusive) of a paired validation change against ``max_esa_rel``: met when the estimate is at most
    the limit; conclusive when it lies two standard errors or more from it (no check at all: both true)."""
    if change is None or limit is None:
        return True, True
    met = change["esa_rel"] <= limit
    return met, bool(abs(change["esa_rel"] - limit) >= 2 * change["esa_rel_se"])


def run_mixed(cfg: MixedPrecisionSettings, model, ctx: StageContext) -> StageOutcome:
    from murso_edge.mixed.select import greedy, minimum_bytes, sensitivity_table
    from murso_edge.qat.qcdq import export_qcdq
    from murso_edge.qat.stage import train_qat

    name = ctx.claim_name(cfg.candidate_names()[0])
    shapes = layer_shapes(model, cfg.scheme.keep_float)
    budget = cfg.budget_bytes()
    floor = minimum_bytes(shapes, cfg.weight_choices, cfg.keep_8bit)
    if budget is not None and floor > budget:
        raise UserError(
            f"mixed_precision: field 'param_bytes': {budget:,} B is below what this model needs with every layer at "
            f"{min(cfg.weight_choices)} bits and keep_8bit/keep_float layers at 8/32 ({floor:,} B)"
        )
    result = _sensitivity(cfg, model, ctx)
    table = sensitivity_table(result)
    plan = greedy(shapes, table, cfg.weight_choices, budget, cfg.max_esa_rel, cfg.keep_8bit, cfg.input_4bit_max)
    say(f"mixed_precision: {len(plan.weight_bits)} layers below 8 bits, ~{plan.param_bytes:,} B packed, "
        f"predicted (before QAT) {100 * plan.predicted_esa_rel:+.1f} % ESA")  # fmt: skip
    rounds: list[dict[str, Any]] = []
    check: _ValidationCheck | None = None  # the max_esa_rel check's images and references, made once
    control = cfg.accuracy_control
    weight_bits = dict(plan.weight_bits)
    while True:
        inputs = {k: v for k, v in plan.input_bits.items() if v != 8}
        scheme = cfg.scheme.model_copy(update={"weight_bits": weight_bits, "input_bits": inputs})
        fields = {k: getattr(cfg, k) for k in cfg.model_fields_set if k in QatSettings.model_fields}
        fields.pop("kind", None)
        qcfg = QatSettings(**{**fields, "scheme": scheme})
        fq, details = train_qat(qcfg, model, ctx)
        if not ctx.writes:
            return StageOutcome(model=model, details=details, changed=False)
        change, every = None, None
        if cfg.max_esa_rel is not None:
            check = check or _ValidationCheck(cfg, model, ctx, validation_offset(cfg.validation, result))
            change, every = check.changes(fq)
        rounds.append({"weight_bits": dict(weight_bits), "val": change, "val_vs": every, "images": details["images"]})
        met, conclusive = verdict(change, cfg.max_esa_rel)
        if met or control is None or len(rounds) > control.rounds:
            break
        lowered = sorted(weight_bits, key=lambda k: -table.get((k, "weights", weight_bits[k]), 0.0))
        for k in lowered[: control.raise_per_round]:
            levels = sorted(set(cfg.weight_choices))
            up = levels[levels.index(weight_bits[k]) + 1]
            weight_bits.pop(k) if up == 8 else weight_bits.update({k: up})
        say(f"mixed_precision: val ESA change {100 * change['esa_rel']:+.2f} % > {100 * cfg.max_esa_rel:.2f} %: "
            f"raising {', '.join(lowered[: control.raise_per_round])}")  # fmt: skip
    if cfg.max_esa_rel is not None and not met:
        say(
            f"mixed_precision: max_esa_rel {cfg.max_esa_rel} NOT met (validation change against the "
            f"{cfg.validation.reference} model "
            f"{100 * change['esa_rel']:+.2f} % +- {100 * change['esa_rel_se']:.2f} after {len(rounds)} QAT runs)"
        )
    if not conclusive:
        say(
            f"mixed_precision: the validation change {100 * change['esa_rel']:+.2f} % +- "
            f"{100 * change['esa_rel_se']:.2f} is within two standard errors of max_esa_rel "
            f"{100 * cfg.max_esa_rel:.2f} % on {change['n']} images: the verdict is not conclusive (raise validation.n)"
        )
    torch_metrics = ctx.evaluate_torch(fq, f"{name} (torch fake-quant)")
    path = ctx.stage_dir / artifact_filename(name)

    say(f"mixed_precision: exporting {path.name} (QCDQ: narrowed int8 ranges)")
    export_qcdq(fq.graph, scheme, list(shapes), replace(ctx.meta, model=model.config), path)
    precision = scheme.precision()
    details["mixed"] = {
        "plan": plan.record(),
        "sensitivity": {"n_images": result["n_images"], "file": cfg.sensitivity_file,
                        "reliability": result.get("reliability")},
        "accuracy_control": {"max_esa_rel": cfg.max_esa_rel, "met": met, "conclusive": conclusive,
                             "validation": {**cfg.validation.model_dump(),
                                            "first_image": None if check is None else check.first_image},
                             "rounds": rounds},
    }  # fmt: skip
    scheme_rec = {"engine": "torchao PT2E QAT, QCDQ export (Clip-narrowed int8 containers)", **scheme.describe()}
    cand = Candidate(name, precision, path, scheme=scheme_rec, torch_metrics=torch_metrics)
    return StageOutcome(model=model, candidates=[cand], details=details, changed=False)


register_stage(MixedPrecisionSettings, run_mixed)
