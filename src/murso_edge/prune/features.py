"""Delete head input features together with the backbone channels that make them, so the saving is real.

A head input ``f_j`` is channel ``j`` of ``features.18`` (Conv2d 1x1 -> BatchNorm2d -> ReLU6) after global average
pooling, so deleting it deletes an output filter of that conv (320 weights), the channel's four BN values, and the
``j``-th input column of the position head and of the orientation head (its first Linear when low-rank). The coupling
is found by torch-pruning's DependencyGraph, traced on the model itself, rather than written out by hand: the group
it returns is checked to be exactly those four layers before anything is cut.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
import torch_pruning as tp

from murso_edge.model.ursonet import MobileURSONet
from murso_edge.prune.head import clone_model, ori_last, ori_matrix

# Any input works for tracing: the network is convolutional up to a global pool; this one is cheap.
_TRACE_INPUT = (1, 3, 64, 64)


def coupled_modules(model: MobileURSONet) -> list[torch.nn.Module]:
    """The layers whose channels move with the head inputs, in the order the checks below expect."""
    last = model.features[len(model.features) - 1]
    return [last[0], last[1], model.pos[0], model.ori[1]]


def feature_group(model: MobileURSONet, remove: list[int]) -> tp.dependency.Group:
    """torch-pruning's group for deleting output channels ``remove`` of the backbone's last conv, verified."""
    with torch.enable_grad():  # the dependency graph is traced through autograd
        dg = tp.DependencyGraph().build_dependency(model, example_inputs=torch.zeros(_TRACE_INPUT), verbose=False)
    conv = coupled_modules(model)[0]
    group = dg.get_pruning_group(conv, tp.prune_conv_out_channels, idxs=remove)
    # the group also lists the parameter-free ops in between (ReLU6, pool, flatten, transposes): only layers with
    # weights are cut, and those must be exactly the four coupled ones
    touched = {id(m) for m in (item.dep.target.module for item in group) if _has_weights(m)}
    if touched != {id(m) for m in coupled_modules(model)}:
        names = sorted(n for n, m in model.named_modules() if id(m) in touched)
        raise RuntimeError(f"unexpected coupling of the head inputs: {names}")
    if not dg.check_pruning_group(group):
        raise ValueError("prune_features would delete every head input")
    return group


def _has_weights(obj: object) -> bool:
    return isinstance(obj, torch.nn.Module) and any(True for _ in obj.parameters(recurse=False))


def prune_features(model: MobileURSONet, keep: np.ndarray, feature_mean: torch.Tensor | None = None) -> MobileURSONet:
    """A copy of ``model`` with only the head inputs ``keep`` (positions, any order; kept in ascending order).

    ``feature_mean`` (F,), the calibration mean of the head inputs, folds each deleted feature's mean contribution
    into both heads' biases, so only its variation around the mean is lost (exact for a constant feature).
    """
    n = model.num_features
    keep = np.unique(np.asarray(keep, dtype=np.int64))
    if keep.size == 0 or keep[0] < 0 or keep[-1] >= n:
        raise ValueError(f"kept features must be non-empty positions in [0, {n})")
    remove = [int(i) for i in np.setdiff1d(np.arange(n), keep)]
    m = clone_model(model)
    if not remove:
        return m
    if feature_mean is not None:
        _fold_mean(m, remove, feature_mean)
    feature_group(m, remove).prune()
    m.set_config(replace(model.config, num_features=int(keep.size)))
    return m


@torch.no_grad()
def _fold_mean(model: MobileURSONet, remove: list[int], mean: torch.Tensor) -> None:
    idx = torch.as_tensor(remove, dtype=torch.long)
    mu = mean.double()[idx]
    w_ori, _ = ori_matrix(model)
    ori_last(model).bias.add_((w_ori[:, idx] @ mu).to(ori_last(model).bias.dtype))
    pos = model.pos[0]
    pos.bias.add_((pos.weight.double()[:, idx] @ mu).to(pos.bias.dtype))
