"""The figures of ``roboloc evaluate --plot DIR``.

- ``trajectory.png``: the estimate over the reference (x, y; the aligned estimate too when an
  alignment was asked for);
- ``error.png``: the position error norm over time, with the filter's 3-sigma envelope
  3 sqrt(trace P) when the estimate has covariances and the PCRLB's when there is a bound;
- ``nees.png``: the NEES over time with its per-epoch 95 % chi-square bounds (covariances only);
- ``error_cdf.png``: the empirical distribution of the error norm, with RMSE, CEP50 and the
  95th percentile marked.

Matplotlib (Agg) is imported inside :func:`write_plots`; the folder is written atomically
(complete or not at all, files 0644).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.eval.consistency import chi2_bounds
from roboloc.io.atomic import atomic_directory

__all__ = ["PLOT_FILES", "write_plots"]

#: The files :func:`write_plots` may write (the NEES figure needs covariances).
PLOT_FILES = ("trajectory.png", "error.png", "nees.png", "error_cdf.png")

_N_SIGMA = 3.0


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _trajectory(plt: Any, comp: Any, path: Path) -> None:
    ev = comp.evaluation
    ref, est = comp.reference.position, comp.estimate.position
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(ref[:, 0], ref[:, 1], "k-", lw=1.2, label="reference")
    ax.plot(est[:, 0], est[:, 1], "-", color="tab:blue", lw=0.9, label="estimate")
    al = ev.accuracy.alignment
    if al.kind != "none":
        a = al.apply(est)
        ax.plot(a[:, 0], a[:, 1], "--", color="tab:orange", lw=0.9, label=f"aligned ({al.kind})")
    ax.plot(ref[0, 0], ref[0, 1], "ko", ms=5, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"RMSE {ev.metrics['rmse_m']:.3g} m, ATE {ev.metrics['ate_m']:.3g} m")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _error(plt: Any, comp: Any, path: Path) -> None:
    ev = comp.evaluation
    t = comp.reference.t
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, ev.error_over_time, lw=0.9, label="|e(t)|")
    if comp.estimate.cov is not None:
        env = _N_SIGMA * np.sqrt(np.clip(np.trace(comp.estimate.cov, axis1=1, axis2=2), 0, None))
        ax.fill_between(t, 0.0, env, alpha=0.25, label=f"{_N_SIGMA:g}-sigma (filter)")
    if ev.pcrlb_pos_sd is not None and np.isfinite(ev.pcrlb_pos_sd).any():
        ax.plot(t, _N_SIGMA * ev.pcrlb_pos_sd, "k--", lw=0.8, label=f"{_N_SIGMA:g}-sigma PCRLB")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [m]")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _nees(plt: Any, comp: Any, path: Path) -> None:
    ev = comp.evaluation
    v = ev.nees_state if ev.nees_state is not None else ev.nees_pos
    prob = float(ev.details.get("prob", 0.95))
    lo, hi = chi2_bounds(int(ev.nees_dof), 1, prob)
    t = comp.reference.t
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.semilogy(t, np.where(np.isfinite(v), v, np.nan), lw=0.8, label="NEES")
    ax.axhline(lo, color="r", ls="--", lw=0.8, label=f"{100 * prob:g} % bounds")
    ax.axhline(hi, color="r", ls="--", lw=0.8)
    ax.axhline(ev.nees_dof, color="k", lw=0.5)
    frac = ev.details["nees"]["in_bounds_frac"]
    ax.set_title(
        f"NEES (dof {ev.nees_dof}): {100 * frac:.0f} % of epochs inside"
        if np.isfinite(frac)
        else "NEES"
    )
    ax.set_xlabel("t [s]")
    ax.set_ylabel("NEES")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cdf(plt: Any, comp: Any, path: Path) -> None:
    ev = comp.evaluation
    e = np.sort(ev.error_over_time)
    p = np.arange(1, e.size + 1) / e.size
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.step(e, p, where="post", lw=1.0, label="empirical")
    m = ev.metrics
    for val, name, ls in ((m["rmse_m"], "RMSE", "-"), (m["p95_m"], "p95", ":")):
        ax.axvline(val, color="k", ls=ls, lw=0.8, label=f"{name} {val:.3g} m")
    ax.set_xlabel("position error [m]")
    ax.set_ylabel("fraction of epochs")
    ax.set_ylim(0.0, 1.01)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(comp: Any, directory: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write the figures of a :class:`~roboloc.eval.run.Comparison` into ``directory``.

    ``nees.png`` only when the estimate has covariances (a roboloc estimate). The folder is
    written atomically (:func:`roboloc.io.atomic.atomic_directory`).

    Returns
    -------
    Path
        ``directory``.
    """
    plt = _pyplot()
    target = Path(directory)
    with atomic_directory(target, overwrite=overwrite) as tmp:
        _trajectory(plt, comp, tmp / "trajectory.png")
        _error(plt, comp, tmp / "error.png")
        if comp.estimate.cov is not None and np.isfinite(comp.evaluation.nees_pos).any():
            _nees(plt, comp, tmp / "nees.png")
        _cdf(plt, comp, tmp / "error_cdf.png")
        for f in tmp.iterdir():
            os.chmod(f, 0o644)
    return target
