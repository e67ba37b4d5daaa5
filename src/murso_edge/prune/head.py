"""Read and rewrite the two heads of a Mobile-URSONet as plain matrices, whatever shape pruning gave them.

Every pruning method here reasons about the orientation head as one affine map ``logits = W f + b`` (K x F), even
when it is stored low-rank as ``ori[-1](ori[1](f))``; these helpers are that single view, so the methods compose in
any order (bins after low-rank, features after bins, ...).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable

import numpy as np
import torch
from torch import nn

from murso_edge.model.ursonet import MobileURSONet


def ori_last(model: MobileURSONet) -> nn.Linear:
    """The Linear that produces the orientation outputs (the only one with a bias)."""
    return model.ori[-1]


def ori_matrix(model: MobileURSONet) -> tuple[torch.Tensor, torch.Tensor]:
    """The orientation head as (W (K, F), b (K,)) in float64: the product of its factors when low-rank."""
    with torch.no_grad():
        last = ori_last(model)
        w = last.weight.double()
        if model.config.ori_rank is not None:
            w = w @ model.ori[1].weight.double()
        return w.clone(), last.bias.double().clone()


def clone_model(model: MobileURSONet) -> MobileURSONet:
    """A deep copy in eval mode: stages never modify their input (it may be the run's baseline, the teacher)."""
    m = copy.deepcopy(model)
    m.eval()
    return m


@torch.no_grad()
def pooled_features(model: MobileURSONet, batches: Iterable[np.ndarray | torch.Tensor]) -> torch.Tensor:
    """(N, F) head inputs (backbone + global average pool) of every image, in float32."""
    model.eval()
    out = [model.forward_features(torch.as_tensor(x)) for x in batches]
    if not out:
        raise ValueError("no calibration images")
    return torch.cat(out)


@torch.no_grad()
def ori_logits(model: MobileURSONet, feats: torch.Tensor) -> torch.Tensor:
    """Orientation logits from cached head inputs (eval mode: dropout is the identity)."""
    model.eval()
    return model.ori(feats)
