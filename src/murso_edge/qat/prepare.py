"""The QAT verbs on a model: prepare (fold, export, annotate), calibrate, freeze on a schedule, convert.

BatchNorm is folded *before* ``torch.export`` rather than trained with PT2E's fused conv-bn QAT pattern:

- the deployed graph has no BatchNorm: training the folded graph trains exactly the weights and the int32 biases
  (scale s_in * s_w) that the artifact carries; PT2E's convert-time fold leaves float biases on the convolutions,
  which onnxruntime and integer accelerators need as int32;
- QAT here fine-tunes a converged model for hundreds to a few thousand images at batch 16-32 on CPU; batch
  statistics of so few images are noisier than the running statistics of the 700k-image training run, and a
  conv-bn pattern whose BatchNorm is frozen (the usual QAT schedule, and the only sound one at this batch size) is
  mathematically the folded convolution;
- without BatchNorm or Dropout in the graph there is no train/eval rewrite of the exported model to get wrong:
  the training forward is the deployed forward, fake quantization included.

Dropout (the orientation head's, p = 0.2) is removed for the same reason: its 1/(1-p) training-time scaling would
also widen the range the orientation Gemm's input observer learns.

Biases are fake-quantized too (:class:`BiasFakeQuantize`): PT2E's derived-qparams observer for a bias passes it
through in float while training, and only ``convert_pt2e`` rounds it to int32 at s_in * s_w. With 8-bit input
and weight scales that step is coarse (about 1e-3 on activations of order 1): the float-bias network and the
artifact then round ~0.2 % of every layer's activations to a neighbouring level, which compounds into a torch vs
onnxruntime ESA gap of 1-3 %. Training against the int32 bias removes that gap.
"""

from __future__ import annotations

import contextlib
import copy
import warnings
from collections.abc import Iterable

import numpy as np
import torch
from torch import nn
from torchao.quantization.pt2e import (
    DerivedObserverOrFakeQuantize,
    FakeQuantizeBase,
    disable_fake_quant,
    disable_observer,
    enable_fake_quant,
)
from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_qat_pt2e

from murso_edge.compress.fold import fold_batchnorm
from murso_edge.model.ursonet import MobileURSONet, ModelConfig, decode_orientation, decode_position
from murso_edge.progress import track
from murso_edge.qat.learned import start_learning
from murso_edge.qat.observers import ActivationObserver, activation_observers, end_calibration
from murso_edge.qat.quantizer import MursoQuantizer
from murso_edge.qat.scheme import QatScheme

MAX_BATCH = 4096


def deployable_float(model: MobileURSONet) -> MobileURSONet:
    """An eval-mode copy with BatchNorm folded and Dropout removed: the float network the artifact quantizes."""
    m = fold_batchnorm(model)
    for module in m.modules():
        for name, child in module.named_children():
            if isinstance(child, nn.Dropout):
                setattr(module, name, nn.Identity())
    return m.eval()


class BiasFakeQuantize(DerivedObserverOrFakeQuantize):
    """A bias's derived int32 quantization (scale s_in * s_w, zero point 0) applied in the training forward, with a
    straight-through gradient; ``convert_pt2e`` treats it as the derived observer it extends."""

    enabled: bool = True

    @classmethod
    def replacing(cls, obs: DerivedObserverOrFakeQuantize) -> BiasFakeQuantize:
        return cls(obs.dtype, obs.obs_or_fqs, obs.derive_qparams_fn, obs.quant_min, obs.quant_max, obs.qscheme,
                   obs.ch_axis)  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x
        scale, _ = self.calculate_qparams()
        q = torch.clamp(torch.round(x / scale), self.quant_min, self.quant_max) * scale
        return x + (q - x).detach()


def _fake_quantize_biases(prepared: torch.fx.GraphModule) -> int:
    """Swap every derived (bias) observer of a prepared graph for :class:`BiasFakeQuantize`; returns how many."""
    n = 0
    for name, mod in list(prepared.named_children()):
        if type(mod) is DerivedObserverOrFakeQuantize and mod.dtype == torch.int32:
            setattr(prepared, name, BiasFakeQuantize.replacing(mod))
            n += 1
    return n


def _set_bias_fake_quant(model: nn.Module, enabled: bool) -> None:
    for m in model.modules():
        if isinstance(m, BiasFakeQuantize):
            m.enabled = enabled


def prepare_qat_model(
    model: MobileURSONet, scheme: QatScheme, input_hw: tuple[int, int]
) -> tuple[torch.fx.GraphModule, MursoQuantizer]:
    """torch.export the deployable float model (dynamic batch) and insert fake quantization per ``scheme``."""
    float_model = deployable_float(model)
    h, w = input_hw
    example = torch.zeros(2, 3, h, w)
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    gm = torch.export.export(float_model, (example,), dynamic_shapes=({0: batch},)).module()
    quantizer = MursoQuantizer(scheme)
    prepared = prepare_qat_pt2e(gm, quantizer)
    _fake_quantize_biases(prepared)
    return prepared, quantizer


@torch.no_grad()
def calibrate(prepared: torch.fx.GraphModule, batches: Iterable[np.ndarray], ema: float = 0.01) -> int:
    """Set every observer's range from float activations (fake quantization off, as onnxruntime's MinMax
    calibrator sees them), then switch activation observers to a moving average with constant ``ema`` for
    fine-tuning. Observers with ``pow2_rounding: mse`` then pick their exponent in a second pass over the same
    images (:func:`mse_pass`). Learned scales (``learn_scales``) start from the calibrated ones.
    Returns the number of images seen."""
    prepared.apply(disable_fake_quant)
    _set_bias_fake_quant(prepared, False)
    batches = [torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)) for x in batches]
    n = 0
    for x in track(batches, "qat calibrate (min/max)", sum(len(x) for x in batches)):
        prepared(x)
        n += len(x)
    if n == 0:
        raise ValueError("calibration saw no images")
    mse_pass(prepared, batches)
    prepared.apply(enable_fake_quant)
    _set_bias_fake_quant(prepared, True)
    end_calibration(prepared)
    for m in prepared.modules():
        if isinstance(m, ActivationObserver):
            m.averaging_constant = ema
    start_learning(prepared)
    return n


@torch.no_grad()
def mse_pass(prepared: torch.fx.GraphModule, batches: list[torch.Tensor]) -> dict[int, int]:
    """For activation observers with ``pow2_rounding: mse``: accumulate, over the calibration images, the squared
    quantization error of each candidate exponent (ranges already fixed by the min/max pass; float activations
    flow on, fake quantization stays off) and keep the best. Returns how many observers chose each offset."""
    chosen: dict[int, int] = {}
    observers = [o for o in activation_observers(prepared) if o.wants_mse]
    if not observers:
        return chosen
    for o in observers:
        o.start_mse()
    for x in track(batches, "qat calibrate (mse exponents)", sum(len(x) for x in batches)):
        prepared(x)
    for o in observers:
        off = o.finish_mse()
        chosen[off] = chosen.get(off, 0) + 1
    return chosen


def freeze_observers(model: nn.Module) -> None:
    """Stop every observer: scales and zero points stay as they are, fake quantization goes on."""
    model.apply(disable_observer)


class FreezeObservers:
    """Training callback: freeze every observer once ``after_images`` images have been seen (ranges first follow
    the changing weights and activations, then the weights adapt to fixed quantization grids)."""

    def __init__(self, after_images: int) -> None:
        self.after_images = after_images
        self.frozen_at: int | None = None

    def on_step(self, model: nn.Module, images_seen: int) -> None:
        if self.frozen_at is None and images_seen >= self.after_images:
            freeze_observers(model)
            self.frozen_at = images_seen


def no_mode_switch(model: nn.Module) -> None:
    """The engine's ``train_mode`` for a prepared graph: nothing to switch (no BatchNorm, no Dropout), and PT2E
    graphs refuse ``.train()`` / ``.eval()``."""


class FakeQuantPose(nn.Module):
    """A prepared (fake-quantized) graph with the float model's ``predict`` and decoding, for torch evaluation.

    ``train()`` / ``eval()`` only flip this wrapper's flag: the exported graph has no mode-dependent ops, and
    PT2E graphs raise on ``.eval()``. Observers should be frozen before evaluating (or eval images would move
    the ranges).
    """

    def __init__(self, graph: torch.fx.GraphModule, config: ModelConfig) -> None:
        super().__init__()
        self.graph = graph
        self.config = config
        self.bins = config.orientation_bins()

    def train(self, mode: bool = True) -> FakeQuantPose:
        self.training = mode
        return self

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.graph(x)

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pos, ori = self.graph(x)
        return decode_orientation(ori, self.bins), decode_position(pos, self.config.position_encoding)


def copy_graph(prepared: torch.fx.GraphModule) -> torch.fx.GraphModule:
    """A deep copy of a prepared graph: weights, observers' ranges and their Python state (mse offsets, the
    weights an mse observer last saw) together, so a snapshot converts exactly as the original would have."""
    with warnings.catch_warnings():
        # deep-copying an exported graph trips torch's own deprecated pytree check (LeafSpec), not ours
        warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)
        return copy.deepcopy(prepared)


@contextlib.contextmanager
def observers_paused(model: nn.Module):
    """Fake quantization stays on, observers stop, for scoring images that must not move the ranges; each
    quantizer's own on/off state comes back afterwards."""
    fqs = [m for m in model.modules() if isinstance(m, FakeQuantizeBase)]
    saved = [m.observer_enabled.clone() for m in fqs]
    model.apply(disable_observer)
    try:
        yield
    finally:
        for m, s in zip(fqs, saved, strict=True):
            m.observer_enabled.copy_(s)


def convert(prepared: torch.fx.GraphModule) -> torch.fx.GraphModule:
    """``convert_pt2e`` on a copy (the prepared model stays usable): fake quantizers -> quantize/dequantize ops
    with their learned scales, weights stored as int8 constants."""
    freeze_observers(prepared)
    return convert_pt2e(copy_graph(prepared), fold_quantize=True)
