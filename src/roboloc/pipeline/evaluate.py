"""``roboloc evaluate`` through the door: an estimate folder against a log's truth, or any
trajectory (TUM, CSV, estimate, log) against any other (:func:`compare`).

Evaluation reads only what the estimate folder stores (the resolved model and noise as data,
the measurement stream, the filter output) and the log's truth: it never re-plans the run,
reads the noise file or builds / runs a filter (:mod:`roboloc.eval.run`).
"""

from __future__ import annotations

from roboloc.eval.run import compare, evaluate_from_cli, run_evaluate
from roboloc.eval.run import evaluate_estimate as evaluate

__all__ = ["compare", "evaluate", "evaluate_from_cli", "run_evaluate"]
