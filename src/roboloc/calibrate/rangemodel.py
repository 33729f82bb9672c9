"""Range-dependent UWB error models, gross-outlier and NLOS screening for uncleaned data.

A UWB ranging error is often not a constant bias: antenna delay gives an offset, and a clock
or propagation-speed mismatch gives an error proportional to the distance (the LIAS data set's
authors model ``r = d + bias + slope d``). Per anchor this module fits three nested Gaussian
models of the error ``e = measured - reference`` against the reference distance ``d``:

* ``none``: ``e ~ N(0, sigma^2)`` (k = 1),
* ``constant``: ``e = offset + N(0, sigma^2)`` (k = 2),
* ``linear``: ``e = offset + scale d + N(0, sigma^2)`` (k = 3, ``scale`` dimensionless),

by ordinary least squares (the maximum-likelihood estimate), with t intervals for ``offset``
and ``scale`` and a chi-square interval for ``sigma``, and selects one by AIC or BIC
(:func:`fit_range_error`). Serially correlated residuals (a moving platform recorded at
100 Hz) are accounted for by an effective sample size ``n_eff = n (1 - rho1) / (1 + rho1)``
(lag-1 autocorrelation ``rho1`` of the residuals in row order, used when it exceeds the
Bartlett bound 1.96 / sqrt(n)); the intervals use ``n_eff - p`` degrees of freedom and
standard errors inflated by ``sqrt(n / n_eff)``, the criteria the log-likelihood scaled by
``n_eff / n`` and the penalty ``k log(n_eff)``.

Screening, in this order (:func:`screen_range_rows`, :func:`screen_gross`,
:func:`screen_nlos`):

1. rows that cannot be a range: a NaN / empty ``reference`` or ``measured``, a value <= 0, a
   value above 100 m (an indoor set-up; a glitch such as a 216 m range among 3 m ones);
2. gross errors per anchor: ``|e - median| > max(z * 1.4826 MAD, floor)`` (default z = 10,
   floor 2 m);
3. NLOS per anchor on the residuals of a robust (Huber) line fit, so that a range-dependent
   trend is not taken for NLOS: a two-component mixture preferred by BIC whose second component
   lies at least ``min_separation`` LOS sigmas *above* the first (a positive delay excess: an
   NLOS path is longer), flagging the samples above the LOS mean whose posterior of the excess
   component exceeds 0.5; heavy tails or skew (a mixture component on both sides of the
   mean) flag nothing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray
from scipy import special

from roboloc.calibrate.fit import FamilyFit, fit_families
from roboloc.core.lazy import lazy_module
from roboloc.errors import ConfigError, DataError

sps = lazy_module("scipy.stats")  # 0.55 s to import: on first use

__all__ = [
    "MAX_RANGE_M",
    "RANGE_MODELS",
    "REASONS",
    "NlosScreen",
    "RangeErrorFit",
    "RangeModelFit",
    "describe_reasons",
    "fit_range_error",
    "huber_line",
    "reason_counts",
    "screen_anchor_nlos",
    "screen_gross",
    "screen_nlos",
    "screen_range_rows",
]

Array = NDArray[np.float64]

RANGE_MODELS = ("none", "constant", "linear")
"""The nested error models: ``e = 0``, ``e = offset``, ``e = offset + scale d`` (+ noise)."""

MAX_RANGE_M = 100.0
"""A range or reference above this (m) is not an indoor UWB range (a glitch or mixed units)."""

REASONS = {
    "nan": "NaN / empty reference or measured",
    "non_positive": "range or reference <= 0 m",
    "above_max": f"range or reference above {MAX_RANGE_M:g} m",
    "gross": "gross error (far outside the anchor's bulk)",
}
"""Reason codes of the row screening and their meaning."""


# --------------------------------------------------------------------------------------------
# the range-error models
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RangeModelFit:
    """One least-squares fit of a range-error model.

    Attributes
    ----------
    model : {"none", "constant", "linear"}
    offset, scale : float
        ``e = offset + scale d`` (m, dimensionless); 0 where the model has no such term.
    offset_ci, scale_ci : (low, high) or None
        t intervals (None where the model has no such term).
    offset_se, scale_se : float
        Standard errors (NaN where the model has no such term).
    sigma : float
        Residual standard deviation ``sqrt(RSS / (n - p))`` (m).
    sigma_ci : (low, high)
        Chi-square interval of sigma with ``n_eff - p`` degrees of freedom.
    sigma_ml : float
        Maximum-likelihood sigma ``sqrt(RSS / n)`` (m).
    loglik : float
        Gaussian log-likelihood at the MLE (all n samples).
    k : int
        Free parameters (the terms plus sigma).
    aic, bic : float
        With the effective sample size (see the module docstring).
    cov : tuple of tuples
        Covariance of (offset, scale) of the terms present (p x p).
    """

    model: str
    offset: float
    scale: float
    offset_ci: tuple[float, float] | None
    scale_ci: tuple[float, float] | None
    offset_se: float
    scale_se: float
    sigma: float
    sigma_ci: tuple[float, float]
    sigma_ml: float
    loglik: float
    k: int
    aic: float
    bic: float
    cov: tuple[tuple[float, ...], ...] = ()

    def mean(self, d: ArrayLike) -> Array:
        """Predicted error ``offset + scale d`` (m) at distances ``d`` (m)."""
        return self.offset + self.scale * np.asarray(d, dtype=np.float64)


@dataclass(frozen=True)
class RangeErrorFit:
    """All range-error models of one anchor and the selection (:func:`fit_range_error`).

    Attributes
    ----------
    fits : dict of str to RangeModelFit
        ``none``, ``constant`` and (when the distances vary) ``linear``.
    selected : str
        The model with the smallest criterion.
    criterion : {"bic", "aic"}
    n : int
    n_eff : float
        Effective sample size (``n`` when the residuals are not significantly correlated).
    rho1 : float
        Lag-1 autocorrelation of the residuals of the largest model (row order).
    d_min, d_max : float
        Range of the reference distances (m): the model is valid there.
    confidence : float
    notes : tuple of str
    """

    fits: dict[str, RangeModelFit]
    selected: str
    criterion: str
    n: int
    n_eff: float
    rho1: float
    d_min: float
    d_max: float
    confidence: float
    notes: tuple[str, ...] = ()

    @property
    def best(self) -> RangeModelFit:
        """The selected fit."""
        return self.fits[self.selected]

    def criteria(self, which: str) -> dict[str, float]:
        """``{model: AIC}`` or ``{model: BIC}``."""
        if which not in ("aic", "bic"):
            raise ConfigError(f"which: expected 'aic' or 'bic', got {which!r}")
        return {m: float(getattr(f, which)) for m, f in self.fits.items()}


def _rho1(r: Array) -> float:
    if r.size < 3:
        return 0.0
    a, b = r[:-1] - r.mean(), r[1:] - r.mean()
    den = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
    return float(np.sum(a * b) / den) if den > 0 else 0.0


def _design(model: str, d: Array) -> Array:
    if model == "none":
        return np.zeros((d.size, 0))
    if model == "constant":
        return np.ones((d.size, 1))
    return np.column_stack([np.ones_like(d), d])


def _linear_identifiable(d: Array) -> bool:
    return d.size >= 5 and float(np.ptp(d)) > 1e-6 * max(1.0, float(np.max(np.abs(d))))


def fit_range_error(
    d: ArrayLike,
    e: ArrayLike,
    *,
    criterion: Literal["bic", "aic"] = "bic",
    confidence: float = 0.95,
    models: Sequence[str] = RANGE_MODELS,
    correlated: bool = True,
    name: str = "range error",
) -> RangeErrorFit:
    """Fit ``e = offset + scale d + N(0, sigma^2)`` and its nested models; select by AIC / BIC.

    Parameters
    ----------
    d : array_like (n,)
        Reference distances (m).
    e : array_like (n,)
        Errors ``measured - reference`` (m), in recording order (for the serial correlation).
    criterion : {"bic", "aic"}
        Selection criterion (smallest wins).
    confidence : float
        Interval level.
    models : sequence of str
        Subset of ``RANGE_MODELS`` to fit; ``linear`` is skipped (with a note) when the
        distances do not vary.
    correlated : bool
        Use the effective sample size for serially correlated residuals (module docstring).
    name : str
        For messages.

    Raises
    ------
    DataError
        Shapes differ, non-finite values, fewer than 3 samples.
    ConfigError
        Unknown model or criterion, a confidence outside (0, 1).
    """
    dd = np.asarray(d, dtype=np.float64).ravel()
    ee = np.asarray(e, dtype=np.float64).ravel()
    if dd.shape != ee.shape:
        raise DataError(f"{name}: d has {dd.size} values, e has {ee.size}")
    if not (np.all(np.isfinite(dd)) and np.all(np.isfinite(ee))):
        raise DataError(f"{name}: d and e must be finite")
    if dd.size < 3:
        raise DataError(f"{name}: {dd.size} samples; a range-error fit needs at least 3")
    if criterion not in ("bic", "aic"):
        raise ConfigError(f"criterion: expected 'bic' or 'aic', got {criterion!r}")
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"confidence: expected a value in (0, 1), got {confidence!r}")
    bad = sorted(set(models) - set(RANGE_MODELS))
    if bad or not models:
        raise ConfigError(f"models: expected a non-empty subset of {list(RANGE_MODELS)}, got {bad}")
    notes: list[str] = []
    todo = [m for m in RANGE_MODELS if m in models]
    if "linear" in todo and not _linear_identifiable(dd):
        todo.remove("linear")
        notes.append(
            f"{name}: the reference distance does not vary ({dd.size} samples, spread "
            f"{float(np.ptp(dd)):.3g} m): no range-proportional term can be fitted"
        )
    if not todo:
        raise ConfigError(f"models: nothing left to fit for {name} (linear needs varying d)")
    n = dd.size
    # residual correlation from the largest model
    X = _design(todo[-1], dd)
    beta = np.linalg.lstsq(X, ee, rcond=None)[0] if X.shape[1] else np.zeros(0)
    rho = _rho1(ee - X @ beta)
    n_eff = float(n)
    if correlated and rho > 1.96 / math.sqrt(n):
        n_eff = max(n * (1.0 - rho) / (1.0 + rho), 4.0)
        notes.append(
            f"{name}: residuals serially correlated (lag-1 rho = {rho:.3g}): intervals and "
            f"criteria use the effective sample size n_eff = {n_eff:.1f} of n = {n}"
        )
    infl = n / n_eff
    alpha = 1.0 - confidence
    fits: dict[str, RangeModelFit] = {}
    for m in todo:
        X = _design(m, dd)
        p = X.shape[1]
        if p:
            xtx_inv = np.linalg.inv(X.T @ X)
            beta = xtx_inv @ (X.T @ ee)
        else:
            xtx_inv = np.zeros((0, 0))
            beta = np.zeros(0)
        res = ee - X @ beta
        rss = float(res @ res)
        dof = max(n - p, 1)
        s2 = rss / dof
        s_ml2 = rss / n
        if s_ml2 <= 0.0:
            raise DataError(f"{name}: the {m} model fits exactly (zero residuals)")
        ll = -0.5 * n * (math.log(2.0 * math.pi * s_ml2) + 1.0)
        k = p + 1
        ll_eff = ll * n_eff / n
        aic = 2.0 * k - 2.0 * ll_eff
        bic = k * math.log(n_eff) - 2.0 * ll_eff
        dof_eff = max(n_eff - p, 1.0)
        cov = xtx_inv * s2 * infl
        se = np.sqrt(np.diag(cov)) if p else np.zeros(0)
        tq = float(sps.t.ppf(1.0 - alpha / 2.0, dof_eff))
        s = math.sqrt(s2)
        lo_c = float(sps.chi2.ppf(1.0 - alpha / 2.0, dof_eff))
        hi_c = float(sps.chi2.ppf(alpha / 2.0, dof_eff))
        sig_ci = (s * math.sqrt(dof_eff / lo_c), s * math.sqrt(dof_eff / hi_c))
        off = float(beta[0]) if p >= 1 else 0.0
        sc = float(beta[1]) if p >= 2 else 0.0
        fits[m] = RangeModelFit(
            model=m,
            offset=off,
            scale=sc,
            offset_ci=(off - tq * float(se[0]), off + tq * float(se[0])) if p >= 1 else None,
            scale_ci=(sc - tq * float(se[1]), sc + tq * float(se[1])) if p >= 2 else None,
            offset_se=float(se[0]) if p >= 1 else math.nan,
            scale_se=float(se[1]) if p >= 2 else math.nan,
            sigma=s,
            sigma_ci=sig_ci,
            sigma_ml=math.sqrt(s_ml2),
            loglik=ll,
            k=k,
            aic=aic,
            bic=bic,
            cov=tuple(tuple(float(v) for v in row) for row in cov),
        )
    sel = min(fits, key=lambda m: getattr(fits[m], criterion))
    return RangeErrorFit(
        fits=fits,
        selected=sel,
        criterion=criterion,
        n=n,
        n_eff=n_eff,
        rho1=rho,
        d_min=float(dd.min()),
        d_max=float(dd.max()),
        confidence=confidence,
        notes=tuple(notes),
    )


def huber_line(
    d: ArrayLike, e: ArrayLike, *, c: float = 1.345, linear: bool = True, max_iter: int = 50
) -> tuple[float, float]:
    """Robust ``e = offset + scale d`` by Huber M-estimation (IRLS, MAD scale); (offset, scale).

    ``linear=False`` fits the offset only (a Huber location). The tuning constant 1.345 gives
    95 % efficiency at the normal.
    """
    dd = np.asarray(d, dtype=np.float64).ravel()
    ee = np.asarray(e, dtype=np.float64).ravel()
    X = np.column_stack([np.ones_like(dd), dd]) if linear else np.ones((dd.size, 1))
    beta = np.linalg.lstsq(X, ee, rcond=None)[0]
    if not linear:
        beta = np.array([float(np.median(ee))])
    for _ in range(max_iter):
        r = ee - X @ beta
        s = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        if s <= 0.0:
            break
        u = np.abs(r) / (c * s)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-300))
        Xw = X * w[:, None]
        new = np.linalg.solve(X.T @ Xw, Xw.T @ ee)
        done = bool(np.max(np.abs(new - beta)) <= 1e-10 * (1.0 + float(np.max(np.abs(beta)))))
        beta = new
        if done:
            break
    return float(beta[0]), float(beta[1]) if linear else 0.0


# --------------------------------------------------------------------------------------------
# screening
# --------------------------------------------------------------------------------------------


def screen_range_rows(
    reference: ArrayLike, measured: ArrayLike, *, max_range: float = MAX_RANGE_M
) -> NDArray[np.object_]:
    """Per row, the reason it cannot be a range (``""`` for a usable row).

    Codes (:data:`REASONS`): ``"nan"`` (NaN / empty reference or measured), ``"non_positive"``
    (<= 0 m), ``"above_max"`` (> ``max_range`` m).
    """
    ref = np.asarray(reference, dtype=np.float64).ravel()
    mea = np.asarray(measured, dtype=np.float64).ravel()
    out = np.full(ref.size, "", dtype=object)
    nan = ~(np.isfinite(ref) & np.isfinite(mea))
    with np.errstate(invalid="ignore"):
        nonpos = ~nan & ((ref <= 0.0) | (mea <= 0.0))
        above = ~nan & ~nonpos & ((ref > max_range) | (mea > max_range))
    out[nan] = "nan"
    out[nonpos] = "non_positive"
    out[above] = "above_max"
    return out


def screen_gross(
    e: ArrayLike, *, z: float = 10.0, floor: float = 2.0
) -> tuple[NDArray[np.bool_], str]:
    """Gross errors: ``|e - median| > max(z * 1.4826 MAD, floor)``; (mask, rule)."""
    x = np.asarray(e, dtype=np.float64).ravel()
    med = float(np.median(x))
    mad = 1.4826 * float(np.median(np.abs(x - med)))
    thr = max(z * mad, floor)
    mask = np.abs(x - med) > thr
    rule = (
        f"|e - median| > max({z:g} x 1.4826 MAD, {floor:g} m) = {thr:.4g} m (median "
        f"{med:.4g} m): {int(mask.sum())} of {x.size}"
    )
    return mask, rule


@dataclass(frozen=True)
class NlosScreen:
    """Result of :func:`screen_nlos`.

    Attributes
    ----------
    mask : ndarray of bool (n,)
        True = flagged NLOS.
    rule : str
        What was done, with the numbers.
    method : str
    fit : FamilyFit or None
        The mixture fit (``mixture``).
    separation : float
        ``(loc2 - loc1) / scale1`` of the mixture (NaN otherwise).
    """

    mask: NDArray[np.bool_]
    rule: str
    method: str
    fit: FamilyFit | None = None
    separation: float = math.nan
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_flagged(self) -> int:
        """Number flagged."""
        return int(self.mask.sum())


def screen_nlos(
    residuals: ArrayLike,
    method: Literal["mixture", "mad", "none"] = "mixture",
    *,
    min_separation: float = 3.0,
    threshold: float = 3.5,
    name: str = "residuals",
) -> NlosScreen:
    """Flag NLOS samples: a positive delay excess in the residuals of a range-error fit.

    Parameters
    ----------
    residuals : array_like (n,)
        Errors minus the fitted range-error model (m).
    method : {"mixture", "mad", "none"}
        ``"mixture"``: normal vs two-component mixture by BIC; flagged only when the mixture
        wins *and* its second component's mean lies at least ``min_separation`` LOS sigmas
        above the first; then the samples above the LOS mean with P(component 2 | r) > 0.5.
        ``"mad"``: one-sided robust z = 0.6745 (r - median) / MAD > ``threshold``.
        ``"none"``: nothing.
    min_separation : float
        Minimum ``(loc2 - loc1) / scale1`` of an NLOS component.
    threshold : float
        Robust z threshold of ``"mad"``.
    """
    r = np.asarray(residuals, dtype=np.float64).ravel()
    none = np.zeros(r.size, dtype=bool)
    if method == "none":
        return NlosScreen(none, "no NLOS screening", "none")
    if method == "mad":
        med = float(np.median(r))
        mad = float(np.median(np.abs(r - med)))
        if mad == 0.0:
            return NlosScreen(none, "MAD is 0: nothing flagged", "mad")
        zz = 0.6745 * (r - med) / mad
        mask = zz > threshold
        return NlosScreen(
            mask,
            f"one-sided robust z = 0.6745 (r - median) / MAD > {threshold:g} (median {med:.4g}, "
            f"MAD {mad:.4g}): {int(mask.sum())} of {r.size} flagged",
            "mad",
        )
    if method != "mixture":
        raise ConfigError(f"nlos_method: expected 'mixture', 'mad' or 'none', got {method!r}")
    rep = fit_families(r, families=("normal", "mixture2"), name=name)
    mix = rep.fits["mixture2"]
    dbic = rep.fits["normal"].bic - mix.bic
    if rep.selected_bic != "mixture2":
        return NlosScreen(
            none,
            f"mixture not preferred over a normal by BIC (BIC_normal - BIC_mixture = {dbic:.3g} "
            "<= 0): nothing flagged",
            "mixture",
            mix,
        )
    p = mix.params
    sep = (p["loc2"] - p["loc1"]) / p["scale1"]
    if sep < min_separation:
        return NlosScreen(
            none,
            f"mixture preferred by BIC (by {dbic:.3g}) but its second component N({p['loc2']:.4g}, "
            f"{p['scale2']:.4g}^2) lies only {sep:.3g} LOS sigmas above the first (< "
            f"{min_separation:g}): heavy tails or skew, not a positive NLOS delay; nothing flagged",
            "mixture",
            mix,
            sep,
        )
    lp1 = (
        math.log1p(-p["weight2"]) + sps.norm.logpdf(r, p["loc1"], p["scale1"])
        if p["weight2"] < 1.0
        else np.full(r.size, -np.inf)
    )
    lp2 = math.log(p["weight2"]) + sps.norm.logpdf(r, p["loc2"], p["scale2"])
    post2 = np.exp(lp2 - special.logsumexp(np.vstack([lp1, lp2]), axis=0))
    mask = (post2 > 0.5) & (r > p["loc1"])
    return NlosScreen(
        mask,
        f"mixture preferred by BIC (by {dbic:.3g}); excess component N({p['loc2']:.4g}, "
        f"{p['scale2']:.4g}^2), weight {p['weight2']:.3g}, {sep:.3g} LOS sigmas above the LOS "
        f"component N({p['loc1']:.4g}, {p['scale1']:.4g}^2); flagged r > LOS mean with "
        f"P(excess | r) > 0.5: {int(mask.sum())} of {r.size}",
        "mixture",
        mix,
        sep,
    )


def reason_counts(reasons: ArrayLike) -> dict[str, int]:
    """``{reason: count}`` of the non-empty reasons, sorted by code."""
    vals = pd.Series(np.asarray(reasons, dtype=object))
    vals = vals[vals != ""]
    return {str(k): int(v) for k, v in sorted(vals.value_counts().items())}


def describe_reasons(counts: Mapping[str, int]) -> str:
    """``"3 NaN / empty ..., 1 range or reference above 100 m"``."""
    return ", ".join(f"{v} {REASONS.get(k, k)}" for k, v in counts.items()) or "none"


def _ols(d: Array, e: Array, linear: bool) -> tuple[float, float]:
    X = np.column_stack([np.ones_like(d), d]) if linear else np.ones((d.size, 1))
    beta = np.linalg.lstsq(X, e, rcond=None)[0]
    return float(beta[0]), float(beta[1]) if linear else 0.0


def _screen_bic(scr: NlosScreen, r: Array, n_line: int) -> float:
    """BIC of the data under the line + (mixture or normal) residual model of a screen."""
    n = r.size
    if scr.fit is not None and scr.mask.any():
        return -2.0 * scr.fit.loglik + (n_line + 5) * math.log(n)
    s2 = float(np.mean((r - r.mean()) ** 2))
    ll = -0.5 * n * (math.log(2.0 * math.pi * max(s2, 1e-300)) + 1.0)
    return -2.0 * ll + (n_line + 2) * math.log(n)


def screen_anchor_nlos(
    d: ArrayLike,
    e: ArrayLike,
    method: Literal["mixture", "mad", "none"] = "mixture",
    *,
    min_separation: float = 3.0,
    max_iter: int = 6,
    name: str = "range error",
) -> tuple[NlosScreen, tuple[float, float], dict[str, Any]]:
    """NLOS screen of one anchor's errors around its range-error line.

    Alternates :func:`screen_nlos` on the residuals of the line and a least-squares refit of
    the line on the unflagged samples until the flags settle, from two starts: a Huber line on
    all samples (right when NLOS is a minority) and a line through the samples left by a
    screen of the raw errors (right when most of a link's samples are NLOS and the blocked
    distances would tilt a robust line). The start whose line-of-sight part is tightest (the
    smallest LOS sigma: the mixture's first component, or the residual sigma when nothing is
    flagged) is kept: when a link's blocked samples all lie at the far distances, a range
    trend can absorb the NLOS shift and the likelihood alone cannot tell the two apart, while
    LOS errors are the narrow cluster. ``info`` also reports each start's BIC.

    Returns
    -------
    (NlosScreen, (offset, scale), info)
        The final screen (``mask`` over the samples), the line it is relative to, and
        ``{"iterations", "start", "bic_starts"}``.
    """
    dd = np.asarray(d, dtype=np.float64).ravel()
    ee = np.asarray(e, dtype=np.float64).ravel()
    lin = _linear_identifiable(dd)
    n_line = 2 if lin else 1

    def run(off: float, sc: float) -> tuple[NlosScreen, float, float, int]:
        mask = np.zeros(ee.size, dtype=bool)
        scr = screen_nlos(ee - (off + sc * dd), method, min_separation=min_separation, name=name)
        it = 1
        while it < max_iter:
            if it > 1 and np.array_equal(scr.mask, mask):
                break
            mask = scr.mask
            if (~mask).sum() < 5:
                break
            off, sc = _ols(dd[~mask], ee[~mask], lin)
            if not mask.any():
                break
            scr = screen_nlos(
                ee - (off + sc * dd), method, min_separation=min_separation, name=name
            )
            it += 1
        return scr, off, sc, it

    starts: dict[str, tuple[float, float]] = {"huber": huber_line(dd, ee, linear=lin)}
    if method == "mixture":
        raw = screen_nlos(ee - float(np.median(ee)), method, min_separation=0.0, name=name)
        if raw.mask.any() and (~raw.mask).sum() >= 5:
            starts["raw_screen"] = _ols(dd[~raw.mask], ee[~raw.mask], lin)
    best: tuple[float, str, NlosScreen, float, float, int] | None = None
    scores: dict[str, float] = {}
    tight: dict[str, float] = {}
    for label, (o0, s0) in starts.items():
        scr, off, sc, it = run(o0, s0)
        r = ee - (off + sc * dd)
        scores[label] = _screen_bic(scr, r, n_line)
        los_sigma = (
            float(scr.fit.params["scale1"])
            if scr.fit is not None and scr.mask.any()
            else float(np.std(r))
        )
        tight[label] = los_sigma
        if best is None or los_sigma < best[0]:
            best = (los_sigma, label, scr, off, sc, it)
    assert best is not None
    _, label, scr, off, sc, it = best
    info = {"iterations": it, "start": label, "los_sigma_starts": tight, "bic_starts": scores}
    return scr, (off, sc), info
