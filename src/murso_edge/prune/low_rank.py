"""Factor the orientation head Linear(F, K) into Linear(F, r, no bias) -> Linear(r, K) by truncated SVD.

The trained head is far from full rank (its K rows are logits of neighbouring rotations, strongly correlated), so a
rank-r factorisation keeps most of it for r (F + K) + K instead of F K + K parameters. Plain SVD minimises the
weights' Frobenius error; with calibration statistics (``whiten``) the SVD is taken of ``W Sigma^1/2`` instead, which
minimises the expected squared logit error E||(W - W') (f - mu)||^2 on those images (the deleted directions' mean
output goes into the bias), the optimum of the logit error for a linear head. The singular values are split evenly
between the two factors (sqrt(S) on each), which keeps their ranges alike for int8 quantization later.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch
from torch import nn

from murso_edge.model.ursonet import MobileURSONet
from murso_edge.prune.head import FeatureStats, clone_model, ori_matrix


def _target(model: MobileURSONet, stats: FeatureStats | None) -> torch.Tensor:
    w, _ = ori_matrix(model)
    return w if stats is None else w @ stats.sqrt_and_inverse()[0]


def singular_values(model: MobileURSONet, stats: FeatureStats | None = None) -> np.ndarray:
    """Singular values (descending) of the head's weight, whitened by ``stats`` when given."""
    return torch.linalg.svdvals(_target(model, stats)).numpy()


def head_parameters(f: int, k: int, rank: int | None) -> int:
    """Parameters of the orientation head: F K + K dense, r (F + K) + K low-rank."""
    return f * k + k if rank is None else rank * (f + k) + k


def choose_rank(
    svals: np.ndarray,
    f: int,
    k: int,
    *,
    rank: int | None = None,
    ratio: float | None = None,
    energy: float | None = None,
    param_budget: int | None = None,
) -> int:
    """The rank one of the four ways asks for (exactly one must be given), clipped to [1, min(F, K)].

    ``ratio``: that fraction of the full rank min(F, K); ``energy``: the smallest rank whose squared singular values
    reach that fraction of the total; ``param_budget``: the largest rank whose head fits that many parameters.
    """
    given = [x is not None for x in (rank, ratio, energy, param_budget)]
    if sum(given) != 1:
        raise ValueError("give exactly one of rank, ratio, energy, param_budget")
    full = min(f, k)
    if rank is not None:
        r = rank
    elif ratio is not None:
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        r = math.ceil(ratio * full)
    elif energy is not None:
        if not 0 < energy <= 1:
            raise ValueError(f"energy must be in (0, 1], got {energy}")
        cum = np.cumsum(np.asarray(svals, np.float64) ** 2)
        r = int(np.searchsorted(cum / cum[-1], energy - 1e-12) + 1)
    else:
        r = (param_budget - k) // (f + k)
        if r < 1:
            raise ValueError(f"param_budget {param_budget} is below a rank-1 head ({head_parameters(f, k, 1)})")
    if r < 1:
        raise ValueError(f"rank must be >= 1, got {r}")
    return int(min(r, full))


def factor_head(model: MobileURSONet, rank: int, stats: FeatureStats | None = None) -> MobileURSONet:
    """A copy of ``model`` whose orientation head is the best rank-``rank`` factorisation of the current one.

    An already low-rank head is re-factored from the product of its factors.
    """
    w, b = ori_matrix(model)
    k, f = w.shape
    if not 1 <= rank <= min(f, k):
        raise ValueError(f"rank must be in [1, {min(f, k)}], got {rank}")
    if stats is None:
        u, s, vh = torch.linalg.svd(w, full_matrices=False)
        right = vh[:rank]
    else:
        sq, inv_sq = stats.sqrt_and_inverse()
        u, s, vh = torch.linalg.svd(w @ sq, full_matrices=False)
        right = vh[:rank] @ inv_sq
    root = s[:rank].sqrt()
    first, second = root[:, None] * right, u[:, :rank] * root[None, :]
    if stats is not None:  # what the deleted directions output on average goes into the bias
        b = b + (w - second @ first) @ stats.mean
    m = clone_model(model)
    lin1, lin2 = nn.Linear(f, rank, bias=False), nn.Linear(rank, k)
    with torch.no_grad():
        lin1.weight.copy_(first)
        lin2.weight.copy_(second)
        lin2.bias.copy_(b)
    m.ori = nn.Sequential(m.ori[0], lin1, lin2)
    m.set_config(replace(model.config, ori_rank=rank))
    return m
