"""The pruning stages of recipe v2: ``prune_bins``, ``prune_features``, ``low_rank`` (model in -> smaller model out).

Each returns a new dense MobileURSONet whose ``config`` describes its pruned shape (no masks), so checkpoints,
ONNX export and every decoder work on it unchanged; the input model is never modified (it may be the baseline).
Each settings class checks its amounts against the head it will receive in its ``preflight`` hook, before any
stage of the recipe runs, and tracks the head's shape for the next stage; each stage registers itself at the
bottom (``pipeline/registry.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import asdict
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, model_validator

from murso_edge.errors import UserError
from murso_edge.model.ursonet import MobileURSONet, count_parameters
from murso_edge.pipeline.base import ModelShape, SettingError, StageContext, StageOutcome, StageSettings
from murso_edge.pipeline.registry import register_stage
from murso_edge.prune.bins import bin_mass, keep_outputs, redundant_outputs, select_outputs
from murso_edge.prune.channels import (
    ChannelCompensation,
    ChannelImportance,
    channel_importance,
    expanding_blocks,
    hidden_stats,
    prune_hidden,
)
from murso_edge.prune.features import Compensation, prune_features
from murso_edge.prune.head import FeatureStats, ori_logits, pooled_features
from murso_edge.prune.importance import DATA_FREE, FeatureImportance, feature_importance
from murso_edge.prune.low_rank import choose_rank, factor_head, head_parameters, singular_values


def _exactly_one(obj: StageSettings, names: tuple[str, ...]) -> None:
    given = [n for n in names if getattr(obj, n) is not None]
    if len(given) != 1:
        raise ValueError(f"give exactly one of {', '.join(names)} (got {', '.join(given) or 'none'})")


class PruneBinsSettings(StageSettings):
    """Delete orientation bins: the redundant ones (``redundant``), then those below ``min_mass`` mean probability
    on the calibration images, or all but the ``keep_top`` most probable."""

    kind: Literal["prune_bins"] = "prune_bins"
    redundant: bool = True
    min_mass: float | None = Field(None, gt=0, lt=1)
    keep_top: int | None = Field(None, ge=1)
    batch_size: int = Field(32, ge=1)

    @model_validator(mode="after")
    def _one_rule(self) -> PruneBinsSettings:
        if self.min_mass is not None and self.keep_top is not None:
            raise ValueError("give min_mass or keep_top, not both")
        if not self.redundant and self.min_mass is None and self.keep_top is None:
            raise ValueError("nothing to prune: set redundant, min_mass or keep_top")
        return self

    def uses_calibration(self) -> bool:
        return self.min_mass is not None or self.keep_top is not None

    def preflight(self, shape: ModelShape) -> ModelShape:
        if shape.bins is None:
            raise SettingError(
                "", "the model's orientation head is a quaternion regression (no bins): there are no bins to prune"
            )
        # how many bins survive depends on the calibration images: the count is an upper bound from here on
        return shape.but(outputs=min(shape.outputs, self.keep_top)) if self.keep_top is not None else shape


class PruneFeaturesSettings(StageSettings):
    """Keep ``keep`` head inputs (or the fraction ``ratio`` of them) by ``importance``, deleting the rest from the
    backbone's last conv and BatchNorm and from both heads; ``compensate`` folds what the deleted features carried
    on the calibration images into the heads (``mean``: their means, into the biases; ``regression``: their
    least-squares prediction from the kept features)."""

    kind: Literal["prune_features"] = "prune_features"
    keep: int | None = Field(None, ge=1)
    ratio: float | None = Field(None, gt=0, le=1)  # fraction of the head inputs KEPT
    importance: FeatureImportance = "l2"
    compensate: Compensation = "regression"
    pos_weight: float = Field(1.0, ge=0)
    batch_size: int = Field(32, ge=1)

    @model_validator(mode="after")
    def _one_amount(self) -> PruneFeaturesSettings:
        _exactly_one(self, ("keep", "ratio"))
        return self

    @property
    def needs_calibration(self) -> bool:
        return self.compensate != "none" or self.importance not in DATA_FREE

    def uses_calibration(self) -> bool:
        return self.needs_calibration

    def kept(self, features: int) -> int:
        """How many of ``features`` head inputs the stage keeps."""
        return self.keep if self.keep is not None else max(1, round(self.ratio * features))

    def preflight(self, shape: ModelShape) -> ModelShape:
        f, n = shape.features, self.kept(shape.features)
        if not 1 <= n <= f - 1 and self.keep is not None:
            raise SettingError(
                "keep", f"{n} is outside 1..{f - 1}: this stage receives {f} head inputs and must delete some, not all"
            )
        if not 1 <= n <= f - 1:
            raise SettingError(
                "ratio", f"{self.ratio} keeps {n} of the {f} head inputs this stage receives; it must keep 1..{f - 1}"
            )
        return shape.but(features=n)


class LowRankSettings(StageSettings):
    """Factor the orientation head to rank r by truncated SVD; r from ``rank``, ``ratio`` (of min(F, K)),
    ``energy`` (fraction of the squared singular values) or ``param_budget`` (head parameters). ``whiten`` takes the
    SVD of the head weighted by the calibration features' covariance (minimises the logit error on them)."""

    kind: Literal["low_rank"] = "low_rank"
    rank: int | None = Field(None, ge=1)
    ratio: float | None = Field(None, gt=0, le=1)
    energy: float | None = Field(None, gt=0, le=1)
    param_budget: int | None = Field(None, ge=1)
    whiten: bool = True
    batch_size: int = Field(32, ge=1)

    renames_layers = True  # ori.1 becomes ori.1 (F -> r) + ori.2 (r -> K)

    @model_validator(mode="after")
    def _one_amount(self) -> LowRankSettings:
        _exactly_one(self, ("rank", "ratio", "energy", "param_budget"))
        return self

    def uses_calibration(self) -> bool:
        return self.whiten

    def preflight(self, shape: ModelShape) -> ModelShape:
        f, k, r0 = shape.features, shape.outputs, shape.rank
        most = max_rank(f, k, r0)
        if r0 is None or r0 >= min(f, k):
            head = f"min(F, K) = {min(f, k)} of the orientation head this stage receives (F {f}, K {k})"
        else:
            head = f"rank {r0} of the orientation head this stage receives, already factored (F {f}, K {k})"
        if self.rank is not None and self.rank > most:
            raise SettingError("rank", f"{self.rank} is above the {head}: a higher rank would grow the head")
        if self.ratio is not None and r0 is not None and math.ceil(self.ratio * min(f, k)) > r0:
            raise SettingError(
                "ratio",
                f"{self.ratio} of min(F, K) = {min(f, k)} is rank {math.ceil(self.ratio * min(f, k))}, above the "
                f"{head}: it would grow the head",
            )
        if self.rank is not None:
            r = self.rank
        elif self.ratio is not None:
            r = math.ceil(self.ratio * min(f, k))
        elif self.param_budget is not None:
            r = max(1, min(most, (self.param_budget - k) // (f + k)))
        else:
            r = most  # energy: chosen on the calibration images, at most this
        return shape.but(rank=r)


# blocks 2..17 of MobileNet-v2 have an expansion conv; features.1 does not (t = 1)
_EXPANDING = tuple(range(2, 18))


class PruneChannelsSettings(StageSettings):
    """Keep the fraction ``keep`` of the expansion (hidden) channels of the inverted residual ``blocks``
    (``features.<i>``, 2..17), rounded up to a multiple of ``multiple_of``, ranked by ``importance``;
    ``compensate: mean`` folds the deleted channels' mean contribution into the block's last BatchNorm,
    ``regression`` also their least-squares prediction from the kept channels into the project conv. The
    block's input and output widths stay, so residual additions are untouched. Meant to be followed by a
    ``finetune`` stage (the backbone's features change)."""

    kind: Literal["prune_channels"] = "prune_channels"
    blocks: list[int] = Field(min_length=1)
    keep: float = Field(gt=0, lt=1)
    multiple_of: int = Field(8, ge=1)
    importance: ChannelImportance = "activation"
    compensate: ChannelCompensation = "mean"
    batch_size: int = Field(32, ge=1)

    @model_validator(mode="after")
    def _blocks_exist(self) -> PruneChannelsSettings:
        bad = [b for b in self.blocks if b not in _EXPANDING]
        if bad:
            raise ValueError(
                f"blocks: {bad} are not inverted residual blocks with an expansion conv (features.2 .. features.17; "
                "features.1 has none)"
            )
        if len(set(self.blocks)) != len(self.blocks):
            raise ValueError(f"blocks: {self.blocks} names a block twice")
        return self

    def uses_calibration(self) -> bool:
        return self.importance == "activation" or self.compensate != "none"

    def kept(self, width: int) -> int:
        """How many of ``width`` hidden channels a block keeps: at least one multiple, never all."""
        n = math.ceil(self.keep * width / self.multiple_of) * self.multiple_of
        return max(1, min(n, width - 1))


def max_rank(f: int, k: int, rank: int | None) -> int:
    """The highest rank a factorisation of a Linear(F, K) head (already of rank ``rank``) can have."""
    return min(f, k) if rank is None else min(f, k, rank)


def calibration_features(model: MobileURSONet, ctx: StageContext, stage: str, batch_size: int) -> torch.Tensor:
    """(N, F) head inputs of the run's calibration images."""
    return pooled_features(model, (torch.from_numpy(x) for x in ctx.calibration_arrays(batch_size, stage)))


def _calibration_labels(ctx: StageContext, stage: str) -> tuple[torch.Tensor, torch.Tensor]:
    data = ctx.require_calibration(stage)
    samples = [data[i] for i in range(len(data))]
    if any(s.q is None or s.t is None for s in samples):
        from murso_edge.errors import UserError

        raise UserError(f"stage '{stage}': importance 'taylor' needs labelled calibration images")
    return torch.from_numpy(np.stack([s.q for s in samples])), torch.from_numpy(np.stack([s.t for s in samples]))


def _sizes(before: MobileURSONet, after: MobileURSONet) -> dict[str, Any]:
    return {
        "parameters_before": count_parameters(before),
        "parameters_after": count_parameters(after),
        "parameters_removed": count_parameters(before) - count_parameters(after),
        "config": {k: v for k, v in asdict(after.config).items() if k != "kept_bins"},
    }


def run_prune_bins(cfg: PruneBinsSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    """Delete redundant and/or low-mass bins; details give the deleted bins' mean probability on calibration."""
    if model.bins is None:  # the preflight checks it on the recipe; this is for a direct call
        raise UserError("stage 'prune_bins': the model's orientation head is a regression (no bins)")
    feats = None
    if ctx.calibration_data is not None or cfg.min_mass is not None or cfg.keep_top is not None:
        feats = calibration_features(model, ctx, "prune_bins", cfg.batch_size)
    keep = select_outputs(model, redundant=cfg.redundant, min_mass=cfg.min_mass, keep_top=cfg.keep_top, feats=feats)
    pruned = keep_outputs(model, keep)
    details = _sizes(model, pruned)
    details |= {
        "bins_before": model.config.ori_outputs,
        "bins_kept": int(keep.size),
        "redundant_deleted": int(redundant_outputs(model).sum()) if cfg.redundant else 0,
    }
    if feats is not None:
        # probability the deleted bins held in the unpruned softmax: what renormalisation hands to the others
        mass = bin_mass(model, feats)
        details["deleted_mass"] = float(1.0 - mass[keep].sum())
        top_before = ori_logits(model, feats).argmax(1).numpy()
        details["argmax_in_kept"] = float(np.isin(top_before, keep).mean())
    return StageOutcome(model=pruned, details=details)


def run_prune_features(cfg: PruneFeaturesSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    """Delete the least important head inputs with the backbone channels and head columns that carry them."""
    n = model.num_features
    keep_n = cfg.kept(n)
    if not 1 <= keep_n <= n - 1:  # the preflight checks it on the recipe; this is for a direct call
        raise UserError(f"field 'keep': {keep_n} of the model's {n} head inputs is outside 1..{n - 1}")
    feats = q = t = None
    if cfg.needs_calibration:
        feats = calibration_features(model, ctx, "prune_features", cfg.batch_size)
    if cfg.importance == "taylor":
        q, t = _calibration_labels(ctx, "prune_features")
    score = feature_importance(model, cfg.importance, feats, q, t, cfg.pos_weight)
    keep = np.sort(np.argsort(-score, kind="stable")[:keep_n])
    stats = FeatureStats.of(feats) if cfg.compensate != "none" else None
    pruned = prune_features(model, keep, stats, cfg.compensate)
    details = _sizes(model, pruned) | {"features_before": n, "features_kept": int(keep_n)}
    return StageOutcome(model=pruned, details=details)


def run_low_rank(cfg: LowRankSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    """Factor the orientation head by (whitened) truncated SVD at the rank the settings ask for."""
    stats = FeatureStats.of(calibration_features(model, ctx, "low_rank", cfg.batch_size)) if cfg.whiten else None
    svals = singular_values(model, stats)
    f, k = model.num_features, model.config.ori_outputs
    most = max_rank(f, k, model.config.ori_rank)
    if cfg.rank is not None and cfg.rank > most:  # not cut silently: a higher rank grows the head
        raise UserError(f"field 'rank': {cfg.rank} is above the highest rank {most} of the head this stage receives")
    try:
        r = choose_rank(svals, f, k, rank=cfg.rank, ratio=cfg.ratio, energy=cfg.energy, param_budget=cfg.param_budget)
    except ValueError as exc:
        raise UserError(f"field 'param_budget': {exc}") from None
    r = min(r, most)
    pruned = factor_head(model, r, stats)
    energy = float((svals[:r] ** 2).sum() / (svals**2).sum())
    details = _sizes(model, pruned) | {
        "rank": r,
        "energy_kept": energy,
        "head_parameters_before": head_parameters(f, k, model.config.ori_rank),
        "head_parameters_after": head_parameters(f, k, r),
    }
    return StageOutcome(model=pruned, details=details)


def run_prune_channels(cfg: PruneChannelsSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    """Delete the least important hidden channels of each named block (model in -> smaller dense model out)."""
    present = set(expanding_blocks(model))
    missing = [b for b in cfg.blocks if b not in present]
    if missing:  # a width multiplier other than 1 still has blocks 2..17; this is for a foreign model
        raise UserError(f"field 'blocks': {missing} are not expanding blocks of this model")
    batches = None
    if cfg.uses_calibration():
        batches = (torch.from_numpy(x) for x in ctx.calibration_arrays(cfg.batch_size, "prune_channels"))
    pruned, widths = select_and_prune_channels(cfg, model, batches)
    return StageOutcome(model=pruned, details=_sizes(model, pruned) | {"hidden_before_after": widths})


def select_and_prune_channels(
    cfg: PruneChannelsSettings, model: MobileURSONet, batches: Iterable[torch.Tensor] | None
) -> tuple[MobileURSONet, dict[str, list[int]]]:
    """The stage's work on pre-processed calibration ``batches`` (None when ``cfg`` reads none): score each named
    block's hidden channels, keep the ``cfg.kept`` best, prune and compensate; also ``{features.B: [before, after]}``.
    One function for the stage and the sweep benchmark, so the benchmark measures what the stage does."""
    stats = hidden_stats(model, batches, cfg.blocks) if batches is not None else None
    keep: dict[int, np.ndarray] = {}
    widths: dict[str, list[int]] = {}
    for b in cfg.blocks:
        width = model.features[b].conv[2].in_channels
        n = cfg.kept(width)
        score = channel_importance(model, b, cfg.importance, None if stats is None else stats[b])
        keep[b] = np.sort(np.argsort(-score, kind="stable")[:n])
        widths[f"features.{b}"] = [width, n]
    return prune_hidden(model, keep, stats, cfg.compensate), widths


StageFn = Callable[[Any, MobileURSONet, StageContext], StageOutcome]
# kind -> (settings class, run function), for direct use (tests, benchmarks); the recipe reads the registry
STAGES: dict[str, tuple[type[StageSettings], StageFn]] = {
    spec.kind: (spec.settings, spec.run)
    for spec in (
        register_stage(PruneBinsSettings, run_prune_bins),
        register_stage(PruneFeaturesSettings, run_prune_features),
        register_stage(LowRankSettings, run_low_rank),
        register_stage(PruneChannelsSettings, run_prune_channels),
    )
}
