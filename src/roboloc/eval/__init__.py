"""Evaluation: accuracy metrics, consistency (NEES / NIS), bounds, the Table I error split.

- :mod:`~roboloc.eval.association`: truth at the estimate times, trajectory alignment;
- :mod:`~roboloc.eval.metrics`: RMSE / CEP / ATE, NEES / NIS, :func:`evaluate`;
- :mod:`~roboloc.eval.consistency`: chi-square bounds, NIS summaries, innovation whiteness;
- :mod:`~roboloc.eval.bounds`: the posterior Cramer-Rao lower bound and GDOP maps;
- :mod:`~roboloc.eval.errorsplit`: the paper's e_r, e_m, e_p, e (Table I, eq. 16-27);
- :mod:`~roboloc.eval.report`: ``metrics.json`` and figures (matplotlib imported lazily).
"""

from roboloc.eval.association import (
    Alignment,
    TruthAtEstimate,
    align_positions,
    associate,
    interpolate_states,
    umeyama,
)
from roboloc.eval.bounds import (
    Dop,
    Epoch,
    dop,
    epoch_schedule,
    gdop_map,
    pcrlb,
    pcrlb_for_run,
    pcrlb_position_rmse,
)
from roboloc.eval.consistency import (
    ConsistencySummary,
    NisSummary,
    Whiteness,
    chi2_bounds,
    consistency_summary,
    innovation_whiteness,
    ljung_box,
    nees,
    nis_summaries,
    nis_summary,
    normalised_innovations,
    sample_autocorrelation,
)
from roboloc.eval.errorsplit import (
    ErrorSplit,
    ErrorSplitStats,
    ErrorStats,
    error_split,
    error_split_from_run,
    error_split_scalar,
)
from roboloc.eval.metrics import (
    METRIC_KEYS,
    AccuracyMetrics,
    Evaluation,
    MonteCarloSummary,
    accuracy_metrics,
    evaluate,
    gaussian_cep,
    monte_carlo_summary,
    position_errors,
)
from roboloc.eval.report import (
    plot_error_over_time,
    plot_gdop_map,
    plot_nees,
    plot_nis_histograms,
    write_evaluation,
)

__all__ = [
    "METRIC_KEYS",
    "AccuracyMetrics",
    "Alignment",
    "ConsistencySummary",
    "Dop",
    "Epoch",
    "ErrorSplit",
    "ErrorSplitStats",
    "ErrorStats",
    "Evaluation",
    "MonteCarloSummary",
    "NisSummary",
    "TruthAtEstimate",
    "Whiteness",
    "accuracy_metrics",
    "align_positions",
    "associate",
    "chi2_bounds",
    "consistency_summary",
    "dop",
    "epoch_schedule",
    "error_split",
    "error_split_from_run",
    "error_split_scalar",
    "evaluate",
    "gaussian_cep",
    "gdop_map",
    "innovation_whiteness",
    "interpolate_states",
    "ljung_box",
    "monte_carlo_summary",
    "nees",
    "nis_summaries",
    "nis_summary",
    "normalised_innovations",
    "pcrlb",
    "pcrlb_for_run",
    "pcrlb_position_rmse",
    "plot_error_over_time",
    "plot_gdop_map",
    "plot_nees",
    "plot_nis_histograms",
    "position_errors",
    "sample_autocorrelation",
    "umeyama",
    "write_evaluation",
]
