"""Evaluation: accuracy metrics, consistency (NEES / NIS), bounds, the Table I error split.

- :mod:`~roboloc.eval.association`: truth at the estimate times, trajectory alignment;
- :mod:`~roboloc.eval.metrics`: RMSE / CEP / ATE, NEES / NIS, :func:`evaluate`;
- :mod:`~roboloc.eval.consistency`: chi-square bounds, NIS summaries, innovation whiteness;
- :mod:`~roboloc.eval.bounds`: the posterior Cramer-Rao lower bound and GDOP maps;
- :mod:`~roboloc.eval.errorsplit`: the paper's e_r, e_m, e_p, e (Table I, eq. 16-27);
- :mod:`~roboloc.eval.report`: ``metrics.json`` and figures (matplotlib imported lazily);
- :mod:`~roboloc.eval.trajectory`: TUM / CSV / estimate / log trajectories as one value;
- :mod:`~roboloc.eval.rpe`: relative pose error (evo's RPE);
- :mod:`~roboloc.eval.run`: ``roboloc evaluate`` on estimate folders and plain trajectories.
"""

from roboloc.eval.association import (
    Alignment,
    TruthAtEstimate,
    align_positions,
    associate,
    interpolate_states,
    match_nearest,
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
    covariance_degenerate,
    innovation_whiteness,
    ljung_box,
    nees,
    nees_guarded,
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
from roboloc.eval.rpe import parse_delta, relative_pose_error
from roboloc.eval.run import Comparison, compare, run_evaluate
from roboloc.eval.trajectory import Trajectory, read_trajectory, write_tum

__all__ = [
    "METRIC_KEYS",
    "AccuracyMetrics",
    "Alignment",
    "Comparison",
    "ConsistencySummary",
    "Dop",
    "Epoch",
    "ErrorSplit",
    "ErrorSplitStats",
    "ErrorStats",
    "Evaluation",
    "MonteCarloSummary",
    "NisSummary",
    "Trajectory",
    "TruthAtEstimate",
    "Whiteness",
    "accuracy_metrics",
    "align_positions",
    "associate",
    "chi2_bounds",
    "compare",
    "consistency_summary",
    "covariance_degenerate",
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
    "match_nearest",
    "monte_carlo_summary",
    "nees",
    "nees_guarded",
    "nis_summaries",
    "nis_summary",
    "normalised_innovations",
    "parse_delta",
    "pcrlb",
    "pcrlb_for_run",
    "pcrlb_position_rmse",
    "plot_error_over_time",
    "plot_gdop_map",
    "plot_nees",
    "plot_nis_histograms",
    "position_errors",
    "read_trajectory",
    "relative_pose_error",
    "run_evaluate",
    "sample_autocorrelation",
    "umeyama",
    "write_evaluation",
    "write_tum",
]
