"""Weighted least-squares positions from ranges and range differences (Gauss-Newton).

:func:`multilaterate` fixes a position from UWB ranges, :func:`multilaterate_tdoa` from
range differences (TDOA). Both start from a closed-form or centroid guess, minimise the
weighted squared residuals by Gauss-Newton with step halving and return the Cramer-Rao
covariance (J^T W J)^-1 at the solution. :mod:`roboloc.pipeline.prior` uses them for the
prior of a run.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.belief import Gaussian
from roboloc.errors import ModelError, ObservabilityError
from roboloc.models.sensors import anchors_layout_check

__all__ = ["multilaterate", "multilaterate_many", "multilaterate_tdoa", "ranges_and_directions"]

Array = NDArray[np.float64]


def _geometry(anchors: ArrayLike, dims: int, tag_height: float) -> tuple[Array, Array]:
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (2, 3) or a.shape[1] < dims:
        raise ModelError(f"anchors: expected shape (K, {dims}) or (K, 3), got {a.shape}")
    dz = np.zeros(a.shape[0]) if a.shape[1] == dims else tag_height - a[:, 2]
    return a[:, :dims], dz


def ranges_and_directions(p: Array, anchors: Array, dz: Array) -> tuple[Array, Array]:
    """Distances from ``p`` (dims,) to ``anchors`` (K, dims) with the height offsets ``dz``
    (K,) of 2-D positions below 3-D anchors, and their gradients d distance / d p (K, dims),
    the unit vectors from each anchor (a zero distance gives a zero row). The Jacobian of the
    range model and, differenced, of the TDOA model, for every least-squares fit here and for
    the prior's gain (:mod:`roboloc.pipeline.prior`). ``p`` of shape (P, 1, dims): P
    positions at once, (P, K) distances and (P, K, dims) gradients
    (:func:`multilaterate_many`)."""
    d = p - anchors
    dist = np.sqrt(np.sum(d * d, axis=-1) + dz**2)
    return dist, d / np.maximum(dist, 1e-12)[..., None]


def _linear_start(A: Array, rg: Array, dz: Array) -> Array:
    """The linear least-squares position of the differenced squared ranges ``rg`` (bias
    removed): |p|^2 - 2 a_i.p + |a_i|^2 + dz_i^2 = rg_i^2, differenced against the mean
    equation, is linear in p (the start of :func:`multilaterate`)."""
    c = rg**2 - dz**2 - np.sum(A**2, axis=1)
    M = -2.0 * (A - A.mean(axis=0))
    return np.asarray(np.linalg.lstsq(M, c - c.mean(), rcond=None)[0], dtype=np.float64)


def _gauss_newton(
    resid_jac: Any, x0: Array, w: Array, max_iter: int, tol: float
) -> tuple[Array, Array]:
    """Minimise sum w_i r_i(x)^2 by Gauss-Newton with step halving; returns (x, J at x)."""
    x = np.asarray(x0, dtype=np.float64).copy()
    r, J = resid_jac(x)
    cost = float(np.sum(w * r * r))
    for _ in range(max_iter):
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        try:
            step = -np.linalg.solve(A + 1e-12 * np.trace(A) * np.eye(x.size), g)
        except np.linalg.LinAlgError:
            raise ObservabilityError(
                "multilateration: singular normal equations; the anchors seen do not fix "
                "the position (add anchors or a longer prior.window)"
            ) from None
        lam = 1.0
        while True:
            xn = x + lam * step
            rn, Jn = resid_jac(xn)
            cn = float(np.sum(w * rn * rn))
            if cn <= cost or lam < 1e-6:
                break
            lam *= 0.5
        done = float(np.linalg.norm(lam * step)) <= tol * (1.0 + float(np.linalg.norm(x)))
        x, r, J, cost = xn, rn, Jn, cn
        if done:
            break
    return x, J


def multilaterate(
    anchors: ArrayLike,
    ranges: ArrayLike,
    sigma: ArrayLike = 0.1,
    *,
    dims: int = 2,
    tag_height: float = 0.0,
    bias: ArrayLike = 0.0,
    x0: ArrayLike | None = None,
    max_iter: int = 50,
    tol: float = 1e-13,
) -> Gaussian:
    """Weighted least-squares position from ranges, by Gauss-Newton.

    Minimises sum_i ((|p - a_i| + bias_i - r_i) / sigma_i)^2 over the position p (dims,);
    with 2-D p and 3-D anchors the tag is at height ``tag_height``. The start is the linear
    least-squares solution of the differenced squared ranges (|p - a_i|^2 - |p - a_0|^2 is
    linear in p) and the covariance is the Gauss-Newton (Cramer-Rao) one, (J^T W J)^-1 at the
    solution, W = diag(sigma^-2).

    Parameters
    ----------
    anchors : array_like (K, 2) or (K, 3)
        Anchor of each range (m); repeated anchors (several ranges of a still robot) are fine.
    ranges : array_like (K,)
        Measured ranges (m).
    sigma, bias : float or array_like (K,)
        Range error standard deviation and known bias (m).
    dims : {2, 3}
    tag_height : float
        m, for 2-D positions with 3-D anchors.
    x0 : array_like (dims,), optional
        Starting point instead of the linear solution.

    Returns
    -------
    Gaussian
        Position estimate (dims,) and covariance (dims, dims) (m^2).

    Raises
    ------
    ObservabilityError
        Fewer than dims + 1 distinct anchors, or all on a line (2-D) / plane (3-D).
    """
    A, dz = _geometry(anchors, dims, tag_height)
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    K = A.shape[0]
    if r.shape[0] != K:
        raise ModelError(f"ranges: expected {K} values (one per anchor row), got {r.shape[0]}")
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (K,))
    b = np.broadcast_to(np.asarray(bias, dtype=np.float64), (K,))
    uniq = np.unique(A, axis=0)
    anchors_layout_check(uniq, dims, "range")
    rg = r - b
    if x0 is None:
        start = _linear_start(A, rg, dz)
    else:
        start = np.asarray(x0, dtype=np.float64).reshape(dims)

    def rj(p: Array) -> tuple[Array, Array]:
        rng_, J = ranges_and_directions(p, A, dz)
        return rng_ - rg, J

    w = 1.0 / s**2
    p, J = _gauss_newton(rj, start, w, max_iter, tol)
    cov = np.linalg.inv(J.T @ (w[:, None] * J))
    return Gaussian(p, 0.5 * (cov + cov.T))


def multilaterate_many(
    anchors: ArrayLike,
    ranges: ArrayLike,
    sigma: ArrayLike,
    masks: ArrayLike,
    starts: ArrayLike,
    *,
    dims: int = 2,
    tag_height: float = 0.0,
    bias: ArrayLike = 0.0,
    max_iter: int = 50,
    tol: float = 1e-13,
) -> tuple[Array, NDArray[np.bool_]]:
    """:func:`multilaterate`'s Gauss-Newton on many problems at once: problem p fits the rows
    ``masks[p]`` of one set of ranges from ``starts[p]``, the same iteration (step halving,
    stopping rule, the 1e-12 trace regularisation) vectorised over the problems.

    Parameters
    ----------
    anchors, ranges, sigma, bias, dims, tag_height, max_iter, tol :
        As :func:`multilaterate`, for all K rows.
    masks : array_like of bool, shape (P, K)
        The rows of each problem.
    starts : array_like, shape (P, dims)
        The start of each problem; a row of NaN: :func:`multilaterate`'s linear start on the
        problem's rows.

    Returns
    -------
    X : ndarray, shape (P, dims)
        The solutions (NaN where ``ok`` is False).
    ok : ndarray of bool, shape (P,)
        False where the problem's normal equations were singular or its solution is not
        finite (:func:`multilaterate` raises :class:`ObservabilityError` or returns a
        non-finite mean there). The anchor layout of each problem is the caller's to check
        (``anchors_layout_check``).
    """
    A, dz = _geometry(anchors, dims, tag_height)
    K = A.shape[0]
    r = np.asarray(ranges, dtype=np.float64).reshape(K)
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (K,))
    b = np.broadcast_to(np.asarray(bias, dtype=np.float64), (K,))
    M = np.asarray(masks, dtype=bool)
    X = np.array(starts, dtype=np.float64).reshape(M.shape[0], dims)
    if M.shape != (X.shape[0], K):
        raise ModelError(f"masks: expected shape ({X.shape[0]}, {K}), got {M.shape}")
    rg = r - b
    for p in np.flatnonzero(np.any(~np.isfinite(X), axis=1)).tolist():
        m = M[p]
        X[p] = _linear_start(A[m], rg[m], dz[m])
    W = M * (1.0 / s**2)[None, :]

    def rj(x: Array) -> tuple[Array, Array]:
        dist, J = ranges_and_directions(x[:, None, :], A, dz)
        return dist - rg[None, :], J

    ok = np.all(np.isfinite(X), axis=1)
    res, J = rj(X)
    cost = np.sum(W * res * res, axis=1)
    live = ok.copy()
    eye = np.eye(dims)
    for _ in range(max_iter):
        idx = np.flatnonzero(live)
        if idx.size == 0:
            break
        Wi, Ji, ri = W[idx], J[idx], res[idx]
        H = np.einsum("pk,pki,pkj->pij", Wi, Ji, Ji)
        g = np.einsum("pk,pki,pk->pi", Wi, Ji, ri)
        H = H + (1e-12 * np.trace(H, axis1=1, axis2=2))[:, None, None] * eye
        step = np.full((idx.size, dims), np.nan)
        sing = np.abs(np.linalg.det(H)) <= 0.0
        good = ~sing
        if np.any(good):
            try:
                step[good] = -np.linalg.solve(H[good], g[good][:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:  # one of them singular: solve them one by one
                for q in np.flatnonzero(good).tolist():
                    try:
                        step[q] = -np.linalg.solve(H[q], g[q])
                    except np.linalg.LinAlgError:
                        good[q] = False
        ok[idx[~good]] = False
        live[idx[~good]] = False
        idx, step, x = idx[good], step[good], X[idx[good]]
        lam = np.ones(idx.size)
        xn = x.copy()
        rn, Jn = res[idx].copy(), J[idx].copy()
        cn = cost[idx].copy()
        todo = np.ones(idx.size, dtype=bool)
        while np.any(todo):
            t = np.flatnonzero(todo)
            xt = x[t] + lam[t, None] * step[t]
            rt, Jt = rj(xt)
            ct = np.sum(W[idx[t]] * rt * rt, axis=1)
            take = (ct <= cost[idx[t]]) | (lam[t] < 1e-6)
            tk = t[take]
            xn[tk], rn[tk], Jn[tk], cn[tk] = xt[take], rt[take], Jt[take], ct[take]
            todo[tk] = False
            lam[t[~take]] *= 0.5
        done = np.linalg.norm(lam[:, None] * step, axis=1) <= tol * (
            1.0 + np.linalg.norm(x, axis=1)
        )
        X[idx], res[idx], J[idx], cost[idx] = xn, rn, Jn, cn
        live[idx[done]] = False
    ok &= np.all(np.isfinite(X), axis=1)
    X[~ok] = np.nan
    return X, ok


def multilaterate_tdoa(
    anchors_a: ArrayLike,
    anchors_b: ArrayLike,
    tdoa: ArrayLike,
    sigma: ArrayLike = 0.1,
    *,
    dims: int = 2,
    tag_height: float = 0.0,
    bias: ArrayLike = 0.0,
    x0: ArrayLike | None = None,
    max_iter: int = 100,
    tol: float = 1e-13,
) -> Gaussian:
    """Weighted least-squares position from range differences (TDOA), by Gauss-Newton.

    Minimises sum_i ((|p - b_i| - |p - a_i| + bias_i - z_i) / sigma_i)^2 (the log's
    ``tdoa_m = |p - b| - |p - a|``), starting at the centroid of the anchors (or ``x0``);
    covariance (J^T W J)^-1 with J_i = u_b - u_a.

    Raises
    ------
    ObservabilityError
        Fewer than dims + 2 distinct anchors or a degenerate layout.
    """
    A, dza = _geometry(anchors_a, dims, tag_height)
    B, dzb = _geometry(anchors_b, dims, tag_height)
    z = np.asarray(tdoa, dtype=np.float64).reshape(-1)
    K = A.shape[0]
    if B.shape[0] != K or z.shape[0] != K:
        raise ModelError(f"anchors_b, tdoa: expected {K} rows like anchors_a")
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (K,))
    b = np.broadcast_to(np.asarray(bias, dtype=np.float64), (K,))
    uniq = np.unique(np.vstack([A, B]), axis=0)
    anchors_layout_check(uniq, dims, "tdoa")
    zg = z - b
    start = uniq.mean(axis=0) if x0 is None else np.asarray(x0, dtype=np.float64).reshape(dims)

    def rj(p: Array) -> tuple[Array, Array]:
        ra, ua = ranges_and_directions(p, A, dza)
        rb, ub = ranges_and_directions(p, B, dzb)
        return rb - ra - zg, ub - ua

    w = 1.0 / s**2
    p, J = _gauss_newton(rj, start, w, max_iter, tol)
    cov = np.linalg.inv(J.T @ (w[:, None] * J))
    return Gaussian(p, 0.5 * (cov + cov.T))
