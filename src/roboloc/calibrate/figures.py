"""Calibration figures (paper Section V, Fig. 3, 5, 6): matplotlib, Agg, imported lazily.

Every function builds a :class:`matplotlib.figure.Figure` on an Agg canvas (no pyplot, no
global backend change) and returns it; :func:`save_figure` writes it as PNG.

* :func:`error_histogram` -- histogram of an error sample with the fitted densities
  (Fig. 3, 5, 6);
* :func:`qq_plot` -- normal QQ plot;
* :func:`spatial_map` -- per-point bias or spread over the UWB grid with the anchors;
* :func:`process_vs_speed` -- per-configuration sigma vs speed with CIs and the fitted relation;
* :func:`range_error_plot` -- UWB LOS error per distance bin and anchor with the selected
  range-error model ``offset + scale d``;
* :func:`allan_plot` -- Allan deviation with the white-noise line and the bias-instability floor;
* :func:`save_calibration_figures` -- all figures of one calibration into a folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from roboloc.calibrate.fit import FitReport
from roboloc.core.lazy import lazy_module
from roboloc.errors import ConfigError

sps = lazy_module("scipy.stats")  # 0.55 s to import: on first use

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

    from roboloc.calibrate.allan import NoiseParameters
    from roboloc.calibrate.protocols import ImuCalibration, ProcessCalibration, UwbCalibration

__all__ = [
    "allan_plot",
    "error_histogram",
    "process_vs_speed",
    "qq_plot",
    "range_error_plot",
    "save_calibration_figures",
    "save_figure",
    "spatial_map",
]


def _figure(w: float = 6.0, h: float = 4.0) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` as PNG to ``path`` (parent folders created)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=dpi)
    return p


def error_histogram(
    errors: ArrayLike,
    fit: FitReport | None = None,
    *,
    title: str = "",
    unit: str = "m",
    bins: int | str = "auto",
) -> Figure:
    """Density histogram of ``errors (n,)`` with the fitted family densities.

    Parameters
    ----------
    errors : array_like (n,)
        Errors (measured - reference), in ``unit``.
    fit : FitReport, optional
        From :func:`roboloc.calibrate.fit.fit_families`; every family is drawn, the
        BIC-selected one thicker. Without it the normal with the sample mean and std is drawn.
    """
    e = np.asarray(errors, dtype=np.float64)
    fig = _figure()
    ax = fig.add_subplot()
    ax.hist(e, bins=bins, density=True, color="0.8", edgecolor="0.5", label=f"errors (n={e.size})")
    lo, hi = float(np.min(e)), float(np.max(e))
    pad = 0.1 * (hi - lo if hi > lo else 1.0)
    xs = np.linspace(lo - pad, hi + pad, 400)
    if fit is None:
        ax.plot(xs, sps.norm.pdf(xs, e.mean(), e.std(ddof=1)), label="normal (moments)")
    else:
        for name, f in fit.fits.items():
            lw = 2.5 if name == fit.selected_bic else 1.0
            ax.plot(xs, np.exp(f.logpdf(xs)), lw=lw, label=f"{name} (BIC {f.bic:.1f})")
    ax.axvline(0.0, color="k", lw=0.8, ls=":")
    ax.axvline(float(e.mean()), color="C3", lw=1.0, ls="--", label=f"mean {e.mean():.3g} {unit}")
    ax.set_xlabel(f"error ({unit})")
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize=7)
    return fig


def qq_plot(errors: ArrayLike, *, title: str = "", unit: str = "m") -> Figure:
    """Normal QQ plot of ``errors (n,)``: ordered errors vs normal quantiles (Blom positions)."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    n = e.size
    q = sps.norm.ppf((np.arange(1, n + 1) - 0.375) / (n + 0.25))
    fig = _figure(5.0, 5.0)
    ax = fig.add_subplot()
    ax.plot(q, e, ".", ms=3)
    m, s = float(e.mean()), float(e.std(ddof=1))
    ax.plot(q, m + s * q, "C3-", lw=1, label="N(mean, std^2)")
    ax.set_xlabel("normal quantile")
    ax.set_ylabel(f"ordered error ({unit})")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig


def spatial_map(
    spatial: Any,
    *,
    value: str = "bias",
    anchors: Any = None,
    size: tuple[float, float] | None = None,
    title: str = "",
) -> Figure:
    """Per-point ``value`` over the calibration grid, with the anchors (Section V-D).

    Parameters
    ----------
    spatial : pandas.DataFrame
        ``UwbCalibration.spatial``: ``x``, ``y`` (m) and the ``value`` column (m).
    value : str
        ``"bias"``, ``"spread"``, ``"bias_corrected"`` or ``"nlos_frac"``.
    anchors : pandas.DataFrame or mapping, optional
        ``anchor_id``, ``x``, ``y`` columns, or ``{id: (x, y)}``.
    size : (float, float), optional
        Room size (m) for the axes limits.
    """
    for c in ("x", "y", value):
        if c not in spatial.columns:
            raise ConfigError(
                f"spatial: column {c!r} missing (have {list(spatial.columns)}); the grid "
                "positions x, y are needed for a map"
            )
    x = spatial["x"].to_numpy(float)
    y = spatial["y"].to_numpy(float)
    v = spatial[value].to_numpy(float)
    fig = _figure(7.0, 5.0)
    ax = fig.add_subplot()
    sc = ax.scatter(x, y, c=v, s=260, marker="s", cmap="viridis", edgecolors="k")
    for xi, yi, vi in zip(x, y, v, strict=True):
        ax.annotate(f"{vi:.3f}", (xi, yi), fontsize=6, ha="center", va="center", color="w")
    fig.colorbar(sc, ax=ax, label=f"{value} (m)" if value != "nlos_frac" else value)
    if anchors is not None:
        if hasattr(anchors, "columns"):
            pts = {
                str(r["anchor_id"]): (float(r["x"]), float(r["y"])) for _, r in anchors.iterrows()
            }
        else:
            pts = {str(k): (float(p[0]), float(p[1])) for k, p in dict(anchors).items()}
        for aid, (ax_, ay_) in pts.items():
            ax.plot(ax_, ay_, "r^", ms=10)
            ax.annotate(aid, (ax_, ay_), textcoords="offset points", xytext=(4, 4), color="r")
    if size is not None:
        ax.set_xlim(-0.2, size[0] + 0.2)
        ax.set_ylim(-0.2, size[1] + 0.2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"UWB range error {value} per grid point")
    return fig


def process_vs_speed(calib: ProcessCalibration, axis: str = "x") -> Figure:
    """Per-configuration sigma (with chi-square CIs) vs speed, and the fitted relation."""
    g = calib.groups[calib.groups["axis"] == axis]
    if g.empty:
        raise ConfigError(f"axis: no groups for {axis!r}; have {sorted(set(calib.groups['axis']))}")
    fig = _figure(7.0, 4.5)
    ax = fig.add_subplot()
    rel = calib.relations[axis][calib.selected[axis]]
    for i, (d, gd) in enumerate(g.groupby("distance", sort=True)):
        v = gd["speed"].to_numpy(float)
        s = gd["std"].to_numpy(float)
        err = np.vstack([s - gd["std_low"].to_numpy(float), gd["std_high"].to_numpy(float) - s])
        ax.errorbar(v, s, yerr=err, fmt="o", color=f"C{i}", capsize=3, label=f"d = {d:.3g} m")
        vv = np.linspace(float(v.min()), float(v.max()), 50)
        if g["distance"].nunique() > 1:
            dd = np.full_like(vv, d)
        else:
            dd = np.interp(vv, v, gd["distance"].to_numpy(float))
        ax.plot(vv, np.sqrt(np.maximum(rel.variance(vv, dd), 0.0)), color=f"C{i}", lw=1)
    terms = " + ".join(f"{rel.coef[t]:.3g} {t}" for t in rel.terms)
    ax.set_title(f"process error ({axis}): Var = {terms} [{rel.name}, AIC-selected]", fontsize=9)
    ax.set_xlabel("commanded speed (m/s)")
    ax.set_ylabel(f"sigma of the {axis} error (m)")
    ax.legend(fontsize=8)
    return fig


def range_error_plot(calib: UwbCalibration) -> Figure:
    """LOS range error against the reference distance, per anchor: the distance-bin means with
    their 95 % t intervals (``UwbCalibration.per_bin``; sample sizes scaled by the anchor's
    ``n_eff / n``) and the selected model's line over the fitted distance span (m)."""
    fig = _figure(7.0, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    pb = calib.per_bin
    for i, (a, rf) in enumerate(sorted(calib.range_fits.items())):
        col = f"C{i % 10}"
        b = pb[pb["anchor_id"] == a] if len(pb) else pb
        if len(b):
            n = b["n"].to_numpy(float) - b["n_nlos"].to_numpy(float)
            n = np.maximum(n * rf.n_eff / rf.n, 2.0)  # the anchor's serial correlation
            half = sps.t.ppf(0.975, n - 1) * b["std"].to_numpy(float) / np.sqrt(n)
            ax.errorbar(b["d_mean"], b["mean"], yerr=half, fmt="o", color=col, ms=4, capsize=2)
        dd = np.linspace(rf.d_min, rf.d_max, 50)
        f = rf.best
        ax.plot(dd, f.mean(dd), color=col, label=f"{a}: {rf.selected} (sigma {f.sigma:.3g} m)")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("reference distance d (m)")
    ax.set_ylabel("LOS error measured - reference (m)")
    ax.set_title(f"UWB range error per anchor, model chosen by {calib.criterion.upper()}")
    ax.legend(fontsize=8)
    return fig


def allan_plot(
    taus: ArrayLike, adev: ArrayLike, params: NoiseParameters | None = None, *, title: str = ""
) -> Figure:
    """Allan deviation on log-log axes; with ``params`` the slope -1/2 line and the floor."""
    t = np.asarray(taus, dtype=np.float64)
    s = np.asarray(adev, dtype=np.float64)
    fig = _figure()
    ax = fig.add_subplot()
    ax.loglog(t, s, "o-", ms=3, label="Allan deviation")
    if params is not None:
        ax.loglog(
            t, params.random_walk / np.sqrt(t), "k--", lw=1, label=f"N = {params.random_walk:.3g}"
        )
        floor = params.bias_instability * 0.664
        ax.axhline(floor, color="C3", ls=":", label=f"B = {params.bias_instability:.3g}")
        ax.plot([params.tau_bias], [floor], "C3s")
    ax.set_xlabel("tau (s)")
    ax.set_ylabel("sigma(tau)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return fig


def save_calibration_figures(
    kind: str,
    calib: ProcessCalibration | ImuCalibration | UwbCalibration,
    table: Any,
    out_dir: str | Path,
    *,
    anchors: Any = None,
    range_model: bool = False,
) -> list[Path]:
    """All figures of one calibration as PNGs in ``out_dir``; returns the paths written.

    Parameters
    ----------
    kind : {"process", "imu", "uwb"}
    calib : the matching calibration result
    table : pandas.DataFrame
        The campaign table (for the raw errors).
    out_dir : str or Path
        Folder (created).
    anchors : optional
        Anchor positions for the UWB map (see :func:`spatial_map`).
    range_model : bool
        UWB: also ``uwb_range_vs_distance.png`` (:func:`range_error_plot`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    err = table["measured"].to_numpy(float) - table["reference"].to_numpy(float)
    if kind == "process":
        pc: Any = calib
        for axis in sorted(pc.merged):
            e = err[(table["axis"].astype(str) == axis).to_numpy()]
            unit = "m"
            paths.append(
                save_figure(
                    error_histogram(
                        e, pc.fits.get(axis), title=f"process error, {axis}", unit=unit
                    ),
                    out / f"process_{axis}_hist.png",
                )
            )
            paths.append(
                save_figure(
                    qq_plot(e, title=f"process error, {axis}"), out / f"process_{axis}_qq.png"
                )
            )
            paths.append(
                save_figure(process_vs_speed(pc, axis), out / f"process_{axis}_vs_speed.png")
            )
    elif kind == "imu":
        ic: Any = calib
        for key, st in ic.stats.items():
            sensor, _, axis = key.partition(".")
            m = np.array(table["sensor"].astype(str) == sensor, dtype=bool)
            if axis:
                m &= (table["axis"].astype(str) == axis).to_numpy()
            unit = "m" if sensor == "accel" else "rad"
            e = err[m]
            fname = key.replace(".", "_")
            paths.append(
                save_figure(
                    error_histogram(e, ic.fits.get(key), title=f"IMU {key} error", unit=unit),
                    out / f"imu_{fname}_hist.png",
                )
            )
            paths.append(
                save_figure(qq_plot(e, title=f"IMU {key}", unit=unit), out / f"imu_{fname}_qq.png")
            )
            del st
        for col, (taus, adev) in ic.allan_curves.items():
            paths.append(
                save_figure(
                    allan_plot(taus, adev, ic.allan.get(col), title=f"Allan deviation, {col}"),
                    out / f"imu_allan_{col}.png",
                )
            )
    elif kind == "uwb":
        uc: Any = calib
        drop = table.index.isin(list(getattr(uc, "excluded", ())))
        err = err[~drop]  # outlier rows (NaN, a 216 m glitch) are not part of the picture
        paths.append(
            save_figure(
                error_histogram(err, uc.pooled_fit, title="UWB range error, pooled"),
                out / "uwb_hist.png",
            )
        )
        paths.append(save_figure(qq_plot(err, title="UWB range error, pooled"), out / "uwb_qq.png"))
        if range_model and getattr(uc, "range_fits", None):
            paths.append(save_figure(range_error_plot(uc), out / "uwb_range_vs_distance.png"))
        if {"x", "y"} <= set(uc.spatial.columns):
            for value in ("bias", "spread", "bias_corrected"):
                paths.append(
                    save_figure(
                        spatial_map(uc.spatial, value=value, anchors=anchors),
                        out / f"uwb_map_{value}.png",
                    )
                )
    else:
        raise ConfigError(f"kind: expected 'process', 'imu' or 'uwb', got {kind!r}")
    return paths
