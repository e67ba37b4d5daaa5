"""Every shipped recipe, target profile, budget and calibration set parses against its schema."""

from pathlib import Path

import pytest

from murso_edge.budget.gate import Budget
from murso_edge.budget.targets import TargetProfile
from murso_edge.compress.calibration import CalibrationSet
from murso_edge.config import load_config
from murso_edge.errors import UserError
from murso_edge.pipeline.recipe import load_recipe
from murso_edge.train.recipe import TrainRecipe

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted((ROOT / "recipes").glob("train-*.yaml")), ids=lambda p: p.name)
def test_train_recipes_parse(path):
    assert load_config(TrainRecipe, path).total_images > 0


def test_int8_recipe_parses_and_points_at_shipped_files():
    r = load_recipe(ROOT / "recipes" / "int8.yaml")
    assert (ROOT / r.model.path).is_file() and (ROOT / r.calibration).is_file()
    assert r.eval.n >= 500 and r.model.bins == 8
    assert [s.kind for s in r.stages] == ["fold_bn", "ptq"] and r.stages[1].keep_float == ["features.0.0"]


COMPRESSION_RECIPES = sorted(p for p in (ROOT / "recipes").glob("*.yaml") if not p.name.startswith("train-"))


@pytest.mark.parametrize("path", COMPRESSION_RECIPES, ids=lambda p: p.name)
def test_compression_recipes_parse_as_v2(path):
    r = load_recipe(path)
    assert r.format_version == 2 and r.stages
    assert r.eval.n is None or r.eval.n >= 500  # every shipped figure comes from >= 500 held-out images


@pytest.mark.parametrize("path", sorted((ROOT / "recipes" / "targets").glob("*.yaml")), ids=lambda p: p.name)
def test_target_profiles_parse(path):
    t = load_config(TargetProfile, path)
    assert t.name == path.stem and "ASSUMED" in t.throughput.calibration


@pytest.mark.parametrize("path", sorted((ROOT / "recipes" / "budgets").glob("*.yaml")), ids=lambda p: p.name)
def test_budgets_parse(path):
    load_config(Budget, path)


@pytest.mark.parametrize("path", sorted((ROOT / "calibration").glob("*.yaml")), ids=lambda p: p.name)
def test_calibration_sets_parse(path):
    assert load_config(CalibrationSet, path).size > 0


def test_override_errors_name_the_field(tmp_path):
    with pytest.raises(UserError, match=r"int8.yaml: field 'stages.1.ptq.calibration.percentile'"):
        load_recipe(ROOT / "recipes" / "int8.yaml", ["stages.1.calibration.percentile=50"])
    with pytest.raises(UserError, match=r"field 'stages.7.x': '7' is not an index of a 2-item list"):
        load_recipe(ROOT / "recipes" / "int8.yaml", ["stages.7.x=1"])
    with pytest.raises(UserError, match="expected FIELD.PATH=VALUE"):
        load_recipe(ROOT / "recipes" / "int8.yaml", ["nonsense"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1,\n")
    with pytest.raises(UserError, match="not valid YAML"):
        load_recipe(bad)
    v1 = tmp_path / "v1.yaml"
    v1.write_text("quantize: {calibration: {percentile: 50}}\n")
    with pytest.raises(UserError, match=r"v1.yaml: field 'quantize.calibration.percentile'"):
        load_recipe(v1)


def test_eval_seed_must_render_held_out_images():
    """eval.seed renders other synthetic test images; seeds that render images a stage trains or calibrates on
    are refused in one line naming the field (and without echoing the whole recipe back)."""
    qat = ROOT / "recipes" / "qat-int8-pow2.yaml"
    r = load_recipe(qat, ["eval.seed=11"])
    assert r.eval.seed == 11
    for seed, what in ((20, "stage 3's fine-tuning images"), (2, "calibration"), (0, "the reference training")):
        with pytest.raises(UserError, match=rf"qat-int8-pow2.yaml: eval.seed {seed} renders {what}") as err:
            load_recipe(qat, [f"eval.seed={seed}"])
        assert "\n" not in str(err.value) and "stages" not in str(err.value)
    with pytest.raises(UserError, match=r"field 'eval': seed: only synthetic"):
        load_recipe(qat, ["eval.seed=11", "eval.data=/data/speed"])
    with pytest.raises(UserError, match=r"field 'eval.seed'"):
        load_recipe(qat, ["eval.seed=-1"])


def test_eval_seed_renders_other_images_than_the_split():
    from murso_edge.data.sources import open_dataset
    from murso_edge.model.checkpoint import load_checkpoint

    _, meta = load_checkpoint(ROOT / "models" / "reference-8bins.pt")
    a = open_dataset("synthetic", "test", meta, 2)
    b = open_dataset("synthetic", "test", meta, 2, seed=11)
    c = open_dataset("synthetic", "test", meta, 2, seed=3)  # the test split's own seed
    assert not (a[0].image == b[0].image).all()
    assert (a[0].image == c[0].image).all()
