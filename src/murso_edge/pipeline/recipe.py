"""Recipe v2: a model, the evaluation data, an ordered list of typed stages, and an output folder.

```yaml
format_version: 2
name: int8
model: {path: models/reference-8bins.pt, bins: 8}
eval: {data: synthetic, split: test, n: 500, shift: eval-sets/shift-synthetic.yaml}
calibration: calibration/synthetic-256.yaml
stages:
  - kind: fold_bn
  - kind: ptq
    weights: {per_channel: true}
    keep_float: ["features.0.0"]
output: out/int8
```

Recipe v1 (a ``quantize:`` section instead of ``stages:``) still loads: ``compress/recipe_v1.py`` translates it to
the stage list it always meant, so ``--set quantize.calibration.method=entropy`` keeps working on old recipes.
Relative paths are taken from the current working directory (run from the project root).

This module names no stage kind: what it checks about stages (candidate names, whether ``save_model`` can save the
model they leave) each stage declares on its settings class (``pipeline/base.py``); the stage union is the
registry's (``pipeline/registry.py``), rebuilt when a stage registers later.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from murso_edge.config import _format_validation, apply_overrides, read_yaml
from murso_edge.errors import UserError
from murso_edge.export.artifacts import FP32_CANDIDATE, artifact_filename
from murso_edge.pipeline import registry
from murso_edge.pipeline.shift import ShiftList

RECIPE_VERSION = 2
REFERENCE_MODEL = "models/reference-8bins.pt"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ModelRef(_Strict):
    path: str = REFERENCE_MODEL
    bins: int | None | Literal["any"] = "any"  # when set, the checkpoint must have this many bins


class EvalData(_Strict):
    data: str = "synthetic"  # or a SPEED / SPEED+ root
    split: str = "test"
    n: int | None = Field(500, ge=1)  # synthetic: images; SPEED: first n (None = all)
    batch_size: int = Field(32, ge=1)
    # synthetic only: render this seed instead of the split's own (test 3), for figures on images nobody chose
    seed: int | None = Field(None, ge=0)
    # shifted sets every model is also scored on (scene presets, SPEED / SPEED+ folders): pipeline/shift.py
    shift: ShiftList = None
    # score the torch model after each stage that changes it (report.json stages[].metrics); false skips those
    # evaluations (one per pruning stage, each as long as the baseline's) and keeps every candidate's figure
    after_stages: bool = True

    @model_validator(mode="after")
    def _seed_is_synthetic(self) -> EvalData:
        if self.seed is not None and self.data != "synthetic":
            raise ValueError("seed: only synthetic evaluation data is rendered from a seed")
        return self


class LatencySettings(_Strict):
    runs: int = Field(30, ge=30)
    warmup: int = Field(5, ge=0)
    threads: int = Field(1, ge=1)


class Recipe(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    format_version: Literal[2] = 2
    name: str = "int8"
    seed: int = 0
    model: ModelRef = ModelRef()
    eval: EvalData = EvalData()
    calibration: str | None = "calibration/synthetic-256.yaml"
    stages: list[registry.stage_union()] = Field(min_length=1)  # type: ignore[valid-type]
    latency: LatencySettings = LatencySettings()
    output: str = "out/int8"
    # also write the final working model as a weights-only checkpoint (``model.pt``, format v2: a pruned or
    # fine-tuned float model that later recipes can start from)
    save_model: bool = False
    # the candidate the report's top-level figures describe (and gate / export take by default); None: the last
    # candidate a stage wrote (fp32 when no stage writes one)
    final: str | None = None

    @model_validator(mode="after")
    def _candidates_are_unique_and_final_is_one(self) -> Recipe:
        """Two candidates of one run may not share a name (nor a file); refused here, before any work."""
        owner = {FP32_CANDIDATE: "the float model's candidate"}
        for i, s in enumerate(self.stages):
            for name in s.candidate_names():
                try:
                    artifact_filename(name)
                except ValueError as exc:
                    raise ValueError(f"field 'stages.{i}.name': {exc}") from None
                if name in owner:
                    raise ValueError(
                        f"field 'stages.{i}.name': candidate name {name!r} is already {owner[name]}; give this stage "
                        "another 'name'"
                    )
                owner[name] = f"stage {i}'s ({s.kind})"
        if self.final is not None and self.final not in owner:
            raise ValueError(
                f"field 'final': {self.final!r} is not a candidate of this recipe (candidates: {sorted(owner)})"
            )
        return self

    @model_validator(mode="after")
    def _eval_images_are_held_out(self) -> Recipe:
        seed = self.eval.seed
        if seed is None:
            return self
        from murso_edge.pipeline.shift import held_out_seeds

        taken = held_out_seeds(self)  # the shift sets' rule: training, calibration (its file's seed) and fine-tuning
        if seed in taken:
            raise ValueError(f"eval.seed {seed} renders {taken[seed]}: evaluation images must be held out")
        return self

    @model_validator(mode="after")
    def _calibration_where_a_stage_reads_it(self) -> Recipe:
        if self.calibration is None:
            for i, s in enumerate(self.stages):
                if s.uses_calibration():
                    raise ValueError(
                        f"field 'calibration': stage {i} ({s.kind}) reads calibration images, and the recipe sets "
                        "none (calibration: null)"
                    )
        return self

    @model_validator(mode="after")
    def _saved_model_must_load(self) -> Recipe:
        unsaveable = [s.kind for s in self.stages if not s.checkpointable]
        if self.save_model and unsaveable:
            raise ValueError(
                "save_model writes a model that must load as a Mobile-URSONet: leave "
                f"{' and '.join(dict.fromkeys(unsaveable))} to the recipe that quantizes it"
            )
        return self


def _rebuild_stage_union() -> None:
    """A stage registered after this module was imported (a plug-in, a test's toy stage) becomes parseable."""
    Recipe.model_fields["stages"].annotation = list[registry.stage_union()]  # type: ignore[valid-type]
    Recipe.model_rebuild(force=True)


registry.on_register(_rebuild_stage_union)


def _translate_v1(data: dict[str, Any], path: str) -> dict[str, Any]:
    if "stages" in data:
        raise UserError(f"{path}: field 'quantize': a recipe has either 'stages' (v2) or 'quantize' (v1), not both")
    out = {k: v for k, v in data.items() if k != "quantize"}
    quantize = data.get("quantize") or {}
    if not isinstance(quantize, dict):
        raise UserError(f"{path}: field 'quantize': expected a mapping")
    from murso_edge.compress.recipe_v1 import v1_to_stages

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
