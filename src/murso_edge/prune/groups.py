"""torch-pruning's dependency groups, checked against the layers a pruning step means to cut.

Both backbone steps (``prune_features``: the last conv's outputs; ``prune_channels``: a block's hidden channels)
let torch-pruning find what a channel deletion couples to, then refuse a group that touches any other weighted
layer: a silent coupling (a residual add, a layer shared by both heads) would otherwise change the model's
function in a way no compensation accounts for.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch_pruning as tp
from torch import nn

# the dependency graph is traced once on a small input: the coupling does not depend on the image size
TRACE_INPUT = (1, 3, 64, 64)


def verified_group(
    model: nn.Module,
    first: nn.Module,
    remove: list[int],
    expected: Sequence[nn.Module],
    what: str,
    empty: str | None = None,
) -> tp.dependency.Group:
    """The group for deleting output channels ``remove`` of ``first``, whose weighted layers must be exactly
    ``expected`` (else ``RuntimeError`` naming the layers, a bug). ``empty``: the ``ValueError`` message for a group
    that would delete every channel; None: not checked (a scoring group of all channels, which is never pruned)."""
    with torch.enable_grad():  # the dependency graph is traced through autograd
        dg = tp.DependencyGraph().build_dependency(model, example_inputs=torch.zeros(TRACE_INPUT), verbose=False)
    group = dg.get_pruning_group(first, tp.prune_conv_out_channels, idxs=remove)
    # the group also lists the parameter-free ops in between (ReLU6, pool, flatten): only layers with weights count
    touched = {id(m) for m in (item.dep.target.module for item in group) if _has_weights(m)}
    if touched != {id(m) for m in expected}:
        names = sorted(n for n, m in model.named_modules() if id(m) in touched)
        raise RuntimeError(f"unexpected coupling of {what}: {names}")
    if empty is not None and not dg.check_pruning_group(group):
        raise ValueError(empty)
    return group


def _has_weights(obj: object) -> bool:
    return isinstance(obj, nn.Module) and any(True for _ in obj.parameters(recurse=False))
