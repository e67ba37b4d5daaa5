"""Factor the orientation head Linear(F, K) into Linear(F, r, no bias) -> Linear(r, K) by truncated SVD.

The trained head is far from full rank (its K rows are logits of neighbouring rotations, strongly correlated), so a
rank-r factorisation keeps most of it for r (F + K) + K instead of F K + K parameters. Plain SVD minimises the
weights' Frobenius error; with calibration statistics (``whiten``) the SVD is taken of ``W Sigma^1/2`` instead, which
minimises the expected squared logit error E||(W - W') (f - mu)||^2 on those images (the deleted directions' mean
output goes into the bias), the optimum of the logit error for a linear head.

The product decides the float model; how it is split into two factors decides the int8 one, because the rank-r
intermediate between them is quantized with one per-tensor range set on the calibration images. The factors are
always those of the plain SVD of the chosen product, sqrt(S) on each side: the first factor's rows orthogonal,
both factors with the same gain per intermediate channel. The whitened SVD's own factors (``sqrt(S) V^T
Sigma^-1/2``) are not used, because ``Sigma^-1/2`` of a covariance from fewer images than features amplifies the
directions those images did not span: with 8 calibration images the intermediate's range on them was [-25, 193]
and 99 % of other images' values fell outside their channel's calibration range: +23.8 % +- 3.0 ESA after int8 PTQ
on 500 images, against +0.5 % +- 1.1 with these factors (docs/pruning.md, "The int8 intermediate of a low-rank
head")."""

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


def balanced_factors(w: torch.Tensor, rank: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(first (r, F), second (K, r)) with ``second @ first`` the best rank-r approximation of ``w`` (``w`` itself
    when its rank is at most r): ``sqrt(S_r) V_r^T`` and ``U_r sqrt(S_r)`` of the SVD ``w = U S V^T``.

    Balanced: ``first @ first.T == second.T @ second == diag(S_r)``, so the intermediate channel i has gain
    sqrt(S_i) in both factors and the first factor's spectral norm is the smallest any split can have,
    sqrt(S_1): the intermediate of any input f is bounded by sqrt(S_1) ||f||.
    """
    u, s, vh = torch.linalg.svd(w, full_matrices=False)
    root = s[:rank].sqrt()
    return root[:, None] * vh[:rank], u[:, :rank] * root[None, :]


def factor_head(model: MobileURSONet, rank: int, stats: FeatureStats | None = None) -> MobileURSONet:
    """A copy of ``model`` whose orientation head is the best rank-``rank`` factorisation of the current one.

    An already low-rank head is re-factored from the product of its factors. Whitened or not, the factors are
    :func:`balanced_factors` of the rank-``rank`` product (see the module docstring for why).
    """
    w, b = ori_matrix(model)
    k, f = w.shape
    if not 1 <= rank <= min(f, k):
        raise ValueError(f"rank must be in [1, {min(f, k)}], got {rank}")
    if stats is None:
        first, second = balanced_factors(w, rank)
    else:
        sq, inv_sq = stats.sqrt_and_inverse()
        u, s, vh = torch.linalg.svd(w @ sq, full_matrices=False)
        product = (u[:, :rank] * s[:rank]) @ (vh[:rank] @ inv_sq)  # the whitened optimum, of rank ``rank``
        b = b + (w - product) @ stats.mean  # what the deleted directions output on average goes into the bias
        first, second = balanced_factors(product, rank)
    m = clone_model(model)
    lin1, lin2 = nn.Linear(f, rank, bias=False), nn.Linear(rank, k)
    with torch.no_grad():
        lin1.weight.copy_(first)
        lin2.weight.copy_(second)
        lin2.bias.copy_(b)
    m.ori = nn.Sequential(m.ori[0], lin1, lin2)
    m.set_config(replace(model.config, ori_rank=rank))
    return m
