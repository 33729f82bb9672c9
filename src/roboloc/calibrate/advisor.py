"""The technique advisor: from calibrated error statistics to a recommended filter.

The paper's Section II lists the assumptions behind recursive estimation (a reference system,
correlated motion, measurements that reflect the position, independent prediction and
measurement errors) and shows that independence plus normality lead to a linear estimator
(eq. 1-6), the root of the Kalman filter (eq. 18-19, Section IV-A). Section IV contrasts the
Kalman filter, which mixes predictions and measurements through the gain K(t), with Bayesian
grid estimation and particle filters, which mix evidence in the probability domain and so do not
need normal errors. Section V insists that the statistics behind the model parameters decide
which of these is justified. :func:`advise` applies those rules to the calibration results:

* normal errors and a linear measurement model -> Kalman filter;
* normal errors and a non-linear measurement model -> EKF or UKF (UKF when strongly non-linear);
* heavy tails -> particle filter (the Student-t likelihood keeps outliers from dragging the
  estimate) or a Gaussian filter with robust innovation gating;
* skewed or multimodal errors (NLOS mixtures) or a multimodal prior -> particle filter, or a
  grid filter when the state is low-dimensional (<= 3);
* a significant bias -> remove it (fold the calibrated bias into ``h``) or estimate it as an
  extra state; it changes no technique but violates the zero-mean assumption of Section IV.

The result is a structured :class:`Advice` with ranked alternatives and plain-sentence reasons.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from roboloc.calibrate.fit import FitReport
from roboloc.calibrate.noisefile import NoiseModel, SensorNoise
from roboloc.calibrate.stats import ErrorStatistics
from roboloc.errors import ConfigError

__all__ = ["TECHNIQUES", "Advice", "ModelDescription", "SensorFinding", "advise", "assess"]

TECHNIQUES = ("kf", "ekf", "ukf", "grid", "particle")
_NAMES = {
    "kf": "Kalman filter",
    "ekf": "extended Kalman filter",
    "ukf": "unscented Kalman filter",
    "grid": "grid (discrete Bayes) filter",
    "particle": "particle filter",
}
_GAUSSIAN = ("kf", "ekf", "ukf")
_GRID_MAX_DIM = 3


@dataclass(frozen=True)
class ModelDescription:
    """What the advisor needs to know about the state-space model.

    Attributes
    ----------
    linear : bool
        All measurement (and motion) models are linear in the state.
    state_dim : int
        State dimension n (a grid filter needs cells^n; feasible for n <= 3).
    strongly_nonlinear : bool
        Curvature matters within one standard deviation (ranges close to an anchor, bearings),
        where the EKF's first-order linearisation is poor.
    multimodal_prior : bool
        The initial belief is not a single blob (global localization, kidnapped robot).
    """

    linear: bool
    state_dim: int
    strongly_nonlinear: bool = False
    multimodal_prior: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.state_dim, bool) or int(self.state_dim) < 1:
            raise ConfigError(f"state_dim: expected an integer >= 1, got {self.state_dim!r}")


@dataclass(frozen=True)
class SensorFinding:
    """What the calibration says about one sensor's errors.

    Attributes
    ----------
    name : str
        Sensor key.
    gaussian, biased, heavy_tails, skewed, multimodal : bool
        The properties that drive the choice.
    bias : float
        Estimated bias (NaN if unknown); ``unit`` its unit.
    family : str
        Selected noise family (``""`` if none).
    evidence : str
        Where the finding comes from (verdict or selected family).
    """

    name: str
    gaussian: bool
    biased: bool
    heavy_tails: bool
    skewed: bool
    multimodal: bool
    bias: float
    unit: str
    family: str
    evidence: str


@dataclass(frozen=True)
class Advice:
    """The advisor's recommendation.

    Attributes
    ----------
    technique : str
        One of :data:`TECHNIQUES`.
    alternatives : tuple of (str, float)
        The other applicable techniques, best first, with their scores.
    scores : dict of str to float
        Score per technique (``-inf``: not applicable).
    reasons : tuple of str
        Plain sentences, referencing the paper's assumptions (Sections II, IV, V).
    actions : tuple of str
        What to do to the model before filtering (remove a bias, gate outliers, ...).
    findings : tuple of SensorFinding
        Per sensor.
    """

    technique: str
    alternatives: tuple[tuple[str, float], ...]
    scores: dict[str, float]
    reasons: tuple[str, ...]
    actions: tuple[str, ...]
    findings: tuple[SensorFinding, ...]

    @property
    def name(self) -> str:
        """Full name of the recommended technique."""
        return _NAMES[self.technique]


# --------------------------------------------------------------------------------------------
# findings
# --------------------------------------------------------------------------------------------


def _from_fit(fit: FitReport) -> tuple[bool, bool, bool, str]:
    """(heavy, skewed, multimodal, family) from the BIC-selected family."""
    sel = fit.selected
    p = sel.params
    if sel.family == "student_t":
        return p["nu"] < 30.0, False, False, "student_t"
    if sel.family == "skew_normal":
        return False, abs(p["shape"]) > 0.5, False, "skew_normal"
    if sel.family == "mixture2":
        sep = abs(p["loc2"] - p["loc1"]) / max(p["scale1"], p["scale2"])
        if sep >= 2.0 and min(p["weight2"], 1.0 - p["weight2"]) >= 0.02:
            return False, False, True, "mixture2"
        return True, False, False, "mixture2"  # a scale mixture: heavy tails
    return False, False, False, sel.family


def assess(name: str, item: Any) -> SensorFinding:
    """A :class:`SensorFinding` from an :class:`ErrorStatistics`, a ``(stats, FitReport)``
    pair, a :class:`FitReport` or a :class:`SensorNoise` entry."""
    stats: ErrorStatistics | None = None
    fit: FitReport | None = None
    if isinstance(item, tuple) and len(item) == 2:
        stats, fit = item
    elif isinstance(item, ErrorStatistics):
        stats = item
    elif isinstance(item, FitReport):
        fit = item
    elif isinstance(item, SensorNoise):
        return _from_entry(name, item)
    else:
        raise ConfigError(
            f"calibration[{name!r}]: expected ErrorStatistics, (ErrorStatistics, FitReport), "
            f"FitReport or SensorNoise, got {type(item).__name__}"
        )
    heavy = skewed = multi = False
    family, evidence = "", ""
    gaussian, biased, bias, unit = True, False, math.nan, ""
    if stats is not None:
        gaussian, biased, bias, unit = stats.normal, stats.biased, stats.mean, stats.unit
        if not stats.normal:
            heavy = stats.excess_kurtosis > 1.0 and "heavy tails" in stats.verdict
            skewed = "skewed" in stats.verdict
            multi = "multimodal" in stats.verdict and stats.excess_kurtosis < -0.5
        evidence = stats.verdict
    if fit is not None:
        h, s, m, family = _from_fit(fit)
        if fit.selected_bic != "normal":
            gaussian = False
            heavy, skewed, multi = h, s, m
        elif stats is None:
            gaussian = True
        evidence = (evidence + "; " if evidence else "") + f"BIC selects {fit.selected_bic}"
    return SensorFinding(name, gaussian, biased, heavy, skewed, multi, bias, unit, family, evidence)


def _from_entry(name: str, e: SensorNoise) -> SensorFinding:
    fam = str(e.noise["family"]) if e.noise else ""
    sw = e.tests.get("shapiro_wilk") or e.tests.get("mardia_skewness")
    rejected = any(bool(t.get("reject", False)) for t in e.tests.values())
    gaussian = (fam in ("", "gaussian")) and not rejected
    heavy = fam == "student_t" or (rejected and "heavy tails" in e.verdict)
    skewed = rejected and "skewed" in e.verdict
    multi = fam == "gaussian_mixture"
    if e.bias_ci is not None:
        biased = not (e.bias_ci[0] <= 0.0 <= e.bias_ci[1])
    else:
        biased = "biased" in e.verdict
    bias = float(e.bias) if isinstance(e.bias, float) else math.nan
    ev = e.verdict or (f"family {fam}" if fam else ("tests recorded" if sw else "no tests"))
    return SensorFinding(name, gaussian, biased, heavy, skewed, multi, bias, e.unit, fam, ev)


# --------------------------------------------------------------------------------------------
# advice
# --------------------------------------------------------------------------------------------


def advise(calibration: Mapping[str, Any] | NoiseModel, model: ModelDescription) -> Advice:
    """Recommend an estimation technique from calibrated statistics.

    Parameters
    ----------
    calibration : mapping or NoiseModel
        Sensor key -> :class:`ErrorStatistics`, ``(ErrorStatistics, FitReport)``,
        :class:`FitReport` or :class:`SensorNoise`; or a whole :class:`NoiseModel`.
    model : ModelDescription
        Linearity and state dimension of the state-space model.

    Returns
    -------
    Advice
        The best-scoring technique, ranked alternatives, reasons and actions.
    """
    items = calibration.sensors if isinstance(calibration, NoiseModel) else calibration
    if not items:
        raise ConfigError("calibration: expected at least one calibrated sensor, got none")
    findings = tuple(assess(str(k), v) for k, v in items.items())
    score = {"kf": 3.0, "ekf": 1.0, "ukf": 1.0, "grid": 0.0, "particle": 0.0}
    reasons: list[str] = []
    actions: list[str] = []

    def names(pred: Any) -> str:
        return ", ".join(f.name for f in findings if pred(f))

    if model.linear:
        reasons.append(
            "The models are linear, so the Kalman filter's update (eq. 18-19) needs no "
            "linearisation (Section IV-A); the EKF and UKF reduce to it at a higher cost."
        )
    else:
        score["kf"] = -math.inf
        score["ekf"] += 2.0 if not model.strongly_nonlinear else 0.5
        score["ukf"] += 2.0 if not model.strongly_nonlinear else 2.5
        which = "the UKF" if model.strongly_nonlinear else "the EKF (or UKF)"
        reasons.append(
            "The measurement model is non-linear, so the linear Kalman filter of Section IV-A "
            f"does not apply; {which} propagates the Gaussian approximation through it"
            + (
                " and captures the curvature the EKF's first-order Jacobian misses."
                if model.strongly_nonlinear
                else "."
            )
        )

    all_gauss = all(f.gaussian for f in findings)
    if all_gauss:
        for t in _GAUSSIAN:
            score[t] += 2.0
        reasons.append(
            "Every calibrated error is consistent with a normal distribution, which is the "
            "assumption (Section II, eq. 2-6) under which mixing prediction and measurement "
            "linearly is optimal; a Gaussian filter is justified (Section VI)."
        )
    heavy = [f for f in findings if f.heavy_tails]
    if heavy:
        for t in _GAUSSIAN:
            score[t] -= 2.0
        score["particle"] += 3.0
        score["grid"] += 2.0
        reasons.append(
            f"The errors of {names(lambda f: f.heavy_tails)} have heavy tails (not normal), "
            "against the normality assumption of Sections II and IV; a particle filter weighs "
            "the particles by the heavy-tailed likelihood (eq. 45-46), so outliers do not drag "
            "the estimate, whereas a Kalman gain treats them as ordinary evidence."
        )
        actions.append(
            f"If a Gaussian filter is kept, gate the innovations of "
            f"{names(lambda f: f.heavy_tails)} (chi-square / NIS gate) and use the inflated "
            "variance of the fitted Student-t as R."
        )
    skewed = [f for f in findings if f.skewed]
    if skewed:
        for t in _GAUSSIAN:
            score[t] -= 1.0
        score["particle"] += 2.0
        score["grid"] += 2.0
        reasons.append(
            f"The errors of {names(lambda f: f.skewed)} are skewed; a Gaussian filter keeps "
            "only their mean and variance, while grid and particle filters use the full density "
            "(Section IV mixes evidence in the probability domain)."
        )
    multi = [f for f in findings if f.multimodal]
    if multi:
        for t in _GAUSSIAN:
            score[t] -= 3.0
        score["particle"] += 4.0
        score["grid"] += 3.0
        reasons.append(
            f"The errors of {names(lambda f: f.multimodal)} are multimodal (a two-component "
            "mixture, e.g. line-of-sight and NLOS); one Gaussian cannot represent them, so "
            "a particle or grid filter that carries the whole posterior is needed (Section IV)."
        )
        actions.append(
            f"Model {names(lambda f: f.multimodal)} with the fitted GaussianMixture2, or flag "
            "NLOS measurements with flag_outliers(method='mixture') and drop them."
        )
    if model.multimodal_prior:
        for t in _GAUSSIAN:
            score[t] -= 3.0
        score["particle"] += 3.0
        score["grid"] += 3.0
        reasons.append(
            "The initial belief is multimodal (global localization); Kalman filters represent "
            "a single Gaussian and cannot hold several hypotheses."
        )
    if model.state_dim <= _GRID_MAX_DIM:
        score["grid"] += 1.0
        if not all_gauss or model.multimodal_prior:
            reasons.append(
                f"The state has {model.state_dim} dimension(s), so a grid over it is feasible "
                "and gives the exact Bayes recursion (Section IV) without sampling noise."
            )
    else:
        score["grid"] = -math.inf
        if not all_gauss or model.multimodal_prior:
            reasons.append(
                f"A grid filter is infeasible for a {model.state_dim}-dimensional state (cells "
                "grow as cells^n)."
            )
    if model.state_dim > 6:
        score["particle"] -= 1.0
    biased = [f for f in findings if f.biased]
    if biased:
        for f in biased:
            u = f" {f.unit}" if f.unit else ""
            b = f" ({f.bias:.3g}{u})" if math.isfinite(f.bias) else ""
            actions.append(
                f"Remove the bias of {f.name}{b}: fold the calibrated bias into the sensor's h "
                "(E[z | x] includes a known bias), or estimate it as an extra state if it drifts."
            )
        reasons.append(
            f"{names(lambda f: f.biased)}: the mean error is significantly non-zero (like the "
            "paper's UWB error, Section V-D, Fig. 6), violating the zero-mean assumption of "
            "Section IV; the filter is unbiased only after the bias is removed or estimated."
        )
    ranked = sorted(
        (t for t in TECHNIQUES if math.isfinite(score[t])),
        key=lambda t: (-score[t], TECHNIQUES.index(t)),
    )
    best = ranked[0]
    return Advice(
        technique=best,
        alternatives=tuple((t, score[t]) for t in ranked[1:]),
        scores=dict(score),
        reasons=(f"Recommended: {_NAMES[best]}.", *reasons),
        actions=tuple(actions),
        findings=findings,
    )
