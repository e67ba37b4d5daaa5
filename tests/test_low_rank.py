"""The low-rank head's factors (issue 23, item 6): the product is the chosen optimum, the split is balanced, so the
rank-r intermediate that int8 PTQ quantizes per tensor stays in a range set by the weights, not by how well a small
calibration set estimated the covariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from murso_edge.model.ursonet import MobileURSONet
from murso_edge.prune.head import FeatureStats, ori_matrix
from murso_edge.prune.low_rank import balanced_factors, factor_head

F = 160  # head inputs: a pruned backbone width keeps the covariance algebra fast


def _model(bins: int = 4) -> MobileURSONet:
    torch.manual_seed(0)
    return MobileURSONet(bins=bins, num_features=F).eval().requires_grad_(False)


def _features(n: int, f: int = F, seed: int = 1) -> torch.Tensor:
    """ReLU6-like pooled features: non-negative, a shared mean and a few strong directions (as the real ones)."""
    g = np.random.default_rng(seed)
    basis = g.normal(size=(8, f))
    x = 0.3 + 0.05 * g.normal(size=(n, 8)) @ basis + 0.01 * g.normal(size=(n, f))
    return torch.from_numpy(np.clip(x, 0, 6))


def _whitened_optimum(w: np.ndarray, feats: np.ndarray, rank: int, shrinkage: float = 1e-2) -> np.ndarray:
    """Reference, in numpy from the definition: argmin over rank-r P of E||(W - P)(f - mu)||^2 under the shrunk
    covariance C = Cov + shrinkage * mean(diag Cov) I, i.e. [W C^1/2]_r C^-1/2 (Eckart-Young after whitening)."""
    c = np.cov(feats, rowvar=False, bias=True)
    c = c + shrinkage * np.mean(np.diag(c)) * np.eye(len(c))
    ev, vec = np.linalg.eigh(c)
    sq, inv_sq = (vec * np.sqrt(ev)) @ vec.T, (vec / np.sqrt(ev)) @ vec.T
    u, s, vh = np.linalg.svd(w @ sq, full_matrices=False)
    return (u[:, :rank] * s[:rank]) @ vh[:rank] @ inv_sq


@pytest.mark.parametrize("rank", [6, 64])
def test_whitened_factors_multiply_to_the_whitened_optimum_and_are_balanced(rank):
    m = _model()  # K = 64 outputs, F = 160 features: rank 64 is full rank
    feats = _features(8)  # fewer calibration images than features: the covariance spans 7 of 160 directions
    lr = factor_head(m, rank, FeatureStats.of(feats.float()))
    first, second = lr.ori[1].weight.detach().double(), lr.ori[2].weight.detach().double()
    w, _ = ori_matrix(m)
    ref = _whitened_optimum(w.numpy(), feats.float().double().numpy(), rank)
    assert np.allclose((second @ first).numpy(), ref, atol=1e-5, rtol=0)
    # balanced: channel i has the same gain in both factors, and the first factor's rows are orthogonal
    g1, g2 = (first @ first.T).numpy(), (second.T @ second).numpy()
    s_ref = np.linalg.svd(ref, compute_uv=False)[:rank]
    assert np.allclose(g1, np.diag(s_ref), atol=1e-5 * s_ref[0]) and np.allclose(g2, g1, atol=1e-5 * s_ref[0])
    # so the first factor's spectral norm is sqrt of the product's, the least of any split of it
    assert torch.linalg.matrix_norm(first, 2).item() == pytest.approx(np.sqrt(s_ref[0]), rel=1e-6)
    assert np.abs(first.numpy()).max() / np.abs(second.numpy()).max() < 2


def test_full_rank_whitened_head_is_the_plain_svd_split():
    m = _model()
    w, _ = ori_matrix(m)
    white = factor_head(m, 64, FeatureStats.of(_features(8).float()))
    plain = factor_head(m, 64)
    assert torch.allclose(white.ori[2].weight @ white.ori[1].weight, w.float(), atol=1e-5)
    # one product, one balanced split (up to the sign of each singular pair): the same intermediate magnitudes
    assert torch.allclose(white.ori[1].weight.abs(), plain.ori[1].weight.abs(), atol=1e-5)


def test_intermediate_of_new_images_stays_bounded_with_a_tiny_calibration_set():
    # the +177 % case: 8 calibration images set the int8 range of the intermediate; other images must not leave it
    # by far. sqrt(S_1) ||f|| bounds any split's best case; the old whitened split exceeded it many times over.
    m = _model()
    cal, new = _features(8, seed=1), _features(500, seed=2)
    lr = factor_head(m, 64, FeatureStats.of(cal.float()))
    first = lr.ori[1].weight.detach().double()
    h = new @ first.T
    s1 = torch.linalg.svdvals(lr.ori[2].weight.detach().double() @ first)[0]
    assert float((h.norm(dim=1) / new.norm(dim=1)).max()) <= float(s1.sqrt()) * (1 + 1e-9)


def test_balanced_factors_of_a_random_matrix():
    w = torch.from_numpy(np.random.default_rng(3).normal(size=(40, 90)))
    first, second = balanced_factors(w, 40)
    assert torch.allclose(second @ first, w, atol=1e-10)
    s = torch.linalg.svdvals(w)
    assert torch.allclose(first @ first.T, torch.diag(s), atol=1e-10)
    assert torch.allclose(second.T @ second, torch.diag(s), atol=1e-10)
