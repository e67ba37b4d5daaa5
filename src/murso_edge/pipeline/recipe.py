"""Recipe v2: a model, the evaluation data, an ordered list of typed stages, and an output folder.

```yaml
format_version: 2
name: int8
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 500}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: ptq
    weights: {per_channel: true}
    keep_float: ["features.0.0"]
output: out/int8
```

Recipe v1 (a ``quantize:`` section instead of ``stages:``) still loads: it is translated to the stage list it always
meant, fold_bn -> [equalize] -> [bias_correction] -> ptq, so ``--set quantize.calibration.method=entropy`` keeps
working on old recipes. Relative paths are taken from the current working directory (run from the project root).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from murso_edge.compress.recipe import EvalData, LatencySettings, ModelRef, QuantizeSettings
from murso_edge.config import _format_validation, apply_overrides, read_yaml
from murso_edge.errors import UserError
from murso_edge.pipeline.registry import StageConfig

RECIPE_VERSION = 2


class Recipe(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format_version: Literal[2] = 2
    name: str = "int8"
    seed: int = 0
    model: ModelRef = ModelRef()
    eval: EvalData = EvalData()
    calibration: str | None = "calibration/synthetic-256.yaml"
    stages: list[StageConfig] = Field(min_length=1)
    latency: LatencySettings = LatencySettings()
    output: str = "out/int8"
    # also write the final working model as a weights-only checkpoint (``model.pt``, format v2: a pruned or
    # fine-tuned float model that later recipes can start from)
    save_model: bool = False
    # the candidate the report's top-level figures describe (and gate / export take by default); None: the last
    # candidate a stage wrote (fp32 when no stage writes one)
    final: str | None = None

    @model_validator(mode="after")
    def _final_is_a_candidate(self) -> Recipe:
        if self.final is None:
            return self
        defaults = {"ptq": "int8", "qat": "qat"}
        names = {"fp32"} | {s.name or defaults[s.kind] for s in self.stages if s.kind in defaults}
        if self.final not in names:
            raise ValueError(f"{self.final!r} is not a candidate of this recipe (candidates: {sorted(names)})")
        return self

    @model_validator(mode="after")
    def _eval_images_are_held_out(self) -> Recipe:
        seed = self.eval.seed
        if seed is None:
            return self
        from murso_edge.data.synthetic import SPLIT_SEEDS

        taken = {SPLIT_SEEDS["train"]: "the reference training stream", SPLIT_SEEDS["calib"]: "calibration"}
        for i, s in enumerate(self.stages):
            data = getattr(s, "data", None)
            if data is not None and hasattr(data, "train_seed"):
                taken.setdefault(data.train_seed, f"stage {i}'s fine-tuning images")
        if seed in taken:
            raise ValueError(f"eval.seed {seed} renders {taken[seed]}: evaluation images must be held out")
        return self

    @model_validator(mode="after")
    def _saved_model_must_load(self) -> Recipe:
        if self.save_model and any(s.kind in ("fold_bn", "equalize") for s in self.stages):
            raise ValueError(
                "save_model writes a model that must load as a Mobile-URSONet: leave fold_bn and "
                "equalize to the recipe that quantizes it"
            )
        return self


def v1_to_stages(quantize: dict[str, Any]) -> list[dict[str, Any]]:
    """The stage list a v1 ``quantize:`` section stands for (validated as v1 first, so its errors read as before)."""
    q = QuantizeSettings.model_validate(quantize)
    stages: list[dict[str, Any]] = [{"kind": "fold_bn"}]
    if q.equalize.enabled:
        stages.append({"kind": "equalize", "iterations": q.equalize.iterations, "relu6": "to_relu"})
    if q.bias_correction:
        stages.append(
            {"kind": "bias_correction", "per_channel": q.weights.per_channel, "batch_size": q.calibration.batch_size}
        )
    stages.append(
        {
            "kind": "ptq",
            "name": "int8",
            "weights": q.weights.model_dump(),
            "activations": q.activations.model_dump(),
            "calibration": q.calibration.model_dump(),
            "float_head_outputs": q.float_head_outputs,
            "keep_float": list(q.keep_float),
            "opset": q.opset,
        }
    )
    return stages


def _translate_v1(data: dict[str, Any], path: str) -> dict[str, Any]:
    if "stages" in data:
        raise UserError(f"{path}: field 'quantize': a recipe has either 'stages' (v2) or 'quantize' (v1), not both")
    out = {k: v for k, v in data.items() if k != "quantize"}
    quantize = data.get("quantize") or {}
    if not isinstance(quantize, dict):
        raise UserError(f"{path}: field 'quantize': expected a mapping")
    try:
        out["stages"] = v1_to_stages(quantize)
    except ValidationError as err:
        msg = _format_validation(path, err)
        raise UserError(msg.replace("field '", "field 'quantize.", 1)) from None
    out.setdefault("format_version", RECIPE_VERSION)
    return out


def load_recipe(path: Path | str, overrides: list[str] | None = None) -> Recipe:
    """Parse a v1 or v2 recipe (plus ``--set`` overrides, list items by index: ``stages.1.calibration.method``)."""
    data = apply_overrides(read_yaml(path), overrides or [], str(path))
    version = data.get("format_version", 1 if "stages" not in data else RECIPE_VERSION)
    if version not in (1, RECIPE_VERSION):
        raise UserError(f"{path}: field 'format_version': {version!r} is not 1 or {RECIPE_VERSION}")
    if version == 1 or "quantize" in data:
        data = _translate_v1({k: v for k, v in data.items() if k != "format_version"}, str(path))
    try:
        return Recipe.model_validate(data)
    except ValidationError as err:
        raise UserError(_format_validation(path, err)) from None


def input_paths(recipe: Recipe, recipe_path: Path | str | None = None) -> list[Path]:
    """Files and folders the run reads: an output may neither equal nor contain nor lie inside any of them."""
    paths = [Path(recipe.model.path)]
    if recipe.calibration:
        paths.append(Path(recipe.calibration))
    if recipe.eval.data != "synthetic":
        paths.append(Path(recipe.eval.data))
    if recipe_path is not None:
        paths.append(Path(recipe_path))
    return paths
