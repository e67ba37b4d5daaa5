"""Recipe fields that can only be checked against the loaded model or this machine, checked before any stage runs.

A recipe's schema catches a bad value; these catch a good value that cannot work here (a ``keep_float`` pattern
naming no layer of this model, ``device: cuda`` without a GPU). Found at the stage, either would cost every stage
before it (minutes to hours of PTQ, fine-tuning or pruning) and, raised from deep inside a library, a traceback.
"""

from __future__ import annotations

import fnmatch
from pathlib import Path

import torch
from torch import nn

from murso_edge.errors import UserError
from murso_edge.pipeline.recipe import Recipe

# Stages after which module paths are no longer the input model's (low_rank turns `ori.1` into `ori.1` + `ori.2`):
# patterns of later stages are checked by the stage itself, against the model it receives.
RENAMING_STAGES = frozenset({"low_rank"})


def layer_paths(model: nn.Module) -> list[str]:
    """Module paths of the layers a quantizer can keep float (Conv2d, Linear)."""
    return [n for n, m in model.named_modules() if isinstance(m, (nn.Conv2d, nn.Linear))]


def _keep_float(stage) -> tuple[str, list[str]]:
    """The stage's ``keep_float`` field (its recipe path below the stage) and patterns; ``("", [])`` if none."""
    if stage.kind == "ptq":
        return "keep_float", list(stage.keep_float)
    if stage.kind == "qat":
        return "scheme.keep_float", list(stage.scheme.keep_float)
    return "", []


def check_recipe_against(recipe: Recipe, model: nn.Module, recipe_path: Path | str | None = None) -> None:
    """Raise :class:`UserError` naming the file and field for the first setting that cannot work on ``model``."""
    where = f"{recipe_path}: " if recipe_path else ""
    paths = layer_paths(model)
    renamed = False
    for i, s in enumerate(recipe.stages):
        if getattr(s, "device", "cpu") == "cuda" and not torch.cuda.is_available():
            raise UserError(f"{where}field 'stages.{i}.device': cuda was asked for but torch sees no CUDA device")
        field, patterns = _keep_float(s)
        for pat in patterns if not renamed else []:
            if not any(fnmatch.fnmatchcase(p, pat) for p in paths):
                raise UserError(
                    f"{where}field 'stages.{i}.{s.kind}.{field}': pattern {pat!r} matches no Conv/Linear layer of "
                    f"{recipe.model.path} (layers are named like {paths[0]!r}, {paths[-1]!r})"
                )
        renamed = renamed or s.kind in RENAMING_STAGES
