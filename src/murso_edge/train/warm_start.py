"""Warm start of a new training run from a released model (e.g. a 16-bin model from the 8-bin reference).

The backbone and the position head carry over unchanged. The orientation head is either copied (same bins), rebuilt
by nearest-bin row copy (different bins), or left fresh. Nearest-bin copy gives every fine bin the logit of the
coarse bin closest to it, so the new model's decoded orientations start where the source model's are, and training
only has to sharpen the distribution.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from murso_edge.errors import UserError
from murso_edge.model.checkpoint import load_checkpoint
from murso_edge.model.orientation import OrientationBins
from murso_edge.model.ursonet import MobileURSONet
from murso_edge.train.recipe import ModelSection


def nearest_bin_rows(src: OrientationBins, dst: OrientationBins) -> np.ndarray:
    """For each bin of ``dst``, the index of the non-redundant ``src`` bin with the smallest rotation angle to it."""
    dots = np.abs(dst.quaternions @ src.quaternions.T)
    dots[:, src.redundant] = -1.0
    return dots.argmax(axis=1)


@torch.no_grad()
def warm_start(source: str, orientation_head: str, section: ModelSection) -> MobileURSONet:
    """The recipe's model, initialised from ``source`` (see the module docstring for the head policies).

    ``section`` is the recipe's model section (bins, width_mult, dropout, position_encoding). With ``copy`` the
    source model is taken whole, pruned head shapes included (fine-tuning a released or pruned model).
    """
    src, _ = load_checkpoint(source)
    bins = section.bins
    if orientation_head == "copy":
        if bins != src.config.bins:
            raise UserError(
                f"{source}: has bins={src.config.bins}, the recipe's model.bins is {bins}; "
                "use init.orientation_head: nearest_bins"
            )
        src.set_config(dataclasses.replace(src.config, dropout=section.dropout))
        src.ori[0].p = src.config.dropout
        return src
    model = MobileURSONet(bins, section.width_mult, section.dropout, section.position_encoding)
    if src.config.width_mult != model.config.width_mult:
        raise UserError(f"{source}: width_mult {src.config.width_mult} does not match the recipe's")
    if src.config.num_features is not None:
        raise UserError(f"{source}: a model with pruned features can only be fine-tuned whole (orientation_head: copy)")
    model.features.load_state_dict(src.features.state_dict())
    if src.config.position_encoding != model.config.position_encoding:
        raise UserError(f"{source}: position_encoding {src.config.position_encoding!r} does not match the recipe's")
    model.pos.load_state_dict(src.pos.state_dict())
    if orientation_head == "new":
        return
    src_lin, dst_lin = src.ori[1], model.ori[1]
    if orientation_head == "copy":
        if src_lin.weight.shape != dst_lin.weight.shape:
            raise UserError(
                f"{source}: orientation head {tuple(src_lin.weight.shape)} cannot be copied into "
                f"{tuple(dst_lin.weight.shape)}; use init.orientation_head: nearest_bins"
            )
        dst_lin.load_state_dict(src_lin.state_dict())
        return
    if src.bins is None or model.bins is None:
        raise UserError(f"{source}: init.orientation_head nearest_bins needs soft-classification models on both sides")
    rows = torch.from_numpy(nearest_bin_rows(src.bins, model.bins))
    dst_lin.weight.copy_(src_lin.weight[rows])
    dst_lin.bias.copy_(src_lin.bias[rows])
    return model
