"""Recipe fields that can only be checked against the loaded model or this machine, checked before any stage runs.

A recipe's schema catches a bad value; these catch a good value that cannot work here (a ``keep_float`` pattern
naming no layer of this model, a ``low_rank`` rank above the head's, ``device: cuda`` without a GPU). Found at the
stage, either would cost every stage before it (minutes to hours of PTQ, fine-tuning or pruning) and, raised from
deep inside a library, a traceback.

Generic: each stage declares what to check (``pipeline/base.py``): its layer-pattern fields (``layer_patterns``),
whether it renames layers, and its own ``preflight`` hook, which checks its settings against the model shape it
will receive and returns the shape it leaves, so the shape is tracked through the stages symbolically.
"""

from __future__ import annotations

import fnmatch
from pathlib import Path

import torch
from torch import nn

from murso_edge.errors import UserError
from murso_edge.pipeline.base import ModelShape, SettingError
from murso_edge.pipeline.recipe import Recipe


def layer_paths(model: nn.Module) -> list[str]:
    """Module paths of the layers a quantizer can keep float (Conv2d, Linear)."""
    return [n for n, m in model.named_modules() if isinstance(m, (nn.Conv2d, nn.Linear))]


def check_recipe_against(recipe: Recipe, model: nn.Module, recipe_path: Path | str | None = None) -> None:
    """Raise :class:`UserError` naming the file and field for the first setting that cannot work on ``model``."""
    where = f"{recipe_path}: " if recipe_path else ""
    shape = ModelShape.of(model)
    for i, s in enumerate(recipe.stages):
        if getattr(s, "device", "cpu") == "cuda" and not torch.cuda.is_available():
            raise UserError(f"{where}field 'stages.{i}.device': cuda was asked for but torch sees no CUDA device")
        field, patterns = s.layer_patterns()
        paths = shape.layers
        for pat in patterns if paths else []:
            if not any(fnmatch.fnmatchcase(p, pat) for p in paths):
                raise UserError(
                    f"{where}field 'stages.{i}.{s.kind}.{field}': pattern {pat!r} matches no Conv/Linear layer of "
                    f"{recipe.model.path} (layers are named like {paths[0]!r}, {paths[-1]!r})"
                )
        try:
            shape = s.preflight(shape)
        except SettingError as exc:
            path = ".".join(p for p in (f"stages.{i}", s.kind, exc.field) if p)
            raise UserError(f"{where}field '{path}': {exc}") from None
        if s.renames_layers:
            shape = shape.but(layers=None)
