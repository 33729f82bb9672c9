"""Allan deviation of a static IMU record and the noise parameters read from it (Section V-C).

The paper establishes the IMU's measurement statistics against a reference (Section V-C,
Fig. 5). The standard complement is a static record: with the IMU at rest, the overlapping
Allan deviation ``sigma(tau)`` of the rate (gyro, rad/s) or specific force (accelerometer,
m/s^2) separates white noise (slope -1/2 on a log-log plot: the angle / velocity random walk)
from bias instability (the flat minimum) and rate random walk (slope +1/2). The random walk
coefficient ``N`` (noise density, units/sqrt(Hz) = units sqrt(s)) is the value of the slope
-1/2 line at ``tau = 1 s``; the bias instability is ``B = sigma_min / 0.664``
(``0.664 = sqrt(2 ln 2 / pi)``, IEEE Std 952). A discrete filter sampling at ``rate_hz`` sees
white noise of standard deviation ``N sqrt(rate_hz)`` per sample.

Confidence intervals use the approximation of IEEE Std 952 / Papoulis: the relative error of
an Allan deviation estimated from ``K`` non-overlapping clusters is ``1 / sqrt(2 (K - 1))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from roboloc.calibrate.stats import Interval
from roboloc.errors import ConfigError, DataError

__all__ = ["BIAS_INSTABILITY_FACTOR", "NoiseParameters", "allan_deviation", "noise_parameters"]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: sigma(tau) at the flicker floor = 0.664 B (sqrt(2 ln 2 / pi)).
BIAS_INSTABILITY_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)


def allan_deviation(
    x: ArrayLike, rate_hz: float, taus: ArrayLike | None = None
) -> tuple[Array, Array, IntArray]:
    """Overlapping Allan deviation of a rate signal.

    With ``theta_k = sum_{i<k} x_i / rate_hz`` (``theta_0 = 0``, ``N + 1`` values) and cluster
    size ``m`` (``tau = m / rate_hz``)::

        sigma^2(tau) = sum_{k=0}^{N-2m} (theta_{k+2m} - 2 theta_{k+m} + theta_k)^2
                       / (2 tau^2 (N - 2m + 1))

    Parameters
    ----------
    x : array_like (N,)
        Static record of a rate (gyro rad/s, accelerometer m/s^2), uniformly sampled.
    rate_hz : float
        Sampling rate (Hz), > 0.
    taus : array_like, optional
        Averaging times (s). Each is rounded to the nearest cluster size ``m >= 1`` with
        ``2m <= N``; duplicates are removed. Default: ~100 log-spaced sizes from 1 to ``N // 2``.

    Returns
    -------
    taus : ndarray (K,)
        Averaging times actually used, ``m / rate_hz`` (s).
    adev : ndarray (K,)
        Allan deviation (units of ``x``).
    n_clusters : ndarray of int (K,)
        Number of non-overlapping clusters ``N // m`` (what the confidence intervals use).

    Raises
    ------
    DataError
        Fewer than 4 samples, NaN / inf, non-numeric.
    ConfigError
        ``rate_hz <= 0`` or a requested tau outside ``[1 / rate_hz, N / (2 rate_hz)]``.
    """
    raw = np.asarray(x)
    if raw.dtype.kind not in "biuf":
        raise DataError(f"x: expected a numeric IMU record, got dtype {raw.dtype}")
    a = raw.astype(np.float64)
    if a.ndim != 1:
        raise DataError(f"x: expected a 1-D record (N,), got shape {a.shape}")
    if a.size < 4:
        raise DataError(f"x: the Allan deviation needs at least 4 samples, got {a.size}")
    if not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.isfinite(a))[0])
        raise DataError(f"x: expected finite samples, got {a[i]} at index {i}")
    rate = float(rate_hz)
    if not (math.isfinite(rate) and rate > 0.0):
        raise ConfigError(f"rate_hz: expected a sampling rate > 0 Hz, got {rate_hz!r}")
    n = a.size
    m_max = n // 2
    if taus is None:
        m = np.unique(np.round(np.logspace(0.0, math.log10(m_max), 100)).astype(np.int64))
    else:
        t = np.atleast_1d(np.asarray(taus, dtype=np.float64))
        m = np.round(t * rate).astype(np.int64)
        bad = (m < 1) | (m > m_max)
        if np.any(bad):
            raise ConfigError(
                f"taus: {t[bad][0]} s is outside [{1 / rate:.4g}, {m_max / rate:.4g}] s for "
                f"{n} samples at {rate:g} Hz"
            )
        m = np.unique(m)
    theta = np.concatenate([[0.0], np.cumsum(a - a.mean())]) / rate  # centring: exact invariance
    adev = np.empty(m.size)
    for j, mj in enumerate(m):
        d = theta[2 * mj :] - 2.0 * theta[mj:-mj] + theta[: -2 * mj]
        tau = mj / rate
        adev[j] = math.sqrt(float(np.sum(d**2)) / (2.0 * tau**2 * d.size))
    return m / rate, adev, (n // m).astype(np.int64)


@dataclass(frozen=True)
class NoiseParameters:
    """IMU noise parameters from an Allan deviation.

    Attributes
    ----------
    random_walk : float
        Angle (gyro) / velocity (accelerometer) random walk coefficient N, the noise density:
        the slope -1/2 line evaluated at tau = 1 s (units of x times sqrt(s), e.g. rad/sqrt(s)
        = rad/s/sqrt(Hz)).
    random_walk_ci : Interval
        From the cluster count at the fitted point nearest tau = 1 s.
    slope : float
        Least-squares log-log slope over the white-noise region (about -0.5).
    white_region : tuple of float
        ``(tau_min, tau_max)`` of the points used for N (s).
    bias_instability : float
        B = min sigma(tau) / 0.664 (units of x).
    bias_instability_ci : Interval
        From the cluster count at the minimum.
    tau_bias : float
        tau of the minimum (s).
    sigma_per_sample : float
        ``N sqrt(rate_hz)``: the white-noise standard deviation per sample (units of x).
    warnings : tuple of str
        E.g. the minimum at the longest tau (record too short for the bias instability).
    """

    random_walk: float
    random_walk_ci: Interval
    slope: float
    white_region: tuple[float, float]
    bias_instability: float
    bias_instability_ci: Interval
    tau_bias: float
    sigma_per_sample: float
    warnings: tuple[str, ...]


def _rel_ci(value: float, k: int, confidence: float, method: str) -> Interval:
    z = float(special.ndtri(0.5 + confidence / 2.0))
    rel = 1.0 / math.sqrt(2.0 * max(k - 1, 1))
    return Interval(value * max(1.0 - z * rel, 0.0), value * (1.0 + z * rel), confidence, method)


def noise_parameters(
    taus: ArrayLike,
    adev: ArrayLike,
    n_clusters: ArrayLike,
    *,
    rate_hz: float,
    confidence: float = 0.95,
    slope_tol: float = 0.1,
) -> NoiseParameters:
    """Random walk and bias instability from :func:`allan_deviation` output.

    The white-noise region is the run of points, from the shortest tau up to the minimum,
    whose local log-log slope is within ``slope_tol`` of -1/2 (at least the first two points).
    ``ln N`` is the mean of ``ln sigma + 0.5 ln tau`` over that region weighted by the number
    of clusters (the slope -1/2 line through the points, evaluated at tau = 1 s).

    Parameters
    ----------
    taus, adev, n_clusters : array_like (K,)
        As returned by :func:`allan_deviation`.
    rate_hz : float
        Sampling rate of the record (Hz), for ``sigma_per_sample``.
    confidence : float
        Level of the intervals.
    slope_tol : float
        Tolerance on the local slope for the white-noise region.
    """
    t = np.asarray(taus, dtype=np.float64)
    s = np.asarray(adev, dtype=np.float64)
    k = np.asarray(n_clusters, dtype=np.int64)
    if not (t.shape == s.shape == k.shape) or t.ndim != 1 or t.size < 3:
        raise DataError(
            f"taus, adev, n_clusters: expected three equal 1-D arrays of >= 3 points, got "
            f"shapes {t.shape}, {s.shape}, {k.shape}"
        )
    if np.any(s <= 0.0) or np.any(t <= 0.0):
        raise DataError("adev: expected positive Allan deviations at positive taus")
    warns: list[str] = []
    lt, ls = np.log(t), np.log(s)
    i_min = int(np.argmin(s))
    local = np.diff(ls) / np.diff(lt)
    end = 1
    while end < max(i_min, 1) and abs(local[end - 1] + 0.5) <= slope_tol:
        end += 1
    end = max(end, 2)
    sel = slice(0, end)
    w = k[sel].astype(np.float64)
    lnN = float(np.sum(w * (ls[sel] + 0.5 * lt[sel])) / np.sum(w))
    N = math.exp(lnN)
    slope = float(np.polyfit(lt[sel], ls[sel], 1)[0]) if end >= 2 else math.nan
    if abs(slope + 0.5) > 2 * slope_tol:
        warns.append(
            f"the short-tau slope is {slope:.3g}, not -1/2: white noise does not dominate "
            "(quantisation or a pre-filtered signal?)"
        )
    j1 = int(np.argmin(np.abs(lt[sel])))
    N_ci = _rel_ci(N, int(k[sel][j1]), confidence, "allan clusters 1/sqrt(2(K-1))")
    B = float(s[i_min] / BIAS_INSTABILITY_FACTOR)
    if i_min == t.size - 1:
        warns.append(
            "the Allan deviation is still falling at the longest tau: the record is too short "
            "to see the bias-instability floor; bias_instability is an upper bound"
        )
    B_ci = _rel_ci(B, int(k[i_min]), confidence, "allan clusters 1/sqrt(2(K-1))")
    return NoiseParameters(
        random_walk=N,
        random_walk_ci=N_ci,
        slope=slope,
        white_region=(float(t[0]), float(t[end - 1])),
        bias_instability=B,
        bias_instability_ci=B_ci,
        tau_bias=float(t[i_min]),
        sigma_per_sample=N * math.sqrt(float(rate_hz)),
        warnings=tuple(warns),
    )
