"""The error split of the paper's Table I: where a localization error comes from.

Table I separates four errors:

- e_r, the *driving-setup* error: the robot does not move exactly as commanded, eq. 7
  ``x(t+1) = Phi x(t) + e_r`` (true displacement minus commanded displacement per step);
- e_m, the *measurement-setup* error, eq. 8 ``x_m(t) = x(t) + e_m`` (measurement minus truth,
  per sensor);
- e_p(t), the *prediction* error of the filter before the measurement at t, eq. 9;
- e(t), the *overall estimation* error after fusing the measurement, eq. 10.

e_r and e_m belong to the robot and its sensors (their statistics Q and R do not depend on the
estimator); e_p and e are what the estimator makes of them. For the scalar Kalman filter the
fusion step x_hat = x_p + K (x_m - x_p) (eq. 18) gives, per step and exactly,

    e = (1 - K) e_p - K e_m      (convention "truth_minus_estimate", the default)
    e = (1 - K) e_p + K e_m      (convention "estimate_minus_truth")

so that E[e^2] = (1 - K)^2 P + K^2 R (eq. 22) = (1 - K) P at the optimal K = P / (P + R)
(eq. 23-24), and the next prediction error is e_p(t+1) = Phi e(t) + e_r (eq. 26; with
"estimate_minus_truth" Phi e(t) - e_r).

Sign conventions: e_m is always measurement minus truth (eq. 8) and e_r always true minus
commanded motion (eq. 7). The default "truth_minus_estimate" writes e_p = x - x_p and
e = x - x_hat (eq. 26, and :class:`~roboloc.filters.scalar.ScalarSimulation`);
"estimate_minus_truth" writes e_p = x_p - x and e = x_hat - x (eq. 9-10). Squares, and hence P
and C, are the same in both.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, DataError, ShapeError
from roboloc.eval.association import interpolate_states
from roboloc.eval.bounds import _held_controls, _specs, run_schedule
from roboloc.eval.consistency import nees

__all__ = [
    "CONVENTIONS",
    "ErrorSplit",
    "ErrorSplitStats",
    "ErrorStats",
    "error_split",
    "error_split_from_run",
    "error_split_scalar",
]

Array = NDArray[np.float64]

CONVENTIONS = ("truth_minus_estimate", "estimate_minus_truth")


@dataclass(frozen=True)
class ErrorStats:
    """Sample statistics of one error over time (axis 0).

    Attributes
    ----------
    n : int
    mean : (d,)
    var : (d,)
        Unbiased sample variance (ddof = 1; NaN for n < 2).
    mean_square : (d,)
        Mean of the squares, E[e^2] as in eq. 20 / 27.
    """

    n: int
    mean: Array
    var: Array
    mean_square: Array


def _stats(e: Array) -> ErrorStats:
    n = e.shape[0]
    var = e.var(axis=0, ddof=1) if n > 1 else np.full(e.shape[1], np.nan)
    return ErrorStats(n, e.mean(axis=0), var, np.mean(e**2, axis=0))


@dataclass(frozen=True, eq=False)
class ErrorSplitStats:
    """Statistics of the four Table I errors and the variance reduction of the fusion steps.

    Attributes
    ----------
    e_r : ErrorStats or None
    e_m : dict sensor -> ErrorStats
    e_p, e : ErrorStats
    reduction : (d,)
        Achieved reduction E[e^2] / E[e_p^2] per component.
    predicted_reduction : (d,)
        The filter's own prediction mean(diag C) / mean(diag P) (for the scalar KF: mean of
        C / P = 1 - K at steady state, eq. 24); NaN without covariances.
    """

    e_r: ErrorStats | None
    e_m: dict[str, ErrorStats]
    e_p: ErrorStats
    e: ErrorStats
    reduction: Array
    predicted_reduction: Array


@dataclass(frozen=True, eq=False)
class ErrorSplit:
    """The errors of Table I for one run.

    Attributes
    ----------
    convention : {"truth_minus_estimate", "estimate_minus_truth"}
    t : (T,) s
    e_r : (T - 1, d) or None
        Driving-setup error per step (true minus commanded motion).
    e_m : dict sensor -> (K, m)
        Measurement-setup error (measurement minus its noise-free value at the truth).
    e_p : (T, d)
        Prediction error at each epoch.
    e : (T, d)
        Overall estimation error at each epoch.
    P, C : (T, d, d) or None
        The filter's predicted and filtered covariances (E[e_p e_p'], E[e e'] if consistent).
    K : (T,) or None
        Scalar gains (scalar case only).
    """

    convention: str
    t: Array
    e_r: Array | None
    e_m: dict[str, Array]
    e_p: Array
    e: Array
    P: Array | None = None
    C: Array | None = None
    K: Array | None = None
    phi: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def sign(self) -> float:
        """-1 for "truth_minus_estimate", +1 for "estimate_minus_truth" (the e_m term of e)."""
        return -1.0 if self.convention == "truth_minus_estimate" else 1.0

    def nees_pred(self) -> Array:
        """e_p' P^-1 e_p per epoch (chi-square, d dof, if P is the true error covariance)."""
        if self.P is None:
            raise ConfigError("nees_pred: this split has no predicted covariance P")
        return nees(self.e_p, self.P)

    def nees(self) -> Array:
        """e' C^-1 e per epoch (chi-square, d dof, if C is the true error covariance)."""
        if self.C is None:
            raise ConfigError("nees: this split has no filtered covariance C")
        return nees(self.e, self.C)

    def fused_error(self, sensor: str | None = None) -> Array:
        """The scalar fusion identity's prediction of e: (1 - K) e_p -/+ K e_m (eq. 18, 21).

        Needs the scalar gains ``K`` and a measurement at every epoch (the scalar case).
        """
        if self.K is None:
            raise ConfigError("fused_error: needs the scalar gains K (use error_split_scalar)")
        name = sensor if sensor is not None else next(iter(self.e_m))
        em = self.e_m[name][:, 0]
        K = self.K
        em = np.where(np.isnan(em), 0.0, em)
        return np.asarray(((1.0 - K) * self.e_p[:, 0] + self.sign * K * em)[:, None])

    def propagated_error(self) -> Array:
        """eq. 26: e_p(t+1) = Phi e(t) + e_r (truth minus estimate; minus e_r otherwise), (T-1, d).

        Needs ``phi`` (scalar case) and ``e_r``.
        """
        if self.phi is None or self.e_r is None:
            raise ConfigError("propagated_error: needs phi and e_r (use error_split_scalar)")
        return np.asarray(self.phi * self.e[:-1] - self.sign * self.e_r)

    def statistics(self) -> ErrorSplitStats:
        """Mean, variance and mean square of each error; achieved and predicted reduction."""
        sp, se = _stats(self.e_p), _stats(self.e)
        with np.errstate(divide="ignore", invalid="ignore"):
            red = se.mean_square / sp.mean_square
            if self.P is not None and self.C is not None:
                dP = np.diagonal(self.P, axis1=1, axis2=2).mean(axis=0)
                dC = np.diagonal(self.C, axis1=1, axis2=2).mean(axis=0)
                pred = dC / dP
            else:
                pred = np.full(self.e.shape[1], np.nan)
        em = {k: _stats(v[np.all(np.isfinite(v), axis=1)]) for k, v in self.e_m.items()}
        er = _stats(self.e_r) if self.e_r is not None and self.e_r.shape[0] else None
        return ErrorSplitStats(er, em, sp, se, np.asarray(red), np.asarray(pred))


def _conv(convention: str) -> float:
    if convention not in CONVENTIONS:
        raise ConfigError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    return 1.0 if convention == "truth_minus_estimate" else -1.0


def _arr2(a: ArrayLike, name: str, T: int | None = None) -> Array:
    x = np.asarray(a, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or (T is not None and x.shape[0] != T):
        want = f"({T}, d)" if T is not None else "(T, d)"
        raise ShapeError(f"{name}: expected shape {want}, got {x.shape}")
    if not np.all(np.isfinite(x)):
        i = int(np.flatnonzero(~np.all(np.isfinite(x), axis=1))[0])
        raise DataError(f"{name}: row {i} is not finite ({x[i].tolist()})")
    return x


def error_split(
    truth: ArrayLike,
    predicted: ArrayLike,
    filtered: ArrayLike,
    *,
    t: ArrayLike | None = None,
    P: ArrayLike | None = None,
    C: ArrayLike | None = None,
    commanded: ArrayLike | None = None,
    measurements: Mapping[str, tuple[ArrayLike, ArrayLike]] | None = None,
    convention: str = "truth_minus_estimate",
) -> ErrorSplit:
    """Table I errors from time-stacked arrays.

    Parameters
    ----------
    truth : array_like, shape (T, d)
        Noise-free true states (or positions) at the epochs.
    predicted, filtered : array_like, shape (T, d)
        The filter's predicted (x_p) and filtered (x_hat) means at the same epochs.
    t : array_like, shape (T,), optional
        Epoch times, s (default 0..T-1).
    P, C : array_like, shape (T, d, d), optional
        The filter's predicted and filtered covariances.
    commanded : array_like, shape (T, d), optional
        The planned / commanded trajectory at the epochs: e_r[k] = (x[k+1] - x[k]) -
        (c[k+1] - c[k]), the true minus the commanded displacement.
    measurements : mapping sensor -> (z (K, m), z_true (K, m)), optional
        Measurements and their noise-free values at the truth: e_m = z - z_true.
    convention : {"truth_minus_estimate", "estimate_minus_truth"}
        Sign of e_p and e (see the module docstring).
    """
    s = _conv(convention)
    x = _arr2(truth, "truth")
    T, d = x.shape
    xp = _arr2(predicted, "predicted", T)
    xh = _arr2(filtered, "filtered", T)
    if xp.shape != x.shape or xh.shape != x.shape:
        raise ShapeError(
            f"predicted / filtered: expected shape {x.shape} like truth, got {xp.shape}, {xh.shape}"
        )
    tt = np.arange(T, dtype=np.float64) if t is None else np.asarray(t, dtype=np.float64)
    covs: list[Array | None] = []
    for M, name in ((P, "P"), (C, "C")):
        if M is None:
            covs.append(None)
            continue
        Ma = np.asarray(M, dtype=np.float64)
        if Ma.shape != (T, d, d):
            raise ShapeError(f"{name}: expected shape ({T}, {d}, {d}), got {Ma.shape}")
        covs.append(Ma)
    e_r = None
    if commanded is not None:
        c = _arr2(commanded, "commanded", T)
        if c.shape != x.shape:
            raise ShapeError(f"commanded: expected shape {x.shape} like truth, got {c.shape}")
        e_r = np.diff(x, axis=0) - np.diff(c, axis=0)
    e_m: dict[str, Array] = {}
    for name, (z, zt) in (measurements or {}).items():
        za = np.asarray(z, dtype=np.float64)
        zta = np.asarray(zt, dtype=np.float64)
        za = za[:, None] if za.ndim == 1 else za
        zta = zta[:, None] if zta.ndim == 1 else zta
        if za.shape != zta.shape:
            raise ShapeError(
                f"measurements[{name!r}]: z {za.shape} and its noise-free value {zta.shape} differ"
            )
        e_m[name] = za - zta
    return ErrorSplit(
        convention=convention,
        t=tt,
        e_r=e_r,
        e_m=e_m,
        e_p=s * (x - xp),
        e=s * (x - xh),
        P=covs[0],
        C=covs[1],
    )


def error_split_scalar(
    x: ArrayLike,
    x_m: ArrayLike,
    history: Any,
    *,
    phi: float = 1.0,
    drive: float = 0.0,
    convention: str = "truth_minus_estimate",
) -> ErrorSplit:
    """Table I errors of the paper's scalar filter (:class:`~roboloc.filters.scalar.ScalarKalman`).

    Parameters
    ----------
    x : array_like, shape (T,)
        True positions x(t), m (eq. 7).
    x_m : array_like, shape (T,)
        Measurements x_m(t), m (eq. 8); NaN = missing.
    history : ScalarKalmanHistory
        ``ScalarKalman.run(x0, P0, x_m)``: x_p, P, K, x_hat, C.
    phi, drive : float
        The commanded motion x(t+1) = phi x(t) + drive, so e_r = x(t+1) - phi x(t) - drive
        (eq. 7; for phi = 1 the true minus the commanded displacement).
    convention : str
        Sign of e_p and e.

    Returns
    -------
    ErrorSplit
        With ``K``, ``phi``, ``P`` and ``C`` (1 x 1) set, so that :meth:`ErrorSplit.fused_error`
        and :meth:`ErrorSplit.propagated_error` check eq. 18 / 21 and eq. 26.
    """
    s = _conv(convention)
    xt = np.asarray(x, dtype=np.float64).ravel()
    z = np.asarray(x_m, dtype=np.float64).ravel()
    T = xt.shape[0]
    if z.shape != (T,) or np.asarray(history.x_p).shape != (T,):
        raise ShapeError(
            f"x_m / history: expected {T} values like x, got {z.shape} and "
            f"{np.asarray(history.x_p).shape}"
        )
    if not np.all(np.isfinite(xt)):
        raise DataError(f"x: truth row {int(np.flatnonzero(~np.isfinite(xt))[0])} is not finite")
    e_r = (xt[1:] - (phi * xt[:-1] + drive))[:, None]
    return ErrorSplit(
        convention=convention,
        t=np.arange(T, dtype=np.float64),
        e_r=e_r,
        e_m={"x_m": (z - xt)[:, None]},
        e_p=(s * (xt - np.asarray(history.x_p)))[:, None],
        e=(s * (xt - np.asarray(history.x_hat)))[:, None],
        P=np.asarray(history.P, dtype=np.float64)[:, None, None],
        C=np.asarray(history.C, dtype=np.float64)[:, None, None],
        K=np.asarray(history.K, dtype=np.float64),
        phi=float(phi),
    )


def error_split_from_run(
    result: Any,
    model: Any,
    stream: Stream,
    truth_t: ArrayLike,
    truth_states: ArrayLike,
    *,
    commanded: ArrayLike | None = None,
    state_slice: Any = None,
    t0: float | None = None,
    u0: ArrayLike | None = None,
    convention: str = "truth_minus_estimate",
) -> ErrorSplit:
    """Table I errors of a simulated run through :func:`~roboloc.filters.run.run_filter`.

    Parameters
    ----------
    result : FilterResult
    model : StateSpaceModel
        The model the filter ran with (its motion gives the commanded motion, its sensors the
        noise-free measurements).
    stream : Stream
        The measurements the filter processed.
    truth_t, truth_states : array_like, shapes (K,), (K, n)
        Noise-free true states, interpolated to the epochs.
    commanded : array_like, shape (T, len(state_slice)), optional
        The planned trajectory at the epochs; e_r = true minus planned displacement. Without
        it e_r[k] = x[k+1] - f(x[k], u_k, dt_k): the true state minus where the noise-free
        motion model, driven by the commands, takes the previous true state (eq. 7).
    state_slice : slice or index array, optional
        State entries of the split (default all).
    t0, u0 :
        As given to ``run_filter``.
    convention : str
        Sign of e_p and e.
    """
    s = _conv(convention)
    sched = run_schedule(model, stream)
    te = sched.t
    T = te.shape[0]
    rt = np.asarray(result.t, dtype=np.float64)
    if rt.shape != te.shape or not np.array_equal(rt, te):
        raise DataError(
            f"result: its {rt.shape[0]} epochs do not match the stream's {te.shape[0]} epochs; "
            "pass the stream the filter ran on"
        )
    tt = np.asarray(truth_t, dtype=np.float64)
    X = np.asarray(truth_states, dtype=np.float64)
    n = model.dim
    if X.ndim != 2 or X.shape != (tt.shape[0], n):
        raise ShapeError(f"truth_states: expected shape ({tt.shape[0]}, {n}), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise DataError("truth_states: contains non-finite values")
    if tt[0] > te[0] or tt[-1] < te[-1]:
        raise DataError(
            f"truth_t spans [{tt[0]:.6f}, {tt[-1]:.6f}] s but the run spans "
            f"[{te[0]:.6f}, {te[-1]:.6f}] s; the truth must cover every epoch"
        )
    ang = tuple(getattr(model.motion, "angle_indices", ()) or ())
    Xe = interpolate_states(te, tt, X, ang)
    idx = np.atleast_1d(np.arange(n)[slice(None) if state_slice is None else state_slice])

    def diff(a: Array, b: Array) -> Array:
        dd = a - b
        if ang:
            dd[:, list(ang)] = (dd[:, list(ang)] + np.pi) % (2 * np.pi) - np.pi
        return dd

    if commanded is not None:
        c = _arr2(commanded, "commanded", T)
        if c.shape[1] != idx.size:
            raise ShapeError(f"commanded: expected {idx.size} columns, got {c.shape[1]}")
        e_r = np.diff(Xe[:, idx], axis=0) - np.diff(c, axis=0)
    else:
        pred = _motion_predictions(model, sched, Xe, u0)
        e_r = diff(Xe[1:], pred)[:, idx].reshape(-1, idx.size)
    e_m = _measurement_errors(model, sched, Xe)
    e_p = s * diff(Xe, np.asarray(result.mean_pred))[:, idx]
    e = s * diff(Xe, np.asarray(result.mean))[:, idx]
    return ErrorSplit(
        convention=convention,
        t=te.copy(),
        e_r=e_r,
        e_m=e_m,
        e_p=e_p,
        e=e,
        P=np.asarray(result.cov_pred)[:, idx][:, :, idx],
        C=np.asarray(result.cov)[:, idx][:, :, idx],
    )


def _compiled(name: str) -> Any:
    """A loop of :mod:`roboloc.eval._compiled` (imported on first use)."""
    from roboloc.eval import _compiled as mod

    return getattr(mod, name)


def _motion_predictions(model: Any, sched: Any, Xe: Array, u0: ArrayLike | None) -> Array:
    """f(x_{k-1}, u_k, dt_k) at the true states for k = 1..T-1, (T - 1, n): compiled when the
    motion has a compiled form, else the model's ``f`` epoch by epoch."""
    T, n = Xe.shape
    te = sched.t
    specs = _specs(model)
    if specs is not None and T > 1:
        motion_predictions = _compiled("motion_predictions")
        ms = specs[0]
        nu = int(ms.n_control)
        u_first = np.zeros(0) if u0 is None or nu == 0 else np.asarray(u0, dtype=np.float64)
        ok = motion_predictions is not None and u_first.shape[0] in (0, nu)
        if ok and nu and sched.ctrl_u.shape[0]:
            ok = bool(np.all(sched.ctrl_dim == nu))
        if ok:
            cu = np.zeros((max(sched.ctrl_u.shape[0], 1), max(nu, 1)))
            if nu and sched.ctrl_u.shape[0]:
                cu[: sched.ctrl_u.shape[0], :nu] = sched.ctrl_u[:, :nu]
            out = np.empty((T - 1, n))
            motion_predictions(
                int(ms.kind),
                np.ascontiguousarray(ms.params),
                nu,
                te,
                np.ascontiguousarray(Xe),
                sched.ctrl_row,
                cu,
                np.ascontiguousarray(u_first),
                out,
            )
            return out
    held = _held_controls(sched, u0)
    rows = [
        np.asarray(model.motion.f(Xe[k - 1], held[k], float(te[k] - te[k - 1])), dtype=np.float64)
        for k in range(1, T)
    ]
    return np.asarray(rows, dtype=np.float64).reshape(T - 1, n)


def _measurement_errors(model: Any, sched: Any, Xe: Array) -> dict[str, Array]:
    """e_m = z - h(x) (or the sensor's ``residual``) at the true state of each update, per
    sensor in order of first update: compiled for sensors with a compiled form and no residual
    function, else the model's ``h`` update by update."""
    us = sched.upd_sensor
    if us.size == 0:
        return {}
    specs = _specs(model)
    sspecs = specs[1] if specs is not None else {}
    measurement_predictions = _compiled("measurement_predictions")
    ep = sched.upd_epoch
    codes, first = np.unique(us, return_index=True)
    out: dict[str, Array] = {}
    for c in codes[np.argsort(first, kind="stable")].tolist():
        name = sched.sensor_names[c]
        sensor = model.sensors[name]
        m = int(sched.sensor_dims[c])
        sel = np.flatnonzero(us == c)
        z = sched.upd_z[sel, :m]
        rows = ep[sel]
        res = getattr(sensor, "residual", None)
        spec = sspecs.get(name)
        if spec is not None and not callable(res) and measurement_predictions is not None:
            zhat = np.empty((sel.size, m))
            measurement_predictions(
                int(spec.kind), np.ascontiguousarray(spec.params), Xe, rows, zhat
            )
            out[name] = z - zhat
            continue
        errs = []
        for i, k in enumerate(rows.tolist()):
            zh = np.atleast_1d(np.asarray(sensor.h(Xe[k]), dtype=np.float64))
            errs.append(np.asarray(res(z[i], zh)) if callable(res) else z[i] - zh)
        out[name] = np.asarray(errs, dtype=np.float64).reshape(sel.size, -1)
    return out
