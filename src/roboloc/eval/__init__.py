"""Evaluation: accuracy metrics, consistency (NEES / NIS) and bounds."""

from roboloc.eval.consistency import ConsistencySummary, chi2_bounds, consistency_summary, nees

__all__ = ["ConsistencySummary", "chi2_bounds", "consistency_summary", "nees"]
