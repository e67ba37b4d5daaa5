"""What every compression stage sees and returns: the stage protocol of recipe v2.

A stage is a verb, model in -> model out, configured by one typed (pydantic) object that is also what the recipe
parses into (its ``kind`` field is the discriminator). Transform stages (fold_bn, equalize, bias_correction,
prune_*, low_rank, finetune) return a changed working model; artifact stages (ptq, qat) leave the working model as
it is and return candidates: ONNX files written into the staging folder, each measured in onnxruntime by the
runner. The runner, not the stage, scores models and writes the report, so every stage is judged alike.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict

from murso_edge.data.base import PoseDataset
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
from murso_edge.model.ursonet import MobileURSONet


class StageSettings(BaseModel):
    """Base of every stage's config: unknown fields are errors, ``name`` labels the stage in the report."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str | None = None


@dataclass
class Candidate:
    """An artifact a stage wrote: ``name`` is unique in the run, ``path`` lies in the staging folder."""

    name: str
    precision: str  # "fp32" or "int8"
    path: Path
    scheme: dict[str, Any] = field(default_factory=dict)
    # metrics of the torch model the artifact was made from (e.g. QAT's fake-quantized model), for parity
    torch_metrics: dict[str, Any] | None = None


@dataclass
class StageOutcome:
    model: MobileURSONet
    candidates: list[Candidate] = field(default_factory=list)
    details: dict[str, Any] = field(default_factory=dict)
    changed: bool = True  # False: the working model is unchanged (artifact stages); the runner skips re-scoring


@dataclass
class StageContext:
    """Shared inputs of a run. Stages must not modify ``baseline`` (the input float model, the teacher)."""

    meta: CheckpointMeta
    seed: int
    stage_dir: Path
    baseline: MobileURSONet
    eval_data: PoseDataset
    eval_batch_size: int
    calibration_data: PoseDataset | None
    evaluate_torch: Callable[[torch.nn.Module, str], dict[str, Any]]
    evaluate_onnx: Callable[[Path, str], dict[str, Any]]
    used_names: set[str] = field(default_factory=set)
    # under torchrun: this process's rank and the number of ranks. Rank 0 scores and writes; other ranks only
    # take part in the training stages (finetune, qat) so that DistributedDataParallel averages over all of them.
    rank: int = 0
    world_size: int = 1

    @property
    def writes(self) -> bool:
        """Whether this process scores models and writes artifacts (rank 0, or the only process)."""
        return self.rank == 0

    @property
    def pre(self) -> Preprocessing:
        return self.meta.preprocessing

    def require_calibration(self, stage: str) -> PoseDataset:
        from murso_edge.errors import UserError

        if self.calibration_data is None:
            raise UserError(f"stage '{stage}' needs calibration data: set 'calibration' in the recipe")
        return self.calibration_data

    def calibration_arrays(self, batch_size: int, stage: str) -> Iterator[np.ndarray]:
        """Pre-processed calibration batches (float32, (B, 3, H, W)), in a fixed order; a progress line counts the
        batches the stage has worked through (murso_edge.progress)."""
        from murso_edge.data.preprocess import to_input
        from murso_edge.progress import track

        data = self.require_calibration(stage)

        def batches() -> Iterator[np.ndarray]:
            for start in range(0, len(data), batch_size):
                idx = range(start, min(start + batch_size, len(data)))
                yield np.stack([to_input(data[i].image, self.pre) for i in idx])

        yield from track(batches(), f"{stage} calibration pass", len(data))

    def claim_name(self, name: str) -> str:
        """Reserve a candidate name; two candidates of one run may not share a file."""
        from murso_edge.errors import UserError

        if name in self.used_names:
            raise UserError(f"candidate name {name!r} is used by two stages; give one of them another 'name'")
        self.used_names.add(name)
        return name
