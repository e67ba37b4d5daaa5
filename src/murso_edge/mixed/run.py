"""``murso-edge sensitivity --recipe R``: the sensitivity table of a recipe's input model (murso_edge.sensitivity)."""

from __future__ import annotations

from pathlib import Path

from murso_edge.errors import UserError


def sensitivity_of_recipe(recipe_path: Path, out: Path | None, plot: Path | None, n: int | None) -> list[Path]:
    """Measure the recipe model's sensitivity with its ``mixed_precision`` stage's settings (defaults without one);
    returns the files written."""
    from murso_edge.data.sources import open_dataset
    from murso_edge.model.checkpoint import load_checkpoint
    from murso_edge.pipeline.recipe import load_recipe
    from murso_edge.sensitivity import SensitivitySettings, load_images, measure, write
    from murso_edge.sensitivity import plot as draw

    recipe = load_recipe(recipe_path, [])
    stage = next((s for s in recipe.stages if s.kind == "mixed_precision"), None)
    cfg = stage.sensitivity if stage is not None else SensitivitySettings()
    if n is not None:
        cfg = cfg.model_copy(update={"n": n})
    if recipe.eval.data != "synthetic":
        raise UserError(f"{recipe_path}: field 'eval.data': sensitivity renders synthetic validation images")
    model, meta = load_checkpoint(recipe.model.path, recipe.model.bins)
    data = open_dataset("synthetic", cfg.split, meta, cfg.n, cfg.seed)
    images = load_images(data, meta.preprocessing, cfg.n)
    result = measure(model, images, cfg)
    result["model"] = recipe.model.path
    paths = write(result, out or Path(recipe.output))
    if plot is not None:
        draw(result, plot)
        paths.append(plot)
    return paths
