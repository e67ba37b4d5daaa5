"""Importance of each head input feature (a channel of the backbone's last 1x1 conv), for ``prune_features``.

A feature feeds both heads, so a score must say what deleting it costs both of them:
- ``l1`` / ``l2``: norms of the feature's weight columns in the heads (data-free). The conv filter and BatchNorm
  weights of the channel are left out on purpose: BN rescales the conv output, so the filter norm says nothing about
  how large the feature is, and BN's gamma/beta only set its scale, which the columns do not see either.
- ``activation``: E[f_j^2] * ||w_j||^2, the output energy the feature contributes on calibration images.
- ``variance``: Var(f_j) * ||w_j||^2, what is left of that once the feature's mean is folded into the heads' biases
  (``compensate_mean`` in :func:`murso_edge.prune.features.prune_features`); ReLU6 features have large means.
- ``taylor``: E[(f_j * dL/df_j)^2] (Molchanov et al. 2019) of the training loss on labelled calibration images.
Per-head scores are normalised to sum 1 and added, the position head weighted by ``pos_weight``, so that neither
head's output scale decides alone.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from murso_edge.model.ursonet import MobileURSONet
from murso_edge.prune.head import ori_matrix

FeatureImportance = Literal["l1", "l2", "activation", "variance", "taylor"]
DATA_FREE: tuple[str, ...] = ("l1", "l2")


def _head_columns(model: MobileURSONet) -> tuple[torch.Tensor, torch.Tensor]:
    w_ori, _ = ori_matrix(model)
    return w_ori, model.pos[0].weight.detach().double()


def _combine(s_ori: torch.Tensor, s_pos: torch.Tensor, pos_weight: float) -> np.ndarray:
    def norm(s: torch.Tensor) -> torch.Tensor:
        return s / s.sum().clamp_min(torch.finfo(s.dtype).tiny)

    return (norm(s_ori) + pos_weight * norm(s_pos)).numpy()


def feature_importance(
    model: MobileURSONet,
    kind: FeatureImportance,
    feats: torch.Tensor | None = None,
    q: torch.Tensor | None = None,
    t: torch.Tensor | None = None,
    pos_weight: float = 1.0,
) -> np.ndarray:
    """(F,) importance of each head input; higher is kept. ``feats`` (N, F) for data-driven kinds, labels ``q``
    (N, 4) and ``t`` (N, 3) for ``taylor``."""
    w_ori, w_pos = _head_columns(model)
    if kind in ("l1", "l2"):
        p = 1 if kind == "l1" else 2
        return _combine(w_ori.abs().pow(p).sum(0), w_pos.abs().pow(p).sum(0), pos_weight)
    if feats is None:
        raise ValueError(f"importance {kind!r} needs calibration data")
    f = feats.double()
    if kind in ("activation", "variance"):
        energy = f.pow(2).mean(0) if kind == "activation" else f.var(0, unbiased=False)
        return _combine(energy * w_ori.pow(2).sum(0), energy * w_pos.pow(2).sum(0), pos_weight)
    if kind == "taylor":
        if q is None or t is None:
            raise ValueError("importance 'taylor' needs labelled calibration data (q, t)")
        return taylor_importance(model, feats, q, t, pos_weight)
    raise ValueError(f"unknown importance {kind!r}")


def taylor_importance(
    model: MobileURSONet, feats: torch.Tensor, q: torch.Tensor, t: torch.Tensor, pos_weight: float = 1.0
) -> np.ndarray:
    """E over images of (f_j * dL/df_j)^2, per head loss, combined like the other kinds."""
    from murso_edge.train.losses import orientation_loss, position_loss

    model.eval()
    h = None if model.bins is None else torch.from_numpy(model.bins.quaternions).float()
    scores = []
    for head in ("ori", "pos"):
        f = feats.detach().float().clone().requires_grad_(True)
        pos, ori = model.forward_head(f)
        if head == "ori":
            loss = orientation_loss(ori, q.float(), t.float(), model, h)
        else:
            loss = position_loss(pos, t.float(), model.config.position_encoding)
        # the losses are batch means: scale back to per-image gradients
        (g,) = torch.autograd.grad(loss * f.shape[0], f)
        scores.append((f.detach().double() * g.double()).pow(2).mean(0))
    return _combine(scores[0], scores[1], pos_weight)
