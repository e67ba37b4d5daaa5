"""Structured pruning of the heads: exact parameter savings, real backbone cuts, equivalences where nothing is lost,
and pruned models surviving checkpoints and ONNX export."""

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from pydantic import TypeAdapter, ValidationError

from murso_edge.data.geometry import Camera
from murso_edge.data.synthetic import SyntheticDataset
from murso_edge.export.onnx_graph import export_onnx
from murso_edge.model.checkpoint import CheckpointMeta, Preprocessing, load_checkpoint, save_checkpoint
from murso_edge.model.orientation import OrientationBins, decode_soft
from murso_edge.model.ursonet import MobileURSONet, count_parameters
from murso_edge.pipeline.base import StageContext
from murso_edge.prune.bins import bin_mass, keep_outputs, select_outputs
from murso_edge.prune.features import prune_features
from murso_edge.prune.head import FeatureStats, ori_matrix
from murso_edge.prune.importance import feature_importance
from murso_edge.prune.low_rank import choose_rank, factor_head, head_parameters
from murso_edge.prune.stage import STAGES, LowRankSettings, PruneBinsSettings, PruneFeaturesSettings

W, H = 64, 40  # tiny input: MobileNet-v2's stride 32 leaves a 2x2 map


def _model(bins: int = 4, seed: int = 0) -> MobileURSONet:
    """An untrained model whose BatchNorm statistics were measured on random images (so its head inputs vary from
    image to image instead of sitting at the ReLU6 bounds), with a sharp softmax and non-zero head biases."""
    torch.manual_seed(seed)
    m = MobileURSONet(bins=bins, position_encoding="uv_logz")
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.momentum = None  # cumulative average over the batches below
    m.train()
    with torch.no_grad():
        m(torch.randn(16, 3, H, W, generator=torch.Generator().manual_seed(100 + seed)))
        m.ori[1].weight.mul_(30.0)
        m.ori[1].bias.normal_()
        m.pos[0].bias.normal_()
    return m.eval()


def _images(n: int = 6, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, H, W, generator=g)


@pytest.mark.parametrize(
    ("bins", "rows"),
    # the redundant Euler triples, counted in docs/orientation-encoding.md: 916 of 4,096 at 16 bins, 204 of 512 at 8;
    # each row of Linear(1280, K) holds 1,280 weights and 1 bias
    [(16, 916), (8, 204)],
)
def test_redundant_deletion_removes_rows_times_inputs_plus_one(bins, rows):
    m = MobileURSONet(bins=bins).eval()
    pruned = keep_outputs(m, select_outputs(m, redundant=True))
    assert count_parameters(m) - count_parameters(pruned) == rows * 1281
    assert {16: 1_173_396, 8: 261_324}[bins] == rows * 1281  # the hand count
    assert pruned.config.ori_outputs == bins**3 - rows
    assert not OrientationBins(bins, pruned.config.kept_bins).redundant.any()


def test_kept_bin_decoding_equals_full_decoding_when_nothing_pruned():
    m = _model(bins=4)
    same = keep_outputs(m, np.arange(m.config.ori_outputs))
    assert same.config.kept_bins == tuple(range(64))
    x = _images()
    (_, ori_full), (_, ori_kept) = m(x), same(x)
    assert torch.equal(ori_full, ori_kept)
    q_full, _ = m.predict(x)
    q_kept, _ = same.predict(x)
    assert torch.equal(q_full, q_kept)


def test_deleted_bins_decode_like_full_grid_with_their_logits_at_minus_infinity():
    m = _model(bins=4)
    keep = select_outputs(m, redundant=True)
    pruned = keep_outputs(m, keep)
    x = _images()
    _, ori = m(x)
    masked = torch.full_like(ori, -torch.inf)
    masked[:, torch.from_numpy(keep)] = ori[:, torch.from_numpy(keep)]
    q_ref = decode_soft(masked, OrientationBins(4))
    q, _ = pruned.predict(x)
    assert torch.allclose(q, q_ref, atol=1e-6)


def test_keep_top_and_min_mass_keep_the_most_probable_bins():
    m = _model(bins=4)
    feats = m.forward_features(_images(16)).detach()
    cand = np.flatnonzero(~OrientationBins(4).redundant)
    p = torch.softmax(m.ori(feats)[:, torch.from_numpy(cand)].double(), dim=1).mean(0).detach().numpy()
    top = select_outputs(m, redundant=True, keep_top=5, feats=feats)
    assert set(top) == set(cand[np.argsort(-p)[:5]])
    thr = float(np.sort(p)[-8])  # the 8th largest mass: exactly 8 bins reach it
    kept = select_outputs(m, redundant=True, min_mass=thr, feats=feats)
    assert len(kept) == 8 and set(kept) == set(cand[p >= thr])
    assert np.allclose(bin_mass(m, feats, cand), p)


def test_feature_pruning_cuts_backbone_conv_bn_and_both_heads():
    m = _model(bins=4)
    keep = np.arange(0, 1280, 3)  # 427 of 1,280
    pruned = prune_features(m, keep, compensate="none")
    conv, bn = pruned.features[18][0], pruned.features[18][1]
    assert conv.weight.shape == (427, 320, 1, 1) and conv.out_channels == 427
    assert bn.weight.shape == bn.running_var.shape == (427,)
    assert pruned.pos[0].weight.shape == (3, 427) and pruned.ori[1].weight.shape == (64, 427)
    assert torch.equal(conv.weight, m.features[18][0].weight[keep])
    assert torch.equal(bn.running_mean, m.features[18][1].running_mean[keep])
    assert pruned.config.num_features == 427 and pruned.num_features == 427
    # hand count: per deleted channel 320 conv weights + 2 BN parameters + 3 pos + 64 ori weights
    assert count_parameters(m) - count_parameters(pruned) == (1280 - 427) * (320 + 2 + 3 + 64)
    x = _images()
    f = m.forward_features(x)
    assert torch.allclose(pruned.forward_features(x), f[:, keep], atol=1e-6)
    pos_ref, ori_ref = m.pos[0].weight[:, keep], m.ori[1].weight[:, keep]
    pos, ori = pruned(x)
    assert torch.allclose(pos, f[:, keep] @ pos_ref.T + m.pos[0].bias, atol=1e-5)
    assert torch.allclose(ori, f[:, keep] @ ori_ref.T + m.ori[1].bias, atol=1e-4)
    assert m.features[18][0].out_channels == 1280  # the input model is untouched


def test_mean_compensation_equals_replacing_deleted_features_by_their_mean():
    m = _model(bins=4)
    x = _images(8)
    f = m.forward_features(x).detach()
    mean = f.mean(0)
    keep = np.arange(1280)[::2]
    pruned = prune_features(m, keep, FeatureStats.of(f), "mean")
    f_sub = mean.expand_as(f).clone()
    f_sub[:, keep] = f[:, keep]
    pos_ref, ori_ref = m.forward_head(f_sub)
    pos, ori = pruned(x)
    assert torch.allclose(pos, pos_ref, atol=1e-4) and torch.allclose(ori, ori_ref, rtol=1e-5, atol=2e-3)


def test_regression_compensation_beats_mean_beats_none_on_its_calibration_images():
    m = _model(bins=4)
    x = _images(24, seed=7)
    f = m.forward_features(x).detach()
    stats = FeatureStats.of(f, shrinkage=1e-6)
    keep = np.arange(1280)[::3]
    with torch.no_grad():
        pos_ref, ori_ref = m(x)
        err = {}
        for comp in ("none", "mean", "regression"):
            pos, ori = prune_features(m, keep, stats, comp)(x)
            err[comp] = float((ori - ori_ref).pow(2).mean() + (pos - pos_ref).pow(2).mean())
    assert err["regression"] < 0.5 * err["mean"] and err["mean"] < 0.5 * err["none"]


@pytest.mark.parametrize("kind", ["l1", "l2", "activation", "variance", "taylor"])
def test_features_without_head_weights_are_least_important(kind):
    m = _model(bins=4)
    dead = [5, 700, 1279]
    with torch.no_grad():
        m.ori[1].weight[:, dead] = 0.0
        m.pos[0].weight[:, dead] = 0.0
    g = torch.Generator().manual_seed(1)
    feats = 6.0 * torch.rand(8, 1280, generator=g)  # head inputs as ReLU6 leaves them, every one varying
    q = torch.nn.functional.normalize(torch.randn(8, 4, generator=g), dim=1)
    t = torch.tensor([[0.1, -0.2, 8.0]]).repeat(8, 1)
    s = feature_importance(m, kind, feats, q, t)
    assert s.shape == (1280,) and (s[dead] == 0).all() and (np.delete(s, dead) > 0).all()
    assert set(np.argsort(s, kind="stable")[:3]) == set(dead)


def test_low_rank_at_full_rank_reproduces_the_head():
    m = _model(bins=4)
    x = _images()
    _, ori = m(x)
    stats = FeatureStats.of(m.forward_features(_images(16, seed=3)).detach())
    for s in (None, stats):
        lr = factor_head(m, 64, s)
        assert lr.ori[1].weight.shape == (64, 1280) and lr.ori[1].bias is None and lr.config.ori_rank == 64
        assert torch.allclose(lr(x)[1], ori, rtol=1e-4, atol=1e-3 * ori.abs().max().item())


def test_low_rank_parameters_and_rank_rules():
    m = _model(bins=4)
    lr = factor_head(m, 10)
    head = sum(p.numel() for p in lr.ori.parameters())
    assert head == 10 * (1280 + 64) + 64 == head_parameters(1280, 64, 10)
    assert choose_rank(np.ones(64), 1280, 64, param_budget=head) == 10
    assert choose_rank(np.ones(64), 1280, 64, param_budget=head - 1) == 9
    assert choose_rank(np.array([3.0, 2.0, 1.0]), 1280, 3, energy=0.9) == 2  # 9+4 of 14 = 0.93 >= 0.9 > 9/14
    assert choose_rank(np.ones(64), 1280, 64, ratio=0.25) == 16
    with pytest.raises(ValueError, match="exactly one"):
        choose_rank(np.ones(64), 1280, 64, rank=3, ratio=0.5)


def test_whitened_low_rank_has_lower_logit_error_on_its_calibration_features():
    m = _model(bins=4)
    feats = m.forward_features(_images(32, seed=5)).detach()
    _, ori = m.forward_head(feats)
    stats = FeatureStats.of(feats)
    plain, white = factor_head(m, 6, None), factor_head(m, 6, stats)
    err_plain = (plain.forward_head(feats)[1] - ori).pow(2).mean()
    err_white = (white.forward_head(feats)[1] - ori).pow(2).mean()
    assert err_white < 0.5 * err_plain


def _composed() -> tuple[MobileURSONet, CheckpointMeta]:
    m = _model(bins=4)
    m = keep_outputs(m, select_outputs(m, redundant=True))
    m = prune_features(m, np.arange(0, 1280, 4), FeatureStats.of(m.forward_features(_images(8)).detach()))
    m = factor_head(m, 12)
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=W, input_height=H))
    return m, meta


def test_pruned_model_survives_checkpoint_roundtrip(tmp_path: Path):
    m, meta = _composed()
    save_checkpoint(m, meta, tmp_path / "p.pt")
    back, meta2 = load_checkpoint(tmp_path / "p.pt")
    assert meta2.model == m.config and meta2.model.num_features == 320 and meta2.model.ori_rank == 12
    x = _images()
    for a, b in zip(m(x), back(x)):
        assert torch.equal(a, b)
    assert torch.equal(m.predict(x)[0], back.predict(x)[0])


def test_pruned_model_and_its_onnx_export_agree():
    m, meta = _composed()
    proto = export_onnx(m, meta)
    sess = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    x = _images(4)
    pos, ori = sess.run(["pos", "ori"], {"image": x.numpy()})
    with torch.no_grad():
        pos_t, ori_t = m(x)
    # 4 bins: 3 yaw x 3 roll x 2 inner pitches + 1 yaw x 3 roll x 2 poles are not redundant = 24 of 64
    assert ori.shape == (4, m.config.ori_outputs) == (4, 24)
    assert np.allclose(pos, pos_t.numpy(), atol=1e-4)
    assert np.allclose(ori, ori_t.numpy(), rtol=1e-4, atol=1e-4 * float(ori_t.abs().max()))


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> StageContext:
    meta = CheckpointMeta(preprocessing=Preprocessing(input_width=W, input_height=H))
    cal = SyntheticDataset(2, 12, Camera.speed().resized(W, H))
    m = _model(bins=4)

    def no_eval(*_a):
        raise AssertionError("stages must not score models themselves")

    return StageContext(meta, 0, tmp_path_factory.mktemp("stage"), m, cal, 8, cal, "synthetic", no_eval, no_eval)


@pytest.mark.parametrize(
    "raw",
    [
        {"kind": "prune_bins"},
        {"kind": "prune_bins", "keep_top": 10},
        {"kind": "prune_features", "keep": 300, "importance": "taylor"},
        {"kind": "prune_features", "keep": 200, "compensate": "regression"},
        {"kind": "prune_features", "ratio": 0.5, "importance": "l2", "compensate": "none"},
        {"kind": "low_rank", "param_budget": 20_000},
        {"kind": "low_rank", "energy": 0.9, "whiten": False},
    ],
)
def test_stages_parse_run_and_leave_the_input_alone(ctx, raw):
    settings_cls, run = STAGES[raw["kind"]]
    cfg = settings_cls.model_validate(raw)
    before = {k: v.clone() for k, v in ctx.baseline.state_dict().items()}
    out = run(cfg, ctx.baseline, ctx)
    assert out.model is not ctx.baseline and out.model.config.pruned
    assert out.details["parameters_removed"] == count_parameters(ctx.baseline) - count_parameters(out.model) > 0
    assert all(torch.equal(v, ctx.baseline.state_dict()[k]) for k, v in before.items())
    if raw["kind"] == "low_rank" and "param_budget" in raw:
        assert out.details["head_parameters_after"] <= 20_000 < head_parameters(1280, 64, out.details["rank"] + 1)
    if raw["kind"] == "prune_bins":
        assert 0 <= out.details["deleted_mass"] < 1 and out.model.config.ori_outputs == raw.get("keep_top", 24)


def test_stage_settings_reject_ambiguous_or_unknown_fields():
    union = TypeAdapter(PruneBinsSettings | PruneFeaturesSettings | LowRankSettings)
    assert isinstance(union.validate_python({"kind": "low_rank", "rank": 8}), LowRankSettings)
    for bad in (
        {"kind": "low_rank", "rank": 8, "ratio": 0.5},
        {"kind": "low_rank"},
        {"kind": "prune_features", "keep": 10, "ratio": 0.5},
        {"kind": "prune_bins", "min_mass": 1e-3, "keep_top": 3},
        {"kind": "prune_bins", "redundant": False},
        {"kind": "prune_bins", "threshold": 0.1},
    ):
        with pytest.raises(ValidationError):
            STAGES[bad["kind"]][0].model_validate(bad)


def test_head_matrix_of_low_rank_model_is_product_of_factors():
    m = factor_head(_model(bins=4), 7)
    w, b = ori_matrix(m)
    assert torch.allclose(w, (m.ori[2].weight @ m.ori[1].weight).double(), atol=1e-6)
    assert torch.equal(b, m.ori[2].bias.double())
