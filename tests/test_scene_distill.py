"""Learning without forgetting over a scene mixture: a teacher distils only the images of its own scene, and a
mixed scene may have its own augmentation (recipes/train-lwf-*.yaml, issue 25)."""

import numpy as np
import pytest
import torch
import yaml
from pydantic import ValidationError

from murso_edge.data.augment import AugmentSpec, augment
from murso_edge.data.geometry import Camera
from murso_edge.data.preprocess import to_input
from murso_edge.model.checkpoint import Preprocessing
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.train.engine import FitRun, Teacher, fit
from murso_edge.train.loop import TrainStream, build_data
from murso_edge.train.losses import DistillSettings, distill_loss
from murso_edge.train.recipe import TrainRecipe

CAM = Camera.speed().resized(64, 40)
PRE = Preprocessing(input_width=64, input_height=40)
STYLE = AugmentSpec(
    rotate_probability=0.0, blur_probability=0.0, jitter_probability=0.0, randconv_probability=1.0,
    fourier_probability=0.0, histogram_probability=1.0,
)  # fmt: skip
PLAIN = AugmentSpec(rotate_probability=0.0, blur_probability=0.0, jitter_probability=0.0)


def _recipe(**top):
    data = {"input_size": [64, 40], "scene": "broad", "scene_mix": {"v1": 0.5}, "val_images": 4, **top.pop("data", {})}
    return TrainRecipe.model_validate({"data": data, "total_images": 16, **top})


def test_weights_select_images_the_hand_way():
    """KL + L1 per image by hand: weights (1, 0, 1) give (kl0 + kl2 + l1_0 + l1_2) / 3, the unweighted form the
    mean of all three."""
    torch.manual_seed(0)
    s_pos, t_pos = torch.randn(3, 3), torch.randn(3, 3)
    s_ori, t_ori = torch.randn(3, 5), torch.randn(3, 5)
    cfg = MobileURSONet(bins=None).config  # regression head: L1 on the 4 outputs, no bin grid needed
    l1 = (s_pos - t_pos).abs().mean(1)
    settings = DistillSettings(ori_weight=0.0)  # position term only for the regression config
    w = torch.tensor([1.0, 0.0, 1.0])
    got = distill_loss(settings, (s_pos, s_ori), (t_pos, t_ori), cfg, cfg, weights=w)
    assert float(got) == pytest.approx(float((l1[0] + l1[2]) / 3), rel=1e-6)
    assert float(distill_loss(settings, (s_pos, s_ori), (t_pos, t_ori), cfg, cfg)) == pytest.approx(float(l1.mean()))
    bins8 = MobileURSONet(bins=2).config  # 2^3 = 8 bins
    s8, t8 = torch.randn(3, 8), torch.randn(3, 8)
    pt8, ps8 = torch.softmax(t8, 1), torch.softmax(s8, 1)
    kl = (pt8 * (pt8.log() - ps8.log())).sum(1)
    only_kl = DistillSettings(pos_weight=0.0)
    got = distill_loss(only_kl, (s_pos, s8), (t_pos, t8), bins8, bins8, weights=w)
    assert float(got) == pytest.approx(float((kl[0] + kl[2]) / 3), rel=1e-5)


def test_stream_carries_the_scene_and_its_own_augmentation():
    train, cam, _ = build_data(_recipe())
    stream = TrainStream(0, 16, STYLE, PRE, train, cam, scene_augment={1: PLAIN})
    picks = [train.scene_index(i) for i in range(16)]
    assert set(picks) == {0, 1}
    for i, k in enumerate(picks):
        x, q, t, scene = stream[i]
        assert int(scene) == k
        s = train[i]
        rng = np.random.default_rng([0, i, 7])
        img, _, _ = augment(s.image, s.q, s.t, cam, PLAIN if k == 1 else STYLE, rng)
        assert np.array_equal(x.numpy(), to_input(img, PRE))  # v1 images unstyled, broad ones styled
    plain_stream = TrainStream(0, 16, STYLE, PRE, build_data(_recipe(data={"scene_mix": {}}))[0], cam)
    assert len(plain_stream[0]) == 3  # a single-scene stream keeps its three items


def test_a_teacher_of_one_scene_leaves_the_other_scenes_images_alone():
    """Label weight 0, plain SGD: a step on a batch with no image of the teacher's scene changes nothing; with one
    it moves the weights."""
    torch.manual_seed(0)
    student, teacher_m = MobileURSONet(bins=2, width_mult=0.25), MobileURSONet(bins=2, width_mult=0.25)
    x = torch.randn(4, 3, 40, 64)
    q = torch.nn.functional.normalize(torch.randn(4, 4), dim=1)
    t = torch.tensor([[0.0, 0.0, 8.0]]).repeat(4, 1)

    def run(groups):
        m = MobileURSONet(bins=2, width_mult=0.25)
        m.load_state_dict(student.state_dict())
        for mod in m.modules():  # BatchNorm statistics would move even without a gradient
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.momentum = 0.0
        data = list(zip(x, q, t, torch.tensor(groups), strict=True))
        opt = torch.optim.SGD(m.parameters(), lr=0.1)
        teacher = Teacher(teacher_m, teacher_m.config, DistillSettings(label_weight=0.0), group=1)
        fit(m, data, opt, lambda _: 0.1, FitRun(head=m.config, total_images=4, batch_size=4), teacher=teacher)
        before = dict(student.named_parameters())
        return max(float((p - before[n]).abs().max().detach()) for n, p in m.named_parameters())

    assert run([0, 0, 0, 0]) == 0.0
    assert run([0, 1, 0, 0]) > 1e-6


@pytest.mark.parametrize(
    "top, words",
    [
        ({"distill": {"from_model": "m.pt", "scene": "shift-dark"}}, "field 'distill.scene'"),
        ({"data": {"scene_augment": {"shift-dark": {}}}}, "scene_augment"),
        ({"distill": {"from_model": "m.pt", "scene": "v1", "settings": {"temperature": 0}}}, "temperature"),
    ],
)
def test_bad_distill_settings_name_the_field(top, words):
    with pytest.raises(ValidationError) as err:
        _recipe(**top)
    assert words in str(err.value)


def test_a_missing_teacher_is_one_line_exit_2_and_nothing_trained(tmp_path):
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    recipe = tmp_path / "r.yaml"
    body = {
        "out_dir": str(tmp_path / "o"), "total_images": 16, "batch_size": 8,
        "model": {"bins": 2, "width_mult": 0.25},
        "data": {"input_size": [64, 40], "scene": "broad", "scene_mix": {"v1": 0.5}, "val_images": 2},
        "distill": {"from_model": str(tmp_path / "teacher.pt"), "scene": "v1"},
    }  # fmt: skip
    recipe.write_text(yaml.safe_dump(body))
    r = CliRunner().invoke(app, ["train", "--recipe", str(recipe)])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "teacher.pt" in lines[0] and "Traceback" not in r.output
    assert "field 'distill.from_model'" in lines[0]
    assert not (tmp_path / "o" / "model.pt").exists() and not (tmp_path / "o" / "last.pt").exists()


def test_a_missing_warm_start_names_the_recipe_field(tmp_path):
    from typer.testing import CliRunner

    from murso_edge.cli.main import app

    recipe = tmp_path / "r.yaml"
    body = {
        "out_dir": str(tmp_path / "o"), "total_images": 16, "batch_size": 8,
        "model": {"bins": 2, "width_mult": 0.25}, "data": {"input_size": [64, 40], "val_images": 2},
        "init": {"from_model": str(tmp_path / "start.pt"), "orientation_head": "copy"},
    }  # fmt: skip
    recipe.write_text(yaml.safe_dump(body))
    r = CliRunner().invoke(app, ["train", "--recipe", str(recipe)])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert "field 'init.from_model'" in lines[0] and "start.pt" in lines[0]
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
