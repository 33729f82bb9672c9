"""The prior of a run: where it starts.

:func:`position_prior` gives the position belief (dims,) from ``prior.kind``: a given
position, the first QR fix, or Gauss-Newton multilateration
(:func:`~roboloc.filters.lsq.multilaterate`, :func:`~roboloc.filters.lsq.multilaterate_tdoa`)
on the ranges / TDOA of the first ``prior.window`` seconds. :func:`full_prior` extends it to
the whole state by state name (velocities, heading, biases); for the 3-D inertial state
:func:`attitude_prior` levels the attitude on the accelerometer and moves the position from
the antenna to the body origin.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.errors import ConfigError, ObservabilityError
from roboloc.filters.lsq import (
    multilaterate,
    multilaterate_many,
    multilaterate_tdoa,
    ranges_and_directions,
)
from roboloc.models.inertial3d import GRAVITY, so3_exp, so3_log
from roboloc.models.sensors import anchors_layout_check
from roboloc.pipeline.build import BuildContext, lever_arm

__all__ = [
    "HEADING_UNKNOWN",
    "PLAUSIBLE_DCOST",
    "BiasCoupling",
    "attitude_prior",
    "first_window",
    "full_prior",
    "heading_from_imu",
    "heading_from_imu_3d",
    "heading_from_odometry",
    "imu_starts_at_rest",
    "position_prior",
    "range_hypotheses",
]

Array = NDArray[np.float64]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BiasCoupling:
    """How a multilateration prior's position error depends on the biases of what it was
    solved from: e_p = gain @ (db + v), db the rows' bias errors (true minus assumed), v
    their noise.

    Attributes
    ----------
    keys : tuple of str
        The bias key of each measurement row (anchor id, TDOA pair ``a-b``).
    gain : ndarray (dims, K)
        The weighted least-squares gain (J' W J)^-1 J' W at the solution, W = diag(sigma^-2).
    """

    keys: tuple[str, ...]
    gain: Array


def _wls_gain(J: Array, s: Array) -> Array:
    """(J' W J)^-1 J' W, W = diag(s^-2): d solution / d rows of a weighted least squares."""
    w = 1.0 / np.asarray(s, dtype=np.float64) ** 2
    info = J.T @ (w[:, None] * J)
    return np.asarray(np.linalg.solve(info, J.T * w[None, :]), dtype=np.float64)


def _height_offsets(A: Array, d: int, th: float) -> Array:
    """Height of a 2-D position (tag at ``th``) above each 3-D anchor; zeros otherwise."""
    return np.zeros(A.shape[0]) if A.shape[1] == d else th - A[:, 2]


def _range_jacobian(x: Array, A: Array, d: int, th: float) -> Array:
    """d range / d position (K, dims) at ``x`` (2-D positions with 3-D anchors at ``th``)."""
    return ranges_and_directions(x, A[:, :d], _height_offsets(A, d, th))[1]


def _tdoa_jacobian(x: Array, A: Array, B: Array, d: int, th: float) -> Array:
    """d (|p - b| - |p - a|) / d position (K, dims) at ``x``."""
    return _range_jacobian(x, B, d, th) - _range_jacobian(x, A, d, th)


def first_window(t: Array, keys: list[str], need: int, window: float) -> Array:
    """Row mask of the prior window: [t0, t0 + window], extended until ``need`` keys seen."""
    t0 = float(t[0])
    seen: set[str] = set()
    t_need = math.inf
    for ti, k in zip(t.tolist(), keys, strict=True):
        seen.add(k)
        if len(seen) >= need:
            t_need = ti
            break
    t_end = max(t0 + window, t_need if math.isfinite(t_need) else t0 + window)
    return np.asarray(t <= t_end)


def _reduce(mask: Array, keys: list[str], z: Array, how: str) -> tuple[list[int], Array]:
    """Rows of the window (``none``) or one row per key with the key's median (``median``)."""
    idx = np.flatnonzero(mask)
    if how == "none":
        return idx.tolist(), z[idx]
    first: dict[str, int] = {}
    for i in idx.tolist():
        first.setdefault(keys[i], i)
    rows = list(first.values())
    ka = np.asarray(keys, dtype=object)
    med = np.array([np.median(z[idx][ka[idx] == keys[i]]) for i in rows])
    return rows, med


def position_prior(
    kind: str, ctx: BuildContext, models: dict[str, Any]
) -> tuple[Gaussian, str, float, BiasCoupling | None]:
    """Prior of the position (dims,), the resolved kind, the time of the data it used, and
    (multilateration on 2-D ranges or on TDOA; not the 3-D hypotheses of
    :func:`range_hypotheses`) how its error depends on the biases of the rows it was solved
    from, for :func:`full_prior`.

    ``auto``: ``given`` with ``prior.position``, else multilateration with ranges / TDOA,
    else the first QR fix.

    The covariance returned here is that of the measurement noise only, with the biases at
    their assumed values (the noise means); :func:`full_prior` adds what the run's bias
    states' prior uncertainty puts on the position, and the cross-covariance.

    Raises
    ------
    ConfigError
        No way to choose a prior, or the chosen kind's sensor is not selected.
    ObservabilityError
        The anchors of the prior window do not fix the position.
    """
    cfg, log, d, sensors = ctx.cfg, ctx.log, ctx.dims, ctx.sensors
    p = cfg.prior
    anchors = ctx.anchors
    if kind == "auto":
        if p.position is not None:
            kind = "given"
        elif "uwb_range" in sensors or "uwb_tdoa" in sensors:
            kind = "multilateration"
        elif "qr" in sensors:
            kind = "qr"
        else:
            raise ConfigError(
                "prior.kind: cannot choose a prior automatically without uwb_range / uwb_tdoa "
                "/ qr in the sensors; set prior.kind = 'given' and prior.position"
            )
    if kind == "given":
        if p.position is None:
            raise ConfigError("prior.position: required by prior.kind = 'given'")
        if len(p.position) != d:
            raise ConfigError(
                f"prior.position: expected {d} values for dims = {d}, got {list(p.position)}"
            )
        return (
            Gaussian(np.asarray(p.position, float), p.position_sigma**2 * np.eye(d)),
            kind,
            math.nan,
            None,
        )
    if kind == "qr":
        if "qr" not in sensors:
            raise ConfigError(f"prior.kind: 'qr' needs 'qr' in sensors (selected: {list(sensors)})")
        df = log.tables["qr"]
        fix = np.array([float(df[c].iloc[0]) for c in ["x", "y", "z"][:d]])
        qs = float(models["qr"].sigma)
        return Gaussian(fix, p.inflate * qs**2 * np.eye(d)), kind, float(df["t"].iloc[0]), None
    if kind != "multilateration":  # pragma: no cover - schema restricts
        raise ConfigError(f"prior.kind: unknown {kind!r}")
    if "uwb_range" in sensors and p.hypotheses and d == 3:
        g, t_used = range_hypotheses(ctx)
        return Gaussian(g.mean, p.inflate * g.cov), kind, t_used, None
    if "uwb_range" in sensors:
        df = log.tables["uwb_range"]
        t = df["t"].to_numpy(np.float64)
        ids = df["anchor_id"].astype(str).tolist()
        mask = first_window(t, ids, d + 1, p.window)
        rows, z = _reduce(mask, ids, df["range_m"].to_numpy(np.float64), p.reduce)
        fams = [ctx.noise.of("uwb_range", ids[i]) for i in rows]
        A = np.stack([anchors[ids[i]] for i in rows])
        sig = np.array([math.sqrt(float(f.var)) for f in fams])
        g = multilaterate(
            A,
            z,
            sig,
            dims=d,
            tag_height=ctx.tag_height,
            bias=np.array([float(f.mean) for f in fams]),
        )
        gain = _wls_gain(_range_jacobian(g.mean, A, d, ctx.tag_height), sig)
        coupling = BiasCoupling(tuple(ids[i] for i in rows), gain)
        return Gaussian(g.mean, p.inflate * g.cov), kind, float(t[mask][-1]), coupling
    if "uwb_tdoa" in sensors:
        df = log.tables["uwb_tdoa"]
        t = df["t"].to_numpy(np.float64)
        pa = df["anchor_a"].astype(str).tolist()
        pb = df["anchor_b"].astype(str).tolist()
        keys = [f"{a}-{b}" for a, b in zip(pa, pb, strict=True)]
        mask = first_window(t, keys, d + 1, p.window)
        rows, z = _reduce(mask, keys, df["tdoa_m"].to_numpy(np.float64), p.reduce)
        fams = [ctx.noise.of("uwb_tdoa", keys[i]) for i in rows]
        Aa = np.stack([anchors[pa[i]] for i in rows])
        Ab = np.stack([anchors[pb[i]] for i in rows])
        sig = np.array([math.sqrt(float(f.var)) for f in fams])
        g = multilaterate_tdoa(
            Aa,
            Ab,
            z,
            sig,
            dims=d,
            tag_height=ctx.tag_height,
            bias=np.array([float(f.mean) for f in fams]),
        )
        gain = _wls_gain(_tdoa_jacobian(g.mean, Aa, Ab, d, ctx.tag_height), sig)
        coupling = BiasCoupling(tuple(keys[i] for i in rows), gain)
        return Gaussian(g.mean, p.inflate * g.cov), kind, float(t[mask][-1]), coupling
    raise ConfigError(
        f"prior.kind: 'multilateration' needs uwb_range or uwb_tdoa in sensors ({list(sensors)})"
    )


#: Cost margin (chi-square, 2 dof, 99.9 %) within which a multilateration hypothesis stays
#: plausible next to the best one; plausible hypotheses all enter the prior's covariance.
PLAUSIBLE_DCOST = 13.8


def _starts(A: Array, d: int, tag_height: float) -> list[Array]:
    """Gauss-Newton starts: the anchors' centroid, and (3-D) the centroid moved 2 m below the
    lowest and above the highest anchor and to the tag height (both sides of the anchors)."""
    c = A[:, :d].mean(axis=0)
    out = [c.copy()]
    if d == 3:
        for z in (A[:, 2].min() - 2.0, A[:, 2].max() + 2.0, tag_height):
            q = c.copy()
            q[2] = z
            out.append(q)
    return out


#: Normalised residual beyond which a range is treated as an outlier (NLOS, multipath) by the
#: truncated least squares of the prior: it is left out of the fit and costs TRUNC^2.
TRUNC = 3.0


#: Hypotheses kept from the first window.
MAX_HYPOTHESES = 4
#: Anchor subsets tried for the starts (all subsets of >= dims + 1 anchors up to this many
#: anchors in the window; beyond it, the full set and the leave-one-out / leave-two-out sets).
MAX_SUBSET_ANCHORS = 10


def _subset_starts(
    A: Array, r: Array, s: Array, b: Array, keys: list[str], d: int, th: float
) -> list[Array]:
    """Starts for the truncated fits: a multilateration on every subset of >= dims + 1
    anchors of the window (so a solution that leaves the NLOS anchors out is among them),
    each from :func:`_starts` and the linear start, all in one vectorised Gauss-Newton
    (:func:`~roboloc.filters.lsq.multilaterate_many`; one :func:`multilaterate` per subset
    and start took 1.6 s of a two_floor run's 2.0 s prior)."""
    uniq = list(dict.fromkeys(keys))
    ka = np.asarray(keys, dtype=object)
    n = len(uniq)
    if n <= MAX_SUBSET_ANCHORS:
        subsets = [c for k in range(d + 1, n + 1) for c in itertools.combinations(uniq, k)]
    else:
        subsets = [tuple(uniq)]
        subsets += [c for k in (n - 1, n - 2) for c in itertools.combinations(uniq, k)]
    masks: list[NDArray[np.bool_]] = []
    x0s: list[Array] = []
    for sub in subsets:
        m = np.isin(ka, sub)
        try:
            anchors_layout_check(np.unique(A[m][:, :d], axis=0), d, "range")
        except ObservabilityError:
            continue
        for x0 in [np.full(d, np.nan), *_starts(A[m], d, th)]:
            masks.append(m)
            x0s.append(x0)
    out: list[Array] = []
    if not masks:
        return out
    X, ok = multilaterate_many(
        A, r, s, np.array(masks), np.array(x0s), dims=d, tag_height=th, bias=b, tol=START_TOL
    )
    for x in X[ok]:  # in the order of the subsets and their starts, as one by one
        if not out or np.min(np.linalg.norm(np.asarray(out) - x, axis=1)) > 0.05:
            out.append(x)
    return out


#: Relative step at which a start's multilateration stops (``multilaterate``'s default is
#: 1e-13): a start is only where :func:`_fit` begins, and two starts within 0.05 m are one, so
#: it needs no more digits (on two_floor's eight anchors the ~800 start fits took 30-60
#: Gauss-Newton evaluations each at 1e-13).
START_TOL = 1e-8


def _resid(x: Array, A: Array, r: Array, s: Array, b: Array, d: int, th: float) -> Array:
    dist = ranges_and_directions(x, A[:, :d], _height_offsets(A, d, th))[0]
    return np.asarray((dist + b - r) / s)


def _gn(
    x: Array,
    A: Array,
    r: Array,
    s: Array,
    b: Array,
    d: int,
    th: float,
    height: tuple[float, float] | None,
) -> tuple[Array, Array] | None:
    """Gauss-Newton on ranges (+ a height reading in 3-D) from ``x``; (x, information)."""
    dz = _height_offsets(A, d, th)
    Ad = A[:, :d]
    info = np.eye(d)
    for _ in range(50):
        dist, u = ranges_and_directions(x, Ad, dz)
        J = u / s[:, None]
        res = (dist + b - r) / s
        if height is not None and d == 3:
            row = np.zeros((1, 3))
            row[0, 2] = 1.0 / height[1]
            J = np.vstack([J, row])
            res = np.concatenate([res, [(x[2] - height[0]) / height[1]]])
        info = J.T @ J
        if np.linalg.cond(info) > 1e12:
            return None
        step = np.linalg.solve(info, -J.T @ res)
        n = float(np.linalg.norm(step))
        if n > 2.0:  # damp long steps (far starts)
            step *= 2.0 / n
        x = x + step
        if n < 1e-10:
            break
    return x, info


def _fit(
    A: Array,
    r: Array,
    s: Array,
    b: Array,
    d: int,
    th: float,
    x0: Array,
    height: tuple[float, float] | None = None,
    keys: list[str] | None = None,
) -> tuple[Gaussian, float] | None:
    """Truncated least squares from ``x0``: Gauss-Newton, then ranges whose normalised
    residual exceeds :data:`TRUNC` are left out and the fit repeated (while ``dims + 1``
    anchors remain). Cost: sum min(res^2, TRUNC^2) over every range (+ the height term);
    None when the measurements do not fix the position."""
    x = np.asarray(x0, dtype=np.float64).copy()
    key_arr = np.asarray(keys if keys is not None else [""] * r.size, dtype=object)
    use = np.abs(_resid(x, A, r, s, b, d, th)) <= TRUNC  # outliers as seen from the start
    if keys is None or len(set(key_arr[use].tolist())) < d + 1:
        use = np.ones(r.size, dtype=bool)
    out = None
    for _ in range(6):
        if keys is not None and len(set(key_arr[use].tolist())) < d + 1:
            break
        g = _gn(x, A[use], r[use], s[use], b[use], d, th, height)
        if g is None:
            break
        x, info = g
        out = (x, info)
        res = _resid(x, A, r, s, b, d, th)
        new = np.abs(res) <= TRUNC
        if keys is not None and len(set(key_arr[new].tolist())) < d + 1:
            break
        if np.array_equal(new, use):
            break
        use = new
    if out is None:
        return None
    x, info = out
    res = _resid(x, A, r, s, b, d, th)
    cost = float(np.sum(np.minimum(res**2, TRUNC**2)))
    if height is not None and d == 3:
        cost += ((x[2] - height[0]) / height[1]) ** 2
    return Gaussian(x, np.asarray(np.linalg.inv(info), dtype=np.float64)), cost


#: m: a barometer whose first readings (less the configured bias) lie further than this
#: outside the anchors' height span measures height on another datum (above sea level, above
#: the pressure at power-on); an anchor constellation does not cover a tag that far off it.
BARO_DATUM_MARGIN = 10.0


def _baro_first(ctx: BuildContext, t0: float) -> tuple[float, int] | None:
    """The median of the barometer's readings in [t0, t0 + ``prior.window``] (at least the
    first 10 from t0) and their count; None without readings."""
    df = ctx.log.tables.get("baro")
    if df is None or df.shape[0] == 0 or "height_m" not in df.columns:
        return None
    t = df["t"].to_numpy(np.float64)
    h = df["height_m"].to_numpy(np.float64)
    ok = np.isfinite(h) & (t >= t0 - START_TOL)
    t, h = t[ok], h[ok]
    if h.size == 0:
        return None
    k = max(int(np.count_nonzero(t <= t0 + float(ctx.cfg.prior.window))), min(10, h.size))
    return float(np.median(h[:k])), k


def baro_datum_refuted(ctx: BuildContext) -> str | None:
    """Why the barometer's datum is not the anchors' frame, or None when it may be.

    Refuted when the median of its first readings (:func:`_baro_first`), less the configured
    bias, lies more than :data:`BARO_DATUM_MARGIN` outside the height span of the anchors.
    Such a barometer is left out of the multilateration prior and, with its offset state
    (``bias.baro``), starts that state from the data (:func:`full_prior`).
    """
    if ctx.dims != 3 or "baro" not in ctx.sensors or "baro" not in ctx.noise.family:
        return None
    z = [float(a[2]) for a in ctx.anchors.values() if np.asarray(a).size >= 3]
    if not z:
        return None
    df = ctx.log.tables.get("baro")
    if df is None or df.shape[0] == 0:
        return None
    first = _baro_first(ctx, float(df["t"].iloc[0]))
    if first is None:
        return None
    h = first[0] - float(ctx.noise.family["baro"].mean)
    lo, hi = min(z) - BARO_DATUM_MARGIN, max(z) + BARO_DATUM_MARGIN
    if lo <= h <= hi:
        return None
    return (
        f"its first readings ({h:.3f} m less the configured bias) lie outside the anchors' "
        f"heights {min(z):.2f} .. {max(z):.2f} m +- {BARO_DATUM_MARGIN:g} m"
    )


def _baro_height(ctx: BuildContext, t_lo: float, t_hi: float) -> tuple[float, float] | None:
    """Mean barometer height in [t_lo, t_hi] less the configured bias, and the sigma of that
    mean under the configured noise (None: not 3-D, no barometer or no reading). The caller
    leaves out a barometer on another datum (:func:`baro_datum_refuted`)."""
    if ctx.dims != 3 or "baro" not in ctx.sensors:
        return None
    df = ctx.log.tables["baro"]
    tb = df["t"].to_numpy(np.float64)
    w = (tb >= t_lo) & (tb <= t_hi)
    if not np.any(w):
        return None
    fam = ctx.noise.family["baro"]
    h = float(np.mean(df["height_m"].to_numpy(np.float64)[w])) - float(fam.mean)
    # the barometer's offset does not average away: keep one reading's sigma
    return h, math.sqrt(float(fam.var))


def range_hypotheses(ctx: BuildContext) -> tuple[Gaussian, float]:
    """Multilateration prior (3-D ranges) that resolves mirror / height / NLOS ambiguity.

    The first window (``prior.window``, extended until every anchor of the table has been
    seen, at most 1 s past ``window``) is solved on every subset of >= dims + 1 anchors from
    several starts (:func:`_subset_starts`, :func:`_starts`: both sides of the anchors and the
    tag height), each refined by truncated least squares on all its ranges (:func:`_fit`:
    ranges beyond :data:`TRUNC` sigmas are left out and cost TRUNC^2, so NLOS anchors do not
    drag the fix below the floor); with a barometer its mean height (less the configured
    bias, one reading's sigma) is fitted jointly. The :data:`MAX_HYPOTHESES` best distinct
    fits are followed through the next ``prior.prune_window`` seconds in 0.5 s slices --
    re-fitted in each slice from where they stood, so each stays on its side -- and their
    costs summed. The best is the prior mean; every hypothesis within
    :data:`PLAUSIBLE_DCOST` of it enters the covariance as a moment-matched mixture (weights
    exp(-dcost / 2)), so an unresolved ambiguity is covered, not hidden; the Gauss-Newton
    covariance is scaled by the reduced chi-square of the best fit when above 1.

    No :class:`BiasCoupling`: measured on two_floor (EKF, 10 seeds), coupling the best fit's
    position to the kept anchors' bias states cost 35 +- 9 mm (0.329 -> 0.364 m, 8 of 10
    seeds worse; docs/accuracy.md): with the anchors of one floor nearly coplanar the
    height's share of the bias prior is large, and the wider prior let the blocked anchors'
    ranges through the gate before the prune had settled the side.

    Returns
    -------
    (Gaussian, float)
        Position prior (dims,) and the time of the last range of the first window.
    """
    cfg, log, d, th = ctx.cfg, ctx.log, ctx.dims, ctx.tag_height
    p = cfg.prior
    anchors = ctx.anchors
    df = log.tables["uwb_range"]
    t = df["t"].to_numpy(np.float64)
    ids = df["anchor_id"].astype(str).tolist()
    rng_all = df["range_m"].to_numpy(np.float64)
    n_ids = len(set(ids))
    need = d + 1
    m0 = first_window(t, ids, need, p.window)
    t_need_all = first_window(t, ids, n_ids, p.window)
    t_end = float(t[m0][-1])
    if float(t[t_need_all][-1]) <= float(t[0]) + p.window + 1.0:
        m0, t_end = t_need_all, float(t[t_need_all][-1])
    fams = {a: ctx.noise.of("uwb_range", a) for a in set(ids)}
    sig_all = np.array([math.sqrt(float(fams[a].var)) for a in ids])
    bias_all = np.array([float(fams[a].mean) for a in ids])
    A_all = np.stack([anchors[a] for a in ids])

    def rows(mask: Array) -> tuple[Array, Array, Array, Array]:
        rr, zz = _reduce(mask, ids, rng_all, p.reduce)
        return A_all[rr], zz, sig_all[rr], bias_all[rr]

    A, r, s, b = rows(m0)
    t0 = float(t[0])
    use_baro = baro_datum_refuted(ctx) is None  # a barometer on another datum is left out
    hb = _baro_height(ctx, t0, t_end) if use_baro else None
    keys0 = [ids[i] for i in _reduce(m0, ids, rng_all, p.reduce)[0]]
    starts = _subset_starts(A, r, s, b, keys0, d, th)
    cand: list[tuple[Gaussian, float]] = []
    for x0 in starts:
        f = _fit(A, r, s, b, d, th, x0, hb, keys0)
        if f is not None:
            cand.append(f)
    cand.sort(key=lambda f: f[1])
    fits: list[tuple[Gaussian, float]] = []
    for f in cand:  # the MAX_HYPOTHESES best distinct fits
        if all(np.linalg.norm(f[0].mean - g.mean) > 0.3 for g, _ in fits):
            fits.append(f)
        if len(fits) == MAX_HYPOTHESES:
            break
    if not fits:  # the anchors of the window do not fix the position: the plain error
        multilaterate(A, r, s, dims=d, tag_height=th, bias=b)
    cost = np.array([c for _, c in fits])
    pos = [g.mean for g, _ in fits]
    lo = t_end
    while len(fits) > 1 and lo < t_end + p.prune_window - 1e-9:
        hi = min(lo + 0.5, t_end + p.prune_window)
        w = (t > lo) & (t <= hi)
        lo = hi
        if len(set(np.asarray(ids, dtype=object)[w].tolist())) < need:
            continue
        Aw, rw, sw, bw = rows(w)
        hw = _baro_height(ctx, hi - 0.5, hi) if use_baro else None
        kw = [ids[i] for i in _reduce(w, ids, rng_all, p.reduce)[0]]
        for i in range(len(fits)):
            f = _fit(Aw, rw, sw, bw, d, th, pos[i], hw, kw)
            if f is None:
                continue
            pos[i] = f[0].mean
            cost[i] += f[1]
    best = int(np.argmin(cost))
    g_best, c_best = fits[best]
    dof = max(r.size - d, 1)
    scale = max(1.0, c_best / dof)
    dc = cost - cost[best]
    keep = np.flatnonzero(dc <= PLAUSIBLE_DCOST)
    wts = np.exp(-0.5 * dc[keep])
    wts /= wts.sum()
    mean = g_best.mean
    cov = np.zeros((d, d))
    for wi, k in zip(wts.tolist(), keep.tolist(), strict=True):
        e = fits[k][0].mean - mean
        cov += wi * (scale * fits[k][0].cov + np.outer(e, e))
    ctx.extra.setdefault("prior_hypotheses", []).extend(
        {"mean": fits[i][0].mean.tolist(), "cost": float(cost[i])} for i in range(len(fits))
    )
    return Gaussian(mean, 0.5 * (cov + cov.T)), t_end


def attitude_prior(ctx: BuildContext, t0: float) -> Array:
    """Rotation vector (3,) of the start attitude: roll and pitch from the mean specific force
        of the IMU over [t0, t0 + max(prior.window, 1 s)) (the body at rest measures +g along its
        z axis), yaw ``prior.heading`` (or the data's, :func:`heading_from_imu_3d`, when
    ``ctx.extra["heading_from_data"]`` holds it); R = Rz(yaw) Ry(pitch) Rx(roll)."""
    imu = ctx.log.tables["imu"]
    ti = imu["t"].to_numpy(np.float64)
    w = ti < t0 + max(ctx.cfg.prior.window, 1.0)
    if not np.any(w):
        w = np.zeros(ti.size, dtype=bool)
        w[0] = True
    f0 = imu.loc[w, ["ax", "ay", "az"]].to_numpy(np.float64).mean(axis=0)
    roll = math.atan2(f0[1], f0[2])
    pitch = math.atan2(-f0[0], math.hypot(f0[1], f0[2]))
    reg = ctx.extra.get("heading_from_data")
    yaw = float(reg[0]) if reg is not None else ctx.cfg.prior.heading
    Rz = so3_exp(np.array([0.0, 0.0, yaw]))
    Ry = so3_exp(np.array([0.0, pitch, 0.0]))
    Rx = so3_exp(np.array([roll, 0.0, 0.0]))
    return np.asarray(so3_log(Rz @ Ry @ Rx))


HEADING_UNKNOWN = 1.5
"""rad: a ``prior.heading_sigma`` at or above this means "heading unknown"; a planar run with
odometry and ranges then starts from :func:`heading_from_odometry`."""

_HEADING_TRAVEL = 3.0
"""m of odometry travel the heading registration uses (at most 60 s of data)."""

_HEADING_SD_FLOOR = 0.05
"""rad: smallest prior sd of a registered heading (odometry scale / slip over the window)."""


def heading_from_odometry(
    ctx: BuildContext, t0: float, *, travel: float = _HEADING_TRAVEL
) -> tuple[float, float] | None:
    """The start heading (rad) and its sd from the data alone: ranges against dead reckoning.

    Dead reckoning of the ``odometry`` table (v, omega; zero-order hold) from ``t0`` gives the
    path in the start frame, d(t) = int v (cos th(t), sin th(t)) dt, th(t) = int omega dt. The
    start position p0 and heading h0 are then the robust (soft-L1) least-squares fit of every
    range of the window, r_k = |p0 + R(h0) d(t_k) - a_k| + noise mean (the anchor's noise
    mean and sd from the run's noise), over the data until ``travel`` m of odometry travel (at
    most 60 s); started from 36 headings, the best kept. sd = max(3 x the fit's standard
    error, :data:`_HEADING_SD_FLOOR`) -- the odometry's own scale / slip error is not in the
    fit. No ground truth is used. None when the log has no odometry or ranges, the robot does
    not travel 0.5 m, or the fit leaves the heading unresolved (sd > 0.5 rad).
    """
    from scipy.optimize import least_squares

    log = ctx.log
    if "odometry" not in log.tables or "uwb_range" not in log.tables or ctx.dims != 2:
        return None
    od = log.tables["odometry"]
    to = od["t"].to_numpy(np.float64)
    v = od["v"].to_numpy(np.float64)
    w = od["omega"].to_numpy(np.float64)
    keep = to >= t0 - 1e-9
    to, v, w = to[keep], v[keep], w[keep]
    if to.size < 3:
        return None
    dt = np.diff(to)
    th = np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
    step = v[:-1] * dt
    px = np.concatenate([[0.0], np.cumsum(step * np.cos(th[:-1]))])
    py = np.concatenate([[0.0], np.cumsum(step * np.sin(th[:-1]))])
    dist = np.concatenate([[0.0], np.cumsum(np.abs(step))])
    far = np.flatnonzero(dist >= travel)
    t_end = float(to[far[0]]) if far.size else float(to[-1])
    t_end = min(t_end, float(to[0]) + 60.0)
    if float(np.interp(t_end, to, dist)) < 0.5:
        return None
    ur = log.tables["uwb_range"]
    tr = ur["t"].to_numpy(np.float64)
    sel = (tr >= t0 - 1e-9) & (tr <= t_end)
    if np.count_nonzero(sel) < 6:
        return None
    ids = ur["anchor_id"].astype(str).to_numpy()[sel]
    r = ur["range_m"].to_numpy(np.float64)[sel]
    tk = tr[sel]
    anchors = ctx.anchors
    A = np.stack([np.asarray(anchors[a], dtype=np.float64) for a in ids])
    fams = {a: ctx.noise.of("uwb_range", a) for a in set(ids.tolist())}
    bias = np.array([float(fams[a].mean) for a in ids])
    sd = np.array([math.sqrt(float(fams[a].var)) for a in ids])
    dx, dy = np.interp(tk, to, px), np.interp(tk, to, py)
    th_h = ctx.tag_height

    def resid(q: Array) -> Array:
        c, sn = math.cos(q[2]), math.sin(q[2])
        x = q[0] + c * dx - sn * dy
        y = q[1] + sn * dx + c * dy
        dz = (th_h - A[:, 2]) if A.shape[1] > 2 else 0.0
        return np.asarray(
            (np.sqrt((x - A[:, 0]) ** 2 + (y - A[:, 1]) ** 2 + dz**2) + bias - r) / sd
        )

    p0 = np.mean(A[:, :2], axis=0)
    best = None
    for h in np.linspace(-math.pi, math.pi, 36, endpoint=False):
        sol = least_squares(resid, np.array([p0[0], p0[1], h]), loss="soft_l1", f_scale=3.0)
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    J = best.jac
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    se = math.sqrt(max(float(cov[2, 2]), 0.0))
    if not math.isfinite(se) or se > 0.5:
        return None
    h0 = math.atan2(math.sin(best.x[2]), math.cos(best.x[2]))
    return h0, max(3.0 * se, _HEADING_SD_FLOOR)


_IMU_HEADING_DR_SD = 0.2
"""m: the IMU dead reckoning of :func:`heading_from_imu` is used while the position error an
unknown accelerometer bias of sd ``bias.accel_sigma0`` leaves, b t^2 / 2, stays below this."""

_IMU_REST_WINDOW = 0.2
"""s of IMU samples after the prior time that decide whether the run starts at rest."""


def _imu_at_rest(ax: Array, ay: Array, gz: Array, accel_sigma: float, gyro_sigma: float) -> bool:
    """A stationarity test on the first IMU samples (the idea of a zero-velocity detector,
    Skog et al., IEEE Trans. Biomed. Eng. 57(11), 2010): the mean horizontal specific force
    and yaw rate within 3 standard errors of the sensor noise, plus 0.1 m/s^2 / 0.02 rad/s of
    an uncalibrated bias, and no sample beyond 5 sigma of the mean."""
    n = ax.size
    if n < 5:
        return False
    se_a, se_g = 3.0 * accel_sigma / math.sqrt(n), 3.0 * gyro_sigma / math.sqrt(n)
    if math.hypot(float(ax.mean()), float(ay.mean())) > se_a + 0.1:
        return False
    if abs(float(gz.mean())) > se_g + 0.02:
        return False
    spread = np.hypot(ax - ax.mean(), ay - ay.mean())
    return bool(np.all(spread <= 5.0 * accel_sigma + 0.05))


def _imu_at_rest_3d(f: Array, w: Array, accel_sigma: float, gyro_sigma: float) -> bool:
    """:func:`_imu_at_rest` for a 3-D IMU (specific force ``f`` and rate ``w``, (n, 3)): the
    mean specific force's magnitude within the same margin of g (the tilt is unknown, so
    only its magnitude is tested), the mean rate's norm within its margin, and no sample
    farther than the same bound from the mean."""
    n = f.shape[0]
    if n < 5:
        return False
    se_a, se_g = 3.0 * accel_sigma / math.sqrt(n), 3.0 * gyro_sigma / math.sqrt(n)
    fm = f.mean(axis=0)
    if abs(float(np.linalg.norm(fm)) - GRAVITY) > se_a + 0.1:
        return False
    if float(np.linalg.norm(w.mean(axis=0))) > se_g + 0.02:
        return False
    return bool(np.all(np.linalg.norm(f - fm, axis=1) <= 5.0 * accel_sigma + 0.05))


def imu_starts_at_rest(ctx: BuildContext, t0: float) -> bool:
    """Whether the run's ``imu`` shows the body at rest over the first
    :data:`_IMU_REST_WINDOW` s after ``t0`` (planar: :func:`_imu_at_rest` on ax, ay, gz less
    the configured ``motion`` biases; 3-D: :func:`_imu_at_rest_3d`). False without an IMU in
    the run. The zero-velocity test (Skog et al. 2010) cannot tell rest from a constant
    velocity; the IMU heading (:func:`heading_from_imu`) and the 3-D levelling
    (:func:`attitude_prior`) assume rest on the same evidence, and the velocity prior
    (:func:`full_prior`, ``prior.velocity_sigma_at_rest``) follows them."""
    log = ctx.log
    if "imu" not in log.tables or "imu" not in ctx.sensors:
        return False
    im = log.tables["imu"]
    ti = im["t"].to_numpy(np.float64)
    keep = ti >= t0 - 1e-9
    if int(np.count_nonzero(keep)) < 5:
        return False
    rest = keep & (ti <= ti[keep][0] + _IMU_REST_WINDOW)
    mp = ctx.cfg.motion
    cols = set(im.columns)
    if ctx.dims == 2:
        if not {"ax", "ay", "gz"} <= cols:
            return False
        ab = np.asarray(mp.accel_bias, dtype=np.float64).reshape(-1)
        ax = im["ax"].to_numpy(np.float64)[rest] - float(ab[0])
        ay = im["ay"].to_numpy(np.float64)[rest] - float(ab[1] if ab.size > 1 else 0.0)
        gz = im["gz"].to_numpy(np.float64)[rest] - float(mp.gyro_bias)
        return _imu_at_rest(ax, ay, gz, mp.accel_sigma, mp.gyro_sigma)
    if not {"ax", "ay", "az", "gx", "gy", "gz"} <= cols:
        return False
    f = im.loc[rest, ["ax", "ay", "az"]].to_numpy(np.float64)
    w = im.loc[rest, ["gx", "gy", "gz"]].to_numpy(np.float64)
    return _imu_at_rest_3d(f, w, mp.accel_sigma, mp.gyro_sigma)


def heading_from_imu(ctx: BuildContext, t0: float) -> tuple[float, float] | None:
    """The start heading (rad) and its sd of a planar inertial run from the data alone.

    From rest at ``t0`` (:func:`_imu_at_rest` on the first :data:`_IMU_REST_WINDOW` s of the
    ``imu`` table; else None), the IMU is dead-reckoned in the start body frame,
    th(t) = int gz dt, d(t) = int int R(th) (ax, ay) dt dt (zero-order hold, the configured
    ``motion.accel_bias`` / ``motion.gyro_bias`` subtracted). The start position p0 and
    heading h0 are the robust (soft-L1) least-squares fit of the position fixes (``qr``:
    p0 + R(h0) d(t_k) = z_k) and ranges (``uwb_range``: |p0 + R(h0) d(t_k) - a_k| + noise
    mean = r_k) while the dead reckoning is good: until an unknown accelerometer bias of sd
    ``bias.accel_sigma0`` could have moved it by :data:`_IMU_HEADING_DR_SD` m. The body-frame
    accelerometer bias (bx, by) is a fitted unknown with the prior N(0, bias.accel_sigma0^2)
    (its dead-reckoning response is linear: d(t) - bx Ux(t) - by Uy(t)), so the heading's
    standard error carries the bias's correlated effect on every residual; each residual is
    weighted by sqrt(sigma^2 + s_vrw(t)^2), the accelerometer white noise integrated twice.
    Started from 36 headings, the best kept; sd = max(the fit's standard error,
    :data:`_HEADING_SD_FLOOR`). The fixes only resolve the heading once the robot has moved
    between two of them, so a run whose first fixes are where it stands gets None (as do: no
    IMU or position data, not at rest, fewer residuals than 6, a fit whose robust residual
    scale 1.4826 median|r| exceeds 3, sd > 0.5 rad). The standard error is multiplied by that
    scale when it exceeds 1 (unmodelled NLOS ranges). No ground truth is used.
    """
    log, cfg = ctx.log, ctx.cfg
    if ctx.dims != 2 or "imu" not in log.tables or "imu" not in ctx.sensors:
        return None
    im = log.tables["imu"]
    if not {"t", "ax", "ay", "gz"} <= set(im.columns):
        return None
    ti = im["t"].to_numpy(np.float64)
    keep = ti >= t0 - 1e-9
    ti = ti[keep]
    mp = cfg.motion
    ab = np.asarray(mp.accel_bias, dtype=np.float64).reshape(-1)
    ax = im["ax"].to_numpy(np.float64)[keep] - float(ab[0])
    ay = im["ay"].to_numpy(np.float64)[keep] - float(ab[1] if ab.size > 1 else 0.0)
    gz = im["gz"].to_numpy(np.float64)[keep] - float(mp.gyro_bias)
    if ti.size < 10:
        return None
    if not imu_starts_at_rest(ctx, t0):  # the same window and biases as the velocity prior
        return None
    sb = float(cfg.bias.accel_sigma0)
    t_max = math.sqrt(2.0 * _IMU_HEADING_DR_SD / max(sb, 1e-6))
    sel = ti <= ti[0] + t_max
    ti, ax, ay, gz = ti[sel], ax[sel], ay[sel], gz[sel]
    if ti.size < 3:
        return None
    dt = np.diff(ti)
    th = np.concatenate([[0.0], np.cumsum(gz[:-1] * dt)])
    t_hi = float(ti[-1])
    dt_imu = float(np.median(dt)) if dt.size else 0.01

    def integrate(bx: Array, by: Array) -> tuple[Array, Array]:
        """Start-frame position of body accelerations (bx, by) held over each interval."""
        wx = np.cos(th[:-1]) * bx[:-1] - np.sin(th[:-1]) * by[:-1]
        wy = np.sin(th[:-1]) * bx[:-1] + np.cos(th[:-1]) * by[:-1]
        vx = np.concatenate([[0.0], np.cumsum(wx * dt)])
        vy = np.concatenate([[0.0], np.cumsum(wy * dt)])
        px = np.concatenate([[0.0], np.cumsum(vx[:-1] * dt + 0.5 * wx * dt**2)])
        py = np.concatenate([[0.0], np.cumsum(vy[:-1] * dt + 0.5 * wy * dt**2)])
        return px, py

    one, zero = np.ones_like(ax), np.zeros_like(ax)
    px, py = integrate(ax, ay)
    ux = integrate(one, zero)  # response to a unit body-x accelerometer bias
    uy = integrate(zero, one)

    def s_dr(t: Array) -> Array:
        return _dr_sd(t, float(ti[0]), mp.accel_sigma, dt_imu)

    fixes, ranges = _window_rows(ctx, t0, t_hi)
    blocks: list[tuple[str, Array, Array, Array, Array]] = []  # kind, t, z/anchor, r, sd
    if fixes is not None:
        tq, z, sq = fixes
        blocks.append(("qr", tq, z, np.zeros(0), np.hypot(sq, s_dr(tq))))
    if ranges is not None:
        tr, A, r, sr, _ids = ranges
        blocks.append(("uwb_range", tr, A, r, np.hypot(sr, s_dr(tr))))
    if not blocks:
        return None
    th_h = ctx.tag_height
    pre: list[tuple[str, Array, Array, Array, Array, Array, Array, Array, Array, Array, Array]]
    pre = [
        (k, tt, z, r, sd, *(np.interp(tt, ti, c) for c in (px, py, *ux, *uy)))  # type: ignore[misc]
        for k, tt, z, r, sd in blocks
    ]
    n_res = sum(2 * b[1].size if b[0] == "qr" else b[1].size for b in pre) + 2
    if n_res <= 5:
        return None

    def resid(q: Array) -> Array:
        c, sn = math.cos(q[2]), math.sin(q[2])
        out = []
        for k, _tt, z, r, sd, dx0, dy0, uxx, uxy, uyx, uyy in pre:
            dx = dx0 - q[3] * uxx - q[4] * uyx  # the bias (q[3], q[4]) taken out
            dy = dy0 - q[3] * uxy - q[4] * uyy
            x = q[0] + c * dx - sn * dy
            y = q[1] + sn * dx + c * dy
            if k == "qr":
                out.append((x - z[:, 0]) / sd)
                out.append((y - z[:, 1]) / sd)
            else:
                dz = (th_h - z[:, 2]) if z.shape[1] > 2 else 0.0
                out.append((np.sqrt((x - z[:, 0]) ** 2 + (y - z[:, 1]) ** 2 + dz**2) - r) / sd)
        out.append(np.asarray(q[3:5]) / sb)  # the bias prior N(0, bias.accel_sigma0^2)
        return np.concatenate(out)

    def jac(q: Array) -> Array:  # d resid / d q, analytic (tests/test_prior_heading_imu.py)
        c, sn = math.cos(q[2]), math.sin(q[2])
        out = []
        for k, _tt, z, _r, sd, dx0, dy0, uxx, uxy, uyx, uyy in pre:
            dx = dx0 - q[3] * uxx - q[4] * uyx
            dy = dy0 - q[3] * uxy - q[4] * uyy
            gx = np.column_stack(  # d x / d (x0, y0, h, bx, by)
                [np.ones_like(dx), np.zeros_like(dx), -sn * dx - c * dy,
                 -c * uxx + sn * uxy, -c * uyx + sn * uyy]
            )  # fmt: skip
            gy = np.column_stack(
                [np.zeros_like(dx), np.ones_like(dx), c * dx - sn * dy,
                 -sn * uxx - c * uxy, -sn * uyx - c * uyy]
            )  # fmt: skip
            if k == "qr":
                out += [gx / sd[:, None], gy / sd[:, None]]
            else:
                ex = q[0] + c * dx - sn * dy - z[:, 0]
                ey = q[1] + sn * dx + c * dy - z[:, 1]
                dz = (th_h - z[:, 2]) if z.shape[1] > 2 else 0.0
                rho = np.maximum(np.sqrt(ex * ex + ey * ey + dz * dz), 1e-12)
                out.append((ex[:, None] * gx + ey[:, None] * gy) / (rho * sd)[:, None])
        Jb = np.zeros((2, 5))
        Jb[0, 3] = Jb[1, 4] = 1.0 / sb
        return np.vstack([*out, Jb])

    k0, _t0, z0, *_ = pre[0]
    p_start = z0[0] if k0 == "qr" else np.mean(z0[:, :2], axis=0)
    return _heading_fit(resid, lambda h: np.array([p_start[0], p_start[1], h, 0.0, 0.0]), 2, jac)


def _heading_fit(resid: Any, start: Any, k: int, jac: Any = None) -> tuple[float, float] | None:
    """The robust (soft-L1, f_scale 3) least-squares fit of ``resid`` from 36 start headings
    (``start(h)`` -> the parameter vector, the heading at index ``k``), the best kept; the
    heading and its sd = standard error x max(1, robust residual scale 1.4826 median|r|),
    at least :data:`_HEADING_SD_FLOOR`. None when that scale exceeds 3, the information is
    singular or the sd exceeds 0.5 rad. ``jac(q)``: the Jacobian of ``resid`` (default:
    forward differences)."""
    from scipy.optimize import least_squares

    best = None
    for h in np.linspace(-math.pi, math.pi, 36, endpoint=False):
        sol = least_squares(
            resid, start(h), jac="2-point" if jac is None else jac, loss="soft_l1", f_scale=3.0
        )
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    scale = 1.4826 * float(np.median(np.abs(resid(best.x))))  # robust residual scale (MAD)
    if scale > 3.0:
        return None
    try:
        cov = np.linalg.inv(best.jac.T @ best.jac)
    except np.linalg.LinAlgError:
        return None
    se = math.sqrt(max(float(cov[k, k]), 0.0)) * max(1.0, scale)
    if not math.isfinite(se) or se > 0.5:
        return None
    h0 = math.atan2(math.sin(best.x[k]), math.cos(best.x[k]))
    return h0, max(se, _HEADING_SD_FLOOR)


def _dr_sd(t: Array, t_start: float, accel_sigma: float, dt_imu: float) -> Array:
    """m: the accelerometer's white noise (``accel_sigma`` per sample of ``dt_imu`` s)
    integrated twice from ``t_start`` (an accelerometer bias is a fitted unknown)."""
    tau = np.maximum(t - t_start, 0.0)
    return np.asarray(accel_sigma * math.sqrt(dt_imu) * tau**1.5 / math.sqrt(3.0))


def _window_rows(
    ctx: BuildContext, t0: float, t_hi: float
) -> tuple[tuple[Array, Array, float] | None, tuple[Array, Array, Array, Array, Array] | None]:
    """The position fixes and ranges of [t0, t_hi] that the IMU heading fits use:
    ``(t, z (k, 2), qr sd)`` of the ``qr`` table and ``(t, anchors (k, 3), range less its
    noise mean, noise sd (k,), anchor ids)`` of ``uwb_range`` (None for a table the run
    does not use, with no rows in the window, or with an anchor ``anchors.csv`` lacks)."""
    log = ctx.log
    fixes = ranges = None
    if "qr" in log.tables and "qr" in ctx.sensors:
        qr = log.tables["qr"]
        tq = qr["t"].to_numpy(np.float64)
        m = (tq >= t0 - 1e-9) & (tq <= t_hi)
        if np.any(m):
            z = np.column_stack([qr["x"].to_numpy(np.float64)[m], qr["y"].to_numpy(np.float64)[m]])
            fixes = (tq[m], z, math.sqrt(float(ctx.noise.family["qr"].var)))
    if "uwb_range" in log.tables and "uwb_range" in ctx.sensors:
        ur = log.tables["uwb_range"]
        tr = ur["t"].to_numpy(np.float64)
        m = (tr >= t0 - 1e-9) & (tr <= t_hi)
        ids = ur["anchor_id"].astype(str).to_numpy()[m]
        if ids.size and all(a in ctx.anchors for a in set(ids.tolist())):
            A = np.stack([np.asarray(ctx.anchors[a], dtype=np.float64) for a in ids])
            fams = {a: ctx.noise.of("uwb_range", a) for a in set(ids.tolist())}
            b = np.array([float(fams[a].mean) for a in ids])
            sr = np.array([math.sqrt(float(fams[a].var)) for a in ids])
            ranges = (tr[m], A, ur["range_m"].to_numpy(np.float64)[m] - b, sr, ids)
    return fixes, ranges


def _dead_reckon_3d(ti: Array, f: Array, w: Array, R0: Array) -> tuple[Array, Array]:
    """Strapdown integration from rest in the levelled start frame (yaw 0): attitudes R_k
    (zero-order hold of the rate ``w``, R_{k+1} = R_k exp(w_k dt)) from ``R0`` and the
    position of the specific force ``f`` less gravity, held over each interval. Returns
    (R (n, 3, 3), p (n, 3))."""
    n = ti.size
    dt = np.diff(ti)
    R = np.empty((n, 3, 3))
    R[0] = R0
    for k in range(n - 1):
        R[k + 1] = R[k] @ so3_exp(w[k] * dt[k])
    return R, _integrate_world(R, f, dt, gravity=True)


def _integrate_world(R: Array, f: Array, dt: Array, *, gravity: bool) -> Array:
    """Position (n, 3) of the body-frame acceleration ``f`` (n, 3) rotated by ``R`` (and less
    gravity), zero-order hold, from p = v = 0."""
    a = np.einsum("kij,kj->ki", R[:-1], f[:-1])
    if gravity:
        a[:, 2] -= GRAVITY
    v = np.vstack([np.zeros(3), np.cumsum(a * dt[:, None], axis=0)])
    step = v[:-1] * dt[:, None] + 0.5 * a * (dt**2)[:, None]
    return np.vstack([np.zeros(3), np.cumsum(step, axis=0)])


def heading_from_imu_3d(ctx: BuildContext, t0: float) -> tuple[float, float] | None:
    """The start heading (rad) and its sd of a 3-D inertial run from the data alone.

    The 3-D counterpart of :func:`heading_from_imu`: from rest at ``t0``
    (:func:`imu_starts_at_rest`), the attitude is levelled on the mean specific force of the
    first :data:`_IMU_REST_WINDOW` s (roll, pitch; yaw 0) and the IMU is dead-reckoned in that
    levelled frame (:func:`_dead_reckon_3d`, the lever arm's rotation included) from the last
    sample at rest. The antenna start position p0 (3-D), the heading h0, a body-frame
    accelerometer bias (3, prior N(0, ``bias.accel_sigma0``^2)) and a range bias per anchor
    (prior N(0, ``bias.range_sigma0``^2) about its noise mean: a link behind an obstacle for
    the whole window is a constant offset) are the robust (soft-L1) least-squares fit of the
    ranges (|p0 + Rz(h0) d(t_k) - a_k| + noise mean + b_a = r_k) and of the position fixes'
    x, y, while the dead reckoning holds (the window of :func:`heading_from_imu`, counted
    from the end of the rest). Started from 36
    headings at the anchors' horizontal centroid and the tag height; sd = the fit's
    standard error (times the robust residual scale when above 1), floored at
    :data:`_HEADING_SD_FLOOR`. None as for the planar fit (not at rest, too few residuals,
    residual scale > 3, sd > 0.5 rad). No ground truth is used.
    """
    log, cfg = ctx.log, ctx.cfg
    if ctx.dims != 3 or "imu" not in log.tables or "imu" not in ctx.sensors:
        return None
    im = log.tables["imu"]
    if not {"t", "ax", "ay", "az", "gx", "gy", "gz"} <= set(im.columns):
        return None
    ti = im["t"].to_numpy(np.float64)
    keep = ti >= t0 - 1e-9
    if int(np.count_nonzero(keep)) < 10 or not imu_starts_at_rest(ctx, t0):
        return None
    mp = cfg.motion
    sb = float(cfg.bias.accel_sigma0)
    t_max = math.sqrt(2.0 * _IMU_HEADING_DR_SD / max(sb, 1e-6))
    ti = ti[keep]
    f = im.loc[keep, ["ax", "ay", "az"]].to_numpy(np.float64)
    w = im.loc[keep, ["gx", "gy", "gz"]].to_numpy(np.float64)
    rest = ti <= ti[0] + _IMU_REST_WINDOW
    f0, w0 = f[rest].mean(axis=0), w[rest].mean(axis=0)
    # the body stays at rest (v = 0, p = p0) until a sample leaves the detector's margins;
    # the dead reckoning's clock (and its accelerometer-bias drift) starts there
    moved = (np.linalg.norm(f - f0, axis=1) > 5.0 * mp.accel_sigma + 0.05) | (
        np.linalg.norm(w - w0, axis=1) > 5.0 * mp.gyro_sigma + 0.02
    )
    i_go = int(np.argmax(moved)) if np.any(moved) else ti.size - 1
    t_go = float(ti[max(i_go - 1, 0)])
    sel = ti <= t_go + t_max
    t_rest = np.asarray(ti[: max(i_go, 1)])
    ti, f, w = ti[sel], f[sel], w[sel]
    if ti.size < 3:
        return None
    f0 = f[: t_rest.size].mean(axis=0)  # level on the whole rest
    roll = math.atan2(f0[1], f0[2])
    pitch = math.atan2(-f0[0], math.hypot(f0[1], f0[2]))
    R0 = so3_exp(np.array([0.0, pitch, 0.0])) @ so3_exp(np.array([roll, 0.0, 0.0]))
    go = ti >= t_go - 1e-12  # integrate from the last sample at rest (v = 0 there)
    R = np.broadcast_to(R0, (ti.size, 3, 3)).copy()
    pb = np.zeros((ti.size, 3))
    if np.count_nonzero(go) >= 2:
        R[go], pb[go] = _dead_reckon_3d(ti[go], f[go], w[go], R0)
    lev = np.asarray(lever_arm(ctx), dtype=np.float64)
    d = pb + np.einsum("kij,j->ki", R, lev) - R0 @ lev  # antenna path, from its start
    dt = np.diff(ti)
    U = []
    for e in np.eye(3):  # response to a unit body-frame accelerometer bias, from t_go
        u = np.zeros((ti.size, 3))
        if np.count_nonzero(go) >= 2:
            u[go] = _integrate_world(R[go], np.tile(e, (int(np.count_nonzero(go)), 1)),
                                     np.diff(ti[go]), gravity=False)  # fmt: skip
        U.append(u)
    t_hi = float(ti[-1])
    dt_imu = float(np.median(dt)) if dt.size else 0.01

    def s_dr(t: Array) -> Array:
        return _dr_sd(t, t_go, mp.accel_sigma, dt_imu)

    def at(tt: Array, P: Array) -> Array:
        return np.column_stack([np.interp(tt, ti, P[:, j]) for j in range(3)])

    blocks: list[tuple[str, Array, Array, Array, Array, list[Array]]] = []
    ai = np.zeros(0, dtype=np.int64)
    nb = 0
    s_bias = float(cfg.bias.range_sigma0)
    fixes, ranges = _window_rows(ctx, t0, t_hi)
    if fixes is not None:
        tq, z, sq = fixes
        blocks.append(
            ("qr", z, np.zeros(0), np.hypot(sq, s_dr(tq)), at(tq, d), [at(tq, u) for u in U])
        )
    if ranges is not None:
        tr, A, r, sr, ids = ranges
        order = sorted(set(ids.tolist()))
        ai = np.array([order.index(a) for a in ids], dtype=np.int64)
        nb = len(order)
        sd_r = np.hypot(sr, s_dr(tr))
        blocks.append(("uwb_range", A, r, sd_r, at(tr, d), [at(tr, u) for u in U]))
    n_res = sum(2 * b[1].shape[0] if b[0] == "qr" else b[1].shape[0] for b in blocks)
    if n_res < 7:
        return None

    def resid(q: Array) -> Array:
        c, sn = math.cos(q[3]), math.sin(q[3])
        out = []
        for k, z, r, sd, dd, uu in blocks:
            p = dd - q[4] * uu[0] - q[5] * uu[1] - q[6] * uu[2]  # the bias taken out
            x = q[0] + c * p[:, 0] - sn * p[:, 1]
            y = q[1] + sn * p[:, 0] + c * p[:, 1]
            if k == "qr":
                out.append((x - z[:, 0]) / sd)
                out.append((y - z[:, 1]) / sd)
            else:
                zz = q[2] + p[:, 2]
                rng_ = np.sqrt((x - z[:, 0]) ** 2 + (y - z[:, 1]) ** 2 + (zz - z[:, 2]) ** 2)
                out.append((rng_ + q[7:][ai] - r) / sd)
        out.append(np.asarray(q[4:7]) / sb)
        out.append(np.asarray(q[7:]) / s_bias)
        return np.concatenate(out)

    n_q = 7 + nb

    def jac(q: Array) -> Array:  # d resid / d q, analytic (tests/test_prior_heading_imu3d.py)
        c, sn = math.cos(q[3]), math.sin(q[3])
        out = []
        for k, z, _r, sd, dd, uu in blocks:
            p = dd - q[4] * uu[0] - q[5] * uu[1] - q[6] * uu[2]
            dxh, dyh = -sn * p[:, 0] - c * p[:, 1], c * p[:, 0] - sn * p[:, 1]
            dxb = np.column_stack([-c * u[:, 0] + sn * u[:, 1] for u in uu])
            dyb = np.column_stack([-sn * u[:, 0] - c * u[:, 1] for u in uu])
            m = p.shape[0]
            if k == "qr":
                Jx, Jy = np.zeros((m, n_q)), np.zeros((m, n_q))
                Jx[:, 0], Jx[:, 3], Jx[:, 4:7] = 1.0, dxh, dxb
                Jy[:, 1], Jy[:, 3], Jy[:, 4:7] = 1.0, dyh, dyb
                out += [Jx / sd[:, None], Jy / sd[:, None]]
            else:
                ex = q[0] + c * p[:, 0] - sn * p[:, 1] - z[:, 0]
                ey = q[1] + sn * p[:, 0] + c * p[:, 1] - z[:, 1]
                ez = q[2] + p[:, 2] - z[:, 2]
                rho = np.maximum(np.sqrt(ex * ex + ey * ey + ez * ez), 1e-12)
                dzb = np.column_stack([-u[:, 2] for u in uu])
                J = np.zeros((m, n_q))
                J[:, 0], J[:, 1], J[:, 2] = ex / rho, ey / rho, ez / rho
                J[:, 3] = (ex * dxh + ey * dyh) / rho
                J[:, 4:7] = (ex[:, None] * dxb + ey[:, None] * dyb + ez[:, None] * dzb) / rho[
                    :, None
                ]
                J[np.arange(m), 7 + ai] = 1.0
                out.append(J / sd[:, None])
        Jb = np.zeros((3, n_q))
        Jb[:, 4:7] = np.eye(3) / sb
        Jr = np.zeros((nb, n_q))
        Jr[:, 7:] = np.eye(nb) / s_bias
        return np.vstack([*out, Jb, Jr])

    xy0 = np.mean(np.stack(list(ctx.anchors.values()))[:, :2], axis=0) if ctx.anchors else [0, 0]
    for k, z, *_ in blocks:
        if k == "qr":
            xy0 = z[0]
    h_tag = ctx.tag_height
    return _heading_fit(
        resid,
        lambda h: np.array([xy0[0], xy0[1], h_tag, h, 0.0, 0.0, 0.0] + [0.0] * nb),
        3,
        jac,
    )


def full_prior(
    pos: Gaussian,
    names: list[str],
    ctx: BuildContext,
    t0: float,
    coupling: BiasCoupling | None = None,
) -> Gaussian:
    """The prior of the whole state from the position prior, by state name.

    Velocities ``vx, vy, vz, v``: 0 +- ``prior.velocity_sigma``, or +-
    ``prior.velocity_sigma_at_rest`` when the IMU shows the body at rest at the start
    (:func:`imu_starts_at_rest`; a velocity sd of 0.5 m/s for a robot at rest spread a
    particle set over 0.6 m before the second QR fix, whose 2 mm then left a few particles
    with wrong velocities and accelerometer biases); ``yaw``: ``prior.heading`` +-
    ``prior.heading_sigma``; ``omega``: 0 +- ``prior.heading_sigma`` (rad/s); ``phix, phiy,
    phiz`` (3-D attitude): :func:`attitude_prior`, roll / pitch +- ``prior.attitude_sigma``,
    yaw +- ``prior.heading_sigma``, and the position moved from the antenna to the body
    origin (p = q - R l); accelerometer / gyro biases: 0 +- ``bias.accel_sigma0`` /
    ``bias.gyro_sigma0``; range biases ``b_<anchor>``: the anchor's noise mean +-
    ``bias.range_sigma0`` (a TDOA pair's Gauss-Markov consider bias, ``bias.uwb_tdoa =
    "consider"``: 0 +- its stationary sd). An unknown heading (``prior.heading_sigma >=``
    :data:`HEADING_UNKNOWN`) of a planar run with odometry and ranges is taken from
    :func:`heading_from_odometry` when it resolves it, else (planar IMU run starting at rest,
    with position fixes or ranges) from :func:`heading_from_imu`.

    ``coupling`` (a multilateration prior's :class:`BiasCoupling`): the position was solved
    with each row's bias at its assumed value, so its error carries the error of those
    biases. With C = gain @ M (M: row -> bias state) and S_b the bias states' prior
    covariance, the position block gains C S_b C' and the position / bias cross-covariance
    is -C S_b: the joint distribution of the two errors, to first order. Without it a biased
    anchor in the first window (an NLOS link) put the position off by many of its stated
    standard deviations, and the filter then gated the first QR fixes that would have
    corrected it. Consider biases (Schmidt) are left uncoupled.
    """
    cfg, d = ctx.cfg, ctx.dims
    p = cfg.prior
    n = len(names)
    mean = np.zeros(n)
    cov = np.zeros((n, n))
    cov[:d, :d] = pos.cov
    mean[:d] = pos.mean
    consider_sd = dict(ctx.extra.get("tdoa_sigma") or {}) if "tdoa_consider" in ctx.extra else {}
    v_sd = p.velocity_sigma
    has_v = any(nm in ("vx", "vy", "vz", "v") for nm in names)
    if p.velocity_sigma_at_rest > 0.0 and has_v and imu_starts_at_rest(ctx, t0):
        v_sd = p.velocity_sigma_at_rest
        logger.info("prior: velocity 0 +- %g m/s (the IMU shows the body at rest)", v_sd)
    for i, nm in enumerate(names):
        if i < d:
            continue
        if nm in ("vx", "vy", "vz", "v"):
            var = v_sd**2
        elif nm == "omega":
            var = p.heading_sigma**2  # rad/s: as unknown as the heading (rad) by default
        elif nm == "yaw":
            mean[i] = p.heading
            var = p.heading_sigma**2
            if p.heading_sigma >= HEADING_UNKNOWN:
                reg = heading_from_odometry(ctx, t0)
                how = "ranges against odometry dead reckoning"
                if reg is None:
                    reg = heading_from_imu(ctx, t0)
                    how = "position fixes / ranges against IMU dead reckoning from rest"
                if reg is not None:
                    mean[i], var = reg[0], reg[1] ** 2
                    logger.info(
                        "prior: heading %.4f +- %.3f rad from %s (prior.heading_sigma %.3g "
                        "rad = unknown)",
                        reg[0],
                        reg[1],
                        how,
                        p.heading_sigma,
                    )
        elif nm in ("phix", "phiy"):
            var = p.attitude_sigma**2
        elif nm == "phiz":
            reg3 = ctx.extra.get("heading_from_data")
            var = (float(reg3[1]) if reg3 is not None else p.heading_sigma) ** 2
        elif nm in ("bax", "bay", "baz"):
            var = cfg.bias.accel_sigma0**2
        elif nm in ("bgx", "bgy", "bgz"):
            var = cfg.bias.gyro_sigma0**2
        elif nm == "b_baro":  # the barometer's offset (bias.baro): the configured bias +- sd0
            mean[i] = float(ctx.noise.family["baro"].mean)
            var = cfg.bias.baro_sigma0**2
        elif nm.startswith("b_") and nm[2:] in consider_sd:
            # a Gauss-Markov consider bias: its stationary distribution, N(0, sigma^2)
            var = consider_sd[nm[2:]] ** 2
        elif nm.startswith("b_"):
            mean[i] = float(ctx.noise.of("uwb_range", nm[2:]).mean)
            var = cfg.bias.range_sigma0**2
        else:  # pragma: no cover - every builder's names are listed above
            raise ConfigError(f"prior: no prior for state {nm!r}")
        cov[i, i] = var
    if coupling is not None:
        _couple_biases(cov, names, d, coupling, set(consider_sd))
    if "phix" in names:
        i = names.index("phix")
        phi0 = attitude_prior(ctx, t0)
        mean[i : i + 3] = phi0
        mean[:3] = mean[:3] - so3_exp(phi0) @ lever_arm(ctx)
    if "b_baro" in names:
        _baro_offset_from_data(ctx, t0, names.index("b_baro"), mean, cov)
    return Gaussian(mean, cov)


#: A configured barometer offset prior is refuted by the data when the median of the first
#: readings lies more than this many standard deviations from what it predicts (a Gaussian
#: gets there once in ~1.7 million).
BARO_OFFSET_REFUTED = 5.0


def _baro_offset_from_data(ctx: BuildContext, t0: float, i: int, mean: Array, cov: Array) -> None:
    """Start the barometer offset state ``b_baro`` (index ``i``) from the data when its
    configured prior (``[sensor.baro] bias`` +- ``bias.baro_sigma0``) is refuted by them.

    A barometer reports height above its own datum: above sea level (the Crazyflie's
    ``asl``), above the pressure at power-on, or above a floor. The configured prior is kept
    unless the barometer's datum is refuted (:func:`baro_datum_refuted`) or the median ``m``
    of its first readings (:func:`_baro_first`, k of them) lies more than
    :data:`BARO_OFFSET_REFUTED` sd from what the prior predicts (sd of one reading: the
    height's and the offset's prior variances and the noise). Then the offset is ``m - z`` of
    the position prior: its error is minus the height's error plus the median's, so var(b) =
    var(z) + (pi / 2) sigma^2 / k and cov(b, x) = -cov(z, x) for every other state (a later
    height fix corrects both). Recorded in ``ctx.extra["baro_offset_from"]`` and logged; no
    ground truth is used.
    """
    first = _baro_first(ctx, t0)
    if first is None:
        return
    m, k = first
    sig2 = float(ctx.noise.family["baro"].var)
    s = math.sqrt(cov[2, 2] + cov[i, i] + 2.0 * cov[2, i] + sig2)
    r = (m - mean[2] - mean[i]) / s
    datum = baro_datum_refuted(ctx)
    if datum is None and abs(r) <= BARO_OFFSET_REFUTED:
        return
    old = (float(mean[i]), math.sqrt(float(cov[i, i])))
    row = -cov[2, :].copy()
    row[i] = cov[2, 2] + 0.5 * math.pi * sig2 / k
    cov[i, :] = row
    cov[:, i] = row
    mean[i] = m - mean[2]
    why = (
        f"data: median of the first {k} readings ({m:.3f} m) minus the prior height "
        f"({mean[2]:.3f} m); the configured {old[0]:g} +- {old[1]:g} m was {abs(r):.0f} sd "
        f"from them{'' if datum is None else '; ' + datum} (a barometer on another datum, "
        "e.g. above sea level)"
    )
    ctx.extra["baro_offset_from"] = why
    logger.warning(
        "baro: offset prior %.3f +- %.3f m from the %s",
        mean[i],
        math.sqrt(row[i]),
        why.removeprefix("data: "),
    )


def _couple_biases(
    cov: Array, names: list[str], d: int, coupling: BiasCoupling, skip: set[str]
) -> None:
    """Add to ``cov`` (in place) the position's dependence on the bias states' errors (see
    :func:`full_prior`)."""
    state = {nm[2:]: i for i, nm in enumerate(names) if nm.startswith("b_") and nm[2:] not in skip}
    js = sorted({state[k] for k in coupling.keys if k in state})
    if not js:
        return
    M = np.zeros((len(coupling.keys), len(js)))
    for row, key in enumerate(coupling.keys):
        if key in state:
            M[row, js.index(state[key])] = 1.0
    C = coupling.gain @ M
    Sb = cov[np.ix_(js, js)]
    cov[:d, :d] += C @ Sb @ C.T
    cross = -C @ Sb
    cov[:d, js] = cross
    cov[js, :d] = cross.T
