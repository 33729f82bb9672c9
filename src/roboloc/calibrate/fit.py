"""Maximum-likelihood fits of error families and model selection (paper Section V).

Sections II and IV of the paper assume normal errors; Section V checks this against a
reference measurement system. When the check fails, the next question is *which* family the
errors follow, because that decides the estimation technique (a Kalman filter needs only the
first two moments; a particle or grid filter can use the full density). This module fits four
candidates by maximum likelihood:

* ``normal`` -- closed form;
* ``student_t`` -- location, scale and degrees of freedom, by L-BFGS-B on the exact
  log-likelihood with an analytic gradient, from several deterministic starts;
* ``skew_normal`` -- :func:`scipy.stats.skewnorm.fit`;
* ``mixture2`` -- a two-component Gaussian mixture (line-of-sight / non-line-of-sight UWB
  errors), by EM written here, from deterministic initialisations, with a log-likelihood
  convergence check;

and ranks them by BIC (and AIC). Standard errors come from the observed information (a
central-difference Hessian of the log-likelihood at the MLE). :func:`flag_outliers` marks
outliers / NLOS measurements by the robust z-score or by the mixture's larger-mean component.
Each fit converts to a :mod:`roboloc.models.noise` family with ``to_noise()``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, special

from roboloc.calibrate.stats import Interval, as_error_sample
from roboloc.core.lazy import lazy_module
from roboloc.errors import ConfigError, DataError
from roboloc.models.noise import Gaussian1D, GaussianMixture2, NoiseFamily, StudentT

stats = lazy_module("scipy.stats")  # 0.55 s to import: on first use

__all__ = [
    "FAMILIES",
    "FamilyFit",
    "FitReport",
    "OutlierResult",
    "fit_families",
    "fit_mixture2",
    "fit_normal",
    "fit_skew_normal",
    "fit_student_t",
    "flag_outliers",
]

Array = NDArray[np.float64]
FAMILIES = ("normal", "student_t", "skew_normal", "mixture2")
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_NU_MAX = 1000.0
_EM_SCREEN = 30  # EM iterations from every start before the best one is continued
_MIN_FIT = {"normal": 3, "student_t": 10, "skew_normal": 10, "mixture2": 20}


@dataclass(frozen=True)
class FamilyFit:
    """One maximum-likelihood fit.

    Attributes
    ----------
    family : str
        ``"normal"``, ``"student_t"``, ``"skew_normal"`` or ``"mixture2"``.
    params : dict of str to float
        ``normal``: loc, scale; ``student_t``: loc, scale, nu; ``skew_normal``: shape (a),
        loc, scale (scipy's parametrisation); ``mixture2``: weight2, loc1, scale1, loc2,
        scale2, ordered so that loc1 <= loc2 (component 2 is the NLOS candidate).
        Units: loc and scale in the errors' units.
    stderr : dict of str to float
        Asymptotic standard errors from the observed information; NaN where the Hessian is
        singular (e.g. nu at its bound, a mixture weight at 0).
    loglik : float
        Maximised log-likelihood.
    k : int
        Number of free parameters.
    n : int
        Sample size.
    converged : bool
        The optimiser / EM met its tolerance.
    iterations : int
        Optimiser / EM iterations.
    note : str
        Caveats (parameter at a bound, approximate noise conversion).
    """

    family: str
    params: dict[str, float]
    stderr: dict[str, float]
    loglik: float
    k: int
    n: int
    converged: bool = True
    iterations: int = 0
    note: str = ""

    @property
    def aic(self) -> float:
        """Akaike information criterion ``2k - 2 loglik``."""
        return 2.0 * self.k - 2.0 * self.loglik

    @property
    def bic(self) -> float:
        """Bayesian information criterion ``k ln n - 2 loglik``."""
        return self.k * math.log(self.n) - 2.0 * self.loglik

    def ci(self, confidence: float = 0.95) -> dict[str, Interval]:
        """Wald intervals ``param +- z stderr`` for every parameter."""
        z = float(special.ndtri(0.5 + confidence / 2.0))
        return {
            k: Interval(v - z * self.stderr[k], v + z * self.stderr[k], confidence, "wald")
            for k, v in self.params.items()
        }

    def logpdf(self, e: ArrayLike) -> Array:
        """Log density of the fitted family at ``e`` (elementwise)."""
        return _LOGPDF[self.family](np.asarray(e, dtype=np.float64), self.params)

    @property
    def noise_exact(self) -> bool:
        """False when :meth:`to_noise` approximates (skew-normal -> moment-matched normal)."""
        return self.family != "skew_normal"

    def to_noise(self) -> NoiseFamily:
        """The matching :mod:`roboloc.models.noise` family.

        ``normal`` -> :class:`Gaussian1D`, ``student_t`` -> :class:`StudentT`, ``mixture2`` ->
        :class:`GaussianMixture2`. ``roboloc.models.noise`` has no skew-normal family yet, so
        ``skew_normal`` maps to the moment-matched :class:`Gaussian1D` (mean
        ``loc + scale delta sqrt(2/pi)``, variance ``scale^2 (1 - 2 delta^2 / pi)``,
        ``delta = a / sqrt(1 + a^2)``); :attr:`noise_exact` is False then.
        """
        p = self.params
        if self.family == "normal":
            return Gaussian1D(sigma=p["scale"], bias=p["loc"])
        if self.family == "student_t":
            return StudentT(scale=p["scale"], nu=p["nu"], bias=p["loc"])
        if self.family == "mixture2":
            return GaussianMixture2(
                sigma1=p["scale1"],
                sigma2=p["scale2"],
                weight2=p["weight2"],
                bias1=p["loc1"],
                bias2=p["loc2"],
            )
        delta = p["shape"] / math.sqrt(1.0 + p["shape"] ** 2)
        mean = p["loc"] + p["scale"] * delta * math.sqrt(2.0 / math.pi)
        var = p["scale"] ** 2 * (1.0 - 2.0 * delta**2 / math.pi)
        return Gaussian1D(sigma=math.sqrt(var), bias=mean)


@dataclass(frozen=True)
class FitReport:
    """All family fits of one error sample and the selection.

    Attributes
    ----------
    name : str
        Sample name.
    n : int
        Sample size.
    fits : dict of str to FamilyFit
        By family name, in :data:`FAMILIES` order.
    selected_bic, selected_aic : str
        Family with the smallest BIC / AIC.
    warnings : tuple of str
        Fits that did not converge, parameters at bounds.
    """

    name: str
    n: int
    fits: dict[str, FamilyFit]
    selected_bic: str
    selected_aic: str
    warnings: tuple[str, ...] = field(default=())

    @property
    def selected(self) -> FamilyFit:
        """The BIC-selected fit."""
        return self.fits[self.selected_bic]

    def delta_bic(self) -> dict[str, float]:
        """BIC of each family minus the smallest BIC (0 for the selected one)."""
        best = self.fits[self.selected_bic].bic
        return {k: f.bic - best for k, f in self.fits.items()}

    def to_noise(self) -> NoiseFamily:
        """Noise family of the BIC-selected fit."""
        return self.selected.to_noise()


# --------------------------------------------------------------------------------------------
# log densities
# --------------------------------------------------------------------------------------------


def _lp_normal(x: Array, p: dict[str, float]) -> Array:
    r = (x - p["loc"]) / p["scale"]
    return np.asarray(-0.5 * r**2 - math.log(p["scale"]) - _LOG_SQRT_2PI)


def _lp_t(x: Array, p: dict[str, float]) -> Array:
    nu, s = p["nu"], p["scale"]
    r = (x - p["loc"]) / s
    c = (
        special.gammaln(0.5 * (nu + 1.0))
        - special.gammaln(0.5 * nu)
        - 0.5 * math.log(nu * math.pi)
        - math.log(s)
    )
    return np.asarray(c - 0.5 * (nu + 1.0) * np.log1p(r**2 / nu))


def _lp_skew(x: Array, p: dict[str, float]) -> Array:
    return np.asarray(stats.skewnorm.logpdf(x, p["shape"], p["loc"], p["scale"]))


def _mix_logparts(x: Array, p: dict[str, float]) -> Array:
    w2 = p["weight2"]
    out = []
    for w, m, s in ((1.0 - w2, p["loc1"], p["scale1"]), (w2, p["loc2"], p["scale2"])):
        lw = math.log(w) if w > 0.0 else -np.inf
        out.append(lw - 0.5 * ((x - m) / s) ** 2 - math.log(s) - _LOG_SQRT_2PI)
    return np.stack(out)


def _lp_mix(x: Array, p: dict[str, float]) -> Array:
    return np.asarray(special.logsumexp(_mix_logparts(x, p), axis=0))


_LOGPDF: dict[str, Callable[[Array, dict[str, float]], Array]] = {
    "normal": _lp_normal,
    "student_t": _lp_t,
    "skew_normal": _lp_skew,
    "mixture2": _lp_mix,
}


def _stderr(x: Array, family: str, params: dict[str, float]) -> dict[str, float]:
    """Standard errors from a central-difference Hessian of the total log-likelihood."""
    keys = list(params)
    theta = np.array([params[k] for k in keys])
    lp = _LOGPDF[family]

    def ll(th: Array) -> float:
        p = dict(zip(keys, th.tolist(), strict=True))
        if any(p[k] <= 0.0 for k in keys if k.startswith("scale") or k == "nu"):
            return -np.inf
        if "weight2" in p and not 0.0 < p["weight2"] < 1.0:
            return -np.inf
        with np.errstate(all="ignore"):
            return float(np.sum(lp(x, p)))

    k = theta.size
    h = 1e-4 * np.maximum(np.abs(theta), 1e-2 * float(np.std(x)) + 1e-12)
    H = np.empty((k, k))
    f0 = ll(theta)
    for i in range(k):
        for j in range(i, k):
            ei, ej = np.eye(k)[i] * h[i], np.eye(k)[j] * h[j]
            if i == j:
                v = (ll(theta + ei) - 2.0 * f0 + ll(theta - ei)) / h[i] ** 2
            else:
                v = (
                    ll(theta + ei + ej)
                    - ll(theta + ei - ej)
                    - ll(theta - ei + ej)
                    + ll(theta - ei - ej)
                ) / (4.0 * h[i] * h[j])
            H[i, j] = H[j, i] = v
    out = dict.fromkeys(keys, math.nan)
    if not np.all(np.isfinite(H)):
        return out
    try:
        cov = np.linalg.inv(-H)
    except np.linalg.LinAlgError:
        return out
    d = np.diag(cov)
    for i, key in enumerate(keys):
        out[key] = float(math.sqrt(d[i])) if d[i] > 0.0 else math.nan
    return out


def _sample(errors: ArrayLike, family: str, name: str) -> Array:
    x, col = as_error_sample(errors, name)
    need = _MIN_FIT[family]
    if x.size < need:
        raise DataError(f"{col}: the {family} fit needs at least {need} samples, got {x.size}")
    if np.ptp(x) == 0.0:
        raise DataError(f"{col}: all {x.size} errors equal {float(x[0])}; nothing to fit")
    return x


# --------------------------------------------------------------------------------------------
# fits
# --------------------------------------------------------------------------------------------


def fit_normal(errors: ArrayLike, *, name: str = "errors") -> FamilyFit:
    """Normal MLE: loc = mean, scale = sqrt(mean((x - loc)^2)) (ddof = 0)."""
    x = _sample(errors, "normal", name)
    n = x.size
    mu, s = float(x.mean()), float(x.std())
    p = {"loc": mu, "scale": s}
    se = {"loc": s / math.sqrt(n), "scale": s / math.sqrt(2.0 * n)}
    return FamilyFit("normal", p, se, float(np.sum(_lp_normal(x, p))), 2, n)


def _t_negll_grad(theta: Array, x: Array) -> tuple[float, Array]:
    mu, ls, lnu = theta
    s, nu = math.exp(ls), math.exp(lnu)
    r = (x - mu) / s
    q = nu + r**2
    ll = x.size * (
        special.gammaln(0.5 * (nu + 1.0))
        - special.gammaln(0.5 * nu)
        - 0.5 * math.log(nu * math.pi)
        - ls
    ) - 0.5 * (nu + 1.0) * float(np.sum(np.log1p(r**2 / nu)))
    g_mu = float(np.sum((nu + 1.0) * r / (s * q)))
    g_ls = float(-x.size + np.sum((nu + 1.0) * r**2 / q))
    g_nu = float(
        x.size * (0.5 * special.digamma(0.5 * (nu + 1.0)) - 0.5 * special.digamma(0.5 * nu))
        - x.size / (2.0 * nu)
        + np.sum(-0.5 * np.log1p(r**2 / nu) + 0.5 * (nu + 1.0) * r**2 / (nu * q))
    )
    return -ll, -np.array([g_mu, g_ls, g_nu * nu])


def fit_student_t(errors: ArrayLike, *, name: str = "errors") -> FamilyFit:
    """Student-t MLE of (loc, scale, nu) by L-BFGS-B on (loc, ln scale, ln nu).

    Starts from loc = median, scale = 1.4826 MAD and nu in (1.5, 5, 50); the best local
    optimum is kept. loc is bounded to the data range, ln scale to ln(MAD) +- 10 and ``nu``
    is bounded to [0.2, 1000]; at the upper bound the data are
    indistinguishable from normal and ``note`` says so.
    """
    x = _sample(errors, "student_t", name)
    med = float(np.median(x))
    mad = float(np.median(np.abs(x - med))) * 1.4826
    if mad <= 0.0:
        mad = float(x.std())
    best: Any = None
    lm = math.log(mad)
    bounds = [
        (float(x.min()), float(x.max())),
        (lm - 10.0, lm + 10.0),  # keeps the line search away from overflow
        (math.log(0.2), math.log(_NU_MAX)),
    ]
    for nu0 in (1.5, 5.0, 50.0):
        res = optimize.minimize(
            _t_negll_grad,
            np.array([med, math.log(mad), math.log(nu0)]),
            args=(x,),
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": 500, "ftol": 1e-13, "gtol": 1e-9},
        )
        if best is None or res.fun < best.fun:
            best = res
    mu, ls, lnu = best.x
    p = {"loc": float(mu), "scale": float(math.exp(ls)), "nu": float(math.exp(lnu))}
    note = ""
    if p["nu"] >= 0.999 * _NU_MAX:
        note = f"nu at its upper bound {_NU_MAX:g}: the tails are indistinguishable from normal"
    return FamilyFit(
        "student_t",
        p,
        _stderr(x, "student_t", p),
        float(-best.fun),
        3,
        x.size,
        bool(best.success),
        int(best.nit),
        note,
    )


def fit_skew_normal(errors: ArrayLike, *, name: str = "errors") -> FamilyFit:
    """Skew-normal MLE with :func:`scipy.stats.skewnorm.fit` (shape a, loc, scale)."""
    x = _sample(errors, "skew_normal", name)
    a, loc, scale = stats.skewnorm.fit(x)
    p = {"shape": float(a), "loc": float(loc), "scale": float(scale)}
    ll = float(np.sum(_lp_skew(x, p)))
    note = "no skew-normal noise family: to_noise() returns the moment-matched Gaussian1D"
    return FamilyFit("skew_normal", p, _stderr(x, "skew_normal", p), ll, 3, x.size, note=note)


def _em_mixture(
    x: Array, p0: dict[str, float], tol: float, max_iter: int, floor: float
) -> tuple[dict[str, float], float, bool, int]:
    p = dict(p0)
    ll_old = -np.inf
    for it in range(1, max_iter + 1):
        parts = _mix_logparts(x, p)
        lse = special.logsumexp(parts, axis=0)
        ll = float(np.sum(lse))
        resp2 = np.exp(parts[1] - lse)
        resp1 = 1.0 - resp2
        n1, n2 = float(resp1.sum()), float(resp2.sum())
        if n1 < 1e-9 or n2 < 1e-9:  # a component emptied: the mixture degenerates
            return p, ll, False, it
        m1, m2 = float(resp1 @ x) / n1, float(resp2 @ x) / n2
        s1 = max(math.sqrt(float(resp1 @ (x - m1) ** 2) / n1), floor)
        s2 = max(math.sqrt(float(resp2 @ (x - m2) ** 2) / n2), floor)
        p = {"weight2": n2 / x.size, "loc1": m1, "scale1": s1, "loc2": m2, "scale2": s2}
        if abs(ll - ll_old) <= tol * (1.0 + abs(ll)):
            ll = float(np.sum(_lp_mix(x, p)))
            return p, ll, True, it
        ll_old = ll
    return p, float(np.sum(_lp_mix(x, p))), False, max_iter


def fit_mixture2(
    errors: ArrayLike, *, name: str = "errors", tol: float = 1e-8, max_iter: int = 1000
) -> FamilyFit:
    """Two-component Gaussian mixture by EM (deterministic initialisations).

    Initialisations: (a) split at the 25th, 50th and 75th percentile, each side's mean and
    standard deviation; (b) "core + tail": the core N(median, (1.4826 MAD)^2) with weight 0.9
    and a wide component N(mean, (3 std)^2). EM stops when
    (``|Delta loglik| <= tol (1 + |loglik|)``): 30 iterations from each, then the start with
    the highest log-likelihood is continued to convergence. Scales are
    floored at ``1e-6 std(x)`` so the likelihood stays bounded. Components are ordered by
    mean (component 2 has the larger mean: the NLOS candidate).
    """
    x = _sample(errors, "mixture2", name)
    sd = float(x.std())
    floor = 1e-6 * sd
    starts = []
    for q in (25.0, 50.0, 75.0):
        c = float(np.percentile(x, q))
        lo, hi = x[x <= c], x[x > c]
        if lo.size >= 2 and hi.size >= 2:
            starts.append(
                {
                    "weight2": hi.size / x.size,
                    "loc1": float(lo.mean()),
                    "scale1": max(float(lo.std()), 1e-3 * sd),
                    "loc2": float(hi.mean()),
                    "scale2": max(float(hi.std()), 1e-3 * sd),
                }
            )
    med = float(np.median(x))
    mad = max(float(np.median(np.abs(x - med))) * 1.4826, 1e-3 * sd)
    starts.append(
        {"weight2": 0.1, "loc1": med, "scale1": mad, "loc2": float(x.mean()), "scale2": 3.0 * sd}
    )
    # short runs from every start, then the best one to convergence
    best: tuple[dict[str, float], float, bool, int] | None = None
    for p0 in starts:
        out = _em_mixture(x, p0, tol, _EM_SCREEN, floor)
        if best is None or out[1] > best[1]:
            best = out
    if best is not None and not best[2]:
        more = _em_mixture(x, best[0], tol, max_iter - _EM_SCREEN, floor)
        best = (more[0], more[1], more[2], best[3] + more[3])
    if best is None:  # unreachable: the core + tail start always exists
        raise DataError(f"{name}: no initialisation for the mixture EM")
    p, ll, conv, it = best
    if p["loc1"] > p["loc2"]:
        p = {
            "weight2": 1.0 - p["weight2"],
            "loc1": p["loc2"],
            "scale1": p["scale2"],
            "loc2": p["loc1"],
            "scale2": p["scale1"],
        }
    note = "" if conv else f"EM did not converge in {max_iter} iterations or degenerated"
    return FamilyFit("mixture2", p, _stderr(x, "mixture2", p), ll, 5, x.size, conv, it, note)


_FITTERS: dict[str, Callable[..., FamilyFit]] = {
    "normal": fit_normal,
    "student_t": fit_student_t,
    "skew_normal": fit_skew_normal,
    "mixture2": fit_mixture2,
}


def fit_families(
    errors: ArrayLike, *, families: Sequence[str] = FAMILIES, name: str | None = None
) -> FitReport:
    """Fit every family in ``families`` and select by BIC (and AIC).

    Parameters
    ----------
    errors : array_like (n,) or pandas Series
        Errors against the reference (units of the sensor).
    families : sequence of str
        Subset of :data:`FAMILIES`.
    name : str, optional
        Name for messages.

    Returns
    -------
    FitReport

    Raises
    ------
    ConfigError
        An unknown family name.
    DataError
        Too few samples (the mixture needs 20), constant data, NaN, non-numeric.
    """
    fams = list(families)
    for f in fams:
        if f not in _FITTERS:
            raise ConfigError(f"families: expected names from {list(FAMILIES)}, got {f!r}")
    if not fams:
        raise ConfigError("families: expected at least one family, got none")
    x, col = as_error_sample(errors, name or "errors")
    fits = {f: _FITTERS[f](x, name=col) for f in fams}
    warns = [
        f"{f}: {fit.note}" for f, fit in fits.items() if fit.note and fit.family != "skew_normal"
    ]
    warns += [f"{f}: optimiser did not converge" for f, fit in fits.items() if not fit.converged]
    sel_bic = min(fits, key=lambda k: fits[k].bic)
    sel_aic = min(fits, key=lambda k: fits[k].aic)
    return FitReport(col, x.size, fits, sel_bic, sel_aic, tuple(dict.fromkeys(warns)))


# --------------------------------------------------------------------------------------------
# outliers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OutlierResult:
    """Outlier / NLOS flags.

    Attributes
    ----------
    mask : ndarray of bool (n,)
        True for flagged samples.
    rule : str
        The rule in words, with its numbers.
    method : str
        ``"mad"`` or ``"mixture"``.
    fit : FamilyFit or None
        The mixture fit (method ``"mixture"``).
    """

    mask: NDArray[np.bool_]
    rule: str
    method: str
    fit: FamilyFit | None = None

    @property
    def n_flagged(self) -> int:
        """Number of flagged samples."""
        return int(self.mask.sum())


def flag_outliers(
    errors: ArrayLike,
    method: Literal["mad", "mixture"] = "mad",
    *,
    threshold: float = 3.5,
    name: str = "errors",
) -> OutlierResult:
    """Flag outliers or NLOS measurements.

    Parameters
    ----------
    errors : array_like (n,)
        Errors against the reference.
    method : {"mad", "mixture"}
        ``"mad"``: robust z = 0.6745 (e - median) / MAD, flagged when ``|z| > threshold``
        (Iglewicz & Hoaglin, 3.5). ``"mixture"``: fit normal and two-component mixture; when the
        mixture wins by BIC, flag the samples whose posterior probability of the larger-mean
        component (component 2, the NLOS candidate: NLOS paths are longer) exceeds 0.5; when
        it does not win, nothing is flagged and ``rule`` says why.
    threshold : float
        Robust z threshold for ``"mad"``.
    """
    x, col = as_error_sample(errors, name)
    if method == "mad":
        if x.size < 3:
            raise DataError(f"{col}: the MAD rule needs at least 3 samples, got {x.size}")
        med = float(np.median(x))
        mad = float(np.median(np.abs(x - med)))
        if mad == 0.0:
            raise DataError(
                f"{col}: MAD is 0 (more than half the errors equal {med}); the robust z-score "
                "is undefined, use method='mixture'"
            )
        z = 0.6745 * (x - med) / mad
        mask = np.abs(z) > threshold
        rule = (
            f"robust z = 0.6745 (e - median) / MAD > {threshold:g} in magnitude "
            f"(median {med:.4g}, MAD {mad:.4g}): {int(mask.sum())} of {x.size} flagged"
        )
        return OutlierResult(mask, rule, "mad")
    if method == "mixture":
        rep = fit_families(x, families=("normal", "mixture2"), name=col)
        mix = rep.fits["mixture2"]
        dbic = rep.fits["normal"].bic - mix.bic
        if rep.selected_bic != "mixture2":
            rule = (
                f"mixture not preferred over a normal by BIC (BIC_normal - BIC_mixture = "
                f"{dbic:.3g} <= 0): nothing flagged"
            )
            return OutlierResult(np.zeros(x.size, dtype=bool), rule, "mixture", mix)
        parts = _mix_logparts(x, mix.params)
        post2 = np.exp(parts[1] - special.logsumexp(parts, axis=0))
        mask = post2 > 0.5
        p = mix.params
        rule = (
            f"mixture preferred by BIC (by {dbic:.3g}); flagged P(component 2 | e) > 0.5 for "
            f"the larger-mean component N({p['loc2']:.4g}, {p['scale2']:.4g}^2), weight "
            f"{p['weight2']:.3g}: {int(mask.sum())} of {x.size} flagged"
        )
        return OutlierResult(mask, rule, "mixture", mix)
    raise ConfigError(f"method: expected 'mad' or 'mixture', got {method!r}")
