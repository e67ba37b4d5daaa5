"""The ``finetune`` stage: recover accuracy after pruning (or any change) on on-the-fly synthetic images, through
the training engine, with distillation from the unpruned float model by default.

The data stream is the project's synthetic renderer with the input model's training scene and a seed of its own
(not the reference run's training seed 0, nor the val/calib/test seeds 1-3), so fine-tuning images are new and
evaluation images stay held out.
"""

from __future__ import annotations

import copy
import math
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from murso_edge.data.augment import AugmentSpec
from murso_edge.data.geometry import Camera
from murso_edge.data.synthetic import SPLIT_SEEDS, SceneSpec, SyntheticDataset
from murso_edge.distributed import ranks_weight_sha256
from murso_edge.errors import UserError
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.pipeline.base import StageContext, StageOutcome, StageSettings
from murso_edge.pipeline.registry import register_stage
from murso_edge.train.average import ParamAverager, WeightAverage
from murso_edge.train.engine import FitRun, FitState, FreezeBatchNorm, Teacher, fit, make_optimizer
from murso_edge.train.keep_best import BestKeeper, KeepBest
from murso_edge.train.losses import DistillSettings

RESERVED_SEEDS = tuple(sorted(set(SPLIT_SEEDS.values())))  # reference training stream, val, calib, test


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class FinetuneData(_Strict):
    scene: SceneSpec | None = None  # None: the input model's training scene
    train_seed: int = 20
    augment: AugmentSpec = AugmentSpec(rotate_probability=0.0, blur_probability=0.2, jitter_probability=0.5)
    workers: int = Field(0, ge=0)


class FinetuneOptim(_Strict):
    name: Literal["adamw", "sgd"] = "adamw"
    lr: float = Field(1e-4, gt=0)
    momentum: float = Field(0.9, ge=0, lt=1)
    weight_decay: float = Field(0.0, ge=0)
    schedule: Literal["cosine", "constant"] = "cosine"
    warmup_images: int = Field(0, ge=0)
    min_lr_ratio: float = Field(0.01, ge=0, le=1)
    grad_clip: float | None = Field(5.0, gt=0)  # None: no clipping


class FitSettings(_Strict):
    """How long and how to fine-tune: shared by ``finetune`` and (as its training part) ``qat``."""

    images: int = Field(2000, ge=1, le=10_000_000)
    batch_size: int = Field(32, ge=1, le=4096)
    optim: FinetuneOptim = FinetuneOptim()
    data: FinetuneData = FinetuneData()
    distill: DistillSettings | None = DistillSettings()
    freeze_bn_after_images: int | None = Field(None, ge=0)
    beta: float = Field(1.0, ge=0)
    threads: int | None = Field(None, ge=1)
    # where the fine-tuning runs; the stage's model comes back to the CPU afterwards (export and onnxruntime
    # scoring are CPU work). Under torchrun with cuda: one GPU per rank (LOCAL_RANK), nccl.
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    # weight averaging over the end of the run (train/average.py); None: the weights of the last step
    average: WeightAverage | None = None

    @model_validator(mode="after")
    def _within_the_run(self) -> FitSettings:
        """Whole batches, and schedule points that happen: otherwise the run silently does not do what it says."""
        if self.images < self.batch_size:
            raise ValueError(
                f"images: {self.images} is less than one batch (batch_size: {self.batch_size}); the run would take "
                "no optimiser step"
            )
        if self.freeze_bn_after_images is not None and self.freeze_bn_after_images > self.images:
            raise ValueError(after_the_end("freeze_bn_after_images", self.freeze_bn_after_images, self.images))
        if self.optim.warmup_images > self.images:
            raise ValueError(after_the_end("optim.warmup_images", self.optim.warmup_images, self.images))
        return self


def after_the_end(field: str, at: int, images: int) -> str:
    return f"{field}: {at} is after the run's end (images: {images}); leave it out instead"


def resolve_device(name: str) -> str:
    """``auto``: cuda when torch sees a GPU, else cpu; ``cuda`` without one is the recipe's mistake."""
    if name == "cpu":
        return "cpu"
    if torch.cuda.is_available():
        return "cuda"
    if name == "cuda":
        raise UserError("field 'device': cuda was asked for but torch sees no CUDA device")
    return "cpu"


class FinetuneSettings(FitSettings, StageSettings):
    trains = True  # torchrun's followers run it for their shards of every batch

    kind: Literal["finetune"] = "finetune"
    # best state on validation images (train/keep_best.py); None (the default, as before): the state at the end
    keep_best: KeepBest | None = None

    @model_validator(mode="after")
    def _one_end_state(self) -> FinetuneSettings:
        check_end_state(self)
        return self


def check_end_state(cfg: FitSettings) -> None:
    """``average`` and ``keep_best`` each pick the state a run ends on; together the choice would be ambiguous."""
    if cfg.average is not None and getattr(cfg, "keep_best", None) is not None:
        raise ValueError("average and keep_best both choose the final weights; set one of them")
    if cfg.average is not None and cfg.average.start_images >= cfg.images:
        raise ValueError(
            f"average.start_images: {cfg.average.start_images} is not before the run's end (images: {cfg.images})"
        )


def schedule_fn(settings: FitSettings):
    """lr as a pure function of images seen: linear warm-up, then cosine to ``min_lr_ratio`` or constant."""
    o, total = settings.optim, settings.images

    def lr(seen: int) -> float:
        if o.warmup_images and seen < o.warmup_images:
            return o.lr * (seen + settings.batch_size) / o.warmup_images
        if o.schedule == "constant":
            return o.lr
        prog = min(1.0, (seen - o.warmup_images) / max(1, total - o.warmup_images))
        return o.lr * (o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * prog)))

    return lr


def synthetic_stream(settings: FitSettings, ctx: StageContext):
    """The fine-tuning images: rendered on the fly at the model's input size, sample i a pure function of i."""
    from murso_edge.data.sources import scene_of
    from murso_edge.train.loop import TrainStream

    if settings.data.train_seed in RESERVED_SEEDS:
        raise UserError(
            f"field 'data.train_seed': {settings.data.train_seed} is reserved (0 reference training, "
            "1 val, 2 calib, 3 test); pick another seed"
        )
    pre = ctx.pre
    cam = Camera.speed().resized(pre.input_width, pre.input_height)
    base = SyntheticDataset(settings.data.train_seed, settings.images, cam, settings.data.scene or scene_of(ctx.meta))
    return TrainStream(settings.data.train_seed, settings.images, settings.data.augment, pre, base, cam)


def finetune_model(
    settings: FitSettings,
    model: torch.nn.Module,
    ctx: StageContext,
    head,
    callbacks=(),
    train_mode=None,
    progress: str = "finetune",
    hooks=None,
    lr_ratios: dict[str, float] | None = None,
) -> FitState:
    """Run the engine on ``model`` in place with the stage's data, schedule and distillation settings."""
    from murso_edge.train.loop import worker_init

    if settings.threads:
        torch.set_num_threads(settings.threads)
    torch.manual_seed(ctx.seed)
    device = resolve_device(settings.device)
    teacher = ctx.baseline if settings.distill is not None else None
    if settings.distill is not None and settings.distill.margin_weight and head.bins is None:
        raise UserError(
            "field 'distill.margin_weight': the model's orientation head is a regression (no bins); the margin "
            "term compares orientation modes over bins"
        )
    if settings.distill is not None and settings.distill.feature_weight and teacher is not None:
        widths = (getattr(model, "num_features", None), getattr(teacher, "num_features", None))
        if None not in widths and widths[0] != widths[1]:
            raise UserError(
                f"field 'distill.feature_weight': the model has {widths[0]} backbone features and its teacher "
                f"{widths[1]} (features were pruned); feature distillation compares them one to one, set it to 0"
            )
    if device != "cpu":
        model.to(device)  # before the optimiser is built, so it holds the device's parameters
        teacher = copy.deepcopy(teacher).to(device) if teacher is not None else None  # the baseline stays put
    opt = make_optimizer(
        model, settings.optim.name, settings.optim.lr, settings.optim.weight_decay, settings.optim.momentum,
        lr_ratios,
    )  # fmt: skip
    cbs = list(callbacks)
    if settings.freeze_bn_after_images is not None:
        cbs.append(FreezeBatchNorm(settings.freeze_bn_after_images))
    averager = ParamAverager(settings.average) if settings.average is not None else None
    if averager is not None:
        cbs.append(averager)
    run = FitRun(
        head=head,
        total_images=settings.images,
        batch_size=settings.batch_size,
        beta=settings.beta,
        grad_clip=settings.optim.grad_clip,
        seed=ctx.seed,
        workers=settings.data.workers,
        worker_init=worker_init,
        device=device,
        progress=progress,
    )
    distill = Teacher(teacher, ctx.baseline.config, settings.distill) if teacher is not None else None
    state = fit(
        model, synthetic_stream(settings, ctx), opt, schedule_fn(settings), run,
        callbacks=cbs, teacher=distill, hooks=hooks, train_mode=train_mode,
    )  # fmt: skip
    if averager is not None:
        state.average = averager.finish(model)
    if device != "cpu":
        model.to("cpu")
    return state


def run_finetune(cfg: FinetuneSettings, model: MobileURSONet, ctx: StageContext) -> StageOutcome:
    student = copy.deepcopy(model)
    keeper = BestKeeper(cfg.keep_best, ctx) if cfg.keep_best and ctx.writes else None
    hooks = keeper.hooks(student) if keeper is not None else None
    state = finetune_model(cfg, student, ctx, student.config, hooks=hooks)
    details = {"images": state.images_seen, "wall_s": round(state.wall_s, 1), "distill": cfg.distill is not None}
    if state.average is not None:
        details["average"] = state.average
    dist = ranks_weight_sha256(student)
    if dist is not None:
        details["distributed"] = dist
    if keeper is not None:
        student = keeper.best
        details["keep_best"] = keeper.record()
    student.eval()
    return StageOutcome(model=student, details=details)


register_stage(FinetuneSettings, run_finetune)
