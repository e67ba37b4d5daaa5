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
- **Choosing the exponent by error** (``pow2_rounding: mse``, what Vitis AI's quantizer does with its fix
  position): rounding *up* never clips but can waste a whole bit of a tensor whose range is dominated by a few
  outliers; the ``mse`` rule tries the exponents 2^ceil .. 2^(ceil - 3) and keeps the one with the smallest squared
  quantization error, measured on the weights themselves, or on the calibration images for activations (a second
  calibration pass, :func:`mse_pass`). The choice is an offset from 2^ceil(log2(range / q_max)), so it follows the
  range while fine-tuning moves it.
"""

from __future__ import annotations

import numpy as np
import torch
from torchao.quantization.pt2e import MovingAverageMinMaxObserver, MovingAveragePerChannelMinMaxObserver

# the rounding rules are the PTQ rewrite's (compress/pow2.py), applied to numpy copies of scales and observed tensors
from murso_edge.compress.pow2 import MSE_OFFSETS, Pow2Rounding, best_offset, offset_errors, pow2_array


def pow2_scale(scale: torch.Tensor, rounding: Pow2Rounding = "up") -> torch.Tensor:
    """:func:`murso_edge.compress.pow2.pow2_array` on a tensor (same dtype and device)."""
    return torch.from_numpy(pow2_array(scale.detach().cpu().numpy(), rounding)).to(scale.device)


def _zero_point(s: torch.Tensor, min_val: torch.Tensor, quant_min: int, quant_max: int, symmetric: bool):
    if symmetric:
        return torch.zeros((), dtype=torch.int32) if quant_min < 0 else torch.full((), (quant_min + quant_max + 1) // 2)
    return torch.clamp(torch.round(quant_min - torch.clamp(min_val, max=0.0) / s), quant_min, quant_max)


def _offset_errors(
    x: torch.Tensor, scale_up: torch.Tensor, min_val: torch.Tensor, quant_min: int, quant_max: int, symmetric: bool
) -> np.ndarray:
    """:func:`murso_edge.compress.pow2.offset_errors` of a tensor, with this module's zero point for each
    candidate scale (recomputed from the observed minimum, as :func:`_pow2_qparams` does)."""
    s_dtype = min_val.dtype

    def zero_point(s: float) -> int:
        return int(_zero_point(torch.tensor(s, dtype=s_dtype), min_val.cpu(), quant_min, quant_max, symmetric))

    return offset_errors(x.detach().cpu().numpy(), float(scale_up.reshape(-1)[0]), quant_min, quant_max, zero_point)


def _pow2_qparams(
    scale: torch.Tensor,
    zero_point: torch.Tensor,
    min_val: torch.Tensor,
    quant_min: int,
    quant_max: int,
    symmetric: bool,
    rounding: Pow2Rounding,
    offset: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    s = pow2_scale(scale, rounding) * 2.0**offset
    if symmetric:  # zero point stays the dtype's centre (0 for int8)
        return s, zero_point
    return s, _zero_point(s, min_val, quant_min, quant_max, False).to(zero_point.dtype)


class ActivationObserver(MovingAverageMinMaxObserver):
    """Per-tensor activation range: running min/max while ``calibrating``, then a moving average (``ema``)."""

    def __init__(self, *args, pow2: bool = False, pow2_rounding: Pow2Rounding = "up", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.pow2, self.pow2_rounding = pow2, pow2_rounding
        self.calibrating = True
        self.offset = 0  # chosen exponent offset of the ``mse`` rule (0 until :func:`mse_pass` ran)
        self._mse_errs: np.ndarray | None = None  # accumulating during the ``mse`` calibration pass

    @property
    def wants_mse(self) -> bool:
        return self.pow2 and self.pow2_rounding == "mse"

    def forward(self, x_orig: torch.Tensor) -> torch.Tensor:
        if self._mse_errs is not None and x_orig.numel():
            self._accumulate_mse(x_orig.detach().to(self.min_val.dtype))
            return x_orig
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
        return _pow2_qparams(s, zp, self.min_val, self.quant_min, self.quant_max, sym, self.pow2_rounding, self.offset)

    def _raw_scale_up(self) -> tuple[torch.Tensor, bool]:
        s, _ = MovingAverageMinMaxObserver.calculate_qparams(self)
        sym = self.qscheme in (torch.per_tensor_symmetric, torch.per_channel_symmetric)
        return pow2_scale(s, "up"), sym

    def start_mse(self) -> None:
        self._mse_errs = np.zeros(len(MSE_OFFSETS))

    def _accumulate_mse(self, x: torch.Tensor) -> None:
        s_up, sym = self._raw_scale_up()
        self._mse_errs += _offset_errors(x, s_up, self.min_val, self.quant_min, self.quant_max, sym)

    def finish_mse(self) -> int:
        """Keep the offset with the smallest accumulated error; returns it."""
        errs, self._mse_errs = self._mse_errs, None
        if errs is not None:
            self.offset = best_offset(errs)
        return self.offset


class WeightObserver(MovingAverageMinMaxObserver):
    """Per-tensor symmetric weight range of the current weights (averaging constant 1), optionally 2^k."""

    def __init__(self, *args, pow2: bool = False, pow2_rounding: Pow2Rounding = "up", **kwargs) -> None:
        kwargs["averaging_constant"] = 1.0
        super().__init__(*args, **kwargs)
        self.pow2, self.pow2_rounding = pow2, pow2_rounding
        self.last: torch.Tensor | None = None  # the weights last observed, for the ``mse`` exponent choice

    def forward(self, x_orig: torch.Tensor) -> torch.Tensor:
        if self.pow2 and self.pow2_rounding == "mse":
            # a copy: ``detach()`` shares the parameter's storage, and the optimiser updates it in place, so an
            # alias would let a frozen observer's exponent follow the weights trained after the freeze, and the
            # converted graph would quantize with an exponent the training forward never used
            self.last = x_orig.detach().to(self.min_val.dtype, copy=True)
        return super().forward(x_orig)

    @torch.jit.export
    def calculate_qparams(self) -> tuple[torch.Tensor, torch.Tensor]:
        s, zp = super().calculate_qparams()
        if not self.pow2:
            return s, zp
        offset = 0
        if self.pow2_rounding == "mse" and self.last is not None:
            errs = _offset_errors(self.last, pow2_scale(s, "up"), self.min_val, self.quant_min, self.quant_max, True)
            offset = best_offset(errs)
        return _pow2_qparams(s, zp, self.min_val, self.quant_min, self.quant_max, True, self.pow2_rounding, offset)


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


def activation_observers(model: torch.nn.Module) -> list[ActivationObserver]:
    return [m for m in model.modules() if isinstance(m, ActivationObserver)]


def end_calibration(model: torch.nn.Module) -> int:
    """Switch every activation observer from calibration (min/max) to training (moving average); returns how many."""
    n = 0
    for m in model.modules():
        if isinstance(m, ActivationObserver):
            m.calibrating = False
            n += 1
    return n
