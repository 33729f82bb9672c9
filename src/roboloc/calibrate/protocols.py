"""The three calibration protocols of paper Section V, simulated and analysed.

Section V establishes the model parameters of Table I against a reference system (a laser
distance meter of +-1.5 mm):

* **process error** ``e_r`` (Section V-A, Fig. 2-3): the robot drives a straight line along x
  at a constant commanded speed between two decision points (0.5 to 1.2 m/s in 0.2 m/s steps,
  20 repetitions each); the along-track (x) distance error and the lateral (y) deviation are
  the process error. :func:`simulate_process_campaign` / :func:`analyse_process`.
* **IMU** (Section V-C, Fig. 4-5): a polar set-up with a 0.5 m outer circle; the accelerometer
  displacement error is measured driving from the outer circle to the centre, the gyroscope
  angle error turning at the centre and driving out along a radial line. A static record
  analysed with the Allan deviation (:mod:`roboloc.calibrate.allan`) complements it.
  :func:`simulate_imu_campaign` / :func:`analyse_imu`.
* **UWB** (Section V-D, Fig. 6): a 5 x 5 grid over the 8.692 m x 5.866 m lab, 100
  measurements per point; the error is normal but not centred at zero. Here the ranges to each
  anchor are calibrated, so the bias is estimated per anchor and removed.
  :func:`simulate_uwb_campaign` / :func:`analyse_uwb`.

Every campaign is a table in the **calibration CSV format** (``docs/calibration.md``): one row
per measurement with ``reference`` and ``measured`` (same SI unit) and grouping columns. The
error is always ``measured - reference``. Every error sample is described with
:func:`roboloc.calibrate.stats.describe_errors` and :func:`roboloc.calibrate.fit.fit_families`;
this module adds the protocol-specific parts (the speed / distance relation of the process
error, the conversion to motion-model and IMU parameters, the per-anchor UWB bias).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, is_dataclass, replace
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from roboloc.calibrate.allan import NoiseParameters, allan_deviation, noise_parameters
from roboloc.calibrate.fit import FAMILIES, FitReport, fit_families
from roboloc.calibrate.noisefile import NoiseModel, RangeModel, SensorNoise
from roboloc.calibrate.rangemodel import (
    REASONS,
    RangeErrorFit,
    describe_reasons,
    fit_range_error,
    reason_counts,
    screen_anchor_nlos,
    screen_gross,
    screen_range_rows,
)
from roboloc.calibrate.stats import (
    MIN_RELIABLE,
    MIN_SAMPLES,
    ErrorStatistics,
    Interval,
    describe_errors,
)
from roboloc.core.lazy import lazy_module
from roboloc.errors import ConfigError, DataError
from roboloc.models.imu import Imu, InertialPlanar, integrate_imu
from roboloc.rng import SeedLike, as_generator, spawn
from roboloc.sim.scenario import DEFAULT_REFERENCE_SIGMA
from roboloc.sim.trajectory import GRAVITY, SpeedProfile, straight_line
from roboloc.sim.world import PAPER_LAB_SIZE, World

sps = lazy_module("scipy.stats")  # 0.55 s to import: on first use

__all__ = [
    "PAPER_SPEEDS",
    "REFERENCE_TEXT",
    "ImuCalibration",
    "ImuTruth",
    "ProcessCalibration",
    "ProcessTruth",
    "RelationFit",
    "UwbCalibration",
    "UwbTruth",
    "allan_curves",
    "analyse_imu",
    "analyse_process",
    "analyse_static_imu",
    "analyse_uwb",
    "fit_variance_relation",
    "grid_points",
    "simulate_imu_campaign",
    "simulate_process_campaign",
    "simulate_scenario_uwb_campaign",
    "simulate_static_imu",
    "simulate_uwb_campaign",
    "simulate_uwb_log",
    "to_jsonable",
]

Array = NDArray[np.float64]

PAPER_SPEEDS = (0.5, 0.7, 0.9, 1.1)
"""Commanded speeds (m/s) of Section V-A: 0.5 to 1.2 m/s in 0.2 m/s steps."""

REFERENCE_TEXT = "laser distance meter, +-1.5 mm (paper Section V; read as 3 sigma = 0.5 mm)"

_PROCESS_PROTOCOL = (
    "Section V-A (Fig. 2-3): straight line along x at constant commanded speed between two "
    "decision points; x distance error and y deviation against the laser reference"
)
_IMU_PROTOCOL = (
    "Section V-C (Fig. 4-5): polar set-up, outer circle {r} m; accelerometer displacement error "
    "driving outer circle -> centre, gyroscope angle error turning at the centre and driving "
    "out along a radial line"
)
_UWB_PROTOCOL = (
    "Section V-D (Fig. 6): {nx} x {ny} grid over the {lx} m x {ly} m lab, {m} ranges per point "
    "and anchor against laser-surveyed positions"
)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def to_jsonable(obj: Any) -> Any:
    """Convert dataclasses, numpy values, intervals and mappings to JSON-ready objects.

    NaN and inf become ``None`` (JSON has no such numbers); tuples become lists.
    """
    if isinstance(obj, Interval):
        return {
            "low": to_jsonable(obj.low),
            "high": to_jsonable(obj.high),
            "confidence": obj.confidence,
            "method": obj.method,
        }
    if is_dataclass(obj) and not isinstance(obj, type):
        return {k: to_jsonable(getattr(obj, k)) for k in obj.__dataclass_fields__}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


def _describe(
    e: Array, name: str, unit: str, seed: Any, n_boot: int, families: bool = True
) -> tuple[ErrorStatistics, FitReport | None]:
    """describe_errors + fit_families (the fits only where n allows them and when asked)."""
    st = describe_errors(e, rng=seed, n_boot=n_boot, name=name, unit=unit)
    fit = None
    if families and e.size >= 20:
        fit = fit_families(e, name=name)
    return st, fit


def _check_groups(df: pd.DataFrame, by: list[str], what: str) -> None:
    counts = df.groupby(by, sort=True).size()
    small = counts[counts < MIN_SAMPLES["describe"]]
    if len(small):
        key = small.index[0]
        raise DataError(
            f"{what}: group {dict(zip(by, np.atleast_1d(key).tolist(), strict=False))} has "
            f"{int(small.iloc[0])} samples; each group needs at least {MIN_SAMPLES['describe']} "
            f"(>= {MIN_RELIABLE} for reliable statistics)"
        )


def _require(df: pd.DataFrame, cols: Sequence[str], what: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise DataError(
            f"{what}: missing column(s) {missing}; the table has {list(df.columns)} "
            "(format: docs/calibration.md)"
        )


# --------------------------------------------------------------------------------------------
# the fitted variance relation (process error vs speed and distance)
# --------------------------------------------------------------------------------------------

#: Candidate variance models: name -> regressors (functions of speed v and distance d).
_RELATIONS: dict[str, tuple[str, ...]] = {
    "constant": ("1",),
    "distance": ("1", "d"),
    "speed_distance": ("1", "v*d"),
    "speed_squared": ("1", "v^2"),
    "distance_and_speed_distance": ("1", "d", "v*d"),
}


def _regressor(term: str, v: Array, d: Array) -> Array:
    return {"1": np.ones_like(v), "d": d, "v*d": v * d, "v^2": v**2}[term]


@dataclass(frozen=True)
class RelationFit:
    """Maximum-likelihood fit of ``Var(e | v, d) = sum_j c_j g_j(v, d)`` over groups.

    Each group (one speed / distance) contributes its sample variance ``s_g^2`` with
    ``n_g - 1`` degrees of freedom; for normal errors ``(n_g - 1) s_g^2 / sigma_g^2`` is
    chi-square, so ``s_g^2`` is Gamma with shape ``(n_g - 1) / 2`` and mean ``sigma_g^2``. The
    coefficients maximise that likelihood (iteratively reweighted least squares of ``s_g^2`` on
    the regressors with weights ``(n_g - 1) / (2 sigma_g^4)``, i.e. weighted least squares of the
    variance); their covariance is the inverse Fisher information ``(X^T W X)^-1``.

    Attributes
    ----------
    name : str
        Model name (a key of the candidate set: ``constant``, ``distance``, ``speed_distance``,
        ``speed_squared``, ``distance_and_speed_distance``).
    terms : tuple of str
        Regressors ``"1"``, ``"d"`` (m), ``"v*d"`` (m^2/s), ``"v^2"`` (m^2/s^2).
    coef : dict of str to float
        Coefficient per term (m^2 / unit of the term).
    stderr : dict of str to float
        Standard errors from the Fisher information.
    ci : dict of str to Interval
        Wald intervals at ``confidence``.
    loglik, aic, bic : float
        Gamma log-likelihood of the group variances and the information criteria
        (BIC with ``n`` = number of groups).
    n_groups : int
        Groups used.
    converged : bool
        IRLS met its tolerance.
    """

    name: str
    terms: tuple[str, ...]
    coef: dict[str, float]
    stderr: dict[str, float]
    ci: dict[str, Interval]
    loglik: float
    aic: float
    bic: float
    n_groups: int
    converged: bool

    def variance(self, v: Any, d: Any) -> Array:
        """Predicted error variance (m^2) at speed ``v`` (m/s) and distance ``d`` (m)."""
        vv = np.asarray(v, dtype=np.float64)
        dd = np.asarray(d, dtype=np.float64)
        vv, dd = np.broadcast_arrays(vv, dd)
        out = np.zeros(vv.shape)
        for t in self.terms:
            out = out + self.coef[t] * _regressor(t, vv, dd)
        return out


def fit_variance_relation(
    s2: Any,
    dof: Any,
    speed: Any,
    distance: Any,
    *,
    models: Sequence[str] | None = None,
    confidence: float = 0.95,
) -> dict[str, RelationFit]:
    """Fit the candidate variance relations to per-group sample variances.

    Parameters
    ----------
    s2 : array_like (G,)
        Sample variance of each group (m^2, ddof = 1).
    dof : array_like (G,)
        ``n_g - 1`` per group.
    speed, distance : array_like (G,)
        Commanded speed (m/s) and mean distance driven (m) of each group.
    models : sequence of str, optional
        Subset of the candidates; default: every candidate whose design has full rank.
    confidence : float
        Level of the Wald intervals.

    Returns
    -------
    dict of str to RelationFit
        By model name; fits with a rank-deficient design are left out.
    """
    y = np.asarray(s2, dtype=np.float64)
    k = np.asarray(dof, dtype=np.float64)
    v = np.asarray(speed, dtype=np.float64)
    d = np.asarray(distance, dtype=np.float64)
    z = float(sps.norm.ppf(0.5 + confidence / 2.0))
    names = list(models) if models is not None else list(_RELATIONS)
    out: dict[str, RelationFit] = {}
    for name in names:
        if name not in _RELATIONS:
            raise ConfigError(f"models: expected names from {list(_RELATIONS)}, got {name!r}")
        terms = _RELATIONS[name]
        X = np.column_stack([_regressor(t, v, d) for t in terms])
        if X.shape[0] <= X.shape[1] or np.linalg.matrix_rank(X) < X.shape[1]:
            continue
        mu: Array = np.full_like(y, float(np.average(y, weights=k)))
        beta: Array = np.zeros(X.shape[1])
        conv = False
        for _ in range(100):
            w = k / (2.0 * np.maximum(mu, 1e-300) ** 2)
            XtW = X.T * w
            new: Array = np.asarray(np.linalg.solve(XtW @ X, XtW @ y), dtype=np.float64)
            mu_new: Array = np.asarray(X @ new, dtype=np.float64)
            if np.any(mu_new <= 0.0):  # keep the variance positive: damp the step
                mu_new = np.maximum(
                    mu_new, 1e-3 * float(np.min(y[y > 0])) if np.any(y > 0) else 1e-12
                )
            if np.allclose(new, beta, rtol=1e-10, atol=1e-14):
                beta, mu, conv = new, mu_new, True
                break
            beta, mu = new, mu_new
        w = k / (2.0 * mu**2)
        cov = np.linalg.inv((X.T * w) @ X)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        shape = k / 2.0
        ll = float(np.sum(sps.gamma.logpdf(y, a=shape, scale=mu / shape)))
        p = X.shape[1]
        out[name] = RelationFit(
            name=name,
            terms=terms,
            coef={t: float(b) for t, b in zip(terms, beta, strict=True)},
            stderr={t: float(s) for t, s in zip(terms, se, strict=True)},
            ci={
                t: Interval(float(b - z * s), float(b + z * s), confidence, "wald (fisher)")
                for t, b, s in zip(terms, beta, se, strict=True)
            },
            loglik=ll,
            aic=2.0 * p - 2.0 * ll,
            bic=p * math.log(len(y)) - 2.0 * ll,
            n_groups=len(y),
            converged=conv,
        )
    return out


# --------------------------------------------------------------------------------------------
# process error: simulation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProcessTruth:
    """True process-error model of a simulated campaign (Section V-A).

    Per run at commanded speed ``v`` (m/s) over the nominal distance ``d`` (m):

    * x (along-track) error ``~ N(bias_x_per_m d, var0_x + var_x_per_m d + var_x_per_m_speed v d)``
    * y (lateral) deviation ``~ N(0, var0_y + var_y_per_m d)``

    i.e. a random walk in distance (variance proportional to the distance driven), optionally
    growing with speed. Both readings pass through the reference system (``reference_sigma``
    per reading, m).

    Attributes
    ----------
    bias_x_per_m : float
        Along-track bias per metre (dimensionless, 0.01 = 1 % overshoot).
    var0_x, var_x_per_m, var_x_per_m_speed : float
        m^2, m^2/m, m^2/(m m/s).
    var0_y, var_y_per_m : float
        m^2, m^2/m.
    reference_sigma : float
        Standard deviation of one laser reading (m).
    """

    bias_x_per_m: float = 0.01
    var0_x: float = 1.0e-5
    var_x_per_m: float = 2.0e-4
    var_x_per_m_speed: float = 2.0e-4
    var0_y: float = 4.0e-6
    var_y_per_m: float = 1.0e-4
    reference_sigma: float = DEFAULT_REFERENCE_SIGMA

    def var_x(self, v: Any, d: Any) -> Array:
        """Variance of the x error (m^2), the reference reading included."""
        vv, dd = np.asarray(v, dtype=float), np.asarray(d, dtype=float)
        return np.asarray(
            self.var0_x
            + self.var_x_per_m * dd
            + self.var_x_per_m_speed * vv * dd
            + self.reference_sigma**2
        )

    def var_y(self, v: Any, d: Any) -> Array:
        """Variance of the y deviation (m^2), the reference reading included."""
        dd = np.asarray(d, dtype=float) + 0.0 * np.asarray(v, dtype=float)
        return np.asarray(self.var0_y + self.var_y_per_m * dd + self.reference_sigma**2)


def simulate_process_campaign(
    speeds: Sequence[float] = PAPER_SPEEDS,
    repetitions: int = 20,
    *,
    duration: float | None = 2.0,
    distances: Sequence[float] | None = None,
    truth: ProcessTruth | None = None,
    accel: float = 2.0,
    seed: SeedLike,
) -> pd.DataFrame:
    """Simulate the process-error campaign of Section V-A (Fig. 2-3).

    Parameters
    ----------
    speeds : sequence of float
        Commanded speeds (m/s); the paper: 0.5 to 1.2 m/s in 0.2 m/s steps.
    repetitions : int
        Runs per configuration (the paper: 20), >= 2.
    duration : float, optional
        Fixed time between the two decision points (s); the nominal distance is then
        ``v (duration - Ta)`` (:func:`roboloc.sim.trajectory.straight_line`, ramps at ``accel``).
        Used when ``distances`` is None.
    distances : sequence of float, optional
        Nominal distances (m) driven at every speed instead of a fixed duration (lets the
        speed and distance dependence be separated).
    truth : ProcessTruth, optional
        The true error model (default :class:`ProcessTruth`).
    accel : float
        Ramp acceleration (m/s^2).
    seed : int, SeedSequence or Generator
        Randomness.

    Returns
    -------
    pandas.DataFrame
        Calibration CSV format, two rows per run: ``speed`` (m/s), ``distance`` (nominal, m),
        ``duration`` (s), ``repetition``, ``axis`` (``x`` / ``y``), ``reference`` (the nominal
        displacement the motion model predicts: ``distance`` for x, 0 for y, m) and
        ``measured`` (the laser-measured actual displacement, m), so that
        ``measured - reference`` is ``e_r`` of eq. 7.
    """
    tr = truth or ProcessTruth()
    if int(repetitions) < 2:
        raise ConfigError(f"repetitions: expected >= 2, got {repetitions}")
    sp = [float(s) for s in speeds]
    if not sp or any(not (s > 0 and math.isfinite(s)) for s in sp):
        raise ConfigError(f"speeds: expected positive speeds (m/s), got {list(speeds)}")
    configs: list[tuple[float, float, float]] = []
    for v in sp:
        if distances is None:
            if duration is None:
                raise ConfigError("duration / distances: give one of them")
            t = straight_line((0.0, 0.0), 0.0, v, duration=duration, accel=accel, rate=100.0)
            dist = float(t.position[-1, 0] - t.position[0, 0])
            configs.append((v, dist, float(duration)))
        else:
            for dd in distances:
                prof = SpeedProfile(float(dd), v, accel)
                configs.append((v, float(dd), prof.duration))
    g = as_generator(seed)
    rows: list[dict[str, Any]] = []
    for v, dist, dur in configs:
        sx = math.sqrt(float(tr.var_x(v, dist)) - tr.reference_sigma**2)
        sy = math.sqrt(float(tr.var_y(v, dist)) - tr.reference_sigma**2)
        for r in range(int(repetitions)):
            ex = tr.bias_x_per_m * dist + sx * g.standard_normal()
            ey = sy * g.standard_normal()
            refn = tr.reference_sigma * g.standard_normal(2)
            for axis, nominal, e, rn in (("x", dist, ex, refn[0]), ("y", 0.0, ey, refn[1])):
                rows.append(
                    {
                        "speed": v,
                        "distance": dist,
                        "duration": dur,
                        "repetition": r,
                        "axis": axis,
                        "reference": nominal,
                        "measured": nominal + e + rn,
                    }
                )
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------------------------
# process error: analysis
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProcessCalibration:
    """Result of :func:`analyse_process`.

    Attributes
    ----------
    per_group : dict of str to dict of str to ErrorStatistics
        ``{axis: {"v=0.5,d=0.92": stats}}``: the errors of each configuration.
    groups : pandas.DataFrame
        One row per (axis, speed, distance): n, mean, std, CIs.
    merged : dict of str to ErrorStatistics
        Per axis, all configurations merged (the paper's Fig. 3).
    fits : dict of str to FitReport
        Family fits of the merged samples.
    relations : dict of str to dict of str to RelationFit
        Per axis, every candidate variance relation.
    selected : dict of str to str
        Per axis, the AIC-selected relation.
    bias_relation : dict of str to dict
        Per axis, the weighted least-squares fit ``mean = b0 + b1 d`` with CIs.
    v_ref, dt_ref : float
        Speed (m/s) and interval (s) at which the motion-model parameters are evaluated.
    q : dict of str to float
        The resulting process noise: ``var_x``, ``var_y`` (m^2 at v_ref, dt_ref),
        ``paper_sigma_r`` (m, per dt_ref), ``random_walk_sigma_rate`` (m/sqrt(s)),
        ``unicycle_sigma_v`` (m/sqrt(s)), ``unicycle_sigma_pos`` (m/sqrt(s)),
        ``cv_accel_psd`` (m^2/s^3).
    assumptions : tuple of str
        The scaling assumptions behind ``q`` in words.
    warnings : tuple of str
        Caveats.
    reference_sigma : float
        Reference reading sigma subtracted from the intercepts (m).
    """

    per_group: dict[str, dict[str, ErrorStatistics]]
    groups: pd.DataFrame
    merged: dict[str, ErrorStatistics]
    fits: dict[str, FitReport]
    relations: dict[str, dict[str, RelationFit]]
    selected: dict[str, str]
    bias_relation: dict[str, dict[str, Any]]
    v_ref: float
    dt_ref: float
    q: dict[str, float]
    assumptions: tuple[str, ...]
    warnings: tuple[str, ...]
    reference_sigma: float

    def noise_model(self, data_source: str = "") -> NoiseModel:
        """The noise-model file: the ``process`` entry read by ``roboloc run``.

        ``process.sigma`` is :class:`~roboloc.models.motion.RandomWalk` ``sigma_rate``
        (m/sqrt(s)), what the run pipeline reads; the per-axis statistics are in
        ``calibration.json``.
        """
        sx = self.merged["x"]
        warns = list(self.warnings)
        bx = self.bias_relation["x"]
        if math.isfinite(bx["slope"]):
            what = (
                f"{bx['slope']:.4g} m per m driven (CI [{bx['slope_ci'][0]:.4g}, "
                f"{bx['slope_ci'][1]:.4g}])"
            )
        else:
            what = f"{sx.mean:.4g} m per run (CI [{sx.mean_ci_t.low:.4g}, {sx.mean_ci_t.high:.4g}])"
        warns.append(
            f"process: along-track bias {what}; the motion models are zero-mean, correct the "
            "commanded distance (control scale) for it"
        )
        entry = SensorNoise(
            unit="m/sqrt(s)",
            n=sx.n,
            bias=0.0,
            sigma=self.q["random_walk_sigma_rate"],
            confidence=sx.confidence,
            noise={"family": "gaussian", "sigma": self.q["random_walk_sigma_rate"], "bias": 0.0},
            selected_by=f"relation {self.selected['x']} (AIC)",
            tests={
                t.name: {
                    "statistic": float(t.statistic),
                    "p_value": float(t.p_value),
                    "reject": bool(t.reject),
                    "alpha": float(t.alpha),
                    "n_used": int(t.n_used),
                }
                for t in sx.tests
            },
            verdict=f"x error merged: {sx.verdict}",
            warnings=tuple(warns),
            protocol=_PROCESS_PROTOCOL + "; " + " ".join(self.assumptions),
            data_source=data_source,
        )
        return NoiseModel(
            sensors={"process": entry},
            protocol=_PROCESS_PROTOCOL,
            data_source=data_source,
            reference=REFERENCE_TEXT,
        )


def _wls_line(x: Array, y: Array, w: Array, conf: float) -> dict[str, Any]:
    """Weighted least squares ``y = b0 + b1 x`` with t intervals (inverse-variance weights)."""
    X = np.column_stack([np.ones_like(x), x])
    if np.linalg.matrix_rank(X) < 2:
        m = float(np.average(y, weights=w))
        se0 = float(math.sqrt(1.0 / np.sum(w)))
        z0 = float(sps.norm.ppf(0.5 + conf / 2.0))
        return {
            "intercept": m,
            "slope": math.nan,
            "intercept_ci": (m - z0 * se0, m + z0 * se0),
            "slope_ci": (math.nan, math.nan),
            "note": "one distance only: slope not identifiable",
        }
    cov = np.linalg.inv((X.T * w) @ X)
    b = cov @ ((X.T * w) @ y)
    z = float(sps.norm.ppf(0.5 + conf / 2.0))
    se = np.sqrt(np.diag(cov))
    return {
        "intercept": float(b[0]),
        "slope": float(b[1]),
        "intercept_ci": (float(b[0] - z * se[0]), float(b[0] + z * se[0])),
        "slope_ci": (float(b[1] - z * se[1]), float(b[1] + z * se[1])),
        "note": "",
    }


def _working_copy(table: pd.DataFrame) -> pd.DataFrame:
    """A copy of an input table without its ``attrs`` (provenance): pandas deep-copies
    ``attrs`` into the result of every operation, which made the analyses 3-8x slower on a
    simulated campaign's table; the provenance is read from ``table`` itself."""
    df = table.copy()
    df.attrs = {}
    return df


def analyse_process(
    table: pd.DataFrame,
    *,
    reference_sigma: float = DEFAULT_REFERENCE_SIGMA,
    v_ref: float | None = None,
    dt_ref: float | None = None,
    confidence: float = 0.95,
    n_boot: int = 500,
    seed: SeedLike = 0,
    families: bool = True,
) -> ProcessCalibration:
    """Process-error statistics, the speed / distance relation and the motion-model Q.

    Parameters
    ----------
    table : pandas.DataFrame
        Calibration CSV format with ``reference``, ``measured``, ``speed`` (m/s), ``axis``
        (``x`` / ``y``) and optionally ``distance`` (m; default ``reference`` of the x rows,
        the nominal distance) and ``duration`` (s).
    reference_sigma : float
        Standard deviation of one reference reading (m); its variance is part of every error
        and is subtracted from the converted Q (reported in ``assumptions``).
    v_ref : float, optional
        Speed at which Q is evaluated (m/s); default the largest calibrated speed
        (conservative: the error grows with speed).
    dt_ref : float, optional
        Decision interval (s) for ``PaperScalar``; default the median ``duration`` or
        ``distance / speed``.
    confidence, n_boot, seed
        Passed to :func:`describe_errors`.
    families : bool
        Also fit the noise families to the merged samples (:func:`fit_families`); False
        skips them (Monte Carlo checks).

    Returns
    -------
    ProcessCalibration

    Raises
    ------
    DataError
        Missing columns, a group with fewer than 8 runs, constant errors.
    """
    _require(table, ["reference", "measured", "speed", "axis"], "process table")
    df = _working_copy(table)
    df["axis"] = df["axis"].astype(str)
    bad_axes = sorted(set(df["axis"]) - {"x", "y"})
    if bad_axes:
        raise DataError(f"process table: column 'axis' must be 'x' or 'y', got {bad_axes}")
    if "x" not in set(df["axis"]):
        raise DataError("process table: no rows with axis 'x' (the along-track error)")
    df["error"] = df["measured"].astype(float) - df["reference"].astype(float)
    if "distance" not in df.columns:
        xs = df[df["axis"] == "x"].groupby("speed")["reference"].mean()
        df["distance"] = df["speed"].map(xs)
        if df["distance"].isna().any():
            raise DataError("process table: a speed has y rows but no x rows to take its distance")
    _check_groups(df, ["axis", "speed", "distance"], "process table")
    gseeds = spawn(seed, int(df.groupby(["axis", "speed", "distance"]).ngroups) + 2)
    gi = 0
    per_group: dict[str, dict[str, ErrorStatistics]] = {}
    rows = []
    warns: list[str] = []
    relations: dict[str, dict[str, RelationFit]] = {}
    selected: dict[str, str] = {}
    bias_rel: dict[str, dict[str, Any]] = {}
    merged: dict[str, ErrorStatistics] = {}
    fits: dict[str, FitReport] = {}
    for axis, dfa in df.groupby("axis", sort=True):
        per_group[str(axis)] = {}
        for (v, d), g in dfa.groupby(["speed", "distance"], sort=True):
            key = f"v={float(v):g},d={float(d):.4g}"
            st = describe_errors(
                g["error"].to_numpy(float),
                rng=gseeds[gi],
                n_boot=n_boot,
                confidence=confidence,
                name=f"process.{axis}[{key}]",
                unit="m",
            )
            gi += 1
            per_group[str(axis)][key] = st
            warns.extend(st.warnings)
            rows.append(
                {
                    "axis": axis,
                    "speed": float(v),
                    "distance": float(d),
                    "n": st.n,
                    "mean": st.mean,
                    "mean_low": st.mean_ci_t.low,
                    "mean_high": st.mean_ci_t.high,
                    "std": st.std,
                    "std_low": st.std_ci_chi2.low,
                    "std_high": st.std_ci_chi2.high,
                    "normal": st.normal,
                }
            )
        e = dfa["error"].to_numpy(float)
        st_m, fit_m = _describe(e, f"process.{axis}", "m", gseeds[gi], n_boot, families)
        gi += 1
        merged[str(axis)] = st_m
        if fit_m is not None:
            fits[str(axis)] = fit_m
    groups = pd.DataFrame(rows)
    for axis, ga in groups.groupby("axis", sort=True):
        s2 = ga["std"].to_numpy() ** 2
        k = ga["n"].to_numpy(float) - 1.0
        rel = fit_variance_relation(
            s2, k, ga["speed"].to_numpy(), ga["distance"].to_numpy(), confidence=confidence
        )
        relations[str(axis)] = rel
        selected[str(axis)] = min(rel, key=lambda n: rel[n].aic)
        w = ga["n"].to_numpy(float) / np.maximum(ga["std"].to_numpy() ** 2, 1e-300)
        bias_rel[str(axis)] = _wls_line(
            ga["distance"].to_numpy(), ga["mean"].to_numpy(), w, confidence
        )
    if len(groups[groups["axis"] == "x"]) < 3:
        warns.append(
            "process: fewer than 3 speed / distance configurations; the variance relation rests "
            "on too few groups"
        )
    speeds = groups["speed"].to_numpy()
    vr = float(v_ref) if v_ref is not None else float(np.max(speeds))
    if "duration" in df.columns:
        dtr = float(dt_ref) if dt_ref is not None else float(np.median(df["duration"]))
    else:
        dtr = (
            float(dt_ref) if dt_ref is not None else float(np.median(df["distance"] / df["speed"]))
        )
    d_ref = vr * dtr
    rx = relations["x"][selected["x"]]
    var_x = max(float(rx.variance(vr, d_ref)) - reference_sigma**2, 0.0)
    if "y" in relations:
        ry = relations["y"][selected["y"]]
        var_y = max(float(ry.variance(vr, d_ref)) - reference_sigma**2, 0.0)
    else:
        var_y = math.nan
        warns.append("process: no y rows; the lateral deviation (sigma_pos) is not calibrated")
    q = {
        "var_x": var_x,
        "var_y": var_y,
        "paper_sigma_r": math.sqrt(var_x),
        "random_walk_sigma_rate": math.sqrt(
            0.5 * (var_x + (var_y if math.isfinite(var_y) else var_x)) / dtr
        ),
        "unicycle_sigma_v": math.sqrt(var_x / dtr),
        "unicycle_sigma_pos": math.sqrt(var_y / dtr) if math.isfinite(var_y) else math.nan,
        "cv_accel_psd": 3.0 * var_x / dtr**3,
    }
    assumptions = (
        f"Q is evaluated at v_ref = {vr:g} m/s over dt_ref = {dtr:g} s (d_ref = {d_ref:.4g} m) "
        f"from the AIC-selected variance relation ({selected['x']} for x), minus the reference "
        f"variance {reference_sigma:.3g}^2 m^2.",
        "Between decision points the error is treated as white in time: Var = q dt, so "
        "PaperScalar.sigma_r = sqrt(Var_x) with dt_ref, RandomWalk.sigma_rate = "
        "sqrt((Var_x + Var_y) / 2 / dt_ref), Unicycle.sigma_v = sqrt(Var_x / dt_ref), "
        "Unicycle.sigma_pos = sqrt(Var_y / dt_ref).",
        "ConstantVelocity.accel_psd = 3 Var_x / dt_ref^3 matches the position variance q dt^3 / 3 "
        "of a white acceleration over one interval with a known initial velocity.",
        "The motion models have no speed dependence: at speeds below v_ref the Q is conservative.",
    )
    return ProcessCalibration(
        per_group=per_group,
        groups=groups,
        merged=merged,
        fits=fits,
        relations=relations,
        selected=selected,
        bias_relation=bias_rel,
        v_ref=vr,
        dt_ref=dtr,
        q=q,
        assumptions=assumptions,
        warnings=tuple(dict.fromkeys(warns)),
        reference_sigma=float(reference_sigma),
    )


# --------------------------------------------------------------------------------------------
# IMU (Section V-C)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImuTruth:
    """The simulated IMU and the polar set-up.

    Attributes
    ----------
    imu : Imu
        Error model (per-sample sigmas, biases, scale factors, rate).
    outer_radius : float
        Radius of the outer circle (m); the paper: 0.5 m.
    n_rays : int
        Radial lines (Fig. 4 shows 8).
    speed : float
        Cruise speed (m/s).
    accel : float
        Ramp acceleration (m/s^2).
    turn_rate, turn_accel : float
        Turn-in-place profile (rad/s, rad/s^2).
    reference_sigma : float
        Laser reading sigma (m); an angle reference at the outer circle has
        ``reference_sigma / outer_radius`` rad.
    """

    imu: Imu = field(
        default_factory=lambda: Imu(
            accel_sigma=0.05,
            gyro_sigma=0.005,
            accel_bias=(0.02, -0.01, 0.0),
            gyro_bias=(0.0, 0.0, 0.002),
            gyro_scale=(1.0, 1.0, 1.01),
            rate_hz=100.0,
        )
    )
    outer_radius: float = 0.5
    n_rays: int = 8
    speed: float = 0.5
    accel: float = 2.0
    turn_rate: float = math.pi / 2
    turn_accel: float = math.pi
    reference_sigma: float = DEFAULT_REFERENCE_SIGMA


def _double_trapz_weights(k: int, dt: float) -> Array:
    """Weights w (k,) with ``p_end = sum_i w_i a_i`` for trapezoid-twice integration from rest."""
    E = np.eye(k)
    v = np.zeros((k, k))
    v[1:] = np.cumsum(0.5 * (E[1:] + E[:-1]) * dt, axis=0)
    p = np.sum(0.5 * (v[1:] + v[:-1]) * dt, axis=0)
    return np.asarray(p)


def simulate_imu_campaign(
    repetitions: int = 20, *, truth: ImuTruth | None = None, seed: SeedLike
) -> pd.DataFrame:
    """Simulate the polar IMU protocol of Section V-C (Fig. 4-5).

    Accelerometer runs: from the outer circle on ray ``k`` to the centre (``outer_radius``
    m, rest to rest); the IMU readings are double-integrated (:func:`integrate_imu`) and the
    displacement along and across the travel direction is compared with the laser reference.
    Gyroscope runs: at the centre the robot turns from heading 0 to the ray angle, then drives
    out to the outer circle; the integrated gyro angle is compared with the reference angle of
    the end point.

    Parameters
    ----------
    repetitions : int
        Runs per ray and sensor.
    truth : ImuTruth, optional
        IMU and set-up (default :class:`ImuTruth`).
    seed : int, SeedSequence or Generator
        Randomness.

    Returns
    -------
    pandas.DataFrame
        Calibration CSV format: ``sensor`` (``accel`` / ``gyro``), ``axis`` (accel: ``along`` /
        ``cross``; gyro: ``z``), ``ray``, ``repetition``, ``duration`` (s of integration),
        ``rate_hz``, ``reference`` and ``measured`` (accel: m; gyro: rad).
    """
    tr = truth or ImuTruth()
    imu = tr.imu
    rate = imu.rate_hz
    dt = 1.0 / rate
    g = as_generator(seed)
    R = float(tr.outer_radius)
    angles = 2.0 * math.pi * np.arange(tr.n_rays) / tr.n_rays
    rows: list[dict[str, Any]] = []
    # one straight drive of R metres (same in every direction in the body frame)
    line = straight_line((0.0, 0.0), 0.0, tr.speed, length=R, rate=rate, accel=tr.accel)
    f_body = line.specific_force
    w_body = line.angular_rate
    for k, ang in enumerate(angles):
        heading_in = float(ang + math.pi)  # from the outer circle towards the centre
        u = np.array([math.cos(heading_in), math.sin(heading_in)])
        n_perp = np.array([-u[1], u[0]])
        for r in range(int(repetitions)):
            acc, gyr = imu.sample(f_body, w_body, None, g)
            track = integrate_imu(line.t, acc, gyr, yaw0=heading_in)
            disp = track.position[-1]
            true_disp = R * u
            ref = true_disp + tr.reference_sigma * g.standard_normal(2)
            for axis, direction in (("along", u), ("cross", n_perp)):
                rows.append(
                    {
                        "sensor": "accel",
                        "axis": axis,
                        "ray": k,
                        "repetition": r,
                        "duration": float(line.t[-1]),
                        "rate_hz": rate,
                        "reference": float(ref @ direction),
                        "measured": float(disp @ direction),
                    }
                )
        # gyro: turn from heading 0 to the ray angle, then drive out
        dyaw = float((ang + math.pi) % (2.0 * math.pi) - math.pi)
        prof = SpeedProfile(abs(dyaw), tr.turn_rate, tr.turn_accel) if abs(dyaw) > 0 else None
        n_turn = math.ceil(prof.duration * rate - 1e-9) if prof is not None else 0
        tt = np.arange(n_turn + 1) * dt
        wz = np.zeros(n_turn + 1) if prof is None else math.copysign(1.0, dyaw) * prof(tt)[1]
        om = np.zeros((n_turn + 1 + line.t.size - 1, 3))
        om[: n_turn + 1, 2] = wz
        sf = np.zeros_like(om)
        sf[:, 2] = GRAVITY
        sf[n_turn + 1 :] = f_body[1:]
        t_all = np.arange(om.shape[0]) * dt
        for r in range(int(repetitions)):
            _, gyr = imu.sample(sf, om, None, g)
            meas = float(np.trapezoid(gyr[:, 2], t_all))
            ref_angle = dyaw + (tr.reference_sigma / R) * float(g.standard_normal())
            rows.append(
                {
                    "sensor": "gyro",
                    "axis": "z",
                    "ray": k,
                    "repetition": r,
                    "duration": float(t_all[-1]),
                    "rate_hz": rate,
                    "reference": ref_angle,
                    "measured": meas,
                }
            )
    return pd.DataFrame(rows)


def simulate_static_imu(
    duration: float = 600.0, *, imu: Imu | None = None, bias_walk: float = 1e-4, seed: SeedLike
) -> pd.DataFrame:
    """A static IMU record for the Allan deviation (robot at rest, level).

    Parameters
    ----------
    duration : float
        Record length (s).
    imu : Imu, optional
        The IMU (default: the one of :class:`ImuTruth`).
    bias_walk : float
        Bias random-walk intensity (units/sqrt(s)) applied to every axis when the ``imu``
        has none, so that the Allan deviation has a minimum.
    seed : int, SeedSequence or Generator

    Returns
    -------
    pandas.DataFrame
        ``t`` (s), ``ax``, ``ay``, ``az`` (m/s^2, gravity on z), ``gx``, ``gy``, ``gz`` (rad/s).
    """
    base = imu or ImuTruth().imu
    if base.accel_bias_walk == 0.0 and base.gyro_bias_walk == 0.0 and bias_walk > 0.0:
        base = replace(base, accel_bias_walk=bias_walk, gyro_bias_walk=bias_walk)
    k = round(duration * base.rate_hz)
    f = np.zeros((k, 3))
    f[:, 2] = GRAVITY
    acc, gyr = base.sample(f, np.zeros((k, 3)), None, as_generator(seed))
    t = np.arange(k) / base.rate_hz
    return pd.DataFrame(
        {
            "t": t,
            "ax": acc[:, 0],
            "ay": acc[:, 1],
            "az": acc[:, 2],
            "gx": gyr[:, 0],
            "gy": gyr[:, 1],
            "gz": gyr[:, 2],
        }
    )


def _record_rate(record: pd.DataFrame) -> float:
    _require(record, ["t"], "static IMU record")
    t = record["t"].to_numpy(float)
    if t.size < 8:
        raise DataError(f"static IMU record: needs at least 8 samples, got {t.size}")
    dts = np.diff(t)
    if np.any(dts <= 0):
        raise DataError(
            f"static IMU record: t must increase, fails at data row {int(np.argmax(dts <= 0)) + 1}"
        )
    return 1.0 / float(np.median(dts))


def allan_curves(record: pd.DataFrame) -> dict[str, tuple[Array, Array]]:
    """Allan deviation ``(taus (K,), adev (K,))`` of every IMU column of a static record."""
    rate = _record_rate(record)
    return {
        c: allan_deviation(record[c].to_numpy(float), rate)[:2]
        for c in ("ax", "ay", "az", "gx", "gy", "gz")
        if c in record.columns
    }


def analyse_static_imu(
    record: pd.DataFrame, *, confidence: float = 0.95
) -> dict[str, NoiseParameters]:
    """Allan-deviation noise parameters of a static record, per column (Section V-C).

    Parameters
    ----------
    record : pandas.DataFrame
        ``t`` (s, uniform) and any of ``ax``, ``ay``, ``az``, ``gx``, ``gy``, ``gz``.

    Returns
    -------
    dict of str to NoiseParameters
        Per column; each carries the Allan curve in ``NoiseParameters`` form (noise density N
        in units sqrt(s), bias instability B).
    """
    rate = _record_rate(record)
    out: dict[str, NoiseParameters] = {}
    for c in ("ax", "ay", "az", "gx", "gy", "gz"):
        if c in record.columns:
            taus, adev, kk = allan_deviation(record[c].to_numpy(float), rate)
            out[c] = noise_parameters(taus, adev, kk, rate_hz=rate, confidence=confidence)
    if not out:
        raise DataError(
            f"static IMU record: no IMU column; expected some of ax, ay, az, gx, gy, gz, got "
            f"{list(record.columns)}"
        )
    return out


@dataclass(frozen=True)
class ImuCalibration:
    """Result of :func:`analyse_imu`.

    Attributes
    ----------
    stats : dict of str to ErrorStatistics
        ``accel.along``, ``accel.cross`` (m), ``gyro`` (rad) error samples (Fig. 5).
    fits : dict of str to FitReport
        Family fits of those samples.
    per_ray : pandas.DataFrame
        Mean / std of each sensor, axis and ray.
    accel_bias : tuple of float
        Body-frame accelerometer bias (x = along-track, y = cross-track), m/s^2, from
        ``mean error / sum(w)`` with ``w`` the double-integration weights.
    accel_bias_ci : tuple of (float, float)
        Intervals of the two biases.
    accel_sigma : float
        Per-sample accelerometer white noise (m/s^2): ``sqrt((s^2 - ref^2) / sum(w^2))``.
    accel_sigma_ci : (float, float)
    gyro_bias : float
        rad/s, from the regression ``e = b T + s theta``.
    gyro_scale_error : float
        ``s`` (dimensionless; scale factor - 1).
    gyro_bias_ci, gyro_scale_error_ci : (float, float)
    gyro_sigma : float
        Per-sample gyro white noise (rad/s): residual variance / (dt T).
    gyro_sigma_ci : (float, float)
    rate_hz : float
        IMU rate.
    allan : dict of str to NoiseParameters
        From a static record, if given.
    warnings : tuple of str
    outer_radius : float
        m.
    allan_curves : dict of str to (taus, adev)
        The Allan deviation curves behind ``allan`` (s, units of the column).
    """

    stats: dict[str, ErrorStatistics]
    fits: dict[str, FitReport]
    per_ray: pd.DataFrame
    accel_bias: tuple[float, float]
    accel_bias_ci: tuple[tuple[float, float], tuple[float, float]]
    accel_sigma: float
    accel_sigma_ci: tuple[float, float]
    gyro_bias: float
    gyro_bias_ci: tuple[float, float]
    gyro_scale_error: float
    gyro_scale_error_ci: tuple[float, float]
    gyro_sigma: float
    gyro_sigma_ci: tuple[float, float]
    rate_hz: float
    allan: dict[str, NoiseParameters]
    warnings: tuple[str, ...]
    outer_radius: float = 0.5
    allan_curves: dict[str, tuple[Array, Array]] = field(default_factory=dict)

    def imu(self) -> Imu:
        """The calibrated :class:`~roboloc.models.imu.Imu` (x, y accel bias; z gyro bias)."""
        return Imu(
            accel_sigma=self.accel_sigma,
            gyro_sigma=self.gyro_sigma,
            accel_bias=(self.accel_bias[0], self.accel_bias[1], 0.0),
            gyro_bias=(0.0, 0.0, self.gyro_bias),
            gyro_scale=(1.0, 1.0, 1.0 + self.gyro_scale_error),
            rate_hz=self.rate_hz,
        )

    def inertial_planar(self) -> InertialPlanar:
        """The :class:`~roboloc.models.imu.InertialPlanar` motion model of the calibrated IMU."""
        return InertialPlanar.from_imu(self.imu())

    def noise_model(self, data_source: str = "") -> NoiseModel:
        """``imu.accel`` and ``imu.gyro`` entries (per-sample sigma and bias, as ``roboloc run``
        reads them: m/s^2 and rad/s per sample, biases subtracted from the readings)."""
        prot = _IMU_PROTOCOL.format(r=self.outer_radius)
        sa, sg = self.stats["accel.along"], self.stats["gyro"]

        def tests(st: ErrorStatistics) -> dict[str, dict[str, Any]]:
            return {
                t.name: {
                    "statistic": float(t.statistic),
                    "p_value": float(t.p_value),
                    "reject": bool(t.reject),
                    "alpha": float(t.alpha),
                    "n_used": int(t.n_used),
                }
                for t in st.tests
            }

        acc = SensorNoise(
            unit="m/s^2",
            n=sa.n,
            bias=(float(self.accel_bias[0]), float(self.accel_bias[1])),
            sigma=self.accel_sigma,
            sigma_ci=self.accel_sigma_ci,
            confidence=sa.confidence,
            selected_by="protocol conversion (double-integration weights)",
            tests=tests(sa),
            verdict=f"displacement error: {sa.verdict}",
            warnings=self.warnings,
            protocol=prot,
            data_source=data_source,
        )
        gyr = SensorNoise(
            unit="rad/s",
            n=sg.n,
            bias=float(self.gyro_bias),
            sigma=self.gyro_sigma,
            bias_ci=self.gyro_bias_ci,
            sigma_ci=self.gyro_sigma_ci,
            confidence=sg.confidence,
            selected_by="protocol conversion (regression on duration and angle)",
            tests=tests(sg),
            verdict=f"angle error: {sg.verdict}",
            warnings=self.warnings,
            protocol=prot,
            data_source=data_source,
        )
        return NoiseModel(
            sensors={"imu.accel": acc, "imu.gyro": gyr},
            protocol=prot,
            data_source=data_source,
            reference=REFERENCE_TEXT,
        )


def analyse_imu(
    table: pd.DataFrame,
    *,
    static: pd.DataFrame | None = None,
    reference_sigma: float = DEFAULT_REFERENCE_SIGMA,
    outer_radius: float = 0.5,
    confidence: float = 0.95,
    n_boot: int = 500,
    seed: SeedLike = 0,
    families: bool = True,
) -> ImuCalibration:
    """Accelerometer and gyroscope statistics of the polar protocol and the IMU parameters.

    The conversion to per-sample parameters assumes rest-to-rest runs integrated with the
    trapezoid rule from a known start (as :func:`integrate_imu` does after a reset):
    the displacement error is ``b sum(w) + sigma sqrt(sum(w^2)) N(0, 1)`` with the weights
    ``w`` of the double integration over ``duration`` at ``rate_hz`` (about ``T^2 / 2`` and
    ``dt T^3 / 3``); the gyro angle error is ``b_g T + s theta + sigma_g sqrt(dt T) N(0, 1)``,
    fitted by weighted least squares (weights ``1 / T``).

    Parameters
    ----------
    table : pandas.DataFrame
        Calibration CSV format with ``sensor`` (``accel`` / ``gyro``), ``axis`` (accel:
        ``along``, optionally ``cross``), ``duration`` (s), ``rate_hz``, ``reference``,
        ``measured`` (accel m, gyro rad).
    static : pandas.DataFrame, optional
        A static record for :func:`analyse_static_imu`.
    reference_sigma : float
        Laser reading sigma (m); the angle reference sigma is ``reference_sigma / outer_radius``.
    outer_radius : float
        Outer circle radius (m).
    families : bool
        Also fit the noise families (False: Monte Carlo checks).

    Raises
    ------
    DataError
        Missing columns (named), fewer than 8 runs of a sensor, constant errors.
    """
    _require(table, ["sensor", "reference", "measured", "duration", "rate_hz"], "IMU table")
    df = _working_copy(table)
    df["sensor"] = df["sensor"].astype(str)
    if "axis" not in df.columns:
        df["axis"] = np.where(df["sensor"] == "accel", "along", "z")
    df["error"] = df["measured"].astype(float) - df["reference"].astype(float)
    for s in ("accel", "gyro"):
        n = int((df["sensor"] == s).sum())
        if n < MIN_SAMPLES["describe"]:
            raise DataError(
                f"IMU table: sensor {s!r} has {n} runs; at least {MIN_SAMPLES['describe']} are "
                f"needed (>= {MIN_RELIABLE} for reliable statistics)"
            )
    seeds = spawn(seed, 8)
    warns: list[str] = []
    st: dict[str, ErrorStatistics] = {}
    fits: dict[str, FitReport] = {}
    acc = df[df["sensor"] == "accel"]
    rates = df["rate_hz"].astype(float).unique()
    if rates.size != 1:
        raise DataError(f"IMU table: expected one rate_hz, got {sorted(rates.tolist())}")
    rate = float(rates[0])
    dt = 1.0 / rate
    bias_xy, bias_ci = [0.0, 0.0], [(math.nan, math.nan), (math.nan, math.nan)]
    sig_parts: list[tuple[float, float, int]] = []
    for i, axis in enumerate(("along", "cross")):
        a = acc[acc["axis"] == axis]
        if a.empty:
            warns.append(f"IMU: no accel {axis!r} rows; that bias component is set to 0")
            continue
        key = f"accel.{axis}"
        s1, f1 = _describe(a["error"].to_numpy(float), key, "m", seeds[i], n_boot, families)
        st[key] = s1
        if f1 is not None:
            fits[key] = f1
        warns.extend(s1.warnings)
        T = float(np.median(a["duration"]))
        if np.ptp(a["duration"].to_numpy(float)) > 1e-9:
            warns.append(f"IMU: accel {axis} durations differ; the median {T:g} s is used")
        w = _double_trapz_weights(round(T * rate) + 1, dt)
        sw, sw2 = float(np.sum(w)), float(np.sum(w**2))
        bias_xy[i] = s1.mean / sw
        bias_ci[i] = (s1.mean_ci_t.low / sw, s1.mean_ci_t.high / sw)
        sig_parts.append((s1.std**2 - reference_sigma**2, sw2, s1.n))
    # pooled per-sample sigma over the accel axes
    num = sum((n - 1) * v / w2 for v, w2, n in sig_parts)
    dof = sum(n - 1 for _, _, n in sig_parts)
    var_a = max(num / dof, 0.0)
    lo_c, hi_c = sps.chi2.ppf([0.5 + confidence / 2, 0.5 - confidence / 2], dof)
    accel_sigma = math.sqrt(var_a)
    accel_sigma_ci = (math.sqrt(var_a * dof / lo_c), math.sqrt(var_a * dof / hi_c))
    # gyro
    gdf = df[df["sensor"] == "gyro"]
    sg, fg = _describe(gdf["error"].to_numpy(float), "gyro", "rad", seeds[3], n_boot, families)
    st["gyro"] = sg
    if fg is not None:
        fits["gyro"] = fg
    warns.extend(sg.warnings)
    T = gdf["duration"].to_numpy(float)
    th = gdf["reference"].to_numpy(float)
    e = gdf["error"].to_numpy(float)
    X = np.column_stack([T, th])
    ref_ang = reference_sigma / outer_radius
    if np.linalg.matrix_rank(X) < 2:
        warns.append("IMU: gyro angles / durations do not vary; the scale error is not separated")
        X = X[:, :1]
    # Var(e_i) = q T_i + r^2 (q = sigma_g^2 dt, r = angle reference sigma): weighted least
    # squares with weights 1 / Var(e_i), q by the method of moments, iterated.
    q_hat = max(float(np.var(e)) / float(np.mean(T)), 1e-30)
    n_g, p_g = e.size, X.shape[1]
    dofg = n_g - p_g
    for _ in range(20):
        Wt = 1.0 / (q_hat * T + ref_ang**2)
        cov_u = np.linalg.inv((X.T * Wt) @ X)
        beta = cov_u @ ((X.T * Wt) @ e)
        res = e - X @ beta
        q_new = max((float(np.sum(res**2)) * n_g / dofg - n_g * ref_ang**2) / float(np.sum(T)), 0.0)
        if abs(q_new - q_hat) <= 1e-9 * max(q_hat, 1e-30):
            q_hat = q_new
            break
        q_hat = max(q_new, 1e-30)
    scale2 = float(np.sum(Wt * res**2) / dofg)  # ~1 when the variance model fits
    cov = cov_u * max(scale2, 1.0)
    tq = float(sps.t.ppf(0.5 + confidence / 2, dofg))
    se = np.sqrt(np.diag(cov))
    gb, gb_ci = float(beta[0]), (float(beta[0] - tq * se[0]), float(beta[0] + tq * se[0]))
    if X.shape[1] == 2:
        gs, gs_ci = float(beta[1]), (float(beta[1] - tq * se[1]), float(beta[1] + tq * se[1]))
    else:
        gs, gs_ci = math.nan, (math.nan, math.nan)
    # mean run variance q mean(T) + r^2 has a chi-square interval with dofg dof
    v_run = float(np.sum(res**2)) / dofg
    lo_c, hi_c = sps.chi2.ppf([0.5 + confidence / 2, 0.5 - confidence / 2], dofg)
    mT = float(np.mean(T))
    var_g = q_hat / dt
    gyro_sigma = math.sqrt(var_g)
    gyro_sigma_ci = (
        math.sqrt(max(v_run * dofg / lo_c - ref_ang**2, 0.0) / (mT * dt)),
        math.sqrt(max(v_run * dofg / hi_c - ref_ang**2, 0.0) / (mT * dt)),
    )
    if ref_ang**2 > q_hat * mT:
        warns.append(
            f"IMU: the angle reference error ({ref_ang:.3g} rad) exceeds the gyro noise over a run "
            f"({math.sqrt(q_hat * mT):.3g} rad): gyro_sigma from the polar protocol is poorly "
            "determined; prefer the Allan deviation of a static record"
        )
    per_ray = (
        df.groupby(["sensor", "axis", "ray"] if "ray" in df.columns else ["sensor", "axis"])[
            "error"
        ]
        .agg(["count", "mean", "std"])
        .reset_index()
    )
    allan = analyse_static_imu(static, confidence=confidence) if static is not None else {}
    curves = allan_curves(static) if static is not None else {}
    for name, p in allan.items():
        warns.extend(f"allan {name}: {w}" for w in p.warnings)
    if allan.get("gz") is not None:
        n_g = allan["gz"].sigma_per_sample
        if not (0.5 * gyro_sigma < n_g < 2.0 * gyro_sigma) and gyro_sigma > 0:
            warns.append(
                f"IMU: gyro white noise from the Allan deviation ({n_g:.3g} rad/s per sample) and "
                f"from the polar protocol ({gyro_sigma:.3g}) differ by more than a factor 2"
            )
    return ImuCalibration(
        stats=st,
        fits=fits,
        per_ray=per_ray,
        accel_bias=(float(bias_xy[0]), float(bias_xy[1])),
        accel_bias_ci=(bias_ci[0], bias_ci[1]),
        accel_sigma=accel_sigma,
        accel_sigma_ci=accel_sigma_ci,
        gyro_bias=gb,
        gyro_bias_ci=gb_ci,
        gyro_scale_error=gs,
        gyro_scale_error_ci=gs_ci,
        gyro_sigma=gyro_sigma,
        gyro_sigma_ci=gyro_sigma_ci,
        rate_hz=rate,
        allan=allan,
        warnings=tuple(dict.fromkeys(warns)),
        outer_radius=float(outer_radius),
        allan_curves=curves,
    )


# --------------------------------------------------------------------------------------------
# UWB (Section V-D)
# --------------------------------------------------------------------------------------------


def grid_points(
    nx: int = 5, ny: int = 5, size: tuple[float, float] = PAPER_LAB_SIZE, margin: float = 0.5
) -> Array:
    """The ``nx x ny`` calibration grid (m), shape (nx ny, 2), row-major in y then x.

    Points are evenly spaced over the lab with ``margin`` metres to the walls.
    """
    if nx < 1 or ny < 1:
        raise ConfigError(f"grid: expected nx, ny >= 1, got {nx}, {ny}")
    xs = np.linspace(margin, size[0] - margin, nx)
    ys = np.linspace(margin, size[1] - margin, ny)
    X, Y = np.meshgrid(xs, ys)
    return np.column_stack([X.ravel(), Y.ravel()])


@dataclass(frozen=True)
class UwbTruth:
    """The simulated UWB set-up of Section V-D.

    Attributes
    ----------
    world : World
        Lab geometry, anchors and obstacles (default :meth:`World.paper_lab`).
    anchor_bias : dict of str to float
        True per-anchor range offset (m); default A1 0.10, A2 0.18, A3 0.05, A4 0.14.
    sigma : float
        Range noise sigma (m).
    tag_height : float
        Tag height above the floor (m).
    nlos_extra_mean : float
        Mean of the exponential extra path (m) added to blocked links, on top of the
        obstacles' ``nlos_bias``; 0 disables it.
    reference_sigma : float
        Laser survey sigma of each grid point (m, per axis).
    anchor_scale : dict of str to float
        True range-proportional error per anchor (dimensionless; error ``scale * d``); absent
        anchors have 0.
    anchor_sigma : dict of str to float
        Per-anchor noise sigma (m) overriding ``sigma``.
    """

    world: World = field(default_factory=World.paper_lab)
    anchor_bias: dict[str, float] = field(
        default_factory=lambda: {"A1": 0.10, "A2": 0.18, "A3": 0.05, "A4": 0.14}
    )
    sigma: float = 0.05
    tag_height: float = 0.3
    nlos_extra_mean: float = 0.2
    reference_sigma: float = DEFAULT_REFERENCE_SIGMA
    anchor_scale: dict[str, float] = field(default_factory=dict)
    anchor_sigma: dict[str, float] = field(default_factory=dict)


def _room_size(world: World) -> tuple[float, float]:
    if world.name == "paper_lab":
        return PAPER_LAB_SIZE
    return (float(world.rooms[0].size[0]), float(world.rooms[0].size[1]))


def simulate_uwb_campaign(
    nx: int = 5,
    ny: int = 5,
    n_per_point: int = 100,
    *,
    truth: UwbTruth | None = None,
    seed: SeedLike,
) -> pd.DataFrame:
    """Simulate the UWB grid protocol of Section V-D (Fig. 6).

    At each of ``nx x ny`` grid points the tag ranges ``n_per_point`` times to every anchor;
    the reference distance is computed from the laser-surveyed point (true position plus
    ``reference_sigma`` per axis) and the surveyed anchor position. Range errors: per-anchor
    offset + scale x true distance + N(0, sigma^2); links blocked by an obstacle add its
    ``nlos_bias`` plus an exponential extra path.

    Returns
    -------
    pandas.DataFrame
        Calibration CSV format: ``point_id``, ``x``, ``y`` (surveyed point, m), ``anchor_id``,
        ``anchor_x``, ``anchor_y``, ``anchor_z`` (surveyed anchor, m), ``sample``, ``los`` (the
        simulator's truth, for checks), ``reference`` (m), ``measured`` (m).
        ``attrs["roboloc_campaign"]`` records that it is the simulated grid protocol (the
        provenance :meth:`UwbCalibration.noise_model` states).
    """
    tr = truth or UwbTruth()
    g = as_generator(seed)
    size = _room_size(tr.world)
    pts = grid_points(nx, ny, size)
    rows = []
    for pid, (px, py) in enumerate(pts):
        p3 = np.array([px, py, tr.tag_height])
        survey = p3 + np.array([*(tr.reference_sigma * g.standard_normal(2)), 0.0])
        for a in tr.world.anchors:
            if a.id not in tr.anchor_bias:
                raise ConfigError(f"anchor_bias: no bias for anchor {a.id!r}")
            d_true = float(np.linalg.norm(p3 - a.position))
            d_ref = float(np.linalg.norm(survey - a.position))
            los = bool(tr.world.line_of_sight(p3, a))
            extra = 0.0 if los else float(tr.world.nlos_bias(p3, a))
            sig = float(tr.anchor_sigma.get(a.id, tr.sigma))
            e = (
                tr.anchor_bias[a.id]
                + float(tr.anchor_scale.get(a.id, 0.0)) * d_true
                + sig * g.standard_normal(n_per_point)
            )
            if not los and tr.nlos_extra_mean > 0:
                e = e + extra + g.exponential(tr.nlos_extra_mean, n_per_point)
            for i in range(n_per_point):
                rows.append(
                    {
                        "point_id": pid,
                        "x": float(survey[0]),
                        "y": float(survey[1]),
                        "anchor_id": a.id,
                        "anchor_x": float(a.position[0]),
                        "anchor_y": float(a.position[1]),
                        "anchor_z": float(a.position[2]),
                        "sample": i,
                        "los": los,
                        "reference": d_ref,
                        "measured": d_true + float(e[i]),
                    }
                )
    out = pd.DataFrame(rows)
    out.attrs["roboloc_campaign"] = {
        "simulated": True,
        "protocol": "uwb_grid",
        "nx": int(nx),
        "ny": int(ny),
        "n_per_point": int(n_per_point),
        "room": [float(size[0]), float(size[1])],
        "world": tr.world.name,
        "reference_sigma": float(tr.reference_sigma),
    }
    return out


@dataclass(frozen=True)
class UwbCalibration:
    """Result of :func:`analyse_uwb`.

    Attributes
    ----------
    pooled : ErrorStatistics
        All usable range errors (outlier rows excluded; Fig. 6: normal, not centred at zero).
    pooled_fit : FitReport
        Family fits of the pooled errors.
    per_anchor : dict of str to ErrorStatistics
        Per anchor, the LOS errors (outliers and NLOS-flagged removed): the constant bias and
        its sigma.
    nlos : dict of str to dict
        Per anchor: number flagged, the rule used.
    spatial : pandas.DataFrame
        Per point (empty without ``point_id``): ``point_id``, ``x``, ``y``, ``n``, ``bias``
        (mean error, m), ``spread`` (std, m), ``bias_corrected`` (mean after removing the
        per-anchor biases), ``nlos_frac``.
    per_point_anchor : pandas.DataFrame
        Per point and anchor (empty without ``point_id``): n, mean, std, flagged.
    residual : ErrorStatistics
        LOS errors after removing the per-anchor constant biases: mean ~ 0 within its CI.
    residual_fit : FitReport
        Family fits of the residuals (used for the noise family of ``uwb_range``).
    warnings : tuple of str
    grid_shape, n_per_point : the grid (with ``point_id``)
    range_fits : dict of str to RangeErrorFit
        Per anchor, the range-dependent error models ``none`` / ``constant`` / ``linear`` and
        the one selected (:func:`roboloc.calibrate.rangemodel.fit_range_error`).
    residual_range : ErrorStatistics or None
        LOS errors after removing each anchor's *selected* range model.
    per_bin : pandas.DataFrame
        Per anchor and distance bin (quantile bins of the reference distance): ``anchor_id``,
        ``bin``, ``d_low``, ``d_high``, ``d_mean`` (m), ``n``, ``n_nlos``, ``mean``, ``std``
        (of the LOS errors, m), ``predicted`` (selected model at ``d_mean``, m).
    outliers : dict
        Rows excluded before the analysis: ``n_rows``, ``n_excluded``, ``by_reason``,
        ``by_anchor``, ``rules``, ``rows`` (the first 50: index, anchor, reference, measured,
        reason).
    source : dict
        Provenance the table carried (``attrs["roboloc_campaign"]`` of a simulated campaign).
    criterion : str
        Range-model selection criterion.
    nlos_method : str
    excluded : tuple
        Index labels of the input table's rows excluded as outliers.
    nlos_flagged : tuple
        Index labels of the rows flagged NLOS.
    """

    pooled: ErrorStatistics
    pooled_fit: FitReport
    per_anchor: dict[str, ErrorStatistics]
    nlos: dict[str, dict[str, Any]]
    spatial: pd.DataFrame
    per_point_anchor: pd.DataFrame
    residual: ErrorStatistics
    residual_fit: FitReport
    warnings: tuple[str, ...]
    grid_shape: tuple[int, int] = (5, 5)
    n_per_point: int = 100
    range_fits: dict[str, RangeErrorFit] = field(default_factory=dict)
    residual_range: ErrorStatistics | None = None
    per_bin: pd.DataFrame = field(default_factory=pd.DataFrame)
    outliers: dict[str, Any] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    criterion: str = "bic"
    nlos_method: str = "mixture"
    excluded: tuple[Any, ...] = ()
    nlos_flagged: tuple[Any, ...] = ()

    @property
    def simulated_grid(self) -> bool:
        """True if the table is the simulated Section V-D grid protocol."""
        return bool(self.source.get("simulated")) and self.source.get("protocol") == "uwb_grid"

    def describe_protocol(self) -> str:
        """What was calibrated, from the data (the paper's grid only for a simulated one)."""
        n_out = int(self.outliers.get("n_excluded", 0))
        tail = (
            f"; {n_out} of {self.outliers.get('n_rows', 0)} rows excluded as outliers"
            if n_out
            else ""
        )
        if self.simulated_grid:
            lx, ly = self.source.get("room", PAPER_LAB_SIZE)
            return (
                _UWB_PROTOCOL.format(
                    nx=self.source.get("nx", self.grid_shape[0]),
                    ny=self.source.get("ny", self.grid_shape[1]),
                    lx=lx,
                    ly=ly,
                    m=self.source.get("n_per_point", self.n_per_point),
                )
                + " (simulated campaign)"
                + tail
            )
        n = sum(f.n for f in self.range_fits.values()) if self.range_fits else self.residual.n
        dmin = min((f.d_min for f in self.range_fits.values()), default=math.nan)
        dmax = max((f.d_max for f in self.range_fits.values()), default=math.nan)
        where = (
            f"{len(self.spatial)} points (point_id)"
            if len(self.spatial)
            else "no point_id: grouped by anchor and distance bins"
        )
        return (
            f"UWB ranges against a reference distance: {n} LOS samples of "
            f"{len(self.per_anchor)} anchors, {where}, d {dmin:.3g}-{dmax:.3g} m; per-anchor "
            f"range model (none / constant / linear) by {self.criterion.upper()}; NLOS screening "
            f"{self.nlos_method}{tail}"
        )

    def noise_model(
        self,
        data_source: str = "",
        *,
        reference: str | None = None,
        protocol: str | None = None,
        data_sha256: str = "",
    ) -> NoiseModel:
        """``uwb_range`` and one ``uwb_range.<anchor>`` entry per anchor.

        ``uwb_range``: gaussian, sigma of the residuals after the per-anchor constant biases,
        bias = the mean per-anchor bias. ``uwb_range.<anchor>``: the anchor's constant bias
        and sigma (with intervals) and a gaussian ``noise`` family with them (what a consumer
        without a range-proportional term uses), plus ``range_model``: the selected
        ``offset + scale d`` model with its own sigma, intervals and AIC / BIC of every model.

        Parameters
        ----------
        data_source : str
            The input (file path).
        reference : str, optional
            The reference system; default: the paper's laser meter for the simulated grid
            protocol, else ``"unspecified"``.
        protocol : str, optional
            Default :meth:`describe_protocol`.
        data_sha256 : str
            SHA-256 of the input file.
        """
        prot = protocol if protocol is not None else self.describe_protocol()
        ref = reference
        if ref is None:
            ref = f"simulated {REFERENCE_TEXT}" if self.simulated_grid else "unspecified"
        res = self.residual
        biases = [s.mean for s in self.per_anchor.values()]
        mean_b = float(np.mean(biases))
        parent = SensorNoise.from_statistics(res, None, protocol=prot, data_source=data_source)
        nf = self.residual_fit.fits["normal"]
        parent = SensorNoise(
            unit="m",
            n=res.n,
            bias=mean_b,
            sigma=res.std,
            bias_ci=None,
            sigma_ci=res.std_ci_chi2.as_tuple(),
            confidence=res.confidence,
            noise={"family": "gaussian", "sigma": float(nf.params["scale"]), "bias": mean_b},
            selected_by="normal (residuals after per-anchor bias removal; BIC selects "
            f"{self.residual_fit.selected_bic})",
            tests=parent.tests,
            verdict=f"residual after per-anchor bias removal: {res.verdict}",
            warnings=self.warnings,
            protocol=prot,
            data_source=data_source,
        )
        sensors: dict[str, SensorNoise] = {"uwb_range": parent}
        for a, s in self.per_anchor.items():
            rf = self.range_fits.get(a)
            rm = None
            sel = "constant bias (no range model fitted)"
            if rf is not None:
                b = rf.best
                rm = RangeModel(
                    selected=rf.selected,
                    criterion=rf.criterion,
                    offset=b.offset,
                    scale=b.scale,
                    sigma=b.sigma,
                    offset_ci=b.offset_ci,
                    scale_ci=b.scale_ci,
                    sigma_ci=b.sigma_ci,
                    n=rf.n,
                    n_eff=rf.n_eff,
                    rho1=rf.rho1,
                    d_min=rf.d_min,
                    d_max=rf.d_max,
                    confidence=rf.confidence,
                    aic=rf.criteria("aic"),
                    bic=rf.criteria("bic"),
                )
                sel = f"range model {rf.selected!r} by {rf.criterion.upper()}"
            sig_ml = float(s.std * math.sqrt((s.n - 1) / s.n))
            sensors[f"uwb_range.{a}"] = SensorNoise(
                unit="m",
                n=s.n,
                bias=s.mean,
                sigma=s.std,
                bias_ci=s.mean_ci_t.as_tuple(),
                sigma_ci=s.std_ci_chi2.as_tuple(),
                confidence=s.confidence,
                noise={"family": "gaussian", "sigma": sig_ml, "bias": s.mean},
                selected_by=sel,
                tests={
                    t.name: {
                        "statistic": float(t.statistic),
                        "p_value": float(t.p_value),
                        "reject": bool(t.reject),
                        "alpha": float(t.alpha),
                        "n_used": int(t.n_used),
                    }
                    for t in s.tests
                },
                verdict=s.verdict,
                warnings=tuple(w for w in self.warnings if w.startswith(f"uwb_range.{a}:")),
                protocol=prot,
                data_source=data_source,
                range_model=rm,
            )
        return NoiseModel(
            sensors=sensors,
            protocol=prot,
            data_source=data_source,
            reference=ref,
            data_sha256=data_sha256,
        )


_MIN_SCREEN = 50
"""Samples per anchor below which the NLOS screening is skipped (the mixture is unstable)."""

_MAX_ROWS_LISTED = 50


def _bulk_check(reasons: NDArray[np.object_], ref: Array, meas: Array, what: str) -> None:
    """Refuse a table whose bulk cannot be ranges (mixed units, a wrong column)."""
    n = reasons.size
    bad = reasons != ""
    if n and bad.mean() > 0.5:
        counts = reason_counts(reasons)
        top = max(counts, key=lambda k: counts[k])
        i = int(np.flatnonzero(reasons == top)[0])
        hint = {
            "above_max": "mixed units (millimetres?); the format expects metres",
            "non_positive": "ranges must be > 0 m (a signed or offset column?)",
            "nan": "an empty or non-numeric column?",
        }.get(top, "")
        raise DataError(
            f"{what}: {int(bad.sum())} of {n} rows are not plausible ranges "
            f"({describe_reasons(counts)}; first at data row {i + 1}: reference {ref[i]!r}, "
            f"measured {meas[i]!r}): {hint}"
        )


def _bins(d: Array, n_bins: int) -> Array:
    k = max(1, min(n_bins, d.size // 20))
    edges = np.quantile(d, np.linspace(0.0, 1.0, k + 1))
    edges = np.unique(edges)
    if edges.size < 2:
        return np.zeros(d.size, dtype=np.int64)
    return np.clip(np.searchsorted(edges, d, side="right") - 1, 0, edges.size - 2)


def analyse_uwb(
    table: pd.DataFrame,
    *,
    nlos_method: str = "mixture",
    confidence: float = 0.95,
    n_boot: int = 500,
    seed: SeedLike = 0,
    families: bool = True,
    criterion: str = "bic",
    gross_z: float = 10.0,
    gross_floor: float = 2.0,
    min_separation: float = 3.0,
    n_bins: int = 8,
) -> UwbCalibration:
    """Per-anchor range-error models, NLOS screening and pooled statistics (Section V-D, Fig. 6).

    Steps (module :mod:`roboloc.calibrate.rangemodel`):

    1. rows that cannot be ranges (NaN, <= 0 m, above 100 m) and gross errors per anchor are
       excluded with a reason each (``outliers``); a table whose bulk is implausible is refused;
    2. per anchor, a robust (Huber) line ``e = offset + scale d`` is fitted and the NLOS
       screen runs on its residuals (a positive delay excess; a range-dependent trend is not
       NLOS), refitting on the kept samples until the flags settle;
    3. per anchor, ``none`` / ``constant`` / ``linear`` are fitted by least squares on the LOS
       samples and one is selected by ``criterion``; the constant bias (mean of the LOS errors,
       t interval) and sigma are described with :func:`describe_errors`;
    4. residuals after the per-anchor biases, the spatial map per ``point_id`` (if present) and
       per distance bin.

    Parameters
    ----------
    table : pandas.DataFrame
        Calibration CSV format with ``reference``, ``measured`` (m), ``anchor_id`` and
        optionally ``point_id``, ``x``, ``y`` (grid point position, m). Without ``point_id``
        (a moving platform against motion capture) the samples are grouped by anchor and
        distance bin; rows should then be in recording order (serial correlation).
    nlos_method : {"mixture", "mad", "none"}
        NLOS screening per anchor (:func:`roboloc.calibrate.rangemodel.screen_nlos`).
    confidence, n_boot, seed
        For :func:`describe_errors`.
    families : bool
        Fit every noise family (False: only the normal; Monte Carlo checks).
    criterion : {"bic", "aic"}
        Range-model selection.
    gross_z, gross_floor : float
        Gross-error rule ``|e - median| > max(gross_z 1.4826 MAD, gross_floor)`` per anchor.
    min_separation : float
        Minimum distance (LOS sigmas) of an NLOS mixture component above the LOS one.
    n_bins : int
        Distance bins per anchor (at least 20 samples each).

    Raises
    ------
    DataError
        Missing columns (named), a table whose bulk is implausible, an anchor with fewer than
        8 usable samples (with how many were removed and why), constant errors.
    """
    _require(table, ["reference", "measured", "anchor_id"], "UWB table")
    if nlos_method not in ("mixture", "mad", "none"):
        raise ConfigError(f"nlos_method: expected 'mixture', 'mad' or 'none', got {nlos_method!r}")
    if criterion not in ("bic", "aic"):
        raise ConfigError(f"criterion: expected 'bic' or 'aic', got {criterion!r}")
    source = dict(table.attrs.get("roboloc_campaign", {}))
    df = _working_copy(table)
    df["anchor_id"] = df["anchor_id"].astype(str)
    ref = pd.to_numeric(df["reference"], errors="coerce").to_numpy(float)
    meas = pd.to_numeric(df["measured"], errors="coerce").to_numpy(float)
    df["reference"] = ref
    df["measured"] = meas
    reasons = screen_range_rows(ref, meas)
    _bulk_check(reasons, ref, meas, "UWB table")
    df["error"] = meas - ref
    rules = {k: v for k, v in REASONS.items() if k != "gross"}
    for a, g in df[reasons == ""].groupby("anchor_id", sort=True):
        if len(g) < 3:
            continue
        m, rule = screen_gross(g["error"].to_numpy(float), z=gross_z, floor=gross_floor)
        pos = df.index.get_indexer(g.index[m])
        reasons[pos] = "gross"
        rules[f"gross.{a}"] = rule
    df["outlier"] = reasons
    by_anchor = {
        str(a): reason_counts(g["outlier"].to_numpy(object))
        for a, g in df.groupby("anchor_id", sort=True)
    }
    listed = df[df["outlier"] != ""].head(_MAX_ROWS_LISTED)
    outliers: dict[str, Any] = {
        "n_rows": len(df),
        "n_excluded": int((reasons != "").sum()),
        "by_reason": reason_counts(reasons),
        "by_anchor": {a: c for a, c in by_anchor.items() if c},
        "rules": rules,
        "rows": [
            {
                "index": int(i) if isinstance(i, int | np.integer) else str(i),
                "anchor_id": r["anchor_id"],
                "reference": r["reference"],
                "measured": r["measured"],
                "reason": r["outlier"],
            }
            for i, r in listed.iterrows()
        ],
    }
    warns: list[str] = []
    if outliers["n_excluded"]:
        warns.append(
            f"uwb_range: {outliers['n_excluded']} of {len(df)} rows excluded as outliers "
            f"({describe_reasons(outliers['by_reason'])})"
        )
    use = df[df["outlier"] == ""].copy()
    need = MIN_SAMPLES["describe"]
    for a in sorted(df["anchor_id"].unique()):
        n_use = int((use["anchor_id"] == a).sum())
        if n_use < need:
            rem = by_anchor.get(str(a), {})
            raise DataError(
                f"UWB table: anchor {a!r} has {n_use} usable samples after removing "
                f"{sum(rem.values())} outliers ({describe_reasons(rem)}); at least {need} are "
                "needed"
            )
    if float(np.ptp(use["error"].to_numpy(float))) <= 1e-12 * max(
        float(use["reference"].abs().max()), 1.0
    ):
        raise DataError(
            "UWB table: every usable error measured - reference is equal: constant data has "
            "no spread"
        )
    seeds = spawn(seed, 5 + use["anchor_id"].nunique())
    pooled, pfit = _describe(
        use["error"].to_numpy(float), "uwb_range", "m", seeds[0], n_boot, families
    )
    if pfit is None:
        pfit = fit_families(use["error"].to_numpy(float), families=("normal",), name="uwb_range")
    warns.extend(pooled.warnings)
    use["flag"] = False
    nlos: dict[str, dict[str, Any]] = {}
    per_anchor: dict[str, ErrorStatistics] = {}
    range_fits: dict[str, RangeErrorFit] = {}
    pred_map: dict[str, tuple[float, float]] = {}
    for i, (a, g) in enumerate(use.groupby("anchor_id", sort=True)):
        key = f"uwb_range.{a}"
        d = g["reference"].to_numpy(float)
        e = g["error"].to_numpy(float)
        mask = np.zeros(e.size, dtype=bool)
        info: dict[str, Any]
        if nlos_method == "none" or e.size < _MIN_SCREEN:
            rule = "no NLOS screening"
            if nlos_method != "none":
                rule = f"not screened: {e.size} samples < {_MIN_SCREEN} needed for NLOS screening"
                warns.append(f"{key}: {rule}; NLOS links (if any) stay in the bias")
            info = {"rule": rule}
        else:
            scr, _line, info = screen_anchor_nlos(
                d, e, nlos_method,  # type: ignore[arg-type]
                min_separation=min_separation, name=key,
            )  # fmt: skip
            mask = scr.mask
            info = {"rule": scr.rule, **info}
            if scr.fit is not None and mask.any():
                info["los_component_mean"] = float(scr.fit.params["loc1"])
                info["separation"] = float(scr.separation)
        nlos[str(a)] = {"n_flagged": int(mask.sum()), "n": int(e.size), **info}
        if mask.mean() > 0.2:
            warns.append(
                f"{key}: {100 * mask.mean():.0f} % of the samples flagged NLOS; check that "
                "anchor's blocked links (re-survey them) before trusting its bias"
            )
        use.loc[g.index, "flag"] = mask
        keep = ~mask
        if keep.sum() < need:
            raise DataError(
                f"UWB table: anchor {a!r} keeps {int(keep.sum())} samples after NLOS "
                f"screening ({int(mask.sum())} flagged); at least {need} are needed"
            )
        s = describe_errors(
            e[keep], rng=seeds[1 + i], n_boot=n_boot, confidence=confidence,
            name=key, unit="m",
        )  # fmt: skip
        per_anchor[str(a)] = s
        warns.extend(s.warnings)
        if not s.biased:
            warns.append(f"{key}: bias CI includes 0 (no significant per-anchor bias)")
        rf = fit_range_error(
            d[keep], e[keep], criterion=criterion, confidence=confidence,  # type: ignore[arg-type]
            name=key,
        )  # fmt: skip
        range_fits[str(a)] = rf
        warns.extend(rf.notes)
        pred_map[str(a)] = (rf.best.offset, rf.best.scale)
    bias_map = {a: s.mean for a, s in per_anchor.items()}
    use["corrected"] = use["error"] - use["anchor_id"].map(bias_map)
    off_v = use["anchor_id"].map({a: v[0] for a, v in pred_map.items()}).to_numpy(float)
    sc_v = use["anchor_id"].map({a: v[1] for a, v in pred_map.items()}).to_numpy(float)
    use["corrected_range"] = use["error"].to_numpy(float) - off_v - sc_v * use["reference"]
    los = use[~use["flag"].astype(bool)]
    residual = describe_errors(
        los["corrected"].to_numpy(float), rng=seeds[-1], n_boot=n_boot, confidence=confidence,
        name="uwb_range.residual", unit="m",
    )  # fmt: skip
    residual_range = describe_errors(
        los["corrected_range"].to_numpy(float), rng=seeds[-2], n_boot=n_boot,
        confidence=confidence, name="uwb_range.residual_range_model", unit="m",
    )  # fmt: skip
    rfit = fit_families(
        los["corrected"].to_numpy(float),
        name="uwb_range.residual",
        families=FAMILIES if families else ("normal",),
    )
    warns.extend(residual.warnings)
    # distance bins per anchor
    bins = []
    for a, g in use.groupby("anchor_id", sort=True):
        b = _bins(g["reference"].to_numpy(float), n_bins)
        gg = g.assign(bin=b)
        off, sc = pred_map[str(a)]
        for j, h in gg.groupby("bin", sort=True):
            hl = h[~h["flag"].astype(bool)]
            dm = float(h["reference"].mean())
            bins.append(
                {
                    "anchor_id": str(a),
                    "bin": int(j),
                    "d_low": float(h["reference"].min()),
                    "d_high": float(h["reference"].max()),
                    "d_mean": dm,
                    "n": len(h),
                    "n_nlos": int(h["flag"].sum()),
                    "mean": float(hl["error"].mean()) if len(hl) else math.nan,
                    "std": float(hl["error"].std(ddof=1)) if len(hl) > 1 else math.nan,
                    "predicted": off + sc * dm,
                }
            )
    per_bin = pd.DataFrame(bins)
    if "point_id" in use.columns:
        pos_cols = [c for c in ("x", "y") if c in use.columns]
        agg = use.groupby("point_id", sort=True)
        spatial = pd.DataFrame(
            {
                "n": agg["error"].size(),
                "bias": agg["error"].mean(),
                "spread": agg["error"].std(ddof=1),
                "bias_corrected": agg["corrected"].mean(),
                "nlos_frac": agg["flag"].mean(),
            }
        )
        for c in pos_cols:
            spatial[c] = agg[c].mean()
        spatial = spatial.reset_index()
        ppa = (
            use.groupby(["point_id", "anchor_id"], sort=True)
            .agg(
                n=("error", "size"),
                mean=("error", "mean"),
                std=("error", "std"),
                flagged=("flag", "sum"),
            )
            .reset_index()
        )
        npts = use["point_id"].nunique()
        side = round(math.sqrt(npts))
        shape = (side, side) if side * side == npts else (npts, 1)
        n_pp = int(use.groupby(["point_id", "anchor_id"]).size().median())
    else:
        spatial = pd.DataFrame(
            columns=["point_id", "n", "bias", "spread", "bias_corrected", "nlos_frac"]
        )
        ppa = pd.DataFrame(columns=["point_id", "anchor_id", "n", "mean", "std", "flagged"])
        shape = (0, 0)
        n_pp = 0
    return UwbCalibration(
        pooled=pooled,
        pooled_fit=pfit,
        per_anchor=per_anchor,
        nlos=nlos,
        spatial=spatial,
        per_point_anchor=ppa,
        residual=residual,
        residual_fit=rfit,
        warnings=tuple(dict.fromkeys(warns)),
        grid_shape=shape,
        n_per_point=n_pp,
        range_fits=range_fits,
        residual_range=residual_range,
        per_bin=per_bin,
        outliers=outliers,
        source=source,
        criterion=criterion,
        nlos_method=nlos_method,
        excluded=tuple(df.index[df["outlier"] != ""].tolist()),
        nlos_flagged=tuple(use.index[use["flag"].astype(bool)].tolist()),
    )


def simulate_scenario_uwb_campaign(
    scenario: Any,
    nx: int = 5,
    ny: int = 5,
    n_per_point: int = 100,
    *,
    seed: SeedLike,
    margin: float = 0.5,
) -> pd.DataFrame:
    """The Section V-D grid protocol for a scenario's own set-up (calibrate -> run loop).

    An ``nx x ny`` grid over the floor-plan bounding box of ``scenario.world`` (``margin`` m
    inside it; points outside every room are dropped), the tag at ``scenario.tag_height``,
    ``n_per_point`` ranges per point to every anchor of the scenario's ``uwb_range`` sensor,
    drawn exactly as :func:`roboloc.sim.simulate.simulate` draws them: the geometric 3-D range
    plus the sensor's noise family, plus on blocked links the obstacles' ``nlos_bias`` and the
    sensor's ``nlos`` extra path. The reference is the point surveyed with
    ``scenario.reference.sigma`` per axis.

    Parameters
    ----------
    scenario : roboloc.sim.scenario.Scenario or str or Path
        A parsed scenario or a scenario TOML file.
    nx, ny, n_per_point : int
    seed : int or numpy.random.Generator
    margin : float
        Distance (m) of the outer grid lines to the bounding box.

    Returns
    -------
    pandas.DataFrame
        The calibration CSV format of :func:`simulate_uwb_campaign` (with ``los``), and
        ``attrs["roboloc_campaign"]`` naming the scenario.

    Raises
    ------
    ConfigError
        The scenario has no ``uwb_range`` sensor, a grid smaller than 1 x 1.
    """
    from pathlib import Path

    from roboloc.sim.scenario import Scenario, load_scenario
    from roboloc.sim.truthmodel import range_scale_of

    sc: Scenario = scenario if isinstance(scenario, Scenario) else load_scenario(Path(scenario))
    if "uwb_range" not in sc.sensors:
        raise ConfigError(
            f"scenario {sc.name!r}: no [sensors.uwb_range] to calibrate (it has "
            f"{sorted(sc.sensors)})"
        )
    if nx < 1 or ny < 1 or n_per_point < 1:
        raise ConfigError(f"grid: expected nx, ny, n_per_point >= 1, got {nx}, {ny}, {n_per_point}")
    spec = sc.sensors["uwb_range"]
    noise = spec.noise["noise"]
    world = sc.world
    (x0, y0), (x1, y1) = np.asarray(world.bounds, dtype=np.float64)
    xs = np.linspace(x0 + margin, x1 - margin, nx) if nx > 1 else np.array([(x0 + x1) / 2])
    ys = np.linspace(y0 + margin, y1 - margin, ny) if ny > 1 else np.array([(y0 + y1) / 2])
    X, Y = np.meshgrid(xs, ys)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    inside = np.any([r.contains(pts) for r in world.rooms], axis=0)
    pts = pts[inside]
    g = as_generator(seed)
    g_survey, g_noise, g_nlos = spawn(g, 3)
    ids = list(spec.options["anchors"])
    frames = []
    for pid, (px, py) in enumerate(pts):
        p3 = np.array([px, py, sc.tag_height])
        survey = p3 + np.array([*(sc.reference.sigma * g_survey.standard_normal(2)), 0.0])
        for aid in ids:
            a = world.anchor(aid)
            d_true = float(np.linalg.norm(p3 - a.position))
            d_ref = float(np.linalg.norm(survey - a.position))
            los = bool(world.line_of_sight(p3, a))
            e = np.asarray(noise.sample(n_per_point, g_noise), dtype=np.float64)
            e = e + range_scale_of(spec, aid) * d_true  # a stated range-proportional error
            if not los:
                e = e + float(world.nlos_bias(p3, a))
                if spec.nlos is not None:
                    e = e + spec.nlos.sample(n_per_point, g_nlos)
            frames.append(
                pd.DataFrame(
                    {
                        "point_id": pid,
                        "x": float(survey[0]),
                        "y": float(survey[1]),
                        "anchor_id": aid,
                        "anchor_x": float(a.position[0]),
                        "anchor_y": float(a.position[1]),
                        "anchor_z": float(a.position[2]),
                        "sample": np.arange(n_per_point),
                        "los": los,
                        "reference": d_ref,
                        "measured": d_true + e,
                    }
                )
            )
    out = pd.concat(frames, ignore_index=True)
    out.attrs["roboloc_campaign"] = {
        "simulated": True,
        "protocol": "uwb_grid",
        "scenario": sc.name,
        "scenario_file": str(sc.path) if sc.path is not None else "",
        "nx": int(nx),
        "ny": int(ny),
        "n_points": len(pts),
        "n_per_point": int(n_per_point),
        "room": [float(x1 - x0), float(y1 - y0)],
        "world": world.name,
        "reference_sigma": float(sc.reference.sigma),
    }
    return out


def simulate_uwb_log(
    truth: UwbTruth | None = None,
    *,
    seed: int,
    duration: float = 60.0,
    speed: float = 0.5,
    rate_hz: float = 10.0,
) -> Any:
    """A fresh simulated UWB log with the campaign's sensor set-up (for checking a calibration).

    The robot drives a smooth random closed curve through the lab
    (:func:`roboloc.sim.simulate.simulate`, trajectory ``smooth_random``); ranges to every anchor
    of ``truth.world`` at ``rate_hz`` with N(0, sigma^2) noise, then each anchor's true bias
    ``truth.anchor_bias`` is added to its ranges, and ``truth.anchor_scale`` times the true
    3-D tag-anchor distance (the simulator has one family for all anchors, so
    ``anchor_sigma`` is refused).
    Obstacles of the world act as in the campaign (``nlos_bias`` plus an exponential extra path
    of mean ``nlos_extra_mean``).

    Returns
    -------
    roboloc.io.log.Log
        ``meta["anchor_bias"]`` (and ``meta["anchor_scale"]``) record the errors added.
    """
    from roboloc.sim.scenario import parse_scenario
    from roboloc.sim.simulate import simulate

    tr = truth or UwbTruth()
    obstacles = []
    for o in tr.world.obstacles:
        if o.kind == "box":
            obstacles.append(
                {"kind": "box", "min": o.a.tolist(), "max": o.b.tolist(),
                 "nlos_bias": o.nlos_bias, "material": o.material}
            )  # fmt: skip
        else:
            obstacles.append(
                {"kind": "wall", "start": o.a.tolist(), "end": o.b.tolist(), "z_min": o.z_min,
                 "z_max": o.z_max, "nlos_bias": o.nlos_bias, "material": o.material}
            )  # fmt: skip
    uwb: dict[str, Any] = {
        "rate_hz": float(rate_hz),
        "noise": {"family": "gaussian", "sigma": float(tr.sigma), "bias": 0.0},
        "anchors": [a.id for a in tr.world.anchors],
    }
    if obstacles and tr.nlos_extra_mean > 0:
        uwb["nlos"] = {"family": "nlos", "bias_mean": float(tr.nlos_extra_mean)}
    heights = {float(a.position[2]) for a in tr.world.anchors}
    world: dict[str, Any] = {"preset": "paper_lab", "anchor_height": heights.pop()}
    if obstacles:
        world["obstacles"] = obstacles
    doc = {
        "name": "uwb_calibration_check",
        "dims": 2,
        "tag_height": float(tr.tag_height),
        "duration": float(duration),
        "world": world,
        "trajectory": {"kind": "smooth_random", "speed": float(speed), "rate_hz": 10.0 * rate_hz},
        "reference": {"sigma": float(tr.reference_sigma)},
        "sensors": {"uwb_range": uwb},
    }
    if tr.world.name != "paper_lab" or heights:
        raise ConfigError("simulate_uwb_log: supports the paper lab with one anchor height only")
    if tr.anchor_sigma:
        raise ConfigError(
            "simulate_uwb_log: per-anchor sigma (anchor_sigma) is not supported; the log "
            "simulator has one noise family for all anchors"
        )
    log = simulate(parse_scenario(doc), int(seed))
    rng = log.tables["uwb_range"].copy()
    rng["range_m"] = rng["range_m"] + rng["anchor_id"].map(
        {k: float(v) for k, v in tr.anchor_bias.items()}
    ).astype(float)
    if any(float(v) != 0.0 for v in tr.anchor_scale.values()):
        tc = log.tables["truth_clean"]
        tt = tc["t"].to_numpy(float)
        tu = rng["t"].to_numpy(float)
        p = np.column_stack(
            [np.interp(tu, tt, tc[c].to_numpy(float)) for c in ("x", "y")]
            + [np.full(tu.size, float(tr.tag_height))]
        )
        anc = np.array([tr.world.anchor(str(a)).position for a in rng["anchor_id"]])
        d_true = np.linalg.norm(p - anc, axis=1)
        sc = rng["anchor_id"].map({k: float(v) for k, v in tr.anchor_scale.items()})
        rng["range_m"] = rng["range_m"] + sc.fillna(0.0).to_numpy(float) * d_true
    tables = dict(log.tables)
    tables["uwb_range"] = rng
    meta = {**log.meta, "anchor_bias": {k: float(v) for k, v in tr.anchor_bias.items()}}
    if tr.anchor_scale:
        meta["anchor_scale"] = {k: float(v) for k, v in tr.anchor_scale.items()}
    return replace(log, tables=tables, meta=meta)
