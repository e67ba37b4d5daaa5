"""recipes/robustness/*.yaml are copies of shipped recipes pointed at the broad and robust models (recipes have no
include): each must stay the shipped recipe with only model.path, name and output changed, so a row of
docs/robustness.md's compression tables is the shipped recipe's figure on the new model, and the copy cannot drift."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
COPIES = {
    "int8-broad-8bins.yaml": ("int8.yaml", "models/broad-8bins.pt"),
    "qat-int8-broad-8bins.yaml": ("qat-int8.yaml", "models/broad-8bins.pt"),
    "qat-int8-per-tensor-broad-8bins.yaml": ("qat-int8-per-tensor.yaml", "models/broad-8bins.pt"),
    "qat-int8-pow2-broad-8bins.yaml": ("qat-int8-pow2.yaml", "models/broad-8bins.pt"),
    "prune-broad-16bins.yaml": ("prune-16bins.yaml", "models/broad-16bins.pt"),
    "int8-broad-16bins-pruned.yaml": ("int8-16bins-pruned.yaml", "out/robustness/prune-broad-16bins/model.pt"),
}
# the same recipes on the released learning-without-forgetting models (models/robust-*)
BROAD = dict(COPIES)
COPIES |= {k.replace("broad", "robust"): (orig, m.replace("broad", "robust")) for k, (orig, m) in BROAD.items()}
# and on the second robust release (models/robust2-*: the LwF rounds that meet the v1 aims)
COPIES |= {k.replace("broad", "robust2"): (orig, m.replace("broad", "robust2")) for k, (orig, m) in BROAD.items()}


def test_every_robustness_recipe_is_listed():
    assert sorted(p.name for p in (ROOT / "recipes" / "robustness").glob("*.yaml")) == sorted(COPIES)


@pytest.mark.parametrize("name", sorted(COPIES))
def test_copy_differs_from_the_shipped_recipe_in_model_name_and_output_only(name):
    shipped_name, model = COPIES[name]
    copy = yaml.safe_load((ROOT / "recipes" / "robustness" / name).read_text())
    shipped = yaml.safe_load((ROOT / "recipes" / shipped_name).read_text())
    stem = name.removesuffix(".yaml")
    assert copy["model"] == {**shipped["model"], "path": model}
    assert copy["name"] == stem and copy["output"] == f"out/robustness/{stem}"
    rest = {k: v for k, v in copy.items() if k not in ("model", "name", "output")}
    assert rest == {k: v for k, v in shipped.items() if k not in ("model", "name", "output")}


@pytest.mark.parametrize("model", ["broad", "robust", "robust2"])
def test_pruned_int8_copy_reads_what_the_prune_copy_saves(model):
    prune = yaml.safe_load((ROOT / "recipes" / "robustness" / f"prune-{model}-16bins.yaml").read_text())
    int8 = yaml.safe_load((ROOT / "recipes" / "robustness" / f"int8-{model}-16bins-pruned.yaml").read_text())
    assert prune["save_model"] is True
    assert int8["model"]["path"] == f"{prune['output']}/model.pt"
    assert int8["model"]["bins"] == prune["model"]["bins"] == 16


@pytest.mark.parametrize("name", sorted(COPIES))
def test_copy_parses(name):
    from murso_edge.pipeline.recipe import load_recipe

    r = load_recipe(ROOT / "recipes" / "robustness" / name)
    assert r.eval.shift is not None and r.eval.n >= 500


def test_stem_ablation_starts_as_the_per_tensor_qat_recipe():
    """Its ``ptq-per-tensor`` twin must be the QAT recipe's (docs/robustness.md compares them as one artifact)."""
    path = ROOT / "recipes" / "robustness" / "ablation" / "stem-per-tensor-broad-8bins.yaml"
    abl = yaml.safe_load(path.read_text())
    qat = yaml.safe_load((ROOT / "recipes" / "qat-int8-per-tensor.yaml").read_text())
    assert abl["stages"][:3] == qat["stages"][:3] and abl["calibration"] == qat["calibration"]
    assert abl["model"] == {**qat["model"], "path": "models/broad-8bins.pt"} and abl["seed"] == qat["seed"]
    from murso_edge.pipeline.recipe import load_recipe

    r = load_recipe(path)
    assert [s.keep_float for s in r.stages[2:]] == [[], ["features.0.0"], []]


def test_distill_only_prune_ablation_changes_only_the_finetunes_labels_and_batchnorm():
    """docs/robustness.md compares it with the robust2 prune copy: only the fine-tune's label weight and BatchNorm."""
    abl = yaml.safe_load((ROOT / "recipes/robustness/ablation/prune-robust2-16bins-distill-only.yaml").read_text())
    copy = yaml.safe_load((ROOT / "recipes/robustness/prune-robust2-16bins.yaml").read_text())
    ft_abl, ft_copy = abl["stages"][2], copy["stages"][2]
    assert ft_abl.pop("freeze_bn_after_images") == 0 and "freeze_bn_after_images" not in ft_copy
    assert ft_abl["distill"].pop("label_weight") == 0.0 and ft_copy["distill"].pop("label_weight") == 1.0
    assert ft_abl == ft_copy and abl["stages"][:2] == copy["stages"][:2]
    rest = {k: v for k, v in abl.items() if k not in ("stages", "name", "output")}
    assert rest == {k: v for k, v in copy.items() if k not in ("stages", "name", "output")}
    from murso_edge.pipeline.recipe import load_recipe

    ft = load_recipe(ROOT / "recipes/robustness/ablation/prune-robust2-16bins-distill-only.yaml").stages[2]
    assert ft.freeze_bn_after_images == 0 and ft.distill.label_weight == 0.0
