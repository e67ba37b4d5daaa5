"""Delete orientation bins (output rows of the head): the redundant Euler triples, then rarely used bins.

Redundant bins (yaw or roll at +180 deg, gimbal-locked pitch) repeat a rotation another bin already holds and are
trained towards a zero soft target, so their rows cost ``F + 1`` parameters each for (almost) no probability mass:
916 of the 4,096 rows at 16 bins, 204 of 512 at 8. Deleting a row renormalises the softmax over the others; that is
not an exact no-op (the deleted duplicate's mass is not added to its twin), so its effect is measured, not assumed.
Bins that the calibration images never put mass on are the next candidates (``min_mass`` / ``keep_top``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from torch import nn

from murso_edge.model.ursonet import MobileURSONet
from murso_edge.prune.head import clone_model, ori_last, ori_logits


def redundant_outputs(model: MobileURSONet) -> np.ndarray:
    """Boolean mask over the head's current outputs: True where the bin repeats another bin's rotation."""
    if model.bins is None:
        raise ValueError("bin pruning needs a soft-classification model (bins), not quaternion regression")
    return np.asarray(model.bins.redundant, dtype=bool)


def bin_mass(model: MobileURSONet, feats: torch.Tensor, outputs: np.ndarray | None = None) -> np.ndarray:
    """Mean softmax probability of each output over the images whose head inputs are ``feats``.

    ``outputs`` (positions into the head's outputs) restricts the softmax to those bins, i.e. the mass each bin
    would get once the others are deleted; the result is indexed like ``outputs``.
    """
    logits = ori_logits(model, feats).double()
    if outputs is not None:
        logits = logits[:, torch.as_tensor(outputs, dtype=torch.long)]
    return torch.softmax(logits, dim=1).mean(dim=0).numpy()


def select_outputs(
    model: MobileURSONet,
    *,
    redundant: bool = True,
    min_mass: float | None = None,
    keep_top: int | None = None,
    feats: torch.Tensor | None = None,
) -> np.ndarray:
    """Positions (ascending) of the head outputs to keep: non-redundant ones, then those with enough mass.

    ``min_mass`` drops bins whose mean probability (over the remaining bins) is below it; ``keep_top`` keeps the
    ``keep_top`` bins of highest mean probability. Both need ``feats``, the calibration images' head inputs.
    """
    if min_mass is not None and keep_top is not None:
        raise ValueError("give min_mass or keep_top, not both")
    k = model.config.ori_outputs
    keep = np.flatnonzero(~redundant_outputs(model)) if redundant else np.arange(k)
    if min_mass is not None or keep_top is not None:
        if feats is None:
            raise ValueError("min_mass / keep_top need calibration features")
        mass = bin_mass(model, feats, keep)
        if min_mass is not None:
            keep = keep[mass >= min_mass]
        else:
            if keep_top < 1:
                raise ValueError(f"keep_top must be >= 1, got {keep_top}")
            order = np.argsort(-mass, kind="stable")[:keep_top]
            keep = np.sort(keep[order])
    if keep.size == 0:
        raise ValueError("bin pruning would delete every bin; lower min_mass")
    return keep


def keep_outputs(model: MobileURSONet, outputs: np.ndarray) -> MobileURSONet:
    """A copy of ``model`` whose orientation head has only the rows ``outputs`` (ascending positions).

    The copy's ``config.kept_bins`` holds the kept rows' indices into the full bins^3 grid, so decoding, soft
    targets, checkpoints and exports use the kept bins' quaternions.
    """
    outputs = np.asarray(outputs, dtype=np.int64)
    if outputs.ndim != 1 or outputs.size == 0 or (np.diff(outputs) <= 0).any():
        raise ValueError("outputs must be ascending, unique positions")
    m = clone_model(model)
    last = ori_last(m)
    if outputs[-1] >= last.out_features:
        raise ValueError(f"output position {outputs[-1]} out of range ({last.out_features} outputs)")
    idx = torch.from_numpy(outputs)
    new = nn.Linear(last.in_features, outputs.size, bias=True)
    with torch.no_grad():
        new.weight.copy_(last.weight[idx])
        new.bias.copy_(last.bias[idx])
    m.ori[len(m.ori) - 1] = new
    grid = model.bins.indices[outputs]
    m.set_config(replace(model.config, kept_bins=tuple(int(i) for i in grid)))
    return m
