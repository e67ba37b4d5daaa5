"""Cross-layer equalisation (Nagel et al. 2019, "Data-Free Quantization") for MobileNet-v2.

Depthwise convolutions are why per-tensor PTQ collapses on MobileNet-v2: after BN folding, channel ranges of one
kernel differ by orders of magnitude. CLE rescales output channel ``i`` of a layer by ``1/s_i`` and the matching
input channel of the next layer by ``s_i`` with ``s_i = sqrt(r1_i / r2_i)``, which equalises both layers'
per-channel weight ranges and leaves the function unchanged when the activation between them is positively
homogeneous.

ReLU6 is not: after the rescaling its clip would have to sit at ``6 / s_i``. Two ways to deal with that:

- ``relu6: keep`` (default): bound each scale so the clip at 6 never binds differently. With ``m_i`` the largest
  pre-activation of channel ``i`` on the calibration images, ``relu6(y / s) == relu6(y) / s`` for every observed
  ``y`` exactly when ``m_i <= 6 * min(1, s)``: a channel that reaches the clip keeps ``s = 1``, and no channel is
  scaled up past the clip (``s >= m_i / 6``). The float function is unchanged on the calibration images; on
  other images only where a channel exceeds its calibrated maximum, and the pipeline measures the float model
  after the stage.
- ``relu6: to_relu``: the DFQ paper's choice, ReLU6 becomes ReLU inside equalised chains and scales are free.
  This network relies on the clip (measured: float ESA 0.352 -> 2.530 on the 425k model), so it is kept only for
  recipes that asked for it (v1 ``quantize.equalize``).

Only chains with no residual add in between are equalised: expand -> depthwise -> project inside each inverted
residual, and the stem conv -> first block.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from typing import Literal

import torch
from torch import nn

from murso_edge.model.mobilenet_v2 import InvertedResidual

RELU6_CLIP = 6.0

Chain = list[tuple[nn.Conv2d, nn.Module | None]]


def _chains(model: nn.Module) -> list[Chain]:
    """Conv chains (conv, the ConvBNReLU holding its activation, or None) along which scales can move."""
    feats = model.features
    chains = []
    stem = feats[0]
    first: InvertedResidual = feats[1]
    chains.append([(stem[0], stem), (first.conv[0][0], first.conv[0]), (first.conv[1], None)])
    for block in list(feats)[2:-1]:
        c = block.conv
        chains.append([(c[0][0], c[0]), (c[1][0], c[1]), (c[2], None)])
    return chains


def _is_depthwise(conv: nn.Conv2d) -> bool:
    return conv.groups == conv.in_channels and conv.groups > 1


def _out_range(conv: nn.Conv2d) -> torch.Tensor:
    return conv.weight.detach().abs().flatten(1).amax(dim=1)


def _in_range(conv: nn.Conv2d) -> torch.Tensor:
    w = conv.weight.detach().abs()
    if _is_depthwise(conv):  # input channel i == output channel i
        return w.flatten(1).amax(dim=1)
    return w.transpose(0, 1).flatten(1).amax(dim=1)


def _pair_scales(c1: nn.Conv2d, c2: nn.Conv2d, peak: torch.Tensor | None) -> torch.Tensor:
    """``s_i = sqrt(r1_i / r2_i)``, bounded (when ``peak``, the channels' largest pre-activations, is given) so that
    ReLU6's clip at 6 acts on every observed value as it did before: ``s = 1`` where a channel reaches the clip,
    ``s >= peak / 6`` elsewhere. Empty channels keep ``s = 1``."""
    r1, r2 = _out_range(c1), _in_range(c2)
    s = torch.sqrt(r1.clamp_min(1e-12) / r2.clamp_min(1e-12))
    s = torch.where((r1 > 1e-12) & (r2 > 1e-12), s, torch.ones_like(s))
    if peak is not None:
        s = torch.maximum(s, peak / RELU6_CLIP)
        s = torch.where((peak >= RELU6_CLIP) | (peak <= 0), torch.ones_like(s), s)
    return s


def _apply(c1: nn.Conv2d, c2: nn.Conv2d, s: torch.Tensor) -> None:
    c1.weight.data /= s.reshape(-1, 1, 1, 1)
    if c1.bias is not None:
        c1.bias.data /= s
    if _is_depthwise(c2):
        c2.weight.data *= s.reshape(-1, 1, 1, 1)
    else:
        c2.weight.data *= s.reshape(1, -1, 1, 1)


def _relu6_to_relu(seq: nn.Module) -> None:
    for name, m in seq.named_children():
        if isinstance(m, nn.ReLU6):
            seq._modules[name] = nn.ReLU(inplace=True)


@torch.no_grad()
def channel_peaks(model: nn.Module, batches: Iterable[torch.Tensor]) -> dict[int, torch.Tensor]:
    """Largest pre-activation of every output channel of every chain conv that feeds a ReLU6, over ``batches``
    (keyed by ``id(conv)``)."""
    convs = [conv for chain in _chains(model) for conv, act in chain[:-1]]
    peaks: dict[int, torch.Tensor] = {}

    def hook(mod: nn.Module, _inp, out: torch.Tensor) -> None:
        m = out.detach().amax(dim=(0, 2, 3))
        peaks[id(mod)] = torch.maximum(peaks[id(mod)], m) if id(mod) in peaks else m

    handles = [c.register_forward_hook(hook) for c in convs]
    try:
        n = 0
        for x in batches:
            model(x)
            n += len(x)
    finally:
        for h in handles:
            h.remove()
    if n == 0:
        raise ValueError("equalize: no calibration images")
    return peaks


@torch.no_grad()
def equalize(
    model: nn.Module,
    iterations: int = 20,
    tol: float = 1e-4,
    relu6: Literal["keep", "to_relu"] = "to_relu",
    batches: Iterable[torch.Tensor] | None = None,
) -> nn.Module:
    """Return a copy of a BN-folded MobileURSONet with cross-layer-equalised weights.

    ``relu6="keep"`` needs ``batches`` (calibration inputs) for the channels' peaks; ``"to_relu"`` swaps ReLU6 for
    ReLU inside chains and needs no data.
    """
    if any(isinstance(m, nn.BatchNorm2d) for m in model.modules()):
        raise ValueError("equalize needs a BatchNorm-folded model: put fold_bn before it")
    model = copy.deepcopy(model).eval()
    peaks = None
    if relu6 == "keep":
        if batches is None:
            raise ValueError("equalize with relu6='keep' needs calibration batches")
        peaks = channel_peaks(model, batches)
    for chain in _chains(model):
        if relu6 == "to_relu":
            for _, act_parent in chain[:-1]:
                _relu6_to_relu(act_parent)
        for _ in range(iterations):
            moved = 0.0
            for (c1, _), (c2, _) in zip(chain, chain[1:]):
                peak = peaks[id(c1)] if peaks is not None else None
                s = _pair_scales(c1, c2, peak)
                _apply(c1, c2, s)
                if peaks is not None:
                    peaks[id(c1)] = peak / s  # channel i of c1 now outputs y / s_i
                moved = max(moved, float(s.log().abs().max()))
            if moved < tol:
                break
    return model


def range_spread(model: nn.Module) -> float:
    """Median over depthwise convs of (largest / smallest output-channel range): what CLE reduces."""
    spreads = []
    for m in model.modules():
        if isinstance(m, nn.Conv2d) and m.groups > 1:
            r = _out_range(m)
            spreads.append(float(r.max() / r.clamp_min(1e-12).min()))
    return float(torch.tensor(spreads).median()) if spreads else 1.0


def per_tensor_step_ratio(before: nn.Module, after: nn.Module) -> float:
    """Median over convs of (per-tensor int8 weight step after / before): < 1 means finer grids after CLE."""
    ratios = []
    for (_, a), (_, b) in zip(before.named_modules(), after.named_modules(), strict=True):
        if isinstance(a, nn.Conv2d) and isinstance(b, nn.Conv2d):
            wa, wb = a.weight.detach(), b.weight.detach()
            ratios.append(float(wb.abs().max() / wa.abs().max().clamp_min(1e-12)))
    return float(torch.tensor(ratios).median()) if ratios else 1.0
