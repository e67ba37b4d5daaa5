"""Empirical bias correction (Nagel et al. 2019): cancel the mean output shift that weight rounding causes.

Quantising ``W`` to ``W_q`` shifts a layer's expected output by ``(W_q - W) E[x]``; depthwise kernels, with few
weights per output, are hit hardest. With ``E[x]`` per input channel measured on the calibration images (float
model), each conv/linear bias is lowered by that shift, using the same per-channel symmetric int8 rounding that
onnxruntime applies to the weights afterwards.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable

import torch
from torch import nn


def fake_quant_per_channel(w: torch.Tensor, bits: int = 8) -> torch.Tensor:
    """Per-output-channel symmetric quantise-dequantise, range [-(2^(b-1)-1), 2^(b-1)-1] (onnxruntime's int8)."""
    qmax = 2 ** (bits - 1) - 1
    absmax = w.abs().flatten(1).amax(dim=1).clamp_min(1e-12)
    scale = (absmax / qmax).reshape(-1, *([1] * (w.ndim - 1)))
    return torch.clamp(torch.round(w / scale), -qmax, qmax) * scale


def fake_quant_per_tensor(w: torch.Tensor, bits: int = 8) -> torch.Tensor:
    """Per-tensor symmetric quantise-dequantise (one scale for the whole weight, as a per-tensor PTQ uses)."""
    qmax = 2 ** (bits - 1) - 1
    scale = w.abs().amax().clamp_min(1e-12) / qmax
    return torch.clamp(torch.round(w / scale), -qmax, qmax) * scale


@torch.no_grad()
def correct_bias(
    model: nn.Module, batches: Iterable[torch.Tensor], skip: set[str] | None = None, per_channel: bool = True
) -> nn.Module:
    """Return a copy of a BN-folded model whose conv/linear biases absorb the expected int8 weight error.

    ``per_channel`` must match the weight quantization that follows. A bias-free Linear (the inner factor of a
    low-rank head) is left alone: giving it a bias would change the model's shape description.
    """
    model = copy.deepcopy(model).eval()
    fake_quant = fake_quant_per_channel if per_channel else fake_quant_per_tensor
    layers = {
        n: m
        for n, m in model.named_modules()
        if isinstance(m, (nn.Conv2d, nn.Linear))
        and n not in (skip or set())
        and not (isinstance(m, nn.Linear) and m.bias is None)
    }
    sums: dict[str, torch.Tensor] = {}
    count = {"n": 0}

    def hook(name):
        def fn(_m, inputs):
            x = inputs[0]
            mean = x.mean(dim=(0, 2, 3)) if x.ndim == 4 else x.mean(dim=0)
            sums[name] = sums.get(name, 0) + mean * x.shape[0]

        return fn

    handles = [m.register_forward_pre_hook(hook(n)) for n, m in layers.items()]
    for x in batches:
        model(x)
        count["n"] += x.shape[0]
    for h in handles:
        h.remove()
    if count["n"] == 0:
        raise ValueError("bias correction needs calibration images")
    for name, m in layers.items():
        ex = sums[name] / count["n"]
        err = fake_quant(m.weight) - m.weight
        if isinstance(m, nn.Linear):
            shift = err @ ex
        elif m.groups == m.in_channels and m.groups > 1:
            shift = err.flatten(1).sum(dim=1) * ex
        else:
            shift = err.sum(dim=(2, 3)) @ ex
        if m.bias is None:
            m.bias = nn.Parameter(torch.zeros(m.out_channels if isinstance(m, nn.Conv2d) else m.out_features))
        m.bias.data -= shift
    return model
