"""Every stage kind a recipe may name: its typed settings and the function that runs it.

The recipe's ``stages:`` list is a pydantic discriminated union built from this table, so an unknown ``kind`` or an
unknown field of a known kind fails with one line naming the file and the field.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, Union

from pydantic import Field

from murso_edge.compress import stages as post_training
from murso_edge.pipeline.base import StageSettings
from murso_edge.prune.stage import STAGES as PRUNE_STAGES
from murso_edge.qat.stage import STAGES as QAT_STAGES
from murso_edge.train import finetune

StageFn = Callable[..., Any]

STAGES: dict[str, tuple[type[StageSettings], StageFn]] = {
    "fold_bn": (post_training.FoldBnSettings, post_training.run_fold_bn),
    "equalize": (post_training.EqualizeSettings, post_training.run_equalize),
    "bias_correction": (post_training.BiasCorrectionSettings, post_training.run_bias_correction),
    "ptq": (post_training.PtqSettings, post_training.run_ptq),
    "finetune": (finetune.FinetuneSettings, finetune.run_finetune),
    **PRUNE_STAGES,
    **QAT_STAGES,
}


# Under torchrun, ranks other than 0 follow the stages only to take part in training; a stage that writes an
# artifact without training (and leaves the working model as it is) has nothing for them to do.
FOLLOWER_SKIPS = frozenset({"ptq"})

StageConfig = Annotated[Union[tuple(cls for cls, _ in STAGES.values())], Field(discriminator="kind")]  # noqa: UP007


def stage_function(kind: str) -> StageFn:
    return STAGES[kind][1]
