"""Comparison campaigns (``roboloc compare``): the paper's future-work table with honest
statistics.

The paper ends (Section VIII) with the comparison it did not make: a Kalman filter with IMU vs
UWB, a particle filter with IMU vs UWB, 2-D vs 3-D navigation. A :class:`Campaign` names
scenarios and the axes (filter, sensor set, dims, speed) and replicates; :func:`run_campaign`
simulates, localizes and evaluates every applicable configuration x replicate through the one
pipeline (``roboloc.sim`` -> ``roboloc.pipeline.localize`` -> ``roboloc.eval``), on local
processes or a Dask cluster, resumable, and reports bootstrap CIs over seeds and paired
Wilcoxon tests with Holm's correction (``docs/comparison.md``, ``docs/campaign_format.md``).
"""

from roboloc.compare.campaign import (
    AXES,
    DEFAULT_COMPARE_AXES,
    DEFAULT_METRICS,
    FILTER_VALUES,
    METRIC_DIRECTION,
    SENSOR_VALUES,
    Campaign,
    Configuration,
    RunSpec,
    ScenarioRef,
    derive_seed,
    load_campaign,
    parse_sensor_set,
    plan,
)
from roboloc.compare.report import not_applicable_frame, write_figures, write_outputs
from roboloc.compare.runner import (
    EXECUTORS,
    ROW_METRICS,
    TIMING_COLUMNS,
    CampaignResult,
    run_campaign,
    run_one,
)
from roboloc.compare.stats import (
    bootstrap_ci,
    holm,
    min_wilcoxon_p,
    paired_comparisons,
    summarize,
)

__all__ = [
    "AXES",
    "DEFAULT_COMPARE_AXES",
    "DEFAULT_METRICS",
    "EXECUTORS",
    "FILTER_VALUES",
    "METRIC_DIRECTION",
    "ROW_METRICS",
    "SENSOR_VALUES",
    "TIMING_COLUMNS",
    "Campaign",
    "CampaignResult",
    "Configuration",
    "RunSpec",
    "ScenarioRef",
    "bootstrap_ci",
    "derive_seed",
    "holm",
    "load_campaign",
    "min_wilcoxon_p",
    "not_applicable_frame",
    "paired_comparisons",
    "parse_sensor_set",
    "plan",
    "run_campaign",
    "run_one",
    "summarize",
    "write_figures",
    "write_outputs",
]
