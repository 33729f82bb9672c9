"""The one door of roboloc: config -> plan -> the engine -> estimate -> evaluation.

Modules (and what each may import):

* :mod:`~roboloc.pipeline.config` -- strict schema, :class:`RunConfig` (errors, models.noise).
* :mod:`~roboloc.pipeline.noise` -- noise-model file and the resolved noise families
  (config, calibrate.noisefile, core, io.log, models.noise).
* :mod:`~roboloc.pipeline.build` -- motion-kind, table and filter registries (config, noise,
  core, models, filters, io.log).
* :mod:`~roboloc.pipeline.prior` -- the start belief (build, filters.lsq, models).
* :mod:`~roboloc.pipeline.localize` -- :func:`plan_run`, :func:`localize`,
  :func:`run_from_cli` (everything above, filters.run, io).
* :mod:`~roboloc.pipeline.evaluate` -- ``roboloc evaluate`` (eval, io only).
"""

from roboloc.filters.lsq import multilaterate, multilaterate_tdoa
from roboloc.pipeline.build import FILTER_KINDS, MOTION_KINDS, TABLE_BUILDERS, MotionKind
from roboloc.pipeline.config import (
    BACKENDS,
    CONTROL_TABLES,
    FILTERS,
    MEASUREMENT_TABLES,
    MOTIONS,
    PRIORS,
    SENSOR_TABLES,
    RunConfig,
    default_config_dict,
)
from roboloc.pipeline.evaluate import evaluate, evaluate_from_cli
from roboloc.pipeline.localize import (
    RunPlan,
    build_run,
    localize,
    plan_run,
    resolve_dims,
    run_from_cli,
    run_plan,
)
from roboloc.pipeline.noise import ResolvedNoise, load_noise_model, resolve_noise

__all__ = [
    "BACKENDS",
    "CONTROL_TABLES",
    "FILTERS",
    "FILTER_KINDS",
    "MEASUREMENT_TABLES",
    "MOTIONS",
    "MOTION_KINDS",
    "PRIORS",
    "SENSOR_TABLES",
    "TABLE_BUILDERS",
    "MotionKind",
    "ResolvedNoise",
    "RunConfig",
    "RunPlan",
    "build_run",
    "default_config_dict",
    "evaluate",
    "evaluate_from_cli",
    "load_noise_model",
    "localize",
    "multilaterate",
    "multilaterate_tdoa",
    "plan_run",
    "resolve_dims",
    "resolve_noise",
    "run_from_cli",
    "run_plan",
]
