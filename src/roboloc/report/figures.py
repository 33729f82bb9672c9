"""Figures of the demo report (matplotlib on an Agg canvas, imported lazily, no pyplot).

* :func:`self_navigation_figure` -- the paper's Fig. 7 / 8 so that the difference is visible:
  per speed, the planned pattern with the estimate's error at every decision point magnified
  and the predicted covariance ellipses (same magnification), and the error over time with the
  filter's 3-sigma envelope;
* :func:`decision_nees_figure` -- run-averaged NEES at each decision point against the
  chi-square bounds (paper Section VI; consistency of the self-navigation EKF);
* :func:`nees_time_figure` -- NEES over time of named runs with the single-run 95 %
  chi-square interval (log scale);
* :func:`nis_figure` -- per-sensor NIS histograms against the chi-square density;
* :func:`ess_figure` -- effective sample size of SIR against pure SIS (eq. 49-51);
* :func:`scalar_kalman_figure` -- the Table I errors of the scalar filter: P(t), C(t) of the
  recursion against the Monte Carlo mean squares;
* :func:`comparison_figure` -- mean RMSE with its 95 % interval per configuration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.lazy import lazy_module

_stats = lazy_module("scipy.stats")  # 0.55 s to import: on first use

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__ = [
    "comparison_figure",
    "decision_nees_figure",
    "ellipse_xy",
    "ess_figure",
    "nees_time_figure",
    "nis_figure",
    "scalar_kalman_figure",
    "self_navigation_figure",
]

Array = NDArray[np.float64]


def _figure(w: float, h: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def ellipse_xy(center: Array, cov: Array, k: float, n: int = 64) -> Array:
    """Points (n, 2) of the ellipse ``{x : (x - c)' cov^-1 (x - c) = k^2}`` (m)."""
    vals, vecs = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
    a = np.linspace(0.0, 2.0 * math.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)], axis=1)
    return np.asarray(center + k * (circle * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T)


def _nice(x: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``x`` (at least 1)."""
    if x <= 1.0:
        return 1.0
    e = 10.0 ** math.floor(math.log10(x))
    return float(max(m * e for m in (1.0, 2.0, 5.0) if m * e <= x))


def self_navigation_figure(study: Any, magnify: float | None = None) -> Figure:
    """Fig. 7 / 8 of the paper for every speed of a :class:`SelfNavStudy` (its first seed).

    Left: planned pattern (black), the estimate just before each QR fix drawn at
    ``decision point + magnify * error`` (red) and the 95 % ellipse of the predicted position
    covariance at that point, magnified by the same factor (default: so that the largest error
    is about 0.15 m on the page: 1, 2 or 5 times a power of ten). Right: |estimate - planned|
    over time (mm) with the filter's 3-sigma envelope ``3 sqrt(var_x + var_y)`` and the
    decision-point arrivals.
    """
    speeds = [float(v) for v in study.speeds]
    runs = [study.examples[v] for v in speeds]
    if magnify is None:
        worst = max(float(np.max(r.error)) for r in runs)
        magnify = _nice(0.15 / worst) if worst > 0 else 1.0
    k95 = math.sqrt(float(_stats.chi2.ppf(0.95, 2)))
    fig = _figure(11.0, 4.2 * len(runs))
    axes = fig.subplots(len(runs), 2, squeeze=False, gridspec_kw={"width_ratios": [1, 1.6]})
    for (a1, a2), v, r in zip(axes, speeds, runs, strict=True):
        a1.plot(r.planned[:, 0], r.planned[:, 1], "k-", lw=1.5, label="planned (ideal)")
        arrive = r.decision_points[1:]
        shown = arrive + magnify * r.dp_error
        for i in range(arrive.shape[0]):
            a1.plot([arrive[i, 0], shown[i, 0]], [arrive[i, 1], shown[i, 1]], "C3-", lw=0.8)
            e = ellipse_xy(arrive[i], r.pred_cov[i, :2, :2] * magnify**2, k95)
            a1.plot(
                e[:, 0],
                e[:, 1],
                "C0-",
                lw=0.7,
                label="95 % ellipse (predicted)" if i == 0 else None,
            )
        a1.plot(shown[:, 0], shown[:, 1], "C3o", ms=3, label="estimate before the QR fix")
        a1.plot(
            r.decision_points[:, 0],
            r.decision_points[:, 1],
            "ks",
            ms=4,
            mfc="none",
            label="QR decision points",
        )
        a1.set_aspect("equal")
        a1.set_title(f"{v:g} m/s: errors and ellipses magnified x{magnify:g}", fontsize=9)
        a1.set_xlabel("x (m)")
        a1.set_ylabel("y (m)")
        a1.legend(fontsize=6, loc="lower left")
        err = np.linalg.norm(r.estimated - r.planned, axis=1)
        env = 3.0 * np.sqrt(np.sum(r.estimated_std**2, axis=1))
        a2.fill_between(r.t, 0.0, 1000 * env, color="C0", alpha=0.2, label="3-sigma (filter)")
        a2.plot(r.t, 1000 * err, "C3-", lw=0.9, label="|estimate - planned|")
        for td in r.decision_times[1:]:
            a2.axvline(td, color="0.7", lw=0.5)
        a2.set_xlabel("t (s)")
        a2.set_ylabel("position error (mm)")
        a2.set_title(f"{v:g} m/s: error over time (grey: QR decision points)", fontsize=9)
        a2.set_ylim(0.0, 1000 * max(float(np.max(err)), float(np.percentile(env, 99))) * 1.1)
        a2.legend(fontsize=7, loc="upper right")
    return fig


def decision_nees_figure(study: Any) -> Figure:
    """Run-averaged position NEES at each decision point per speed, with the 95 % bounds of
    the average of N chi-square(2) values (N = runs per speed)."""
    fig = _figure(7.0, 3.6)
    ax = fig.add_subplot()
    n_runs = int(study.nees.shape[1])
    lo = _stats.chi2.ppf(0.025, 2 * n_runs) / n_runs
    hi = _stats.chi2.ppf(0.975, 2 * n_runs) / n_runs
    S = study.nees.shape[2]
    for p, v in enumerate(study.speeds):
        ax.plot(np.arange(1, S + 1), study.nees[p].mean(axis=0), "o-", ms=3, label=f"{v:g} m/s")
    ax.axhspan(lo, hi, color="0.85", label=f"95 % bounds (N={n_runs})")
    ax.axhline(2.0, color="k", lw=0.6)
    ax.set_yscale("log")
    ax.set_xlabel("decision point")
    ax.set_ylabel("average NEES (2 dof)")
    ax.legend(fontsize=8)
    return fig


def nees_time_figure(series: Mapping[str, tuple[Array, Array]], dof: int = 2) -> Figure:
    """NEES over time (log scale) of each named run ``{name: (t (T,), nees (T,))}`` with the
    single-run 95 % chi-square(dof) interval."""
    fig = _figure(7.5, 3.6)
    ax = fig.add_subplot()
    for name, (t, v) in series.items():
        ax.semilogy(t, v, lw=0.7, label=name)
    ax.axhspan(
        _stats.chi2.ppf(0.025, dof),
        _stats.chi2.ppf(0.975, dof),
        color="0.85",
        label="95 % interval",
    )
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"NEES ({dof} dof)")
    ax.legend(fontsize=7, ncol=2)
    return fig


def nis_figure(traces: Mapping[str, Any], bins: int = 30) -> Figure:
    """Per sensor: density histogram of the accepted NIS with the chi-square(m) density, the
    y axis scaled to the histogram (the chi-square(1) density diverges at 0)."""
    names = list(traces)
    fig = _figure(2.9 * max(1, len(names)), 2.8)
    axes = np.atleast_1d(fig.subplots(1, max(1, len(names))))
    for ax, name in zip(axes, names, strict=False):
        tr = traces[name]
        v = np.asarray(tr.nis, dtype=np.float64)[np.asarray(tr.accepted, dtype=bool)]
        inn = np.asarray(tr.innovation)
        dof = int(inn.shape[1]) if inn.ndim == 2 else 1
        top = max(float(_stats.chi2.ppf(0.995, dof)), float(np.max(v)) if v.size else 1.0)
        h, _, _ = ax.hist(v, bins=bins, range=(0.0, top), density=True, color="0.75")
        x = np.linspace(top / 400, top, 400)
        ax.plot(x, _stats.chi2.pdf(x, dof), "k-", lw=1.0, label=f"chi-square({dof})")
        ax.set_ylim(0.0, 1.3 * float(np.max(h)) if h.size and np.max(h) > 0 else 1.0)
        ax.set_title(
            f"{name} (n={v.size}, mean {v.mean() if v.size else float('nan'):.2f})", fontsize=8
        )
        ax.set_xlabel("NIS")
    axes[0].set_ylabel("density")
    axes[0].legend(fontsize=7)
    return fig


def ess_figure(runs: Mapping[str, Any]) -> Figure:
    """Effective sample size over time of every run that has one."""
    fig = _figure(7.0, 3.2)
    ax = fig.add_subplot()
    for name, r in runs.items():
        if r.ess is not None:
            ax.semilogy(r.t, r.ess, lw=0.8, label=name)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("effective sample size")
    ax.legend(fontsize=8)
    return fig


def scalar_kalman_figure(study: Any) -> Figure:
    """P(t) and C(t) of the scalar recursion (eq. 27, 24) with the Monte Carlo E[e_p^2],
    E[e^2] and the driving / measurement variances Q, R (Table I)."""
    fig = _figure(7.0, 3.6)
    ax = fig.add_subplot()
    t = np.arange(study.K.size)
    ax.semilogy(t, study.P, "C0-", label="P(t), eq. 27")
    ax.semilogy(t, study.mse_p, "C0x", ms=3, label=r"E[$e_p^2$] (Monte Carlo)")
    ax.semilogy(t, study.C, "C1-", label="C(t), eq. 24")
    ax.semilogy(t, study.mse_e, "C1+", ms=4, label=r"E[$e^2$] (Monte Carlo)")
    ax.axhline(study.filt.Q, color="k", ls=":", lw=0.8, label=r"Q = Var($e_r$)")
    ax.axhline(study.filt.R, color="k", ls="--", lw=0.8, label=r"R = Var($e_m$)")
    ax.set_xlabel("step t")
    ax.set_ylabel(r"m$^2$")
    ax.legend(fontsize=7, ncol=2)
    return fig


def comparison_figure(
    labels: Sequence[str], mean: Sequence[float], low: Sequence[float], high: Sequence[float]
) -> Figure:
    """Horizontal bars: mean position RMSE per configuration with its 95 % interval (m)."""
    m = np.asarray(mean, dtype=np.float64)
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    fig = _figure(7.5, max(2.5, 0.22 * len(labels) + 1.0))
    ax = fig.add_subplot()
    y = np.arange(len(labels))
    xerr = np.vstack(
        [np.where(np.isfinite(lo), m - lo, 0.0), np.where(np.isfinite(hi), hi - m, 0.0)]
    )
    ax.barh(y, m, xerr=xerr, color="C0", alpha=0.7, capsize=2)
    ax.set_yticks(y, labels, fontsize=6)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("position RMSE (m), mean over seeds with 95 % CI")
    return fig
