"""Delete head input features together with the backbone channels that make them, so the saving is real.

A head input ``f_j`` is channel ``j`` of ``features.18`` (Conv2d 1x1 -> BatchNorm2d -> ReLU6) after global average
pooling, so deleting it deletes an output filter of that conv (320 weights), the channel's four BN values, and the
``j``-th input column of the position head and of the orientation head (its first Linear when low-rank). The coupling
is found by torch-pruning's DependencyGraph, traced on the model itself, rather than written out by hand: the group
it returns is checked to be exactly those four layers before anything is cut.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

import numpy as np
import torch
import torch_pruning as tp

from murso_edge.model.ursonet import MobileURSONet
from murso_edge.prune.groups import verified_group
from murso_edge.prune.head import FeatureStats, clone_model, ori_last


def coupled_modules(model: MobileURSONet) -> list[torch.nn.Module]:
    """The layers whose channels move with the head inputs, in the order the checks below expect."""
    last = model.features[len(model.features) - 1]
    return [last[0], last[1], model.pos[0], model.ori[1]]


def feature_group(model: MobileURSONet, remove: list[int]) -> tp.dependency.Group:
    """torch-pruning's group for deleting output channels ``remove`` of the backbone's last conv, verified: its
    weighted layers must be exactly the four coupled ones."""
    layers = coupled_modules(model)
    return verified_group(
        model, layers[0], remove, layers, "the head inputs", empty="prune_features would delete every head input"
    )


Compensation = Literal["none", "mean", "regression"]


def prune_features(
    model: MobileURSONet, keep: np.ndarray, stats: FeatureStats | None = None, compensate: Compensation = "mean"
) -> MobileURSONet:
    """A copy of ``model`` with only the head inputs ``keep`` (positions, any order; kept in ascending order).

    With calibration ``stats`` the heads absorb what the deleted features carried: ``mean`` folds their mean
    contribution into the biases (exact for a constant feature); ``regression`` also predicts them linearly from
    the kept features (ridge least squares on the calibration covariance) and folds that prediction into the kept
    columns, the closed-form optimum of the heads' squared output error on those images.
    """
    n = model.num_features
    keep = np.unique(np.asarray(keep, dtype=np.int64))
    if keep.size == 0 or keep[0] < 0 or keep[-1] >= n:
        raise ValueError(f"kept features must be non-empty positions in [0, {n})")
    if compensate != "none" and stats is None:
        raise ValueError(f"compensate={compensate!r} needs calibration statistics")
    remove = [int(i) for i in np.setdiff1d(np.arange(n), keep)]
    m = clone_model(model)
    if not remove:
        return m
    if compensate != "none":
        kept = [int(i) for i in keep]
        if compensate == "regression":
            a, c = stats.regression(kept, remove)
        else:
            a, c = torch.zeros(len(remove), len(kept), dtype=torch.float64), stats.mean[torch.as_tensor(remove)]
        _fold(m, kept, remove, a, c)
    feature_group(m, remove).prune()
    m.set_config(replace(model.config, num_features=int(keep.size)))
    return m


@torch.no_grad()
def _fold(model: MobileURSONet, keep: list[int], remove: list[int], a: torch.Tensor, c: torch.Tensor) -> None:
    """Substitute f_remove = A f_keep + c into every Linear that reads the head inputs."""
    k, r = torch.as_tensor(keep), torch.as_tensor(remove)
    for lin in (model.pos[0], model.ori[1]):
        w_rem = lin.weight.double()[:, r]
        lin.weight[:, k] += (w_rem @ a).to(lin.weight.dtype)
        delta = w_rem @ c
        if lin.bias is not None:
            lin.bias += delta.to(lin.bias.dtype)
        else:  # the bias-free first factor of a low-rank head: the constant passes through the second one
            last = ori_last(model)
            last.bias += (last.weight.double() @ delta).to(last.bias.dtype)
