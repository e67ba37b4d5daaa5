"""Weight averaging over the end of a fine-tuning run (``finetune`` and ``qat`` stages).

On this model a few percent of images have a bimodal orientation distribution, and a small change to the weights
moves their decoded orientation to the other mode (docs/qat.md, "flips"); the last optimiser steps' noise is such a
change. Averaging the weights over the last part of the run (an exponential moving average, as timm's ``ModelEma``
keeps, or a uniform average, as in SWA) ends the run at a point that depends less on the last few batches.

The averaging itself is torch's (``torch.optim.swa_utils``' update functions); this module only decides which
tensors take part: the parameters. Buffers are left to the live model: BatchNorm statistics in float fine-tuning
(folded or frozen in the uses measured here) and observer ranges in QAT, which the recipe freezes before averaging
starts (``start_images`` at or after ``freeze_observers_after_images``), so the averaged weights are quantized on
the grid they were trained on.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch.optim.swa_utils import get_ema_multi_avg_fn, get_swa_multi_avg_fn


class WeightAverage(BaseModel):
    """Average the weights from ``start_images`` on: ``ema`` with ``decay`` per optimiser step, or ``uniform``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    method: Literal["ema", "uniform"] = "ema"
    decay: float = Field(0.98, gt=0, lt=1)  # ema only: ~1 / (1 - decay) steps remembered
    start_images: int = Field(0, ge=0)


class ParamAverager:
    """Engine callback: fold the current parameters into the average before every step from ``start_images`` on
    (the weights the previous step produced); :meth:`finish` adds the final weights and writes the average back."""

    def __init__(self, cfg: WeightAverage) -> None:
        self.cfg = cfg
        self.avg: list[torch.Tensor] | None = None
        self.n_averaged = 0
        self.started_at: int | None = None
        self._fn = get_ema_multi_avg_fn(cfg.decay) if cfg.method == "ema" else get_swa_multi_avg_fn()

    @torch.no_grad()
    def _update(self, model: torch.nn.Module) -> None:
        current = [p.detach() for p in model.parameters()]
        if self.avg is None:
            self.avg = [p.clone() for p in current]
        else:
            self._fn(self.avg, current, self.n_averaged)
        self.n_averaged += 1

    def on_step(self, model: torch.nn.Module, images_seen: int) -> None:
        if images_seen >= self.cfg.start_images:
            if self.started_at is None:
                self.started_at = images_seen
            self._update(model)

    @torch.no_grad()
    def finish(self, model: torch.nn.Module) -> dict[str, object]:
        """Write the average into ``model``'s parameters (in place); what was averaged, for the stage's details."""
        if self.started_at is None:
            return {"method": self.cfg.method, "averaged_states": 0, "note": "run ended before start_images"}
        self._update(model)
        assert self.avg is not None  # _update has run
        for p, a in zip(model.parameters(), self.avg, strict=True):
            p.copy_(a)
        out = {"method": self.cfg.method, "from_images": self.started_at, "averaged_states": self.n_averaged}
        return out | ({"decay": self.cfg.decay} if self.cfg.method == "ema" else {})
