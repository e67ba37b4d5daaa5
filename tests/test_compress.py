"""Compression transforms against independent references: folding and CLE preserve the function, bias
correction removes the mean shift it targets, keep_float patterns resolve to the right layers."""

import copy

import pytest
import torch
from torch import nn

from murso_edge.compress.bias_correction import correct_bias, fake_quant_per_channel
from murso_edge.compress.equalize import equalize, range_spread
from murso_edge.compress.fold import fold_batchnorm
from murso_edge.model import MobileURSONet


def _trained_like(seed=0, bins=4):
    """A model with non-trivial BN statistics (as after training), in eval mode."""
    torch.manual_seed(seed)
    m = MobileURSONet(bins=bins)
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.2, 3.0)
            mod.weight.data.uniform_(0.2, 2.0)
            mod.bias.data.uniform_(-0.3, 0.3)
    return m.eval()


def test_fold_batchnorm_preserves_outputs():
    m = _trained_like()
    f = fold_batchnorm(m)
    assert not any(isinstance(x, nn.BatchNorm2d) for x in f.modules())
    x = torch.randn(2, 3, 40, 64)
    for a, b in zip(m(x), f(x)):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)


def test_fold_single_pair_by_hand():
    conv = nn.Conv2d(1, 1, 1, bias=False)
    conv.weight.data.fill_(2.0)
    bn = nn.BatchNorm2d(1).eval()
    bn.running_mean.fill_(1.0)
    bn.running_var.fill_(4.0 - bn.eps)  # sigma = 2
    bn.weight.data.fill_(3.0)
    bn.bias.data.fill_(0.5)
    from murso_edge.compress.fold import fold_conv_bn

    fused = fold_conv_bn(conv, bn)
    # y = 3 * (2x - 1) / 2 + 0.5 = 3x - 1
    assert fused.weight.item() == pytest.approx(3.0) and fused.bias.item() == pytest.approx(-1.0)


def _relu_only(m):
    m = copy.deepcopy(m)
    for mod in m.modules():
        for name, child in mod.named_children():
            if isinstance(child, nn.ReLU6):
                mod._modules[name] = nn.ReLU()
    return m


def test_equalize_preserves_function_with_relu_and_evens_ranges():
    f = fold_batchnorm(_trained_like(1))
    e = equalize(f, relu6="to_relu")
    x = torch.randn(2, 3, 40, 64)
    ref = _relu_only(f)  # CLE's only functional change is ReLU6 -> ReLU inside equalised chains
    for a, b in zip(ref(x), e(x)):
        assert torch.allclose(a, b, atol=1e-3, rtol=1e-3)
    assert range_spread(e) < range_spread(f)


def test_fake_quant_matches_int8_grid():
    w = torch.tensor([[1.27, -0.5, 0.004], [0.1, 0.2, -0.3]])
    q = fake_quant_per_channel(w)
    # channel 0: scale 0.01 -> 1.27, -0.50, 0.00; channel 1: scale 0.3/127
    assert torch.allclose(q[0], torch.tensor([1.27, -0.50, 0.0]), atol=1e-6)
    assert (q[1] / (0.3 / 127)).round().tolist() == [42.0, 85.0, -127.0]


def test_bias_correction_cancels_mean_shift_of_a_linear_layer():
    torch.manual_seed(0)
    lin = nn.Linear(64, 8)
    model = nn.Sequential(lin).eval()
    xs = [torch.rand(32, 64) + 1.0 for _ in range(4)]  # positive mean inputs: rounding errors do not cancel
    corrected = correct_bias(model, xs)
    quant = copy.deepcopy(corrected)
    quant[0].weight.data = fake_quant_per_channel(quant[0].weight.data)
    plain = copy.deepcopy(model)
    plain[0].weight.data = fake_quant_per_channel(plain[0].weight.data)
    x = torch.cat(xs)
    ref = model(x).mean(0)
    err_plain = (plain(x).mean(0) - ref).abs().max()
    err_corr = (quant(x).mean(0) - ref).abs().max()
    assert err_corr < 0.05 * err_plain


def test_keep_float_patterns_resolve(tiny_checkpoint):
    from murso_edge.compress.ptq import resolve_keep_float
    from murso_edge.errors import UserError
    from murso_edge.export.artifacts import module_path
    from murso_edge.export.onnx_graph import export_onnx
    from murso_edge.model.checkpoint import load_checkpoint

    m, meta = load_checkpoint(tiny_checkpoint)
    proto = export_onnx(fold_batchnorm(m), meta)
    names = resolve_keep_float(proto, ["ori.*"])
    assert len(names) == 1 and "ori" in names[0]
    assert len(resolve_keep_float(proto, ["features.1.*"])) == 2  # depthwise + project conv of block 1
    assert module_path("/features/features.1/conv/conv.0/conv.0.0/Conv") == "features.1.conv.0.0"
    with pytest.raises(UserError, match="matches no"):
        resolve_keep_float(proto, ["nothing.here"])


def _dead_channel_pair() -> nn.Sequential:
    """Depthwise conv -> BN where channel 1's BN saw a constant zero input in training (variance 0)."""
    conv = nn.Conv2d(3, 3, 3, padding=1, groups=3, bias=False)
    bn = nn.BatchNorm2d(3)
    with torch.no_grad():
        conv.weight.copy_(torch.tensor([0.5, 0.7, -0.3]).reshape(3, 1, 1, 1).expand(3, 1, 3, 3))
        bn.running_mean.copy_(torch.tensor([0.2, 0.0, -0.1]))
        bn.running_var.copy_(torch.tensor([0.04, 0.0, 0.09]))
        bn.weight.copy_(torch.tensor([1.0, 0.8, 1.5]))
        bn.bias.copy_(torch.tensor([0.1, 0.25, -0.2]))
    return nn.Sequential(nn.Sequential(conv, bn)).eval()


def test_dead_channel_zeroing_keeps_the_training_output_and_frees_the_weight_range():
    from murso_edge.compress.fold import zero_dead_channels

    model = _dead_channel_pair()
    folded_plain = fold_batchnorm(model)
    # by hand: the dead channel's folded weight is 0.7 * 0.8 / sqrt(0 + 1e-5) = 177.1, the live ones 2.5 and 2.25
    assert folded_plain[0][0].weight.abs().max().item() == pytest.approx(0.7 * 0.8 / 1e-5**0.5, rel=1e-5)
    cleaned, dead = zero_dead_channels(model)
    assert dead == {"0.0": [1]}
    folded = fold_batchnorm(cleaned)
    w = folded[0][0].weight
    assert torch.all(w[1] == 0)
    assert w.abs().max().item() == pytest.approx(0.5 / (0.04 + 1e-5) ** 0.5, rel=1e-5)  # live channel 0
    # on inputs whose channel 1 is zero (what the BatchNorm saw in training) both models give the same output,
    # and channel 1 is beta = 0.25 everywhere
    x = torch.randn(4, 3, 8, 8)
    x[:, 1] = 0
    with torch.no_grad():
        ref, out = model(x), folded(x)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    assert torch.all(out[:, 1] == 0.25)


def test_dead_channel_zeroing_needs_batchnorm_statistics():
    from murso_edge.compress.fold import zero_dead_channels

    with pytest.raises(ValueError, match="before BatchNorm folding"):
        zero_dead_channels(fold_batchnorm(_dead_channel_pair()))


def _relu6_saturation(model: nn.Module, x: torch.Tensor) -> float:
    """Fraction of ReLU6 outputs at the clip on ``x``: the test below is only meaningful if the clip binds."""
    hits, total = [], []

    def hook(_m, _i, out):
        hits.append(float((out >= 6.0).sum()))
        total.append(out.numel())

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.ReLU6)]
    with torch.no_grad():
        model(x)
    for h in hs:
        h.remove()
    return sum(hits) / sum(total)


def test_equalize_keeping_relu6_preserves_the_function_on_its_calibration_images():
    f = fold_batchnorm(_trained_like(2))
    torch.manual_seed(0)
    x = torch.randn(4, 3, 40, 64) * 3
    assert _relu6_saturation(f, x) > 1e-4  # the clip binds somewhere, so an unbounded CLE would change outputs
    e = equalize(f, relu6="keep", batches=[x[:2], x[2:]])
    assert not any(isinstance(m, nn.ReLU) for m in e.modules())  # ReLU6 stays ReLU6
    with torch.no_grad():
        for a, b in zip(f(x), e(x)):
            torch.testing.assert_close(b, a, atol=1e-4, rtol=1e-4)
        unbounded = equalize(f, relu6="to_relu")
        for m in unbounded.modules():  # the same free scales with ReLU6 put back: outputs move
            for name, child in m.named_children():
                if isinstance(child, nn.ReLU):
                    m._modules[name] = nn.ReLU6()
        assert max(float((a - b).abs().max()) for a, b in zip(f(x), unbounded(x))) > 1e-2

    def spread(m: nn.Module) -> float:  # median over convs of largest / median channel range: per-tensor's enemy
        r = [c.weight.detach().abs().flatten(1).amax(1) for c in m.modules() if isinstance(c, nn.Conv2d)]
        return float(torch.stack([v.max() / v.median() for v in r]).median())

    assert spread(e) < 0.9 * spread(f)


def test_equalize_scale_bounds_by_hand():
    """One pair conv1 (2 channels) -> ReLU6 -> conv2: channel 0 reaches the clip (peak 8) and keeps s = 1;
    channel 1 (weight range 4 vs 0.25 in conv2, peak 3) would take s = sqrt(4 / 0.25) = 4 and is allowed to."""
    from murso_edge.compress.equalize import _apply, _pair_scales

    c1 = nn.Conv2d(1, 2, 1, bias=True)
    c2 = nn.Conv2d(2, 1, 1, bias=False)
    with torch.no_grad():
        c1.weight.copy_(torch.tensor([9.0, 4.0]).reshape(2, 1, 1, 1))
        c1.bias.copy_(torch.tensor([0.0, -1.0]))
        c2.weight.copy_(torch.tensor([1.0, 0.25]).reshape(1, 2, 1, 1))
    s = _pair_scales(c1, c2, torch.tensor([8.0, 3.0]))
    assert s.tolist() == pytest.approx([1.0, 4.0])
    # a channel with a small conv2 weight but a low peak may not be scaled *up* past the clip: sqrt(1/16) = 0.25,
    # bounded below by peak / 6 = 0.5
    c1.weight.data[1] = 1.0
    c2.weight.data[0, 1] = 16.0
    s = _pair_scales(c1, c2, torch.tensor([8.0, 3.0]))
    assert s.tolist() == pytest.approx([1.0, 0.5])
    _apply(c1, c2, s)
    assert c1.weight.flatten().tolist() == pytest.approx([9.0, 2.0]) and c2.weight.flatten().tolist() == pytest.approx(
        [1.0, 8.0]
    )
