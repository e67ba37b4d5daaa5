"""Mobile-URSONet losses: soft-classification cross-entropy or regression angle loss, relative position, and
distillation from a teacher over the student's kept bins."""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from murso_edge.model.orientation import OrientationBins, soft_targets_torch
from murso_edge.model.ursonet import MobileURSONet, ModelConfig, decode_position


def position_loss(pos_out: torch.Tensor, t: torch.Tensor, encoding: str) -> torch.Tensor:
    """URSONet's ``||t - t_hat|| / ||t||`` on the metric position rebuilt from the head's output."""
    t_hat = decode_position(pos_out, encoding)  # type: ignore[arg-type]
    return ((t - t_hat).norm(dim=1) / t.norm(dim=1)).mean()


def orientation_loss_bins(
    ori_out: torch.Tensor, q: torch.Tensor, t: torch.Tensor, bins: OrientationBins | None, h: torch.Tensor | None
) -> torch.Tensor:
    """Soft classification: cross-entropy against the soft target over the head's (kept) bins ``h``;
    regression (``bins`` None): ``arccos|<q,q_hat>| / ||t||``."""
    if bins is None:
        q_hat = ori_out / ori_out.norm(dim=1, keepdim=True).clamp_min(1e-8)
        dots = (q_hat * q).sum(dim=1).abs().clamp(max=1.0 - 1e-7)
        return (torch.arccos(dots) / t.norm(dim=1)).mean()
    assert h is not None
    target = soft_targets_torch(q, h, bins.n, bins.redundant_mask_t)
    return -(target * torch.log_softmax(ori_out.float(), dim=1)).sum(dim=1).mean()


def orientation_loss(
    ori_out: torch.Tensor, q: torch.Tensor, t: torch.Tensor, model: MobileURSONet, h: torch.Tensor | None
) -> torch.Tensor:
    """:func:`orientation_loss_bins` with the model's own bins."""
    return orientation_loss_bins(ori_out, q, t, model.bins, h)


def teacher_columns(student: ModelConfig, teacher: ModelConfig) -> torch.Tensor | None:
    """Columns of the teacher's orientation output that correspond to the student's kept bins, in order.

    None when both heads have the same outputs. Raises ``ValueError`` when the student keeps a bin the teacher
    lacks, or the grids differ (distillation across bin counts is not defined here).
    """
    if student.bins is None or teacher.bins is None:
        return None
    if student.bins != teacher.bins:
        raise ValueError(f"distillation needs the same bin grid (student {student.bins}, teacher {teacher.bins})")
    s_idx = student.orientation_bins().indices  # type: ignore[union-attr]
    t_idx = teacher.orientation_bins().indices  # type: ignore[union-attr]
    if np.array_equal(s_idx, t_idx):
        return None
    pos = np.searchsorted(t_idx, s_idx)
    if (pos >= t_idx.size).any() or not np.array_equal(t_idx[np.minimum(pos, t_idx.size - 1)], s_idx):
        raise ValueError("the student keeps orientation bins the teacher does not have")
    return torch.from_numpy(pos)


class DistillSettings(BaseModel):
    """Distillation from a teacher (the unpruned / float model): KL on the orientation distribution over the
    student's kept bins (teacher renormalised over them), L1 or L2 on the position head's raw output."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    temperature: float = Field(1.0, gt=0)
    ori_weight: float = Field(1.0, ge=0)
    pos_weight: float = Field(1.0, ge=0)
    pos_loss: Literal["l1", "l2"] = "l1"
    label_weight: float = Field(1.0, ge=0)  # weight of the ordinary (label) loss beside the distillation terms
    # keep the teacher's choice between two near-equal orientation modes (:func:`mode_margin_loss`); 0: off
    margin_weight: float = Field(0.0, ge=0)
    margin_keep: float = Field(0.5, ge=0, le=1)
    # match the student's pooled backbone features (both heads' input) to the teacher's (:func:`feature_loss`); 0:
    # off. The head outputs alone carry a few hundred numbers per image; the 1280 features tell a pruned backbone
    # what each of its channels should carry, which is what pruning took away.
    feature_weight: float = Field(0.0, ge=0)


def distill_loss(
    settings: DistillSettings,
    student_out: tuple[torch.Tensor, torch.Tensor],
    teacher_out: tuple[torch.Tensor, torch.Tensor],
    student: ModelConfig,
    teacher: ModelConfig,
    h: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """The distillation term of ``settings``, from the (pos, ori) outputs of student and teacher: ``ori_weight *
    T^2 * KL(teacher || student)`` over the student's bins + ``margin_weight *`` :func:`mode_margin_loss` +
    ``pos_weight * |pos_s - pos_t|`` (L1, or L2 with ``pos_loss: l2``). ``label_weight`` is not part of it: it
    weighs the label loss the trainer adds.

    One function for every caller (the training engine optimises it, QAT's exponent search scores with it), so
    they cannot drift apart. ``h``: the student's bin quaternions (K, 4) on the outputs' device, needed by the
    margin term; None: built from ``student``. ``weights`` (B,): each image's share of the terms, averaged over the
    whole batch (0 leaves an image out, as a scene-selective teacher does for the images of other scenes); None: 1.
    """

    def reduce(per_image: torch.Tensor) -> torch.Tensor:
        return (per_image * weights).mean() if weights is not None else per_image.mean()

    s_pos, s_ori = student_out
    t_pos, t_ori = teacher_out
    cols = teacher_columns(student, teacher)
    if cols is not None:
        t_ori = t_ori[:, cols.to(t_ori.device)]
    loss = torch.zeros((), device=s_ori.device)
    if settings.ori_weight:
        if student.bins is None:
            loss = loss + settings.ori_weight * reduce((s_ori - t_ori).abs().mean(dim=1))
        else:
            temperature = settings.temperature
            tt = torch.log_softmax(t_ori.float() / temperature, dim=1)
            ss = torch.log_softmax(s_ori.float() / temperature, dim=1)
            kl = reduce((tt.exp() * (tt - ss)).sum(dim=1))
            loss = loss + settings.ori_weight * temperature**2 * kl
    if settings.margin_weight and student.bins is not None:
        if h is None:
            h = torch.from_numpy(student.orientation_bins().quaternions).float().to(s_ori.device)  # type: ignore[union-attr]
        loss = loss + settings.margin_weight * mode_margin_loss(s_ori, t_ori, h, settings.margin_keep, weights=weights)
    if settings.pos_weight:
        d = s_pos - t_pos
        loss = loss + settings.pos_weight * reduce((d.abs() if settings.pos_loss == "l1" else d * d).mean(dim=1))
    return loss


def feature_loss(s_feat: torch.Tensor, t_feat: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Squared distance of the student's (B, F) features to the teacher's, relative to the teacher's squared norm
    (per image), so the term is scale-free: 0 for equal features, 1 for zero ones. ``weights`` as in
    :func:`distill_loss`."""
    if s_feat.shape != t_feat.shape:
        raise ValueError(
            f"feature distillation needs the teacher's feature width: student {tuple(s_feat.shape)}, "
            f"teacher {tuple(t_feat.shape)}"
        )
    per_image = ((s_feat.float() - t_feat.float()) ** 2).sum(dim=1) / (t_feat.float() ** 2).sum(dim=1).clamp_min(
        torch.finfo(torch.float32).tiny
    )
    return (per_image * weights).mean() if weights is not None else per_image.mean()


def _mean_outer(logits: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) ``sum_i p_i h_i h_i^T``: the matrix whose dominant eigenvector is the decoded orientation."""
    p = torch.softmax(logits.float(), dim=1)
    return torch.einsum("bk,ki,kj->bij", p, h, h)


def mode_margin_loss(s_ori: torch.Tensor, t_ori: torch.Tensor, h: torch.Tensor, keep: float = 0.5,
                     floor: float = 1e-2, weights: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """Keep the teacher's choice between the two leading orientation modes.

    The decoded orientation is the dominant eigenvector v1 of ``M = sum_i p_i h_i h_i^T``. On near-symmetric views
    the distribution is bimodal and the teacher's two leading eigenvalues are close; a small change to the student
    (quantization noise, a fine-tuning step) can swap them, and the decoded orientation jumps by up to pi
    ("flips", docs/qat.md). KL over the bins barely sees that swap, because the two modes' masses move by a little.
    This term measures the student's margin along the teacher's eigenvectors, ``g_s = v1' M_s v1 - v2' M_s v2``
    (linear in the student's probabilities: no eigen-decomposition to differentiate), and penalises it where it
    falls below ``keep`` times the teacher's ``g_t = lambda1 - lambda2``, relative to ``g_t`` (floored at
    ``floor``): inactive on images the student decodes as clearly as the teacher, strongest on the bimodal ones.
    """
    with torch.no_grad():
        vals, vecs = torch.linalg.eigh(_mean_outer(t_ori, h).double())
        v1, v2 = vecs[:, :, -1].float(), vecs[:, :, -2].float()
        g_t = (vals[:, -1] - vals[:, -2]).float()
    m_s = _mean_outer(s_ori, h)
    g_s = torch.einsum("bi,bij,bj->b", v1, m_s, v1) - torch.einsum("bi,bij,bj->b", v2, m_s, v2)
    per_image = torch.relu(keep * g_t - g_s) / g_t.clamp_min(floor)
    return (per_image * weights).mean() if weights is not None else per_image.mean()
