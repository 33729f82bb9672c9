"""Scalar measurement-error families: what a sensor's error looks like, as data.

A sensor model (``roboloc.models.sensors``) adds one of these to its noise-free geometry:
``z = g(x) + e`` with ``e ~ noise``. Every family is a small frozen dataclass with the same
interface: ``mean`` (the bias E[e], which the sensor folds into ``h``), ``var`` (the variance
about that mean, the Gaussian filters' ``R``), ``logpdf(e)`` (used by particle and grid filters,
so heavy tails are honoured), ``cdf(e)`` (for Kolmogorov-Smirnov tests of calibration and
simulation), ``sample(shape, rng)`` and ``scaled(k)`` (the same family with its variance
times ``k`` and its mean unchanged: a measurement's own sigma, issue 12). The paper's UWB
error (Section V-D, Fig. 6) is normal but not centred at zero, hence a biased
:class:`Gaussian1D`. :func:`noise_from_dict` and ``to_dict`` give TOML round trips.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from roboloc.core.validate import as_real as _real
from roboloc.errors import ConfigError, ModelError

__all__ = [
    "NOISE_DROPOUT",
    "NOISE_GAUSSIAN",
    "NOISE_KINDS",
    "NOISE_MIXTURE2",
    "NOISE_NLOS",
    "NOISE_PARAMS",
    "NOISE_STUDENT_T",
    "Dropout",
    "Gaussian1D",
    "GaussianMixture2",
    "Nlos",
    "NoiseFamily",
    "NoiseSpec",
    "StudentT",
    "noise_from_dict",
    "scale_family",
    "variance_factor",
]

Array = NDArray[np.float64]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

# Compiled forms (``compiled_spec()``): a kind code and NOISE_PARAMS float64 parameters with the
# log-density constants precomputed, read by roboloc.filters.backends._noise:
#   NOISE_GAUSSIAN  1  [bias, 1/sigma, -log(sigma) - log(sqrt(2 pi))]
#   NOISE_STUDENT_T 2  [bias, 1/scale, nu, log normaliser, -(nu + 1) / 2]
#   NOISE_NLOS      3  [k - 1, 1/theta, -gammaln(k) - k log(theta)]
#   NOISE_MIXTURE2  4  [has1, log w1, bias1, 1/sigma1, c1, has2, log w2, bias2, 1/sigma2, c2]
#                      (c = -log(sigma) - log(sqrt(2 pi)); has = 1 if the weight is > 0)
#   NOISE_DROPOUT   5  [log p, log(1 - p)]
NOISE_GAUSSIAN = 1
NOISE_STUDENT_T = 2
NOISE_NLOS = 3
NOISE_MIXTURE2 = 4
NOISE_DROPOUT = 5

#: Length of every compiled parameter vector (unused entries are 0).
NOISE_PARAMS = 10

#: kind code -> family name.
NOISE_KINDS: dict[int, str] = {
    NOISE_GAUSSIAN: "gaussian",
    NOISE_STUDENT_T: "student_t",
    NOISE_NLOS: "nlos",
    NOISE_MIXTURE2: "gaussian_mixture",
    NOISE_DROPOUT: "dropout",
}


@dataclass(frozen=True, eq=False)
class NoiseSpec:
    """Compiled form of a noise family: a kind code and a flat parameter vector.

    Attributes
    ----------
    kind : int
        One of the ``NOISE_*`` codes.
    params : ndarray, shape (NOISE_PARAMS,)
        The family's parameters with the log-density constants precomputed (layout in the
        module source); read-only.
    mean : float
        ``noise.mean``, the bias a sensor folds into ``h``: the error is ``e = z - h + mean``.
    """

    kind: int
    params: Array
    mean: float

    def __post_init__(self) -> None:
        p = np.zeros(NOISE_PARAMS)
        v = np.asarray(self.params, dtype=np.float64).ravel()
        if v.shape[0] > NOISE_PARAMS:
            raise ModelError(f"params: expected at most {NOISE_PARAMS} values, got {v.shape[0]}")
        p[: v.shape[0]] = v
        p.setflags(write=False)
        object.__setattr__(self, "params", p)
        object.__setattr__(self, "kind", int(self.kind))
        object.__setattr__(self, "mean", float(self.mean))


def _gauss_const(sigma: float) -> float:
    return -math.log(sigma) - _LOG_SQRT_2PI


def variance_factor(k: float) -> float:
    """``k`` as a finite float > 0 (the argument of every family's ``scaled``).

    Raises
    ------
    ModelError
        ``k`` is not a finite number > 0.
    """
    kf = _real(k, "k")
    if not (math.isfinite(kf) and kf > 0.0):
        raise ModelError(f"k: expected a finite variance factor > 0, got {k!r}")
    return kf


def _shape(shape: int | tuple[int, ...]) -> tuple[int, ...]:
    return tuple(int(s) for s in np.atleast_1d(np.asarray(shape, dtype=np.int64)))


@dataclass(frozen=True)
class Gaussian1D:
    """Normal error e ~ N(bias, sigma^2) (paper Section V-D: normal, not centred at zero).

    Parameters
    ----------
    sigma : float
        Standard deviation (units of the measurement, e.g. m for a range), > 0.
    bias : float
        Mean error (same units); a known bias is part of the sensor's expected value ``h``.
    """

    sigma: float
    bias: float = 0.0
    family: ClassVar[str] = "gaussian"

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma", _real(self.sigma, "sigma", positive=True))
        object.__setattr__(self, "bias", _real(self.bias, "bias"))

    @property
    def mean(self) -> float:
        """E[e] = bias."""
        return self.bias

    @property
    def var(self) -> float:
        """Var[e] = sigma^2."""
        return self.sigma**2

    def logpdf(self, e: ArrayLike) -> Array:
        """log N(e; bias, sigma^2), elementwise."""
        r = (np.asarray(e, dtype=np.float64) - self.bias) / self.sigma
        return np.asarray(-0.5 * r**2 - math.log(self.sigma) - _LOG_SQRT_2PI)

    def cdf(self, e: ArrayLike) -> Array:
        """P(error <= e), elementwise."""
        return np.asarray(special.ndtr((np.asarray(e, dtype=np.float64) - self.bias) / self.sigma))

    def sample(self, shape: int | tuple[int, ...], rng: np.random.Generator) -> Array:
        """Draw errors of the given shape from ``rng``."""
        return self.bias + self.sigma * rng.standard_normal(_shape(shape))

    def scaled(self, k: float) -> Gaussian1D:
        """N(bias, k sigma^2): sigma times sqrt(k), the bias unchanged; ``self`` for k == 1."""
        kf = variance_factor(k)
        return self if kf == 1.0 else Gaussian1D(self.sigma * math.sqrt(kf), self.bias)

    def compiled_spec(self) -> NoiseSpec:
        """Compiled form for the particle and grid backends (kind ``NOISE_GAUSSIAN``)."""
        p = [self.bias, 1.0 / self.sigma, _gauss_const(self.sigma)]
        return NoiseSpec(NOISE_GAUSSIAN, np.array(p), self.mean)

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready ``{"family": "gaussian", "sigma": ..., "bias": ...}``."""
        return {"family": self.family, "sigma": self.sigma, "bias": self.bias}


@dataclass(frozen=True)
class StudentT:
    """Heavy-tailed error e = bias + scale * T, T ~ Student-t with ``nu`` degrees of freedom.

    Parameters
    ----------
    scale : float
        Scale (measurement units), > 0. It is *not* the standard deviation: the variance is
        ``scale^2 nu / (nu - 2)`` for ``nu > 2``.
    nu : float
        Degrees of freedom, > 0. For ``nu <= 2`` the variance is infinite (``var == inf``) and
        Gaussian filters must refuse the sensor (its ``R`` raises :class:`ModelError`); particle
        and grid filters use :meth:`logpdf` and work for any ``nu``.
    bias : float
        Location (measurement units): the mean for ``nu > 1`` and the median always.
    """

    scale: float
    nu: float
    bias: float = 0.0
    family: ClassVar[str] = "student_t"

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", _real(self.scale, "scale", positive=True))
        object.__setattr__(self, "nu", _real(self.nu, "nu", positive=True))
        object.__setattr__(self, "bias", _real(self.bias, "bias"))

    @property
    def mean(self) -> float:
        """The location ``bias`` (E[e] for nu > 1; for nu <= 1 the mean does not exist and the
        median is used as the sensor's centre)."""
        return self.bias

    @property
    def var(self) -> float:
        """scale^2 nu / (nu - 2) for nu > 2, else ``inf``."""
        if self.nu <= 2.0:
            return math.inf
        return self.scale**2 * self.nu / (self.nu - 2.0)

    def logpdf(self, e: ArrayLike) -> Array:
        """Student-t log density, elementwise."""
        nu = self.nu
        r = (np.asarray(e, dtype=np.float64) - self.bias) / self.scale
        const = (
            special.gammaln(0.5 * (nu + 1.0))
            - special.gammaln(0.5 * nu)
            - 0.5 * math.log(nu * math.pi)
            - math.log(self.scale)
        )
        return np.asarray(const - 0.5 * (nu + 1.0) * np.log1p(r**2 / nu))

    def cdf(self, e: ArrayLike) -> Array:
        """P(error <= e), elementwise."""
        r = (np.asarray(e, dtype=np.float64) - self.bias) / self.scale
        return np.asarray(special.stdtr(self.nu, r))

    def sample(self, shape: int | tuple[int, ...], rng: np.random.Generator) -> Array:
        """Draw errors of the given shape from ``rng``."""
        return self.bias + self.scale * rng.standard_t(self.nu, _shape(shape))

    def scaled(self, k: float) -> StudentT:
        """The scale times sqrt(k) (so the variance, where finite, times k); nu and the
        location unchanged; ``self`` for k == 1."""
        kf = variance_factor(k)
        return self if kf == 1.0 else StudentT(self.scale * math.sqrt(kf), self.nu, self.bias)

    def compiled_spec(self) -> NoiseSpec:
        """Compiled form (kind ``NOISE_STUDENT_T``), the log normaliser precomputed."""
        nu = self.nu
        const = (
            special.gammaln(0.5 * (nu + 1.0))
            - special.gammaln(0.5 * nu)
            - 0.5 * math.log(nu * math.pi)
            - math.log(self.scale)
        )
        p = [self.bias, 1.0 / self.scale, nu, float(const), -0.5 * (nu + 1.0)]
        return NoiseSpec(NOISE_STUDENT_T, np.array(p), self.mean)

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready ``{"family": "student_t", "scale": ..., "nu": ..., "bias": ...}``."""
        return {"family": self.family, "scale": self.scale, "nu": self.nu, "bias": self.bias}


@dataclass(frozen=True)
class Nlos:
    """Non-line-of-sight extra range: a strictly positive bias b ~ Gamma with given mean / std.

    When the direct path between tag and anchor crosses an obstacle, a UWB range or TDOA
    measures a longer (reflected or slowed) path, so the error is positive. The bias is
    Gamma-distributed with shape ``k = (bias_mean / bias_sigma)^2`` and scale
    ``theta = bias_sigma^2 / bias_mean``; ``bias_sigma == bias_mean`` (the default) gives the
    exponential distribution.

    Parameters
    ----------
    bias_mean : float
        Mean extra range E[b] (m), > 0.
    bias_sigma : float, optional
        Standard deviation of b (m), > 0; defaults to ``bias_mean`` (exponential).
    """

    bias_mean: float
    bias_sigma: float | None = None
    family: ClassVar[str] = "nlos"

    def __post_init__(self) -> None:
        m = _real(self.bias_mean, "bias_mean", positive=True)
        s = m if self.bias_sigma is None else _real(self.bias_sigma, "bias_sigma", positive=True)
        object.__setattr__(self, "bias_mean", m)
        object.__setattr__(self, "bias_sigma", s)

    @property
    def _sigma(self) -> float:
        return float(self.bias_sigma if self.bias_sigma is not None else self.bias_mean)

    @property
    def shape_k(self) -> float:
        """Gamma shape k = (mean / sigma)^2."""
        return (self.bias_mean / self._sigma) ** 2

    @property
    def scale_theta(self) -> float:
        """Gamma scale theta = sigma^2 / mean (m)."""
        return self._sigma**2 / self.bias_mean

    @property
    def mean(self) -> float:
        """E[b] = bias_mean (m)."""
        return self.bias_mean

    @property
    def var(self) -> float:
        """Var[b] = bias_sigma^2 (m^2)."""
        return self._sigma**2

    def logpdf(self, e: ArrayLike) -> Array:
        """Gamma log density; ``-inf`` for e < 0."""
        e = np.asarray(e, dtype=np.float64)
        k, th = self.shape_k, self.scale_theta
        pos = e >= 0.0
        es = np.where(pos, e, 1.0)
        val = special.xlogy(k - 1.0, es) - es / th - special.gammaln(k) - k * math.log(th)
        return np.asarray(np.where(pos, val, -np.inf))

    def cdf(self, e: ArrayLike) -> Array:
        """P(b <= e), elementwise (0 for e <= 0)."""
        e = np.asarray(e, dtype=np.float64)
        return np.asarray(special.gammainc(self.shape_k, np.maximum(e, 0.0) / self.scale_theta))

    def sample(self, shape: int | tuple[int, ...], rng: np.random.Generator) -> Array:
        """Draw positive biases (m) of the given shape from ``rng``."""
        return rng.gamma(self.shape_k, self.scale_theta, _shape(shape))

    def scaled(self, k: float) -> Nlos:
        """The same mean with bias_sigma times sqrt(k) (variance times k: Gamma shape / k,
        scale theta times k); ``self`` for k == 1."""
        kf = variance_factor(k)
        return self if kf == 1.0 else Nlos(self.bias_mean, self._sigma * math.sqrt(kf))

    def compiled_spec(self) -> NoiseSpec:
        """Compiled form (kind ``NOISE_NLOS``): Gamma(k, theta) with its normaliser."""
        k, th = self.shape_k, self.scale_theta
        p = [k - 1.0, 1.0 / th, float(-special.gammaln(k) - k * math.log(th))]
        return NoiseSpec(NOISE_NLOS, np.array(p), self.mean)

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready ``{"family": "nlos", "bias_mean": ..., "bias_sigma": ...}``."""
        return {"family": self.family, "bias_mean": self.bias_mean, "bias_sigma": self._sigma}


@dataclass(frozen=True)
class GaussianMixture2:
    """Two-component Gaussian mixture, e.g. line-of-sight / non-line-of-sight UWB errors.

    e ~ (1 - weight2) N(bias1, sigma1^2) + weight2 N(bias2, sigma2^2).

    Parameters
    ----------
    sigma1, sigma2 : float
        Component standard deviations (measurement units), > 0.
    weight2 : float
        Probability of the second component, in [0, 1].
    bias1, bias2 : float
        Component means (measurement units).
    """

    sigma1: float
    sigma2: float
    weight2: float
    bias1: float = 0.0
    bias2: float = 0.0
    family: ClassVar[str] = "gaussian_mixture"

    def __post_init__(self) -> None:
        for name in ("sigma1", "sigma2"):
            object.__setattr__(self, name, _real(getattr(self, name), name, positive=True))
        w = _real(self.weight2, "weight2")
        if not 0.0 <= w <= 1.0:
            raise ModelError(f"weight2: expected a probability in [0, 1], got {w}")
        object.__setattr__(self, "weight2", w)
        for name in ("bias1", "bias2"):
            object.__setattr__(self, name, _real(getattr(self, name), name))

    @property
    def mean(self) -> float:
        """E[e] = (1 - w) bias1 + w bias2."""
        return (1.0 - self.weight2) * self.bias1 + self.weight2 * self.bias2

    @property
    def var(self) -> float:
        """Var[e] by the law of total variance."""
        w, m = self.weight2, self.mean
        second = (1.0 - w) * (self.sigma1**2 + self.bias1**2) + w * (self.sigma2**2 + self.bias2**2)
        return second - m**2

    def logpdf(self, e: ArrayLike) -> Array:
        """Mixture log density (log-sum-exp of the components), elementwise."""
        e = np.asarray(e, dtype=np.float64)
        parts = []
        comps = (
            (1.0 - self.weight2, self.sigma1, self.bias1),
            (self.weight2, self.sigma2, self.bias2),
        )
        for w, s, b in comps:
            if w > 0.0:
                parts.append(math.log(w) - 0.5 * ((e - b) / s) ** 2 - math.log(s) - _LOG_SQRT_2PI)
        return np.asarray(special.logsumexp(np.stack(parts), axis=0))

    def cdf(self, e: ArrayLike) -> Array:
        """P(error <= e), elementwise."""
        e = np.asarray(e, dtype=np.float64)
        w = self.weight2
        c1 = special.ndtr((e - self.bias1) / self.sigma1)
        c2 = special.ndtr((e - self.bias2) / self.sigma2)
        return np.asarray((1.0 - w) * c1 + w * c2)

    def sample(self, shape: int | tuple[int, ...], rng: np.random.Generator) -> Array:
        """Draw errors of the given shape from ``rng``."""
        shp = _shape(shape)
        second = rng.random(shp) < self.weight2
        z = rng.standard_normal(shp)
        return np.where(second, self.bias2 + self.sigma2 * z, self.bias1 + self.sigma1 * z)

    def scaled(self, k: float) -> GaussianMixture2:
        """Both component sigmas times sqrt(k); weights and component means unchanged (the
        variance is exactly k times for equal component means); ``self`` for k == 1."""
        kf = variance_factor(k)
        if kf == 1.0:
            return self
        r = math.sqrt(kf)
        return GaussianMixture2(
            self.sigma1 * r, self.sigma2 * r, self.weight2, self.bias1, self.bias2
        )

    def compiled_spec(self) -> NoiseSpec:
        """Compiled form (kind ``NOISE_MIXTURE2``); a component of weight 0 is left out."""
        p: list[float] = []
        comps = (
            (1.0 - self.weight2, self.sigma1, self.bias1),
            (self.weight2, self.sigma2, self.bias2),
        )
        for w, s, b in comps:
            if w > 0.0:
                p += [1.0, math.log(w), b, 1.0 / s, _gauss_const(s)]
            else:
                p += [0.0, 0.0, b, 1.0 / s, _gauss_const(s)]
        return NoiseSpec(NOISE_MIXTURE2, np.array(p), self.mean)

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready dict with keys family, sigma1, sigma2, weight2, bias1, bias2."""
        return {
            "family": self.family,
            "sigma1": self.sigma1,
            "sigma2": self.sigma2,
            "weight2": self.weight2,
            "bias1": self.bias1,
            "bias2": self.bias2,
        }


@dataclass(frozen=True)
class Dropout:
    """Probability ``p`` that a measurement is missing (a Bernoulli variable, not an additive
    error): ``sample`` returns a boolean mask, True where the measurement is dropped.

    The "error" here is the indicator d in {0, 1} (1 = missing): ``mean`` = p,
    ``var`` = p (1 - p), ``logpdf(d)`` and ``cdf(d)`` are those of Bernoulli(p).

    Parameters
    ----------
    p : float
        Drop probability per measurement, in [0, 1].
    """

    p: float
    family: ClassVar[str] = "dropout"

    def __post_init__(self) -> None:
        p = _real(self.p, "p")
        if not 0.0 <= p <= 1.0:
            raise ModelError(f"p: expected a probability in [0, 1], got {p}")
        object.__setattr__(self, "p", p)

    @property
    def mean(self) -> float:
        """E[d] = p."""
        return self.p

    @property
    def var(self) -> float:
        """Var[d] = p (1 - p)."""
        return self.p * (1.0 - self.p)

    def logpdf(self, e: ArrayLike) -> Array:
        """log P(d = e): log p at 1, log(1 - p) at 0, -inf elsewhere."""
        e = np.asarray(e, dtype=np.float64)
        with np.errstate(divide="ignore"):
            lp1, lp0 = np.log(self.p), np.log1p(-self.p)
        return np.asarray(np.where(e == 1.0, lp1, np.where(e == 0.0, lp0, -np.inf)))

    def cdf(self, e: ArrayLike) -> Array:
        """P(d <= e)."""
        e = np.asarray(e, dtype=np.float64)
        return np.asarray(np.where(e < 0.0, 0.0, np.where(e < 1.0, 1.0 - self.p, 1.0)))

    def sample(self, shape: int | tuple[int, ...], rng: np.random.Generator) -> NDArray[np.bool_]:
        """Boolean mask of the given shape, True where the measurement is missing."""
        return rng.random(_shape(shape)) < self.p

    def scaled(self, k: float) -> Dropout:
        """A drop probability has no scale: ``self`` for k == 1, else :class:`ModelError`."""
        if variance_factor(k) == 1.0:
            return self
        raise ModelError(f"noise: the 'dropout' family has no scale to multiply by {k!r}")

    def compiled_spec(self) -> NoiseSpec:
        """Compiled form (kind ``NOISE_DROPOUT``): log P(d = 1), log P(d = 0)."""
        lp1 = math.log(self.p) if self.p > 0.0 else -math.inf
        lp0 = math.log1p(-self.p) if self.p < 1.0 else -math.inf
        return NoiseSpec(NOISE_DROPOUT, np.array([lp1, lp0]), self.mean)

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready ``{"family": "dropout", "p": ...}``."""
        return {"family": self.family, "p": self.p}


NoiseFamily = Gaussian1D | StudentT | Nlos | GaussianMixture2 | Dropout

_FAMILIES: dict[str, tuple[type, tuple[str, ...], tuple[str, ...]]] = {
    # family: (class, required keys, optional keys)
    "gaussian": (Gaussian1D, ("sigma",), ("bias",)),
    "student_t": (StudentT, ("scale", "nu"), ("bias",)),
    "nlos": (Nlos, ("bias_mean",), ("bias_sigma",)),
    "gaussian_mixture": (GaussianMixture2, ("sigma1", "sigma2", "weight2"), ("bias1", "bias2")),
    "dropout": (Dropout, ("p",), ()),
}


def noise_from_dict(d: Mapping[str, Any], *, where: str = "noise") -> NoiseFamily:
    """Build a noise family from a TOML-style table.

    Parameters
    ----------
    d : mapping
        ``{"family": "gaussian", "sigma": 0.1, "bias": 0.05}``; families and keys:
        ``gaussian`` (sigma, bias), ``student_t`` (scale, nu, bias), ``nlos``
        (bias_mean, bias_sigma), ``gaussian_mixture`` (sigma1, sigma2, weight2, bias1, bias2),
        ``dropout`` (p). The inverse is each family's ``to_dict()``.
    where : str
        Prefix for error messages (e.g. ``"sensors.uwb0.noise"``).

    Raises
    ------
    ConfigError
        Missing or unknown family, an unknown or missing key, or an invalid value (the
        message names the key).
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: expected a table with a 'family' key, got {type(d).__name__}")
    fam = d.get("family")
    if fam not in _FAMILIES:
        raise ConfigError(f"{where}.family: expected one of {sorted(_FAMILIES)}, got {fam!r}")
    cls, required, optional = _FAMILIES[str(fam)]
    allowed = {"family", *required, *optional}
    for key in d:
        if key not in allowed:
            raise ConfigError(
                f"{where}.{key}: unknown key for family {fam!r}; allowed keys are {sorted(allowed)}"
            )
    for key in required:
        if key not in d:
            raise ConfigError(f"{where}.{key}: missing; family {fam!r} requires {list(required)}")
    kwargs = {k: v for k, v in d.items() if k != "family"}
    try:
        out: NoiseFamily = cls(**kwargs)
    except ModelError as exc:
        raise ConfigError(f"{where}.{exc}") from exc
    return out


def scale_family(noise: NoiseFamily, c: float) -> NoiseFamily:
    """The family of ``c * e`` for ``e ~ noise`` (c > 0): every location and scale times c.

    Used to run a range model ``z = (1 + s) d + e`` as ``z / (1 + s) = d + e / (1 + s)``
    (:meth:`roboloc.models.sensors.UwbRange.unit_scale`).

    Raises
    ------
    ModelError
        ``c`` not a finite number > 0, or a family without a scale (``Dropout``).
    """
    cf = _real(c, "c")
    if not (math.isfinite(cf) and cf > 0.0):
        raise ModelError(f"c: expected a finite factor > 0, got {c!r}")
    if isinstance(noise, Gaussian1D):
        return Gaussian1D(noise.sigma * cf, noise.bias * cf)
    if isinstance(noise, StudentT):
        return StudentT(noise.scale * cf, noise.nu, noise.bias * cf)
    if isinstance(noise, GaussianMixture2):
        return GaussianMixture2(
            noise.sigma1 * cf, noise.sigma2 * cf, noise.weight2, noise.bias1 * cf, noise.bias2 * cf
        )
    if isinstance(noise, Nlos):
        bs = noise.bias_sigma if noise.bias_sigma is not None else noise.bias_mean
        return Nlos(noise.bias_mean * cf, bs * cf)
    raise ModelError(f"noise: the {noise.family!r} family has no scale to multiply by {cf:g}")
