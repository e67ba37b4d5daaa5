"""Conv + BatchNorm folding: the first step of every deployment path (int8 convs carry no BatchNorm).

Folding is exact in eval mode: ``y = g (W x + b - mu) / sqrt(var + eps) + beta`` becomes one conv with
``W' = W g / sigma`` and ``b' = (b - mu) g / sigma + beta``. The BatchNorm is replaced by ``Identity`` so that
module paths (and thus ``keep_float`` patterns and state_dict keys of the convs) are unchanged.

Dead channels (:func:`zero_dead_channels`, optional): a BatchNorm whose running variance is ~0 saw a constant
input channel for the whole training run (in this network: a depthwise channel whose expand channel never fires).
Its gain ``g / sqrt(var + eps)`` is then ~``g / sqrt(eps)``, a few hundred, so after folding that one channel's
weights are 10-70x the layer's typical range although they only ever multiply zeros. A per-tensor int8 scale set
by them rounds most of the layer's live channels to a handful of levels. Zeroing those weights (and setting the
BatchNorm's mean so that the channel still outputs the constant it output in training, ``beta``) changes nothing
the network computed on its training data and gives per-tensor weights the live channels' range.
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


DEAD_VARIANCE = 0.1  # dead: BatchNorm running variance below this fraction of eps (training std < ~1e-3)


def _conv_bn_pairs(model: nn.Module):
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for a, b in zip(names, names[1:]):
            conv, bn = module._modules[a], module._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                yield module, a, b


@torch.no_grad()
def zero_dead_channels(model: nn.Module, rel_variance: float = DEAD_VARIANCE) -> tuple[nn.Module, dict[str, list[int]]]:
    """A copy of an unfolded model whose dead channels (BatchNorm running variance < ``rel_variance * eps``) have
    zero conv weights and output exactly their BatchNorm's ``beta``; returns it and ``{conv path: [channels]}``.

    Raises ``ValueError`` on a model without BatchNorm (already folded: the statistics that prove a channel dead
    are gone), so a recipe that puts this after ``fold_bn`` fails loudly instead of doing nothing.
    """
    model = copy.deepcopy(model).eval()
    paths = {id(m): n for n, m in model.named_modules()}
    found: dict[str, list[int]] = {}
    pairs = list(_conv_bn_pairs(model))
    if not pairs:
        raise ValueError("no Conv -> BatchNorm pairs: dead channels are found from BatchNorm statistics, "
                         "so this must run before BatchNorm folding")  # fmt: skip
    for module, a, b in pairs:
        conv, bn = module._modules[a], module._modules[b]
        dead = (bn.running_var < rel_variance * bn.eps).nonzero().flatten()
        if dead.numel() == 0:
            continue
        conv.weight[dead] = 0.0
        # the conv now outputs its bias (or 0) there; BatchNorm maps its running mean to beta
        bn.running_mean[dead] = conv.bias[dead] if conv.bias is not None else 0.0
        found[paths[id(conv)]] = dead.tolist()
    return model, found


@torch.no_grad()
def fold_batchnorm(model: nn.Module) -> nn.Module:
    """Return an eval-mode copy of ``model`` with every Conv2d -> BatchNorm2d pair inside a Sequential folded."""
    model = copy.deepcopy(model).eval()
    for module, a, b in list(_conv_bn_pairs(model)):
        module._modules[a] = fold_conv_bn(module._modules[a], module._modules[b])
        module._modules[b] = nn.Identity()
    return model
