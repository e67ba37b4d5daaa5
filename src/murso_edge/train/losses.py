"""Mobile-URSONet losses: soft-classification cross-entropy or regression angle loss, plus relative position."""

from __future__ import annotations

import torch

from murso_edge.model.orientation import soft_targets_torch
from murso_edge.model.ursonet import MobileURSONet, decode_position


def position_loss(pos_out: torch.Tensor, t: torch.Tensor, encoding: str) -> torch.Tensor:
    """URSONet's ``||t - t_hat|| / ||t||`` on the metric position rebuilt from the head's output."""
    t_hat = decode_position(pos_out, encoding)  # type: ignore[arg-type]
    return ((t - t_hat).norm(dim=1) / t.norm(dim=1)).mean()


def orientation_loss(
    ori_out: torch.Tensor, q: torch.Tensor, t: torch.Tensor, model: MobileURSONet, h: torch.Tensor | None
) -> torch.Tensor:
    """Soft classification: cross-entropy against the soft target; regression: ``arccos|<q,q_hat>| / ||t||``."""
    if model.bins is None:
        q_hat = ori_out / ori_out.norm(dim=1, keepdim=True).clamp_min(1e-8)
        dots = (q_hat * q).sum(dim=1).abs().clamp(max=1.0 - 1e-7)
        return (torch.arccos(dots) / t.norm(dim=1)).mean()
    assert h is not None
    target = soft_targets_torch(q, h, model.bins.n, model.bins.redundant_mask_t)
    return -(target * torch.log_softmax(ori_out.float(), dim=1)).sum(dim=1).mean()
