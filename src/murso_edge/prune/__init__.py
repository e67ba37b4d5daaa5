"""Structured pruning of Mobile-URSONet's heads: orientation bins, head input features, low-rank factoring.

Every function returns a new, smaller dense model whose ``config`` describes its shape (see docs/pruning.md); the
recipe stages are in :mod:`murso_edge.prune.stage`.
"""

from murso_edge.prune.bins import bin_mass, keep_outputs, redundant_outputs, select_outputs
from murso_edge.prune.features import prune_features
from murso_edge.prune.head import FeatureStats
from murso_edge.prune.importance import feature_importance
from murso_edge.prune.low_rank import choose_rank, factor_head, head_parameters, singular_values

__all__ = [
    "FeatureStats",
    "bin_mass",
    "choose_rank",
    "factor_head",
    "feature_importance",
    "head_parameters",
    "keep_outputs",
    "prune_features",
    "redundant_outputs",
    "select_outputs",
    "singular_values",
]
