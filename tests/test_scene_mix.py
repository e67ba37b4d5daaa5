"""data.scene_mix: a seeded mixture of scene presets in the training and validation streams."""

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from murso_edge.data.geometry import Camera
from murso_edge.data.mixture import MixedSceneDataset
from murso_edge.data.scenes import load_scene
from murso_edge.data.synthetic import SyntheticDataset
from murso_edge.train.loop import build_data
from murso_edge.train.recipe import TrainRecipe

CAM = Camera.speed().resized(64, 40)


def _recipe(**data):
    return TrainRecipe.model_validate({"data": {"input_size": [64, 40], "scene": "broad", **data}})


def test_each_image_is_the_plain_render_of_the_scene_its_draw_picked():
    broad, v1 = load_scene("broad").scene, load_scene("v1").scene
    mix = MixedSceneDataset(5, 12, CAM, [broad, v1], [0.5, 0.5])
    picks = [mix.scene_index(i) for i in range(12)]
    assert set(picks) == {0, 1}  # both scenes occur in 12 draws (fixed seed)
    ref = {0: SyntheticDataset(5, 12, CAM, broad), 1: SyntheticDataset(5, 12, CAM, v1)}
    for i, k in enumerate(picks):
        a, b = mix[i], ref[k][i]
        assert np.array_equal(a.image, b.image) and np.allclose(a.q, b.q) and np.allclose(a.t, b.t)


def test_the_draw_follows_the_weights_and_is_a_function_of_seed_and_index():
    specs = [load_scene("broad").scene, load_scene("v1").scene]
    mix = MixedSceneDataset(7, 4000, CAM, specs, [0.8, 0.2])
    share = np.mean([mix.scene_index(i) for i in range(4000)])
    assert abs(share - 0.2) < 4 * np.sqrt(0.2 * 0.8 / 4000)
    again = MixedSceneDataset(7, 4000, CAM, specs, [0.8, 0.2])
    assert [again.scene_index(i) for i in (3999, 0, 17)] == [mix.scene_index(i) for i in (3999, 0, 17)]


def test_build_data_mixes_train_and_val_streams():
    train, _, val = build_data(_recipe(scene_mix={"v1": 0.5}, val_images=6).model_copy(update={"total_images": 50}))
    assert isinstance(train, MixedSceneDataset) and isinstance(val, MixedSceneDataset)
    assert list(train.cum) == pytest.approx([0.5, 1.0])
    assert len(val) == 6 and val.seed == 1
    plain, _, _ = build_data(_recipe())
    assert not isinstance(plain, MixedSceneDataset)


@pytest.mark.parametrize(
    "mix, words",
    [
        ({"v1": 0.0}, "in (0, 1)"),
        ({"v1": 1.0}, "in (0, 1)"),
        ({"v1": 0.6, "shift-dark": 0.5}, "sum to less than 1"),
        ({"no-such-preset": 0.3}, "no-such-preset"),
    ],
)
def test_bad_mixtures_name_the_field(mix, words):
    with pytest.raises(ValidationError) as err:
        _recipe(scene_mix=mix)
    assert "scene_mix" in str(err.value) and words in str(err.value)


def test_bad_mixture_in_a_recipe_file_is_one_line_exit_2(tmp_path):
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    recipe = tmp_path / "r.yaml"
    recipe.write_text(yaml.safe_dump({"out_dir": str(tmp_path / "o"), "data": {"scene_mix": {"v1": 1.5}}}))
    r = CliRunner().invoke(app, ["train", "--recipe", str(recipe)])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "r.yaml" in lines[0] and "scene_mix" in lines[0] and "Traceback" not in r.output
    assert not (tmp_path / "o").exists()
