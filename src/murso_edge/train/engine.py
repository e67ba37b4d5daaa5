"""One training engine for float training, fine-tuning after pruning, and quantization-aware training.

``fit`` runs the optimisation loop over an indexable stream of (image tensor, q, t) samples; everything that
differs between the three uses comes in as arguments: the model (an ``nn.Module`` or a PT2E ``GraphModule`` whose
forward returns ``(pos, ori)``), the optimiser, the learning-rate schedule (a pure function of images seen, so
there is no scheduler state to save), what the run is (:class:`FitRun`: head, length, batch, device), callbacks
(freeze BatchNorm statistics, freeze observers, ...), an optional :class:`Teacher` for distillation, and hooks for
validation and checkpoints. The stream's sample ``i`` is a pure function of ``i``, so a run is fully described by
the number of images already seen: resuming restores weights, optimiser state, the counter and the torch RNG and
gives the same weights as an uninterrupted run.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch.utils.data import DataLoader, Dataset

from murso_edge.distributed import rank_shard, world
from murso_edge.errors import UserError
from murso_edge.model.ursonet import ModelConfig
from murso_edge.progress import Progress
from murso_edge.train.losses import (
    DistillSettings,
    distill_loss,
    feature_loss,
    orientation_loss_bins,
    position_loss,
)


class Callback(Protocol):
    """Called before every optimiser step with the number of images seen before that step."""

    def on_step(self, model: torch.nn.Module, images_seen: int) -> None: ...


@dataclass(frozen=True)
class FitRun:
    """What a call of :func:`fit` trains and where: the student's head (losses and bins), the planned length
    (the last validation runs there), the batch per rank, the label loss's orientation weight ``beta``, gradient
    clipping, the data loader's seed and workers, the device and memory format, and the progress bar's label."""

    head: ModelConfig
    total_images: int
    batch_size: int
    beta: float = 1.0
    grad_clip: float | None = None
    seed: int = 0
    workers: int = 0
    worker_init: Callable[[int], None] | None = None
    device: str = "cpu"
    memory_format: torch.memory_format = torch.contiguous_format
    progress: str = "train"


@dataclass(frozen=True)
class Teacher:
    """Distillation: the teacher (run in eval mode, no gradients), its head, and the loss settings.

    ``group``: distil only the images whose stream sample carries this group (a fourth item, the scene index of a
    mixed-scene stream, :class:`murso_edge.data.mixture.MixedSceneDataset`): learning without forgetting, where the
    model that knew a scene teaches the images of that scene and the others learn from their labels alone. None:
    every image."""

    model: torch.nn.Module
    config: ModelConfig
    settings: DistillSettings
    group: int | None = None


@dataclass
class FitState:
    """What a resumed run needs besides weights and optimiser state."""

    images_seen: int = 0
    log: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0
    average: dict[str, Any] | None = None  # set when the run ended on averaged weights (train/average.py)

    def as_dict(self) -> dict[str, Any]:
        return {"images_seen": self.images_seen, "log": self.log, "wall_s": self.wall_s}


@dataclass
class FitHooks:
    """Periodic work keyed on images seen: ``validate`` returns a log row, ``checkpoint`` saves a resumable state."""

    validate: Callable[[FitState, dict[str, float], float], dict[str, Any]] | None = None
    validate_every: int = 0
    checkpoint: Callable[[FitState], None] | None = None
    checkpoint_every: int = 0
    on_log: Callable[[list[dict[str, Any]]], None] | None = None


def make_optimizer(
    model: torch.nn.Module,
    name: str,
    lr: float,
    weight_decay: float = 0.0,
    momentum: float = 0.9,
    lr_ratios: dict[str, float] | None = None,
) -> torch.optim.Optimizer:
    """AdamW or SGD with weight decay on matrices/kernels only (not on biases, BatchNorm or quantizer scales).

    ``lr_ratios`` maps a parameter-name suffix to a learning-rate multiplier: those parameters get their own
    group (no weight decay, ``lr_ratio`` kept in the group so the engine's schedule scales it too), e.g. learned
    quantization scales, which need a far larger step than weights being fine-tuned."""
    lr_ratios = lr_ratios or {}
    special: dict[str, list[torch.nn.Parameter]] = {k: [] for k in lr_ratios}
    decay, no_decay = [], []
    for pname, p in model.named_parameters():
        if not p.requires_grad:
            continue
        key = next((k for k in lr_ratios if pname.endswith(k)), None)
        if key is not None:
            special[key].append(p)
        else:
            (decay if p.ndim > 1 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    groups += [
        {"params": ps, "weight_decay": 0.0, "lr_ratio": lr_ratios[k], "lr": lr * lr_ratios[k]}
        for k, ps in special.items()
        if ps
    ]
    if name == "sgd":
        return torch.optim.SGD(groups, lr=lr, momentum=momentum)
    return torch.optim.AdamW(groups, lr=lr)


def crossed(before: int, after: int, every: int) -> bool:
    """True when a multiple of ``every`` lies in (before, after]: periodic work keyed on images, not steps."""
    return every > 0 and after // every > before // every


def planned_images(total_images: int, step_images: int) -> int:
    """The images a run of ``total_images`` trains on: whole optimiser steps only, so a total that is not a multiple
    of the global batch ends (final validation, ``model.pt``) at the last whole step instead of never reaching its
    total (a 30,000-image recipe at batch 32 stopped at 29,984 with only a resumable state)."""
    return total_images - total_images % step_images if total_images >= step_images else total_images


def fit(
    model: torch.nn.Module,
    data: Dataset,
    optimizer: torch.optim.Optimizer,
    schedule: Callable[[int], float],
    run: FitRun,
    *,
    state: FitState | None = None,
    stop_at: int | None = None,
    callbacks: Sequence[Callback] = (),
    teacher: Teacher | None = None,
    hooks: FitHooks | None = None,
    train_mode: Callable[[torch.nn.Module], Any] | None = None,
) -> FitState:
    """Optimise ``model`` on samples ``state.images_seen .. stop_at`` of ``data``; returns the updated state.

    ``run.total_images`` is the planned length (the last validation runs there); ``stop_at`` ends early with a
    resumable state. ``train_mode`` puts the model in training mode (``model.train()`` by default; a PT2E
    GraphModule needs torchao's ``move_exported_model_to_train``); hooks may switch to eval and must switch back
    with the same function, which is passed to them via ``FitHooks`` closures.
    """
    state = state or FitState()
    hooks = hooks or FitHooks()
    train_mode = train_mode or (lambda m: m.train())
    batch_size, head, device = run.batch_size, run.head, run.device
    start = state.images_seen
    rank, size = world()
    step_images = batch_size * size  # images per optimiser step over all ranks
    total_images = planned_images(run.total_images, step_images)
    stop_at = min(total_images, stop_at or total_images)
    n_steps = max(0, (stop_at - start) // step_images)
    if run.total_images < step_images:
        # every step takes a whole global batch: fewer images than that would silently train nothing
        raise UserError(
            f"images: {run.total_images} is less than one global batch ({batch_size} per rank x {size} ranks); "
            "the run would take no optimiser step"
        )
    net = model
    if size > 1:  # DistributedDataParallel: gradients averaged over ranks, so every rank keeps the same weights
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model)
        if rank != 0:
            hooks = FitHooks()  # only rank 0 validates, logs and writes checkpoints
    loader = DataLoader(
        data,
        batch_size=batch_size,
        sampler=rank_shard(start, n_steps, batch_size, rank, size),
        num_workers=run.workers,
        worker_init_fn=run.worker_init if run.workers else None,
        prefetch_factor=4 if run.workers else None,
        persistent_workers=False,
        # A private generator: the loader draws a base seed when iterated, which must not advance the global RNG
        # (dropout's), or a resumed run would diverge from an uninterrupted one.
        generator=torch.Generator().manual_seed(run.seed),
    )
    bins = head.orientation_bins()
    h_bins = torch.from_numpy(bins.quaternions).float().to(device) if bins is not None else None
    taps = None
    if teacher is not None:
        teacher.model.eval()
        if teacher.settings.feature_weight:
            taps = (PooledFeatures(model), PooledFeatures(teacher.model))
    run_loss = {"ori": 0.0, "pos": 0.0, "distill": 0.0, "n": 0}
    t0, wall0 = time.time(), state.wall_s
    bar = Progress(run.progress, stop_at, initial=start, disable=rank != 0)
    try:
        train_mode(model)
        for batch in loader:
            x, q, t = batch[0].to(device, memory_format=run.memory_format), batch[1].to(device), batch[2].to(device)
            lr = schedule(state.images_seen)
            for g in optimizer.param_groups:
                g["lr"] = lr * g.get("lr_ratio", 1.0)
            for cb in callbacks:
                cb.on_step(model, state.images_seen)
            pos_out, ori_out = net(x)
            l_pos = position_loss(pos_out, t, head.position_encoding)
            l_ori = orientation_loss_bins(ori_out, q, t, bins, h_bins)
            loss = run.beta * l_ori + l_pos
            l_dist = torch.zeros(())
            if teacher is not None:
                weights = _group_weights(teacher, batch)
                with torch.no_grad():
                    t_out = teacher.model(x)
                l_dist = distill_loss(
                    teacher.settings, (pos_out, ori_out), t_out, head, teacher.config, h_bins, weights=weights
                )
                if taps is not None:
                    l_dist = l_dist + teacher.settings.feature_weight * feature_loss(
                        taps[0].value, taps[1].value, weights=weights
                    )
                loss = teacher.settings.label_weight * loss + l_dist
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if run.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), run.grad_clip)
            optimizer.step()
            before = state.images_seen
            state.images_seen += step_images
            state.wall_s = wall0 + time.time() - t0
            run_loss["ori"] += l_ori.item() * batch_size
            run_loss["pos"] += l_pos.item() * batch_size
            run_loss["distill"] += float(l_dist.item()) * batch_size
            run_loss["n"] += batch_size
            bar.update(step_images, lambda losses=run_loss, lr=lr: _loss_stats(losses, lr, teacher is not None))
            seen = state.images_seen
            if hooks.validate is not None and (crossed(before, seen, hooks.validate_every) or seen >= total_images):
                n = max(1, run_loss["n"])
                means = {k: run_loss[k] / n for k in ("ori", "pos", "distill")}
                row = hooks.validate(state, means, lr)
                state.log.append(row)
                run_loss = {"ori": 0.0, "pos": 0.0, "distill": 0.0, "n": 0}
                if hooks.on_log is not None:
                    hooks.on_log(state.log)
                bar.write(_row_text(row))
                train_mode(model)
            if hooks.checkpoint is not None and (crossed(before, seen, hooks.checkpoint_every) or seen >= stop_at):
                hooks.checkpoint(state)
        bar.close()
    finally:  # a failed run leaves no hook on the caller's models
        for tap in taps or ():
            tap.close()
    return state


class PooledFeatures:
    """The globally pooled output of a model's ``features`` module (both heads' input), kept by a forward hook
    during the model's forward pass: distillation of features without a second forward through the backbone."""

    def __init__(self, model: torch.nn.Module) -> None:
        backbone = getattr(model, "features", None)
        if not isinstance(backbone, torch.nn.Module):
            raise UserError(
                "field 'distill.feature_weight': the model has no backbone module 'features' to read its features "
                "from (a QAT graph is one); set it to 0"
            )
        self.value: torch.Tensor | None = None
        self._handle = backbone.register_forward_hook(self._keep)

    def _keep(self, module: torch.nn.Module, inputs: Any, output: torch.Tensor) -> None:
        self.value = torch.flatten(torch.nn.functional.adaptive_avg_pool2d(output, 1), 1)

    def close(self) -> None:
        self._handle.remove()


def _group_weights(teacher: Teacher, batch: Sequence[torch.Tensor]) -> torch.Tensor | None:
    """1 for the images of the teacher's group, 0 for the others; None when the teacher takes every image."""
    if teacher.group is None:
        return None
    if len(batch) < 4:
        raise ValueError("a teacher with a group needs a stream whose samples carry one (a scene mixture)")
    return (batch[3] == teacher.group).float().to(batch[0].device)


def _row_text(row: dict[str, Any]) -> str:
    import json

    return json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()})


def _loss_stats(run_loss: dict[str, float], lr: float, distill: bool) -> dict[str, float]:
    """Mean losses since the last validation row, for the progress line."""
    n = run_loss["n"]
    keys = ("ori", "pos", "distill") if distill else ("ori", "pos")
    return {**({f"loss_{k}": run_loss[k] / n for k in keys} if n else {}), "lr": lr}


class FreezeBatchNorm:
    """From ``after_images`` on, BatchNorm layers use and keep their running statistics (eval mode), as is usual
    late in fine-tuning and QAT: small batches' statistics are noisy, and the deployed graph uses fixed ones."""

    def __init__(self, after_images: int) -> None:
        self.after_images = after_images

    def on_step(self, model: torch.nn.Module, images_seen: int) -> None:
        if images_seen >= self.after_images:
            for m in model.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()
