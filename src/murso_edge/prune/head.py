"""Read and rewrite the two heads of a Mobile-URSONet as plain matrices, whatever shape pruning gave them.

Every pruning method here reasons about the orientation head as one affine map ``logits = W f + b`` (K x F), even
when it is stored low-rank as ``ori[-1](ori[1](f))``; these helpers are that single view, so the methods compose in
any order (bins after low-rank, features after bins, ...).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from dataclasses import dataclass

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


# Shrinkage of the calibration covariance towards (mean variance) x I, as a fraction of the mean variance: a
# calibration set of N images spans at most N - 1 of the F feature directions, and an unregularised whitening would
# treat the others as never used. Chosen by the measurement in docs/pruning.md.
SHRINKAGE = 1e-2


@dataclass(frozen=True)
class FeatureStats:
    """Mean (F,) and covariance (F, F) of the head inputs on calibration images, in float64, with the shrinkage
    used wherever the covariance is inverted or square-rooted."""

    mean: torch.Tensor
    cov: torch.Tensor
    shrinkage: float = SHRINKAGE

    @classmethod
    def of(cls, feats: torch.Tensor, shrinkage: float = SHRINKAGE) -> FeatureStats:
        f = feats.double()
        mu = f.mean(0)
        c = f - mu
        return cls(mu, c.T @ c / max(1, f.shape[0]), shrinkage)

    def regularised(self) -> torch.Tensor:
        n = self.cov.shape[0]
        lam = self.shrinkage * float(torch.diagonal(self.cov).mean().clamp_min(1e-12))
        return self.cov + lam * torch.eye(n, dtype=self.cov.dtype)

    def subset(self, idx: torch.Tensor | np.ndarray) -> FeatureStats:
        """The statistics of the features ``idx`` only (what a feature-pruned model's head sees)."""
        i = torch.as_tensor(np.asarray(idx), dtype=torch.long)
        return FeatureStats(self.mean[i], self.cov[i][:, i], self.shrinkage)

    def sqrt_and_inverse(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Sigma^1/2 and Sigma^-1/2 of the regularised covariance."""
        evals, evecs = torch.linalg.eigh(self.regularised())
        evals = evals.clamp_min(torch.finfo(evals.dtype).tiny)
        return (evecs * evals.sqrt()) @ evecs.T, (evecs / evals.sqrt()) @ evecs.T

    def regression(self, keep: list[int], remove: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(A, c) of the least-squares prediction f_remove ~ A f_keep + c (ridge by the shrinkage)."""
        k, r = torch.as_tensor(keep), torch.as_tensor(remove)
        sub = self.subset(k).regularised()
        a = torch.linalg.solve(sub, self.cov[k][:, r]).T
        return a, self.mean[r] - a @ self.mean[k]
