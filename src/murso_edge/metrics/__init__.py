"""ESA score and its breakdowns."""

from murso_edge.metrics.esa import distance_breakdown, esa_score, g_factor, summary

__all__ = ["distance_breakdown", "esa_score", "g_factor", "summary"]
