"""Backbone channel pruning (``prune_channels``): the hidden channels of inverted residual blocks, cut for real
(parameter counts by hand), exact where a channel carried nothing, mean-preserving with compensation, and the
pruned shape surviving checkpoints (format v3), plain state_dicts, ONNX and the recipe's bad-input rules."""

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from pydantic import ValidationError

from murso_edge.data.geometry import Camera
from murso_edge.data.synthetic import SyntheticDataset
from murso_edge.export.onnx_graph import export_onnx
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, load_checkpoint, save_checkpoint
from murso_edge.model.mobilenet_v2 import default_hidden_channels
from murso_edge.model.ursonet import MobileURSONet, count_parameters
from murso_edge.pipeline.base import StageContext
from murso_edge.prune.channels import channel_importance, hidden_stats, prune_hidden
from murso_edge.prune.stage import STAGES, PruneChannelsSettings

W, H = 64, 40


def _model(seed: int = 0) -> MobileURSONet:
    """Untrained, with BatchNorm statistics measured on random images (so activations vary)."""
    torch.manual_seed(seed)
    m = MobileURSONet(bins=4, position_encoding="uv_logz")
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.momentum = None
    m.train()
    with torch.no_grad():
        m(torch.randn(16, 3, H, W, generator=torch.Generator().manual_seed(100 + seed)))
    return m.eval()


def _images(n: int = 6, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, 3, H, W, generator=torch.Generator().manual_seed(seed))


def test_default_widths_are_mobilenet_v2s():
    # Sandler et al. 2018, Table 2: t = 6 expansions of 16, 24, 32, 64, 96, 160 input channels
    assert default_hidden_channels() == (
        32,
        96,
        144,
        144,
        192,
        192,
        192,
        384,
        384,
        384,
        384,
        576,
        576,
        576,
        960,
        960,
        960,
    )


def test_pruning_block_15_to_480_removes_480_times_333_parameters():
    # a hidden channel of block 15 (160 -> 960 -> 160): 160 expand weights, 9 depthwise, 160 project, and 2 x 2
    # BatchNorm values (weight, bias): 333 parameters; 480 deleted channels
    m = _model()
    pruned = prune_hidden(m, {15: np.arange(480)})
    assert count_parameters(m) - count_parameters(pruned) == 480 * 333
    assert (
        pruned.config.hidden_channels[14] == 480
        and pruned.config.hidden_channels[:14] == default_hidden_channels()[:14]
    )
    assert pruned.features[15].conv[0][0].out_channels == pruned.features[15].conv[1][0].groups == 480
    assert pruned.features[15].conv[2].out_channels == 160  # the block's output width, so the skip, stays


def test_a_channel_with_a_zero_project_column_is_deleted_exactly():
    """What a hidden channel adds to the block is its project column times its activation: with the column zeroed
    the channel contributes nothing, so deleting it must leave every output unchanged."""
    m = _model()
    with torch.no_grad():
        m.features[16].conv[2].weight[:, 100:700] = 0
        m.features[13].conv[2].weight[:, :300] = 0
    pruned = prune_hidden(m, {16: np.r_[0:100, 700:960], 13: np.arange(300, 576)})
    x = _images()
    with torch.no_grad():
        for a, b in zip(m(x), pruned(x)):
            assert torch.allclose(a, b, atol=1e-5, rtol=1e-5)
    assert pruned.config.hidden_channels[15] == 360 and pruned.config.hidden_channels[12] == 276


def test_mean_compensation_keeps_the_block_outputs_mean_on_its_images():
    """The project conv and its BatchNorm are affine, so folding the deleted channels' mean contribution into the
    running mean leaves the mean over the calibration images and pixels of the block's output where it was."""
    m = _model()
    x = _images(8)
    stats = hidden_stats(m, [x], [14])
    keep = {14: np.arange(0, 576, 2)}
    outs = {}
    for name, model in (("full", m), ("comp", prune_hidden(m, keep, stats, "mean")), ("none", prune_hidden(m, keep))):
        with torch.no_grad():
            y = model.features[:14](x)
            outs[name] = model.features[14].conv(y).double().mean(dim=(0, 2, 3))
    assert torch.allclose(outs["comp"], outs["full"], atol=1e-5)
    assert (outs["none"] - outs["full"]).abs().max() > 100 * (outs["comp"] - outs["full"]).abs().max()


def _block_outputs(model: MobileURSONet, block: int, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return model.features[block].conv(model.features[:block](x)).double()


def test_regression_compensation_beats_mean_beats_none_on_its_calibration_images():
    """Least squares from the kept channels is the optimum of the project conv's squared output error on the
    calibration pixels (up to the ridge), so it must do better there than the mean, which beats nothing."""
    m = _model()
    x = _images(12)
    stats = hidden_stats(m, [x[:6], x[6:]], [15])  # two batches: the statistics accumulate
    keep = {15: np.arange(0, 960, 3)}
    full = _block_outputs(m, 15, x)
    err = {how: float(((_block_outputs(prune_hidden(m, keep, stats, how), 15, x) - full) ** 2).mean())
           for how in ("none", "mean", "regression")}  # fmt: skip
    assert err["regression"] < 0.5 * err["mean"] < 0.5 * err["none"]


def test_a_duplicated_channel_is_folded_into_its_twin_by_the_regression():
    """Channel 7 made an exact copy of channel 3 (expand filter, both BatchNorms, depthwise filter): its activation
    is channel 3's, so the regression moves its project column onto channel 3 (the ridge shrinks it by ~1 %), where
    the mean compensation cannot."""
    m = _model()
    blk = m.features[16]
    with torch.no_grad():
        for layer in (blk.conv[0][0], blk.conv[1][0]):
            layer.weight[7] = layer.weight[3]
        for bn in (blk.conv[0][1], blk.conv[1][1]):
            for t in (bn.weight, bn.bias, bn.running_mean, bn.running_var):
                t[7] = t[3]
    x = _images(12)
    stats = hidden_stats(m, [x], [16])
    keep = {16: np.r_[0:7, 8:960]}
    full = _block_outputs(m, 16, x)
    err = {how: float(((_block_outputs(prune_hidden(m, keep, stats, how), 16, x) - full) ** 2).mean())
           for how in ("mean", "regression")}  # fmt: skip
    assert err["regression"] < 0.01 * err["mean"]


def test_activation_importance_is_mean_activation_times_project_column_norm():
    m = _model()
    x = _images(4)
    stats = hidden_stats(m, [x], [12])[12]
    with torch.no_grad():
        h = m.features[12].conv[:2](m.features[:12](x)).double()
    pixels = h.permute(0, 2, 3, 1).reshape(-1, 576).numpy()
    assert np.allclose(stats.mean.numpy(), pixels.mean(0))
    assert np.allclose(stats.cov.numpy(), np.cov(pixels, rowvar=False, bias=True), atol=1e-10)
    score = channel_importance(m, 12, "activation", stats)
    col = m.features[12].conv[2].weight.detach().double()[:, 5, 0, 0]
    assert score[5] == pytest.approx(float(stats.mean[5] * col.norm()), rel=1e-12)
    l2 = channel_importance(m, 12, "l2", None)
    assert l2.shape == (576,) and np.all(l2 > 0)


def test_channel_pruned_model_survives_checkpoint_state_dict_and_onnx(tmp_path: Path):
    m = prune_hidden(_model(), {12: np.arange(200), 17: np.arange(0, 960, 3)})
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=W, input_height=H))
    save_checkpoint(m, meta, tmp_path / "p.pt")
    assert torch.load(tmp_path / "p.pt", weights_only=True)["format_version"] == 3
    back, meta2 = load_checkpoint(tmp_path / "p.pt")
    assert meta2.model.hidden_channels == m.config.hidden_channels
    torch.save(m.state_dict(), tmp_path / "plain.pt")  # a plain state_dict: the widths come from the shapes
    plain, _ = load_checkpoint(tmp_path / "plain.pt")
    assert plain.config.hidden_channels == m.config.hidden_channels
    x = _images(3)
    with torch.no_grad():
        ref = m(x)
        for other in (back, plain):
            assert all(torch.equal(a, b) for a, b in zip(ref, other(x)))
    sess = ort.InferenceSession(export_onnx(m, meta).SerializeToString(), providers=["CPUExecutionProvider"])
    pos, ori = sess.run(["pos", "ori"], {"image": x.numpy()})
    assert np.allclose(pos, ref[0].numpy(), atol=1e-4) and np.allclose(ori, ref[1].numpy(), atol=1e-4)
    # an unpruned model keeps writing format v2
    save_checkpoint(_model(), meta, tmp_path / "u.pt")
    assert torch.load(tmp_path / "u.pt", weights_only=True)["format_version"] == 2


def test_checkpoint_with_wrong_number_of_widths_is_refused(tmp_path: Path):
    m = _model()
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=W, input_height=H))
    save_checkpoint(prune_hidden(m, {15: np.arange(8)}), meta, tmp_path / "p.pt")
    obj = torch.load(tmp_path / "p.pt", weights_only=True)
    obj["meta"]["model"]["hidden_channels"] = obj["meta"]["model"]["hidden_channels"][:-1]
    torch.save(obj, tmp_path / "bad.pt")
    from murso_edge.errors import UserError

    with pytest.raises(UserError, match="hidden_channels"):
        load_checkpoint(tmp_path / "bad.pt")


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> StageContext:
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=W, input_height=H))
    cal = SyntheticDataset(2, 12, Camera.speed().resized(W, H))

    def no_eval(*_a):
        raise AssertionError("stages must not score models themselves")

    return StageContext(meta, 0, tmp_path_factory.mktemp("stage"), _model(), cal, 8, cal, "synthetic", no_eval, no_eval)


@pytest.mark.parametrize(("importance", "how"), [("activation", "regression"), ("l2", "none"), ("activation", "mean")])
def test_stage_keeps_the_rounded_fraction_and_leaves_its_input_alone(ctx, importance, how):
    settings_cls, run = STAGES["prune_channels"]
    cfg = settings_cls.model_validate(
        {"kind": "prune_channels", "blocks": [4, 15], "keep": 0.3, "importance": importance, "compensate": how}
    )
    before = {k: v.clone() for k, v in ctx.baseline.state_dict().items()}
    out = run(cfg, ctx.baseline, ctx)
    # 0.3 x 144 = 43.2 -> 48 (a multiple of 8); 0.3 x 960 = 288
    assert out.details["hidden_before_after"] == {"features.4": [144, 48], "features.15": [960, 288]}
    assert out.details["parameters_removed"] == (144 - 48) * (24 + 9 + 32 + 4) + (960 - 288) * 333
    assert all(torch.equal(v, ctx.baseline.state_dict()[k]) for k, v in before.items())


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        ({"blocks": [1], "keep": 0.5}, "blocks"),  # features.1 has no expansion conv
        ({"blocks": [18], "keep": 0.5}, "blocks"),
        ({"blocks": [3, 3], "keep": 0.5}, "blocks"),
        ({"blocks": [], "keep": 0.5}, "blocks"),
        ({"blocks": [3], "keep": 1.0}, "keep"),
        ({"blocks": [3], "keep": 0}, "keep"),
        ({"blocks": [3], "keep": 0.5, "importance": "taylor"}, "importance"),
    ],
)
def test_bad_settings_are_refused_naming_the_field(raw, field):
    with pytest.raises(ValidationError) as err:
        PruneChannelsSettings.model_validate({"kind": "prune_channels", **raw})
    assert field in str(err.value)
