"""Learned activation scales (``scheme.learn_scales: activations``): trained quantization thresholds in log2.

Why: observers set each activation scale from the range it sees (min/max, then a moving average) and, for
power-of-two scales, an exponent by squared error on the calibration images. Neither asks what the *pose* loses:
the exponent with the least squared error of a tensor is not always the one that costs the least ESA downstream,
and at 8 bits with 2^k scales one exponent step is a whole bit. Learning the scale by gradient descent on the
training loss (LSQ, Esser et al. 2020) answers that question; learning its **log2** (TQT, Jain et al. 2019, the
method behind Xilinx's / AMD's power-of-two QAT) makes the step size scale-free and lets the power-of-two
constraint be a rounding of the exponent, with a straight-through gradient.

torchao's ``LearnableFakeQuantize`` learns the linear scale (and a zero point) and has no power-of-two mode, and it
switches ``requires_grad`` when learning starts or stops, which DistributedDataParallel (whose gradient buckets
are fixed when it wraps the model) does not follow. So this quantizer extends torchao's ``FakeQuantize``:

- until :meth:`LearnedScaleFakeQuantize.start_learning` it *is* that FakeQuantize with murso-edge's observer
  (calibration: min/max, then the ``mse`` exponent choice); learning starts from the calibrated scale;
- while learning (observer enabled), ``scale = 2^round(log2_scale)`` for pow2 schemes (``2^log2_scale`` otherwise)
  and the fake quantization is torch's fused learnable kernel (twice as fast on CPU as the same in autograd
  terms, measured on one activation tensor), so the gradient reaching the scale is LSQ's:
  ``round(x/s) - x/s`` inside the range, ``q_min - z`` / ``q_max - z`` where a value clips; the zero point stays
  the calibrated one (0 for symmetric int8, and for uint8 after a ReLU6);
- once frozen (``disable_observer``, the stage's ``freeze_observers_after_images``), the scale buffer is fixed and
  the parameter gets a zero gradient (``0 * log2_scale``: every parameter still has a gradient, as DDP wants);
- ``calculate_qparams`` returns the scale buffer, so bias scales (``s_in * s_w``), ``convert_pt2e`` and the ONNX
  file carry the learned scale, exactly the one the last training forward used.

Rounding is half-to-even (the kernels' ``nearbyint``), as ONNX QuantizeLinear and
``torch.fake_quantize_per_tensor_affine``.
"""

from __future__ import annotations

import torch
from torch import nn
from torchao.quantization.pt2e import FakeQuantize

from murso_edge.qat.observers import PerChannelWeightObserver, WeightObserver

SCALE_PARAM = "log2_scale"  # parameter name suffix the optimiser puts in its own group (``scale_lr``)


class LearnedScaleFakeQuantize(FakeQuantize):
    """Fake quantization whose scale is learned in log2 (optionally rounded to a power of two).

    Used for activations (``learn_scales: activations``) and, with ``all``, for the weights: a weight quantizer
    starts from its observer's scale of the weights seen in calibration (``mse`` exponent for pow2) and from then
    on keeps its learned scale while the weights move. Per-channel weights learn one log2 scale per output channel
    (LSQ's own setting for 2-4 bit weights, where a max-abs scale wastes most of a handful of codes on one outlier);
    the parameter takes its per-channel shape when learning starts, before any optimiser sees it."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.log2_scale = nn.Parameter(torch.zeros(()))
        self.register_buffer("learning", torch.tensor([0], dtype=torch.uint8))
        self.register_buffer("start_scale", torch.ones(1))  # the calibrated scale learning started from

    @property
    def pow2(self) -> bool:
        return bool(getattr(self.activation_post_process, "pow2", False))

    @torch.no_grad()
    def start_learning(self) -> None:
        """Take the observer's calibrated scale and zero point as the starting point and learn from here on."""
        s, zp = self.activation_post_process.calculate_qparams()
        keep = slice(None) if self.is_per_channel else slice(0, 1)
        s = s.reshape(-1)[keep].to(self.scale.dtype)
        zp = zp.reshape(-1)[keep]
        self.scale.resize_(s.shape).copy_(s)
        self.zero_point.resize_(zp.shape).copy_(zp)
        self.start_scale.resize_(s.shape).copy_(s)
        log2 = torch.log2(s.double()).to(self.log2_scale.dtype)
        self.log2_scale.data = log2 if self.is_per_channel else log2.reshape(())
        self.learning[0] = 1

    def learned_scale(self) -> torch.Tensor:
        """The scale the parameter stands for: 2^log2_scale, its exponent rounded (straight through) for pow2."""
        e = self.log2_scale
        if self.pow2:
            e = e + (torch.round(e) - e).detach()
        return torch.exp2(e)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.learning[0] == 0:
            return super().forward(x)
        if self.observer_enabled[0] == 1:
            s = self.learned_scale()
            with torch.no_grad():
                self.scale.copy_(s.detach().reshape(self.scale.shape))
        else:  # frozen: the fixed grid, and a zero gradient for the parameter (DDP expects one for each)
            s = self.scale.reshape(self.log2_scale.shape) + 0.0 * self.log2_scale
        if self.fake_quant_enabled[0] == 0:
            return x + 0.0 * s.sum()
        # torch's fused LSQ kernels: the same forward as torch.fake_quantize_*_affine (what the observers' grid
        # and onnxruntime compute) and, in one pass, the gradient above; the zero point is a constant here
        zp = self.zero_point.to(torch.float32)
        if self.is_per_channel:
            return torch._fake_quantize_learnable_per_channel_affine(
                x, s.reshape(-1), zp.reshape(-1), self.ch_axis, self.quant_min, self.quant_max, 1.0
            )
        return torch._fake_quantize_learnable_per_tensor_affine(
            x, s.reshape(1), zp.reshape(1), self.quant_min, self.quant_max, 1.0
        )

    @torch.jit.export
    def calculate_qparams(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.learning[0] == 1:
            return self.scale.detach().clone(), self.zero_point.clone()
        return super().calculate_qparams()


def start_learning(model: nn.Module) -> int:
    """Switch every :class:`LearnedScaleFakeQuantize` of ``model`` from its observer to learning; returns how many."""
    n = 0
    for m in model.modules():
        if isinstance(m, LearnedScaleFakeQuantize):
            m.start_learning()
            n += 1
    return n


def _largest(change: torch.Tensor) -> float:
    flat = change.reshape(-1)
    return float(flat[flat.abs().argmax()])


def learned_record(model: nn.Module) -> dict[str, object] | None:
    """How far learning moved the scales from their calibrated values (the stage's ``details.learned_scales``):
    how many quantizers learned, and the log2 change of each scale (for pow2 schemes: whole exponent steps)."""
    mods = [m for m in model.modules() if isinstance(m, LearnedScaleFakeQuantize) and m.learning[0] == 1]
    if not mods:
        return None
    # per quantizer, its largest change (per-channel weights: over the channels)
    steps = [_largest(torch.log2(m.scale.double() / m.start_scale.double())) for m in mods]
    weight = [isinstance(m.activation_post_process, (WeightObserver, PerChannelWeightObserver)) for m in mods]
    return {
        "quantizers": len(mods),
        "changed": sum(abs(d) > 1e-6 for d in steps),
        "weight_quantizers": sum(weight),
        "weights_changed": sum(abs(d) > 1e-6 for d, w in zip(steps, weight, strict=True) if w),
        "log2_change": [round(d, 4) for d in steps],
    }
