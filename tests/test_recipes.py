"""Every shipped recipe, target profile, budget and calibration set parses against its schema."""

from pathlib import Path

import pytest

from murso_edge.budget.gate import Budget
from murso_edge.budget.targets import TargetProfile
from murso_edge.compress.calibration import CalibrationSet
from murso_edge.compress.recipe import QuantizeRecipe
from murso_edge.config import load_config
from murso_edge.errors import UserError
from murso_edge.train.recipe import TrainRecipe

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted((ROOT / "recipes").glob("train-*.yaml")), ids=lambda p: p.name)
def test_train_recipes_parse(path):
    assert load_config(TrainRecipe, path).total_images > 0


def test_int8_recipe_parses_and_points_at_shipped_files():
    r = load_config(QuantizeRecipe, ROOT / "recipes" / "int8.yaml")
    assert (ROOT / r.model.path).is_file() and (ROOT / r.calibration).is_file()
    assert r.eval.n >= 500 and r.model.bins == 8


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
    with pytest.raises(UserError, match=r"int8.yaml: field 'quantize.calibration.percentile'"):
        load_config(QuantizeRecipe, ROOT / "recipes" / "int8.yaml", ["quantize.calibration.percentile=50"])
    with pytest.raises(UserError, match="expected FIELD.PATH=VALUE"):
        load_config(QuantizeRecipe, ROOT / "recipes" / "int8.yaml", ["nonsense"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1,\n")
    with pytest.raises(UserError, match="not valid YAML"):
        load_config(QuantizeRecipe, bad)
