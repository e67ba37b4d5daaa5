"""What every compression stage sees and returns: the stage protocol of recipe v2.

A stage is a verb, model in -> model out, configured by one typed (pydantic) object that is also what the recipe
parses into (its ``kind`` field is the discriminator). Transform stages (fold_bn, equalize, bias_correction,
prune_*, low_rank, finetune) return a changed working model; artifact stages (ptq, qat) leave the working model as
it is and return candidates: ONNX files written into the staging folder, each measured in onnxruntime by the
runner. The runner, not the stage, scores models and writes the report, so every stage is judged alike.

A stage also *declares* what the pipeline must know about it, on its settings class (class-level attributes and
hook methods of :class:`StageSettings`, defaults below), so the generic layer (recipe, preflight, registry,
runner) never names a stage kind: its default candidate name, whether torchrun's follower ranks run it, whether
it renames layers or leaves a model that cannot be saved as a checkpoint, whether it reads calibration images,
which of its fields hold layer patterns, its ONNX opset preference, and a preflight hook that checks its settings
against the model shape it will receive. A candidate carries a typed precision (``murso_edge.precision``).
A stage registers itself in one line: ``register_stage(MySettings, run_my_stage)`` (``pipeline/registry.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict

from murso_edge.data.base import PoseDataset
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.precision import Precision


class SettingError(ValueError):
    """A stage setting that cannot work on the model it receives: ``field`` is its path below the stage (``rank``,
    ``scheme.keep_float``; ``""`` for the stage as a whole). The preflight adds the file and ``stages.N.<kind>``."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class ModelShape:
    """What the preflight knows of the working model before a stage runs, tracked symbolically through the stages.

    ``features``: the heads' input width F; ``outputs``: the orientation head's outputs K (an upper bound after a
    stage whose pruning depends on data); ``bins``: bins per dimension (None: a regression head); ``rank``: the
    orientation head's factor rank (None: dense; an upper bound after a data-dependent choice); ``layers``: the
    Conv/Linear module paths, None once a stage has renamed layers."""

    features: int
    outputs: int
    bins: int | None
    rank: int | None = None
    layers: tuple[str, ...] | None = None

    @classmethod
    def of(cls, model: MobileURSONet) -> ModelShape:
        layers = tuple(n for n, m in model.named_modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)))
        cfg = model.config
        return cls(model.num_features, cfg.ori_outputs, cfg.bins, cfg.ori_rank, layers)

    def but(self, **changes: Any) -> ModelShape:
        return replace(self, **changes)


class StageSettings(BaseModel):
    """Base of every stage's config: unknown fields are errors, ``name`` labels the stage in the report (and names
    its candidate, for a stage that writes one).

    Declarations (override on the subclass; the defaults describe a transform stage such as ``fold_bn``):"""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    # the name of the candidate the stage writes when ``name`` is not set; None: it writes none (a transform stage)
    default_candidate: ClassVar[str | None] = None
    # it changes the working model; torchrun's follower ranks run it so that they hold the same working model
    changes_model: ClassVar[bool] = True
    # it trains (followers run it to take part in DistributedDataParallel)
    trains: ClassVar[bool] = False
    # module paths after it are no longer the input model's; later layer patterns are checked by their stage
    renames_layers: ClassVar[bool] = False
    # the model it leaves can be saved (``save_model``) and loaded as a Mobile-URSONet checkpoint
    checkpointable: ClassVar[bool] = True

    name: str | None = None

    @property
    def runs_on_followers(self) -> bool:
        """Whether a torchrun rank > 0 runs this stage: it changes the working model or trains. A stage that only
        writes an artifact has nothing for a follower to do."""
        return self.changes_model or self.trains

    def candidate_names(self) -> list[str]:
        """Names of the candidates this stage will write (unique in a recipe, checked when it loads)."""
        return [self.name or self.default_candidate] if self.default_candidate else []

    def uses_calibration(self) -> bool:
        """Whether the stage reads the recipe's calibration images (a recipe without ``calibration`` is refused at
        load, not when the stage is reached)."""
        return False

    def layer_patterns(self) -> tuple[str, list[str]]:
        """``(field path below the stage, patterns)`` of the settings that name Conv/Linear layers by module path
        or glob (``keep_float``); the preflight refuses a pattern that matches no layer. ``("", [])``: none."""
        return "", []

    def export_opset(self) -> int | None:
        """The ONNX opset this stage exports at, which the run's ``fp32`` candidate follows; None: no preference."""
        return None

    def preflight(self, shape: ModelShape) -> ModelShape:
        """Check the settings against the model shape this stage will receive, before any stage runs; raise
        :class:`SettingError` for a value that cannot work; return the shape the stage leaves (for the next)."""
        return shape


@dataclass
class Candidate:
    """An artifact a stage wrote: ``name`` is unique in the run, ``path`` lies in the staging folder, ``precision``
    the numerics it runs at (the report writes its label, ``fp32`` / ``int8``, and the whole record)."""

    name: str
    precision: Precision
    path: Path
    scheme: dict[str, Any] = field(default_factory=dict)
    # metrics of the torch model the artifact was made from (e.g. QAT's fake-quantized model), for parity
    torch_metrics: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.precision, Precision):  # free text is what this type replaced
            raise TypeError(f"candidate {self.name!r}: precision must be a murso_edge.precision.Precision")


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
    # under torchrun: this process's rank and the number of ranks. Rank 0 scores and writes; other ranks only run
    # the stages that change the model or train (``runs_on_followers``), so that DistributedDataParallel averages
    # over all of them.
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
