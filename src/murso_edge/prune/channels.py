"""Delete expansion channels of the backbone's inverted residual blocks (``prune_channels``).

A block is expand 1x1 conv -> BN -> ReLU6 -> depthwise 3x3 -> BN -> ReLU6 -> project 1x1 conv -> BN (+ skip).
Hidden channel ``j`` is output filter ``j`` of the expand conv, channel ``j`` of both BatchNorms, depthwise filter
``j`` and input column ``j`` of the project conv; deleting it leaves the block's input and output widths, hence
the residual additions, untouched, so each block is pruned on its own. Blocks 15-17 (hidden width 960) hold 1.1 M
of the 8-bin model's 2.85 M weights: below 8 bits these are what the 1 MB budget has to pay for
(docs/mixed-precision.md). The coupling is found by torch-pruning's DependencyGraph on the model itself and checked
to be exactly those five layers before anything is cut, as ``prune/features.py`` does for the head inputs.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace
from typing import Literal

import numpy as np
import torch
import torch_pruning as tp
from torch import nn

from murso_edge.model.mobilenet_v2 import InvertedResidual, default_hidden_channels
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.prune.groups import verified_group
from murso_edge.prune.head import FeatureStats, clone_model

ChannelImportance = Literal["activation", "l2"]
ChannelCompensation = Literal["none", "mean", "regression"]


def expanding_blocks(model: MobileURSONet) -> list[int]:
    """Indices into ``model.features`` of the blocks with an expansion conv (2..17): the ones that can be pruned."""
    return [i for i, m in enumerate(model.features) if isinstance(m, InvertedResidual) and len(m.conv) == 4]


def block_layers(block: InvertedResidual) -> list[nn.Module]:
    """expand conv, its BN, depthwise conv, its BN, project conv: the layers a hidden channel lives in."""
    return [block.conv[0][0], block.conv[0][1], block.conv[1][0], block.conv[1][1], block.conv[2]]


def hidden_group(model: MobileURSONet, block: int, remove: list[int], *, scoring: bool = False) -> tp.dependency.Group:
    """torch-pruning's group for deleting hidden channels ``remove`` of ``features[block]``, verified: its weighted
    layers must be exactly the block's expand conv, BNs, depthwise and project conv (``scoring``: a group of every
    channel, for an importance, which is never pruned)."""
    layers = block_layers(model.features[block])
    empty = None if scoring else f"block {block}: would delete every hidden channel"
    return verified_group(model, layers[0], remove, layers, f"block {block}'s hidden channels", empty=empty)


@torch.no_grad()
def hidden_stats(model: MobileURSONet, batches: Iterable[torch.Tensor], blocks: list[int]) -> dict[int, FeatureStats]:
    """Per block, the mean and covariance (float64) of the hidden channels after the depthwise ReLU6 (what the
    project conv reads), every pixel of every image a sample: the importance and the compensations use them."""
    sums: dict[int, torch.Tensor] = {}
    outer: dict[int, torch.Tensor] = {}
    count = {b: 0 for b in blocks}
    hooks = []
    for b in blocks:

        def hook(_m: nn.Module, _i: object, out: torch.Tensor, b: int = b) -> None:
            h = out.double().permute(0, 2, 3, 1).reshape(-1, out.shape[1])
            s, o = h.sum(0), h.T @ h
            sums[b], outer[b] = (s, o) if b not in sums else (sums[b] + s, outer[b] + o)
            count[b] += h.shape[0]

        hooks.append(model.features[b].conv[1].register_forward_hook(hook))
    was = model.training
    model.eval()
    try:
        for x in batches:
            model(x)
    finally:
        for h in hooks:
            h.remove()
        model.train(was)
    if not count or min(count.values()) == 0:
        raise ValueError("no calibration images reached the blocks")
    stats = {}
    for b in blocks:
        mu = sums[b] / count[b]
        stats[b] = FeatureStats(mu, outer[b] / count[b] - torch.outer(mu, mu))
    return stats


def channel_importance(
    model: MobileURSONet, block: int, importance: ChannelImportance, stats: FeatureStats | None
) -> np.ndarray:
    """A score per hidden channel of ``features[block]`` (higher = keep).

    ``activation``: mean activation x L2 norm of the project conv's column, the size of what the channel adds to
    the block's output on the calibration images (ReLU6 makes it non-negative, so the mean is its typical size).
    ``l2``: torch-pruning's group magnitude (L2 over every weight of the group, each layer's norms normalised),
    data-free."""
    proj = model.features[block].conv[2].weight.detach().double()  # (out, hidden, 1, 1)
    if importance == "activation":
        if stats is None:
            raise ValueError("importance 'activation' needs calibration images")
        return (stats.mean * proj.flatten(1).norm(dim=0)).numpy()
    n = proj.shape[1]
    group = hidden_group(model, block, list(range(n)), scoring=True)
    score = tp.importance.GroupMagnitudeImportance(p=2)(group)
    return score.detach().double().numpy()


@torch.no_grad()
def compensate(
    model: MobileURSONet, block: int, keep: list[int], remove: list[int], stats: FeatureStats, how: ChannelCompensation
) -> None:
    """Fold what the deleted channels carried into the kept ones and the project BatchNorm.

    The project conv is linear, y = W_K h_K + W_R h_R. ``mean`` replaces h_R by its calibration mean m_R (exact for
    a constant channel); ``regression`` by its least-squares prediction A h_K + c from the kept channels (ridge,
    every calibration pixel a sample; exact for a channel that is a linear combination of kept ones; ThiNet's and
    He et al.'s 2017 reconstruction, in closed form). W_K += W_R A; the constant W_R c goes into the BatchNorm's
    running mean (eval mode: BN(y + d) = BN'(y) with mean - d)."""
    if how == "none":
        return
    proj, bn = model.features[block].conv[2], model.features[block].conv[3]
    k, r = torch.as_tensor(keep), torch.as_tensor(remove)
    w = proj.weight.detach().double()[:, :, 0, 0]
    w_r = w[:, r]
    if how == "regression":
        a, c = stats.regression(keep, remove)
        proj.weight[:, k, 0, 0] += (w_r @ a).to(proj.weight.dtype)
    else:
        c = stats.mean[r]
    bn.running_mean -= (w_r @ c).to(bn.running_mean.dtype)


def prune_hidden(
    model: MobileURSONet,
    keep: dict[int, np.ndarray],
    stats: dict[int, FeatureStats] | None = None,
    how: ChannelCompensation = "mean",
) -> MobileURSONet:
    """A copy of ``model`` keeping, in each block ``b`` of ``keep``, only the hidden channels ``keep[b]``.

    With ``stats`` (``hidden_stats`` on calibration images) the deleted channels are compensated ``how``
    (:func:`compensate`)."""
    m = clone_model(model)
    hidden = list(m.config.hidden_channels or default_hidden_channels(m.config.width_mult))
    for b, kept in sorted(keep.items()):
        n = m.features[b].conv[2].in_channels
        kept = np.unique(np.asarray(kept, dtype=np.int64))
        if kept.size == 0 or kept[0] < 0 or kept[-1] >= n:
            raise ValueError(f"block {b}: kept channels must be non-empty positions in [0, {n})")
        remove = [int(i) for i in np.setdiff1d(np.arange(n), kept)]
        if not remove:
            continue
        if stats is not None:
            compensate(m, b, [int(i) for i in kept], remove, stats[b], how)
        hidden_group(m, b, remove).prune()
        hidden[b - 1] = int(kept.size)
    m.set_config(replace(m.config, hidden_channels=tuple(hidden)))
    return m
