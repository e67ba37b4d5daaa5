"""Conv + BatchNorm folding: the first step of every deployment path (int8 convs carry no BatchNorm).

Folding is exact in eval mode: ``y = g (W x + b - mu) / sqrt(var + eps) + beta`` becomes one conv with
``W' = W g / sigma`` and ``b' = (b - mu) g / sigma + beta``. The BatchNorm is replaced by ``Identity`` so that
module paths (and thus ``keep_float`` patterns and state_dict keys of the convs) are unchanged.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """A new Conv2d (with bias) equal to ``bn(conv(x))`` in eval mode."""
    fused = copy.deepcopy(conv)
    sigma = torch.sqrt(bn.running_var + bn.eps)
    gain = bn.weight / sigma
    w = conv.weight * gain.reshape(-1, 1, 1, 1)
    b = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    fused.weight = nn.Parameter(w.detach().clone())
    fused.bias = nn.Parameter(((b - bn.running_mean) * gain + bn.bias).detach().clone())
    return fused


@torch.no_grad()
def fold_batchnorm(model: nn.Module) -> nn.Module:
    """Return an eval-mode copy of ``model`` with every Conv2d -> BatchNorm2d pair inside a Sequential folded."""
    model = copy.deepcopy(model).eval()
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for a, b in zip(names, names[1:]):
            conv, bn = module._modules[a], module._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                module._modules[a] = fold_conv_bn(conv, bn)
                module._modules[b] = nn.Identity()
    return model
