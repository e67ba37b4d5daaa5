"""Learned activation scales (TQT-style, log2): the gradient LSQ prescribes, power-of-two scales that stay powers of
two while learning, the exponent a task loss asks for, a frozen grid, and the optimiser's own group for them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from murso_edge.qat.learned import SCALE_PARAM, LearnedScaleFakeQuantize, learned_record, start_learning
from murso_edge.qat.observers import ActivationObserver
from murso_edge.qat.quantizer import activation_spec
from murso_edge.qat.scheme import QatScheme
from murso_edge.train.engine import make_optimizer


def _fq(pow2: bool = True) -> LearnedScaleFakeQuantize:
    scheme = QatScheme(weights="per_tensor", activations="int8", pow2=pow2, learn_scales="activations")
    fq = activation_spec(scheme).observer_or_fake_quant_ctr()
    assert isinstance(fq, LearnedScaleFakeQuantize) and isinstance(fq.activation_post_process, ActivationObserver)
    return fq


def _calibrated(fq: LearnedScaleFakeQuantize, amax: float) -> LearnedScaleFakeQuantize:
    """Calibrate on [-amax, amax] (min/max), then switch to learning, as ``prepare.calibrate`` does."""
    fq.disable_fake_quant()
    fq(torch.tensor([-amax, amax]))
    fq.activation_post_process.calibrating = False
    fq.enable_fake_quant()
    start_learning(fq)
    return fq


def test_scale_gradient_is_lsq_in_log2_by_hand():
    # range 7.5 -> symmetric int8 scale 7.5 / 127.5 = 0.0588, rounded up to 2^-4 = 0.0625 (range +-7.94)
    fq = _calibrated(_fq(), 7.5)
    assert fq.scale.item() == 0.0625 and fq.log2_scale.item() == -4.0
    x = torch.tensor([0.1, 0.03, 9.0, -9.0])
    y = fq(x)
    # 0.1 / 0.0625 = 1.6 -> 2; 0.03 / 0.0625 = 0.48 -> 0; 9 clips at 127; -9 clips at -128
    np.testing.assert_allclose(y.detach().numpy(), [0.125, 0.0, 127 * 0.0625, -128 * 0.0625], rtol=0, atol=0)
    y.sum().backward()
    # d y / d s: round(x/s) - x/s inside the range, the clipped code outside; d s / d log2 s = s ln 2
    dyds = (2 - 1.6) + (0 - 0.48) + 127 + (-128)
    assert fq.log2_scale.grad.item() == pytest.approx(dyds * 0.0625 * math.log(2), rel=1e-5)


def _best_exponent(x: torch.Tensor) -> int:
    """Brute force with torch's own fake quantizer: the 2^k (int8 symmetric) with the least squared error."""
    errs = {}
    for k in range(-8, 3):
        q = torch.fake_quantize_per_tensor_affine(x, 2.0**k, 0, -128, 127)
        errs[k] = float((q - x).pow(2).sum())
    return min(errs, key=errs.get)


def test_learned_pow2_scale_moves_to_the_exponent_the_loss_wants_and_stays_pow2():
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(4096, generator=g) * 2 - 1) * 20.0  # uniform on [-20, 20]
    fq = _calibrated(_fq(), 3.0)  # calibrated on a too-small range: 3 / 127.5 -> 2^-5, clips most of x
    assert fq.scale.item() == 2.0**-5
    opt = torch.optim.Adam([fq.log2_scale], lr=0.05)
    for _ in range(150):
        loss = (fq(x) - x).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        s = fq.scale.item()
        assert math.frexp(s)[0] == 0.5  # an exact power of two at every step
    assert fq.scale.item() == 2.0 ** _best_exponent(x) == 0.25
    assert learned_record(fq) == {
        "quantizers": 1, "changed": 1, "weight_quantizers": 0, "weights_changed": 0, "log2_change": [3.0]
    }  # fmt: skip
    assert fq.calculate_qparams()[0].item() == 0.25  # what convert_pt2e and the bias scales read


def test_non_pow2_learned_scale_is_continuous():
    fq = _calibrated(_fq(pow2=False), 7.5)
    assert fq.scale.item() == pytest.approx(7.5 / 127.5, rel=1e-6)
    with torch.no_grad():
        fq.log2_scale.add_(0.3)
    fq(torch.zeros(3))
    assert fq.scale.item() == pytest.approx(7.5 / 127.5 * 2**0.3, rel=1e-6)


def test_frozen_learned_scale_keeps_its_grid_and_passes_zero_gradient():
    fq = _calibrated(_fq(), 7.5)
    fq.disable_observer()  # what freeze_observers does
    with torch.no_grad():
        fq.log2_scale.fill_(3.0)  # the parameter may drift (optimiser momentum); the grid does not
    x = torch.tensor([0.1, 9.0])
    y = fq(x)
    y.sum().backward()
    assert fq.scale.item() == 0.0625 and fq.log2_scale.grad.item() == 0.0
    np.testing.assert_allclose(y.detach().numpy(), [0.125, 127 * 0.0625])


def test_optimizer_gives_scales_their_own_group_and_the_schedule_scales_it():
    model = torch.nn.Sequential(torch.nn.Linear(3, 2))
    fq = _fq()
    model.add_module("act_fq", fq)
    opt = make_optimizer(model, "adamw", 1e-5, weight_decay=0.1, lr_ratios={SCALE_PARAM: 1000.0})
    groups = [(len(g["params"]), g["weight_decay"], g.get("lr_ratio", 1.0), g["lr"]) for g in opt.param_groups]
    assert groups == [(1, 0.1, 1.0, 1e-5), (1, 0.0, 1.0, 1e-5), (1, 0.0, 1000.0, pytest.approx(1e-2))]
    assert opt.param_groups[2]["params"][0] is fq.log2_scale


@pytest.mark.slow
def test_learn_all_scales_learns_weight_scales_too():
    from pydantic import ValidationError

    from murso_edge.model import MobileURSONet
    from murso_edge.qat.observers import WeightObserver
    from murso_edge.qat.prepare import calibrate, prepare_qat_model

    with pytest.raises(ValidationError, match="pow2 scales need per_tensor weights"):
        QatScheme(learn_scales="all", pow2=True)
    torch.manual_seed(0)
    scheme = QatScheme(weights="per_tensor", activations="int8", pow2=True, pow2_rounding="mse", learn_scales="all")
    prepared, _ = prepare_qat_model(MobileURSONet(bins=4, position_encoding="uv_logz").eval(), scheme, (40, 64))
    calibrate(prepared, [np.random.default_rng(0).standard_normal((4, 3, 40, 64)).astype(np.float32)])
    fqs = [m for m in prepared.modules() if isinstance(m, LearnedScaleFakeQuantize)]
    weights = [m for m in fqs if isinstance(m.activation_post_process, WeightObserver)]
    assert len(weights) == 54 and len(fqs) > len(weights)  # 52 convs + 2 Gemms, and the activations
    for m in weights:  # each starts from its observer's mse exponent of the weights, an exact power of two
        assert m.learning.item() == 1 and math.frexp(m.scale.item())[0] == 0.5
        assert m.scale.item() == m.activation_post_process.calculate_qparams()[0].item()
    rec = learned_record(prepared)
    assert rec["weight_quantizers"] == 54 and rec["changed"] == 0
    # per-channel weights learn too, and the record counts them as weight quantizers (one vector of scales each)
    scheme = QatScheme(weights="per_channel", activations="int8", learn_scales="all")
    prepared, _ = prepare_qat_model(MobileURSONet(bins=4, position_encoding="uv_logz").eval(), scheme, (40, 64))
    calibrate(prepared, [np.random.default_rng(0).standard_normal((4, 3, 40, 64)).astype(np.float32)])
    per_channel = [m for m in prepared.modules() if isinstance(m, LearnedScaleFakeQuantize) and m.is_per_channel]
    assert len(per_channel) == 54 and all(m.log2_scale.dim() == 1 and m.log2_scale.numel() > 1 for m in per_channel)
    assert learned_record(prepared)["weight_quantizers"] == 54


def test_per_channel_weight_scales_learn_one_log2_each_by_hand():
    """3-bit per-channel weights (codes -3..3): one log2 scale per output channel, calibrated to max-abs / 3, and
    LSQ's gradient per channel; what convert_pt2e reads is the vector of scales."""
    from murso_edge.qat.quantizer import weight_spec

    scheme = QatScheme(weights="per_channel", activations="int8", learn_scales="all")
    fq = weight_spec(scheme, (-3, 3)).observer_or_fake_quant_ctr()
    assert isinstance(fq, LearnedScaleFakeQuantize) and fq.is_per_channel
    w = torch.tensor([[3.0, 1.2, -0.4], [0.6, -0.2, 0.14]])
    fq.disable_fake_quant()
    fq(w)
    fq.enable_fake_quant()
    start_learning(fq)
    np.testing.assert_allclose(fq.scale.numpy(), [1.0, 0.2], rtol=1e-6)
    assert fq.log2_scale.shape == (2,)
    np.testing.assert_allclose(fq.log2_scale.detach().numpy(), [0.0, math.log2(0.2)], rtol=1e-6)
    y = fq(w)
    # channel 0, s = 1: codes 3, 1 (1.2), 0 (-0.4); channel 1, s = 0.2: 3, -1, 1 (0.14 / 0.2 = 0.7)
    np.testing.assert_allclose(y.detach().numpy(), [[3.0, 1.0, 0.0], [0.6, -0.2, 0.2]], rtol=1e-6)
    y.sum().backward()
    # d y / d s = round(x/s) - x/s per element, d s / d log2 s = s ln 2, summed over each channel's elements
    want = [(0 + (1 - 1.2) + (0 + 0.4)) * 1.0 * math.log(2), (0 + 0 + (1 - 0.7)) * 0.2 * math.log(2)]
    np.testing.assert_allclose(fq.log2_scale.grad.numpy(), want, rtol=1e-4, atol=1e-7)
    with torch.no_grad():
        fq.log2_scale.add_(torch.tensor([0.0, -0.5]))  # channel 1's scale moves alone
    fq(w)
    np.testing.assert_allclose(fq.calculate_qparams()[0].numpy(), [1.0, 0.2 * 2**-0.5], rtol=1e-6)
    assert fq.calculate_qparams()[1].tolist() == [0, 0]  # symmetric: zero points stay 0 (FINN's constraint)
    rec = learned_record(fq)
    assert rec["quantizers"] == 1 and rec["changed"] == 1 and rec["log2_change"] == [-0.5]
    fq.disable_observer()  # frozen: the grid stays, the parameter gets a zero gradient of its own shape
    fq.log2_scale.grad = None
    fq(w).sum().backward()
    assert fq.log2_scale.grad.tolist() == [0.0, 0.0]


def test_exponent_search_walks_to_the_brute_force_exponent_of_the_loss():
    from murso_edge.qat.exponent_search import ExponentSearch, search_exponents

    g = torch.Generator().manual_seed(1)
    x = (torch.rand(2048, generator=g) * 2 - 1) * 20.0
    fq = _calibrated(_fq(), 3.0)  # starts at 2^-5: far too fine for [-20, 20]
    model = torch.nn.Sequential(fq)
    batches = [x[:1024].numpy(), x[1024:].numpy()]

    def loss(out, i):  # squared error against the unquantized values of batch i
        return float((out - torch.from_numpy(batches[i])).pow(2).mean())

    one = search_exponents(model, batches, loss, ExponentSearch(sweeps=1))
    assert one["log2_change"] == [1] and fq.scale.item() == 2.0**-4  # one sweep: one step at most
    rec = search_exponents(model, batches, loss, ExponentSearch(sweeps=5))
    assert fq.scale.item() == 2.0 ** _best_exponent(x) == 0.25 and rec["log2_change"] == [2]
    assert rec["loss_after"] < rec["loss_before"]
    assert fq.observer_enabled.item() == 1  # observers as they were before the search
    again = search_exponents(model, batches, loss, ExponentSearch(sweeps=5))  # at the optimum: stays
    assert again["changed"] == 0 and again["evaluations"] == 3
    assert again["loss_before"] == again["loss_after"] == rec["loss_after"]
