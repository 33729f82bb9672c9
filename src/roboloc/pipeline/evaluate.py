"""``roboloc evaluate`` through the door: an estimate folder against a log's truth.

Evaluation reads only what the estimate folder stores (the resolved model and noise as data,
the measurement stream, the filter output) and the log's truth: it never re-plans the run,
reads the noise file or builds / runs a filter (:mod:`roboloc.eval.run`).
"""

from __future__ import annotations

from roboloc.eval.run import evaluate_estimate as evaluate
from roboloc.eval.run import evaluate_from_cli

__all__ = ["evaluate", "evaluate_from_cli"]
