"""Keep the best state of a fine-tuning run on held-out validation images (``finetune`` and ``qat`` stages).

A fine-tuning run of a few thousand images moves ESA by about +/-1.5 % from one set of fine-tuning images to the
next (docs/qat.md), of the order of what it gains. Scoring the model on the synthetic ``val`` split (seed 1: never
a training, calibration or test image) before fine-tuning and every ``every_images``, and keeping the best state,
means a run never ends worse, on validation, than where it started; the test images play no part in the choice.
Off by default in both stages: on this model 300 validation images ranked states differently from 500 test images
by up to 3 % ESA, so the choice needs a validation set large enough for the differences it is asked to resolve.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field

from murso_edge.pipeline.base import StageContext
from murso_edge.train.engine import FitHooks


class KeepBest(BaseModel):
    """Score on ``val_images`` validation images before fine-tuning and every ``every_images``; keep the best."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    every_images: int = Field(400, ge=1)
    val_images: int = Field(300, ge=1)


class BestKeeper:
    """Validation scores during a run and a copy of the best state so far.

    ``as_pose`` turns the trained module into something with ``predict`` (a fake-quantized graph needs a
    wrapper), ``snapshot`` copies it, ``paused`` is a context in which scoring must not change it (observers)."""

    def __init__(
        self,
        cfg: KeepBest,
        ctx: StageContext,
        as_pose: Callable[[torch.nn.Module], torch.nn.Module] = lambda m: m,
        snapshot: Callable[[torch.nn.Module], torch.nn.Module] = copy.deepcopy,
        paused: Callable[[torch.nn.Module], Any] = lambda m: contextlib.nullcontext(),
    ) -> None:
        from murso_edge.data.sources import open_dataset

        self.cfg = cfg
        self.val = open_dataset("synthetic", "val", ctx.meta, cfg.val_images)
        self.pre, self.bs = ctx.pre, ctx.eval_batch_size
        self.as_pose, self.snapshot, self.paused = as_pose, snapshot, paused
        self.scores: list[tuple[int, float]] = []
        self.best: torch.nn.Module | None = None
        self.best_esa, self.best_at = float("inf"), 0

    def score(self, model: torch.nn.Module, images: int, lr: float | None = None) -> dict[str, Any]:
        from murso_edge.evaluate import evaluate_predictor, torch_predictor

        with self.paused(model), torch.no_grad():
            res, _ = evaluate_predictor(torch_predictor(self.as_pose(model)), self.val, self.pre, self.bs)
        esa = float(res["esa"])
        self.scores.append((images, esa))
        if esa < self.best_esa:
            self.best, self.best_esa, self.best_at = self.snapshot(model), esa, images
        return {"images": images, "val_esa": esa, "lr": lr}

    def hooks(self, model: torch.nn.Module) -> FitHooks:
        """Score ``model`` now (the starting state) and return the engine hooks that score it during the run."""
        self.score(model, 0)
        return FitHooks(validate=lambda st, _m, lr: self.score(model, st.images_seen, lr),
                        validate_every=self.cfg.every_images)  # fmt: skip

    def record(self) -> dict[str, Any]:
        return {
            "val": "synthetic:val",
            "val_images": len(self.val),
            "val_esa": [[i, round(e, 6)] for i, e in self.scores],
            "kept_images": self.best_at,
        }
