"""Observers behind QAT's fake quantization: calibrated ranges first, then moving averages, optionally 2^k scales.

Why custom observers rather than torchao's defaults:

- **Calibration is min/max, training is a moving average.** torchao's ``MovingAverageMinMaxObserver`` with its
  default constant 0.01 barely leaves the first batch during a 16-batch calibration pass, so the ranges QAT starts
  from would be one batch's ranges, not the calibration set's. Here an activation observer takes the running
  min/max while ``calibrating`` (what onnxruntime's MinMax calibrator does for the PTQ candidate), then follows a
  moving average once fine-tuning starts, until the schedule freezes it.
- **Weights are observed exactly.** A weight's observer uses averaging constant 1: the scale is that of the current
  weights, as the converted graph will quantize them.
- **Power-of-two scales** (DPU / FINN style): ``calculate_qparams`` rounds the scale to 2^k and recomputes the zero
  point with it, so the training forward (FakeQuantize copies these qparams), ``convert_pt2e`` and the ONNX file all
  carry the same 2^k scale. Gradients pass straight through the rounding (the scale is a buffer, not learned).
"""

from __future__ import annotations

import math

import torch
from torchao.quantization.pt2e import MovingAverageMinMaxObserver, MovingAveragePerChannelMinMaxObserver

from murso_edge.qat.scheme import Pow2Rounding  # noqa: E402


def pow2_scale(scale: torch.Tensor, rounding: Pow2Rounding = "up") -> torch.Tensor:
    """Round positive scales to powers of two: ``up`` (2^ceil(log2 s), never clips the observed range, at most one
    bit of resolution lost) or ``nearest`` in log2 (may clip up to ~29 % of the range, keeps more resolution)."""
    e = torch.log2(scale.double())
    e = torch.ceil(e - 1e-9) if rounding == "up" else torch.round(e)
    return torch.pow(2.0, e).to(scale.dtype)


def pow2_scale_float(scale: float, rounding: Pow2Rounding = "up") -> float:
    """:func:`pow2_scale` for one Python float (exact: ``math.ldexp`` builds 2^k without rounding error)."""
    e = math.log2(scale)
    k = math.ceil(e - 1e-9) if rounding == "up" else round(e)
    return math.ldexp(1.0, int(k))


def _pow2_qparams(
    scale: torch.Tensor,
    zero_point: torch.Tensor,
    min_val: torch.Tensor,
    quant_min: int,
    quant_max: int,
    symmetric: bool,
    rounding: Pow2Rounding,
) -> tuple[torch.Tensor, torch.Tensor]:
    s = pow2_scale(scale, rounding)
    if symmetric:  # zero point stays the dtype's centre (0 for int8)
        return s, zero_point
    zp = torch.clamp(torch.round(quant_min - torch.clamp(min_val, max=0.0) / s), quant_min, quant_max)
    return s, zp.to(zero_point.dtype)


class ActivationObserver(MovingAverageMinMaxObserver):
    """Per-tensor activation range: running min/max while ``calibrating``, then a moving average (``ema``)."""

    def __init__(self, *args, pow2: bool = False, pow2_rounding: Pow2Rounding = "up", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.pow2, self.pow2_rounding = pow2, pow2_rounding
        self.calibrating = True

    def forward(self, x_orig: torch.Tensor) -> torch.Tensor:
        if not self.calibrating or x_orig.numel() == 0:
            return super().forward(x_orig)
        x = x_orig.detach().to(self.min_val.dtype)
        lo, hi = torch.aminmax(x)
        self.min_val.copy_(torch.minimum(self.min_val, lo))
        self.max_val.copy_(torch.maximum(self.max_val, hi))
        return x_orig

    @torch.jit.export
    def calculate_qparams(self) -> tuple[torch.Tensor, torch.Tensor]:
        s, zp = super().calculate_qparams()
        if not self.pow2:
            return s, zp
        sym = self.qscheme in (torch.per_tensor_symmetric, torch.per_channel_symmetric)
        return _pow2_qparams(s, zp, self.min_val, self.quant_min, self.quant_max, sym, self.pow2_rounding)


class WeightObserver(MovingAverageMinMaxObserver):
    """Per-tensor symmetric weight range of the current weights (averaging constant 1), optionally 2^k."""

    def __init__(self, *args, pow2: bool = False, pow2_rounding: Pow2Rounding = "up", **kwargs) -> None:
        kwargs["averaging_constant"] = 1.0
        super().__init__(*args, **kwargs)
        self.pow2, self.pow2_rounding = pow2, pow2_rounding

    @torch.jit.export
    def calculate_qparams(self) -> tuple[torch.Tensor, torch.Tensor]:
        s, zp = super().calculate_qparams()
        if not self.pow2:
            return s, zp
        return _pow2_qparams(s, zp, self.min_val, self.quant_min, self.quant_max, True, self.pow2_rounding)


class PerChannelWeightObserver(MovingAveragePerChannelMinMaxObserver):
    """Per-output-channel symmetric weight range of the current weights, optionally 2^k per channel."""

    def __init__(self, *args, pow2: bool = False, pow2_rounding: Pow2Rounding = "up", **kwargs) -> None:
        kwargs["averaging_constant"] = 1.0
        super().__init__(*args, **kwargs)
        self.pow2, self.pow2_rounding = pow2, pow2_rounding

    @torch.jit.export
    def calculate_qparams(self) -> tuple[torch.Tensor, torch.Tensor]:
        s, zp = super().calculate_qparams()
        if not self.pow2:
            return s, zp
        return _pow2_qparams(s, zp, self.min_val, self.quant_min, self.quant_max, True, self.pow2_rounding)


def end_calibration(model: torch.nn.Module) -> int:
    """Switch every activation observer from calibration (min/max) to training (moving average); returns how many."""
    n = 0
    for m in model.modules():
        if isinstance(m, ActivationObserver):
            m.calibrating = False
            n += 1
    return n
