"""Power-of-two exponents chosen on the task loss: a greedy search over every learned activation scale.

Why: the ``mse`` rule picks each activation's exponent by its own squared quantization error, one tensor at a
time. What the deployed network loses is the error *after* the heads: one exponent (the global pool's input) moved
by one step was worth about 1.5 points of ESA on 2000 val images (docs/qat.md), and learning the scales by
gradient descent finds such moves only by chance (a straight-through exponent must cross a rounding boundary,
and which ones cross depends on the learning rate). With a few dozen quantizers and two neighbours each, the
loss itself can simply be evaluated: for each quantizer in graph order, try 2^(k-1) and 2^(k+1), keep the one with
the lowest distillation loss against the float model on the calibration images (the stage's ``distill``
weights), and go on from there (coordinate descent, like the per-layer searches of AdaRound / AdaQuant, on a
discrete set). Fine-tuning then starts from the searched grid.

Measured on the reference model (docs/qat.md): on 256 calibration images the search lowered the distillation
loss by 3.2 %, and the artifact scored +1.088 % on 2000 val images against +0.328 % without it, so no shipped
recipe uses it; it stays for users with other models and larger calibration sets.

The search reads and writes the scales of :class:`LearnedScaleFakeQuantize` modules (``learn_scales`` on), with
every observer paused, so nothing else of the prepared model changes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from murso_edge.progress import Progress


class ExponentSearch(BaseModel):
    """``exponent_search`` of a pow2 QAT stage: which neighbours to try, on how many calibration images."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    images: int | None = Field(256, ge=1)  # the first N calibration images (None: all of them)
    offsets: list[int] = Field([-1, 1], min_length=1)  # exponent steps tried around the current one
    sweeps: int = Field(1, ge=1, le=5)  # passes over all quantizers


def _set_exponent(fq, k: int) -> None:
    fq.log2_scale.fill_(float(k))
    fq.scale.fill_(math.ldexp(1.0, k))


@torch.no_grad()
def search_exponents(
    prepared: torch.nn.Module,
    batches: Sequence[np.ndarray],
    loss_fn,
    settings: ExponentSearch,
) -> dict[str, object]:
    """Greedy task-loss search over the activation exponents of ``prepared`` (in place).

    ``loss_fn(prepared_outputs, batch_index) -> float`` scores one batch (mean over its images); the search
    minimises its image-weighted mean over ``batches``. Returns the record for the stage's details."""
    # torchao is imported here: the recipe parses ExponentSearch without it
    from murso_edge.qat.learned import LearnedScaleFakeQuantize
    from murso_edge.qat.observers import ActivationObserver
    from murso_edge.qat.prepare import observers_paused

    fqs = [
        m
        for m in prepared.modules()
        if isinstance(m, LearnedScaleFakeQuantize)
        and m.learning.item() == 1
        and m.pow2
        and isinstance(m.activation_post_process, ActivationObserver)
    ]
    xs = [torch.from_numpy(np.ascontiguousarray(b, dtype=np.float32)) for b in batches]
    n = sum(len(x) for x in xs)
    if not fqs or n == 0:
        return {"quantizers": 0, "changed": 0, "images": n}

    def total() -> float:
        return sum(loss_fn(prepared(x), i) * len(x) for i, x in enumerate(xs)) / n

    start = [round(float(m.log2_scale)) for m in fqs]
    planned = 1 + settings.sweeps * len(fqs) * len(settings.offsets)  # at most: a sweep that moves nothing ends it
    with observers_paused(prepared), Progress("exponent search", planned, "loss evaluations") as bar:
        for m, k in zip(fqs, start, strict=True):
            _set_exponent(m, k)  # the grid the search starts from: the calibrated one, exactly 2^k
        before = best = total()
        evaluations = 1
        bar.update(1, lambda: {"loss": best, "loss_before": before})
        for _ in range(settings.sweeps):
            moved = False
            for m in fqs:
                k0 = round(float(m.log2_scale))
                choice = k0
                for d in settings.offsets:
                    _set_exponent(m, k0 + d)
                    loss = total()
                    evaluations += 1
                    if loss < best:
                        best, choice = loss, k0 + d
                    bar.update(1)
                _set_exponent(m, choice)
                moved |= choice != k0
            if not moved:
                break
    steps = [round(float(m.log2_scale)) - k for m, k in zip(fqs, start, strict=True)]
    return {
        "quantizers": len(fqs),
        "changed": sum(s != 0 for s in steps),
        "log2_change": steps,
        "images": n,
        "loss_before": round(before, 6),
        "loss_after": round(best, 6),
        "evaluations": evaluations,
    }
