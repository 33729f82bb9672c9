"""Evaluation outputs: the stable ``metrics.json`` and the standard figures.

:func:`write_evaluation` writes :meth:`Evaluation.to_json_dict` atomically. The figure helpers
draw the error over time inside the filter's n-sigma envelope, the NEES over time inside its
chi-square band, each sensor's NIS histogram against the chi-square density, and a GDOP heat
map with the anchors. Matplotlib (Agg backend) is imported inside the functions, so importing
:mod:`roboloc.eval` does not pull it in. Each helper returns the Figure (for inspection) and,
given ``path``, saves it atomically (a temporary file renamed into place).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from roboloc.core.lazy import lazy_module
from roboloc.errors import ConfigError
from roboloc.eval.consistency import chi2_bounds
from roboloc.io.atomic import atomic_write_text

_stats = lazy_module("scipy.stats")  # 0.55 s to import: on first use

__all__ = [
    "plot_error_over_time",
    "plot_gdop_map",
    "plot_nees",
    "plot_nis_histograms",
    "write_evaluation",
]


def write_evaluation(evaluation: Any, out_json: str | os.PathLike[str]) -> Path:
    """Write the stable ``metrics.json`` of an :class:`~roboloc.eval.metrics.Evaluation`.

    NaN / inf are written as ``null`` (strict JSON).
    """
    text = json.dumps(evaluation.to_json_dict(), indent=2, allow_nan=False) + "\n"
    return atomic_write_text(out_json, text)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | os.PathLike[str] | None) -> None:
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=p.suffix or ".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def plot_error_over_time(
    evaluation: Any, path: str | os.PathLike[str] | None = None, *, n_sigma: float = 2.0
) -> Any:
    """Position error norm over time with the filter's ``n_sigma`` envelope.

    Line 0 is |e(t)| (m); the shaded envelope is n_sigma * sqrt(trace of the position
    covariance); with a PCRLB, line 1 is n_sigma * sqrt(trace PCRLB).
    """
    if n_sigma <= 0:
        raise ConfigError(f"n_sigma: expected > 0, got {n_sigma}")
    plt = _pyplot()
    t = evaluation.t
    env = n_sigma * np.sqrt(np.sum(evaluation.sigma_pos**2, axis=1))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, evaluation.error_over_time, lw=1.0, label="|e(t)|")
    ax.fill_between(t, 0.0, env, alpha=0.25, label=f"{n_sigma:g}-sigma (filter)")
    if evaluation.pcrlb_pos_sd is not None:
        ax.plot(
            t, n_sigma * evaluation.pcrlb_pos_sd, "k--", lw=0.8, label=f"{n_sigma:g}-sigma PCRLB"
        )
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [m]")
    ax.legend(loc="upper right")
    fig.tight_layout()
    _save(fig, path)
    return fig


def plot_nees(
    nees_values: ArrayLike,
    dof: int,
    path: str | os.PathLike[str] | None = None,
    *,
    t: ArrayLike | None = None,
    prob: float = 0.95,
) -> Any:
    """NEES over time (run average for (M, T) input) with its chi-square ``prob`` band.

    Line 0 is the (run-averaged) NEES; lines 1 and 2 are the lower and upper bounds.
    """
    plt = _pyplot()
    v = np.asarray(nees_values, dtype=np.float64)
    if v.ndim == 1:
        v = v[None]
    avg = v.mean(axis=0)
    lo, hi = chi2_bounds(int(dof), v.shape[0], prob)
    tt = np.arange(avg.size) if t is None else np.asarray(t, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(tt, avg, lw=1.0, label=f"NEES (M={v.shape[0]})")
    ax.plot(tt, np.full_like(avg, lo), "r--", lw=0.8, label=f"{100 * prob:g} % bounds")
    ax.plot(tt, np.full_like(avg, hi), "r--", lw=0.8)
    ax.axhline(dof, color="k", lw=0.5)
    ax.set_xlabel("t [s]" if t is not None else "step")
    ax.set_ylabel("NEES")
    ax.legend(loc="upper right")
    fig.tight_layout()
    _save(fig, path)
    return fig


def plot_nis_histograms(
    result: Any, path: str | os.PathLike[str] | None = None, *, bins: int = 30
) -> Any:
    """Histogram (density) of each sensor's accepted NIS against the chi-square(m) pdf."""
    plt = _pyplot()
    traces = getattr(result, "traces", result)
    names = list(traces)
    fig, axes = plt.subplots(1, max(1, len(names)), figsize=(3.5 * max(1, len(names)), 3))
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=False):
        tr = traces[name]
        v = np.asarray(tr.nis)[np.asarray(tr.accepted, dtype=bool)]
        dof = int(np.asarray(tr.innovation).shape[1]) if np.ndim(tr.innovation) == 2 else 1
        ax.hist(v, bins=bins, density=True, alpha=0.6)
        x = np.linspace(
            max(1e-6, 0.0),
            max(float(np.max(v)) if v.size else 1.0, _stats.chi2.ppf(0.995, dof)),
            200,
        )
        ax.plot(x, _stats.chi2.pdf(x, dof), "k-", lw=1.0)
        ax.set_title(f"{name} (m={dof}, n={v.size})")
        ax.set_xlabel("NIS")
    fig.tight_layout()
    _save(fig, path)
    return fig


def plot_gdop_map(
    gdop: ArrayLike,
    grid_x: ArrayLike,
    grid_y: ArrayLike,
    anchors: ArrayLike,
    path: str | os.PathLike[str] | None = None,
    *,
    vmax: float | None = None,
    labels: Sequence[str] | None = None,
) -> Any:
    """Heat map of a DOP grid (Ny, Nx) from :func:`~roboloc.eval.bounds.gdop_map`, with anchors.

    Infinite values (singular geometry) are drawn at ``vmax`` (default the 95th percentile of
    the finite values).
    """
    plt = _pyplot()
    g = np.asarray(gdop, dtype=np.float64)
    a = np.asarray(anchors, dtype=np.float64)
    finite = g[np.isfinite(g)]
    top = vmax if vmax is not None else (float(np.percentile(finite, 95)) if finite.size else 1.0)
    fig, ax = plt.subplots(figsize=(5, 4.5))
    im = ax.pcolormesh(
        np.asarray(grid_x),
        np.asarray(grid_y),
        np.where(np.isfinite(g), g, top),
        vmin=0.0,
        vmax=top,
        shading="auto",
    )
    fig.colorbar(im, ax=ax, label="DOP")
    ax.plot(a[:, 0], a[:, 1], "r^", ms=8, label="anchors")
    if labels is not None:
        for (x, y), s in zip(a[:, :2], labels, strict=False):
            ax.annotate(s, (x, y), textcoords="offset points", xytext=(4, 4))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    _save(fig, path)
    return fig
