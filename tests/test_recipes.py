"""Every shipped recipe, target profile, budget and calibration set parses against its schema, to what its file
says (the raw YAML is the reference: no field dropped, renamed or defaulted over), and points at shipped files."""

import functools
import math
from pathlib import Path

import pytest
import yaml

from murso_edge.budget.gate import Budget
from murso_edge.budget.targets import TargetProfile
from murso_edge.compress.calibration import CalibrationSet
from murso_edge.config import load_config
from murso_edge.errors import UserError
from murso_edge.pipeline.recipe import load_recipe
from murso_edge.train.recipe import TrainRecipe

ROOT = Path(__file__).resolve().parents[1]


def _kept(written, parsed, where: str = "") -> list[str]:
    """Where a value ``written`` in a YAML file differs from what the schema ``parsed`` it into (JSON dump); YAML 1.1
    reads ``1e-5`` as a string, which pydantic then reads as the number."""
    if isinstance(written, dict):
        if not isinstance(parsed, dict):
            return [f"{where}: {parsed!r} is not a mapping"]
        missing = [f"{where}.{k}: dropped" for k in written if k not in parsed]
        return missing + [d for k, v in written.items() if k in parsed for d in _kept(v, parsed[k], f"{where}.{k}")]
    if isinstance(written, list):
        if not isinstance(parsed, list) or len(parsed) != len(written):
            return [f"{where}: {written!r} parsed as {parsed!r}"]
        return [d for i, (w, p) in enumerate(zip(written, parsed)) for d in _kept(w, p, f"{where}.{i}")]
    if isinstance(written, bool) or isinstance(parsed, bool):
        same = type(written) is type(parsed) and written == parsed
    elif isinstance(parsed, (int, float)):
        try:
            same = math.isclose(float(written), float(parsed), rel_tol=1e-12)
        except (TypeError, ValueError):
            same = False
    else:
        same = written == parsed
    return [] if same else [f"{where}: {written!r} parsed as {parsed!r}"]


def test_kept_finds_a_dropped_or_changed_field():
    assert _kept({"a": {"b": 1, "c": [1, 2]}, "lr": "1e-5"}, {"a": {"b": 1.0, "c": [1, 2], "d": 0}, "lr": 1e-5}) == []
    assert _kept({"a": {"b": 1}}, {"a": {}}) == [".a.b: dropped"]
    assert _kept({"a": [1, 2]}, {"a": [1, 3]}) == [".a.1: 2 parsed as 3"]
    assert _kept({"a": True}, {"a": 1}) == [".a: True parsed as 1"]


@functools.cache
def _checkpoint_bins(path: str) -> int:
    """The bins a shipped checkpoint declares, read from its metadata (memory-mapped: no weights are read)."""
    import torch

    return torch.load(ROOT / path, mmap=True, weights_only=True, map_location="cpu")["meta"]["model"]["bins"]


@pytest.mark.parametrize("path", sorted((ROOT / "recipes").glob("train-*.yaml")), ids=lambda p: p.name)
def test_train_recipes_parse(path):
    r = load_config(TrainRecipe, path)
    written = yaml.safe_load(path.read_text())
    scene = written.get("data", {}).get("scene")
    if isinstance(scene, str):  # a preset name stands for the preset file's fields (read here from the file itself)
        from murso_edge.data.scenes import load_scene

        fields = load_scene(scene).scene.model_dump(mode="json")
        assert fields != type(r.data.scene)().model_dump(mode="json"), "a named preset should differ from v1"
        written["data"]["scene"] = fields
    assert _kept(written, r.model_dump(mode="json")) == []
    assert r.total_images >= r.batch_size and r.val_every_images <= r.total_images


def test_int8_recipe_parses_and_points_at_shipped_files():
    r = load_recipe(ROOT / "recipes" / "int8.yaml")
    assert (ROOT / r.model.path).is_file() and (ROOT / r.calibration).is_file()
    assert r.eval.n >= 500 and r.model.bins == 8
    assert [s.kind for s in r.stages] == ["fold_bn", "ptq"] and r.stages[1].keep_float == ["features.0.0"]


COMPRESSION_RECIPES = sorted(p for p in (ROOT / "recipes").glob("*.yaml") if not p.name.startswith("train-"))


@pytest.mark.parametrize("path", COMPRESSION_RECIPES, ids=lambda p: p.name)
def test_compression_recipes_parse_as_v2(path):
    """Written as v2 (not translated from v1), parsed to the stage list the file gives with every field it sets,
    reading a shipped model with the bins it claims and a shipped calibration set."""
    raw = yaml.safe_load(path.read_text())
    r = load_recipe(path)
    assert raw.get("format_version") == 2 and "quantize" not in raw
    assert [s.kind for s in r.stages] == [s["kind"] for s in raw["stages"]]
    assert _kept(raw, r.model_dump(mode="json")) == []
    assert (ROOT / r.model.path).is_file() and (r.calibration is None or (ROOT / r.calibration).is_file())
    if r.model.bins != "any":
        assert _checkpoint_bins(r.model.path) == r.model.bins
    assert r.eval.n is None or r.eval.n >= 500  # every shipped figure comes from >= 500 held-out images


@pytest.mark.parametrize("path", sorted((ROOT / "recipes" / "targets").glob("*.yaml")), ids=lambda p: p.name)
def test_target_profiles_parse(path):
    t = load_config(TargetProfile, path)
    assert t.name == path.stem and "ASSUMED" in t.throughput.calibration


TARGETS = sorted((ROOT / "recipes" / "targets").glob("*.yaml"))


@pytest.mark.parametrize("path", sorted((ROOT / "recipes" / "budgets").glob("*.yaml")), ids=lambda p: p.name)
def test_budgets_parse(path):
    """Each shipped target's limits are the file's defaults with that target's overrides on top; overrides name
    shipped targets (a misspelt one would silently never apply) and memory limits name memories every target has."""
    raw = yaml.safe_load(path.read_text())
    b = load_config(Budget, path)
    assert set(raw.get("targets", {})) <= {t.stem for t in TARGETS}
    for t in TARGETS:
        want = {**raw["defaults"], **raw.get("targets", {}).get(t.stem, {})}
        limits = b.limits_for(t.stem).model_dump()
        assert {k: limits[k] for k in want} == want and all(limits[k] is None for k in limits.keys() - want)
        profile = load_config(TargetProfile, t)
        for v in limits.values():
            if isinstance(v, str):
                assert profile.memory(v) > 0


@pytest.mark.parametrize("path", sorted((ROOT / "calibration").glob("*.yaml")), ids=lambda p: p.name)
def test_calibration_sets_parse(path):
    raw = yaml.safe_load(path.read_text())
    c = load_config(CalibrationSet, path)
    assert _kept(raw, c.model_dump(mode="json")) == []
    assert c.size == (raw["n"] if raw["kind"] == "synthetic" else len(raw["files"])) > 0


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


def test_eval_seed_renders_other_images_than_the_split(tiny_checkpoint):
    from murso_edge.data.sources import open_dataset
    from murso_edge.model.checkpoint import load_checkpoint

    _, meta = load_checkpoint(tiny_checkpoint)
    a = open_dataset("synthetic", "test", meta, 2)
    b = open_dataset("synthetic", "test", meta, 2, seed=11)
    c = open_dataset("synthetic", "test", meta, 2, seed=3)  # the test split's own seed
    assert not (a[0].image == b[0].image).all()
    assert (a[0].image == c[0].image).all()
