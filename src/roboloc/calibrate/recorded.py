"""Calibration of recorded UWB data against motion capture (paper Section V on real data).

Two recorded data sets stand in for the paper's laser reference:

* **UTIL static TDOA** (:func:`roboloc.io.datasets.load_util_static`): two anchors and a tag on
  stands, Vicon poses. :func:`util_static_calibration` tabulates the TDOA error ``err12``
  (pair ``12``: ``d(An2, tag) - d(An1, tag)``) by condition -- LOS distance tests (An1 moved
  from 6.5 m to 1.05 m), LOS angle tests, NLOS obstacles of six materials -- fits the bias and
  sigma against the An1-tag distance, and describes each material's error distribution.
* **LIAS planar TWR** (:func:`roboloc.io.datasets.load_lias`): 8 anchors, 3 tags on a trolley,
  mocap. :func:`lias_link_calibration` fits ``measured = scale * true + bias`` per tag-anchor
  link and compares it with the authors' table (``r = d + bias + slope d``, i.e.
  ``scale = 1 + slope``; :func:`roboloc.io.datasets.load_lias_calibration`).

Gross outliers are part of the raw data (README: e.g. distT12 ``tdoa21`` std 8.4 m). They are
screened with :func:`roboloc.calibrate.fit.flag_outliers` (robust z > 3.5 by default, stated
in every result) before :func:`roboloc.calibrate.stats.describe_errors`; the raw median and the
robust sigma ``IQR / 1.349`` are reported alongside.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from roboloc.calibrate.fit import FAMILIES, FitReport, fit_families, flag_outliers
from roboloc.calibrate.stats import MIN_SAMPLES, ErrorStatistics, describe_errors
from roboloc.core.lazy import lazy_module
from roboloc.errors import DataError
from roboloc.rng import spawn

sps = lazy_module("scipy.stats")  # 0.55 s to import: on first use

__all__ = [
    "LiasLinkCalibration",
    "UtilStaticCalibration",
    "lias_calibration_table",
    "lias_link_calibration",
    "lias_link_errors",
    "util_static_calibration",
]

_IQR = 1.349


def _enough_after_screen(name: str, n_raw: int, n_flagged: int, rule: str, need: int) -> None:
    """One-line :class:`DataError` when fewer than ``need`` samples survive the outlier rule,
    saying how many were removed and by which rule."""
    kept = n_raw - n_flagged
    if kept < need:
        raise DataError(
            f"{name}: {kept} usable samples after removing {n_flagged} of {n_raw} as outliers "
            f"({rule.split(':')[0]}); at least {need} are needed"
        )


def _robust(e: np.ndarray) -> tuple[float, float]:
    q25, q50, q75 = np.quantile(e, (0.25, 0.5, 0.75))
    return float(q50), float((q75 - q25) / _IQR)


def _wls(x: np.ndarray, y: np.ndarray, w: np.ndarray, conf: float) -> dict[str, Any]:
    """``y = a + b x`` by weighted least squares, t intervals with the residual scale."""
    X = np.column_stack([np.ones_like(x), x])
    cov_u = np.linalg.inv((X.T * w) @ X)
    beta = cov_u @ ((X.T * w) @ y)
    res = y - X @ beta
    dof = max(len(y) - 2, 1)
    s2 = float(np.sum(w * res**2) / dof)
    se = np.sqrt(np.diag(cov_u) * s2)
    tq = float(sps.t.ppf(0.5 + conf / 2.0, dof))
    r = float(np.corrcoef(x, y)[0, 1]) if len(y) > 2 else math.nan
    return {
        "intercept": float(beta[0]),
        "slope": float(beta[1]),
        "intercept_ci": (float(beta[0] - tq * se[0]), float(beta[0] + tq * se[0])),
        "slope_ci": (float(beta[1] - tq * se[1]), float(beta[1] + tq * se[1])),
        "residual_scale": math.sqrt(s2),
        "correlation": r,
        "n": len(y),
    }


# --------------------------------------------------------------------------------------------
# UTIL static TDOA
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UtilStaticCalibration:
    """Result of :func:`util_static_calibration`.

    Attributes
    ----------
    table : pandas.DataFrame
        One row per test (pair ``12``): ``test``, ``condition``, ``setup``, ``material``,
        ``d_an1_tag_m``, ``d_an2_tag_m``, ``angle_deg``, ``n_raw``, ``n_flagged`` (screened),
        ``median``, ``robust_sigma`` (IQR / 1.349, raw), ``mean``, ``mean_low``, ``mean_high``
        (t interval, screened), ``std``, ``std_low``, ``std_high`` (chi-square), ``normal``,
        ``family`` (BIC-selected), all in m.
    stats : dict of str to ErrorStatistics
        Screened errors of each test.
    fits : dict of str to FitReport
        Family fits of each test's screened errors.
    bias_vs_distance : dict
        LOS distance tests: weighted least squares ``mean = a + b d_an1_tag`` (weights
        ``n / std^2``), with t intervals (``residual_scale`` > 1: the test-to-test spread
        exceeds sampling noise).
    bias_vs_difference : dict
        The same against ``d_an1_tag - d_an2_tag`` (the README: the sign changes around equal
        distances).
    sigma_vs_distance : dict
        Unweighted fit ``std = a + b d_an1_tag``.
    nlos_shift : pandas.DataFrame
        NLOS tests: median and robust sigma minus the LOS reference test ``nlos/los-data``.
    screening : str
        The outlier rule applied.
    """

    table: pd.DataFrame
    stats: dict[str, ErrorStatistics]
    fits: dict[str, FitReport]
    bias_vs_distance: dict[str, Any]
    bias_vs_difference: dict[str, Any]
    sigma_vs_distance: dict[str, Any]
    nlos_shift: pd.DataFrame
    screening: str


def util_static_calibration(
    df: pd.DataFrame | None = None,
    *,
    root: str | os.PathLike[str] | None = None,
    threshold: float = 3.5,
    confidence: float = 0.95,
    n_boot: int = 200,
    seed: int = 0,
    families: bool = True,
) -> UtilStaticCalibration:
    """Error statistics of the UTIL static TDOA tests by condition (pair ``12``).

    Parameters
    ----------
    df : pandas.DataFrame, optional
        :func:`load_util_static` output (loaded from ``root`` when None).
    threshold : float
        Robust z threshold of the MAD screening (:func:`flag_outliers`).
    confidence, n_boot, seed
        For :func:`describe_errors`.
    families : bool
        Fit every noise family per test (False: only the normal; faster).
    """
    if df is None:
        from roboloc.io.datasets import load_util_static

        df = load_util_static(root=root)
    need = ["test", "pair", "err_m", "condition", "setup", "material", "d_an1_tag_m", "d_an2_tag_m"]
    miss = [c for c in need if c not in df.columns]
    if miss:
        raise DataError(f"util static table: missing columns {miss}")
    d12 = df[df["pair"].astype(str) == "12"]
    tests = sorted(d12["test"].unique())
    seeds = spawn(seed, len(tests))
    rows, st_all, fit_all = [], {}, {}
    rule = ""
    for i, test in enumerate(tests):
        g = d12[d12["test"] == test]
        e = g["err_m"].to_numpy(float)
        med, rs = _robust(e)
        out = flag_outliers(e, "mad", threshold=threshold, name=test)
        rule = rule or out.rule.split(":")[0]
        _enough_after_screen(
            f"util static test {test}", e.size, out.n_flagged, out.rule, MIN_SAMPLES["describe"]
        )
        keep = e[~out.mask]
        st = describe_errors(
            keep, rng=seeds[i], n_boot=n_boot, confidence=confidence, name=test, unit="m"
        )
        fr = fit_families(keep, name=test, families=FAMILIES if families else ("normal",))
        st_all[test], fit_all[test] = st, fr
        first = g.iloc[0]
        rows.append(
            {
                "test": test,
                "condition": first["condition"],
                "setup": first["setup"],
                "material": first["material"],
                "d_an1_tag_m": float(first["d_an1_tag_m"]),
                "d_an2_tag_m": float(first["d_an2_tag_m"]),
                "angle_deg": float(first["angle_deg"]) if "angle_deg" in g else math.nan,
                "n_raw": int(e.size),
                "n_flagged": out.n_flagged,
                "median": med,
                "robust_sigma": rs,
                "mean": st.mean,
                "mean_low": st.mean_ci_t.low,
                "mean_high": st.mean_ci_t.high,
                "std": st.std,
                "std_low": st.std_ci_chi2.low,
                "std_high": st.std_ci_chi2.high,
                "normal": st.normal,
                "family": fr.selected_bic,
            }
        )
    table = pd.DataFrame(rows)
    dist = table[table["setup"] == "distTest"].sort_values("d_an1_tag_m")
    if len(dist) < 3:
        raise DataError("util static: fewer than 3 LOS distance tests; no relation can be fitted")
    x = dist["d_an1_tag_m"].to_numpy(float)
    w = dist["n_raw"].to_numpy(float) / dist["std"].to_numpy(float) ** 2
    bvd = _wls(x, dist["mean"].to_numpy(float), w, confidence)
    diff = x - dist["d_an2_tag_m"].to_numpy(float)
    bvdiff = _wls(diff, dist["mean"].to_numpy(float), w, confidence)
    svd = _wls(x, dist["std"].to_numpy(float), np.ones_like(x), confidence)
    ref = table[table["test"] == "nlos/los-data"]
    nl = table[table["condition"] == "nlos"].copy()
    if len(ref):
        nl["median_shift"] = nl["median"] - float(ref["median"].iloc[0])
        nl["robust_sigma_ratio"] = nl["robust_sigma"] / float(ref["robust_sigma"].iloc[0])
    return UtilStaticCalibration(
        table=table,
        stats=st_all,
        fits=fit_all,
        bias_vs_distance=bvd,
        bias_vs_difference=bvdiff,
        sigma_vs_distance=svd,
        nlos_shift=nl.reset_index(drop=True),
        screening=rule,
    )


# --------------------------------------------------------------------------------------------
# LIAS per-link TWR bias and scale
# --------------------------------------------------------------------------------------------


def lias_link_errors(
    tag: int, *, session: str = "dynamic_fast", root: str | os.PathLike[str] | None = None
) -> pd.DataFrame:
    """Per-range truth for one tag: ``t``, ``anchor_id``, ``range_m``, ``true_m`` (3-D distance
    from the tag position, linearly interpolated in time from the mocap, to the anchor), m."""
    from roboloc.io.datasets import load_lias

    log = load_lias(session=session, tag=tag, root=root)
    u = log.tables["uwb_range"]
    tr = log.truth
    tt = tr["t"].to_numpy(float)
    tu = u["t"].to_numpy(float)
    inside = (tu >= tt[0]) & (tu <= tt[-1])
    u = u[inside].reset_index(drop=True)
    tu = tu[inside]
    P = np.column_stack([np.interp(tu, tt, tr[c].to_numpy(float)) for c in ("x", "y", "z")])
    A = log.anchors.set_index("anchor_id")[["x", "y", "z"]]
    anc = A.loc[u["anchor_id"]].to_numpy(float)
    out = u.copy()
    out["true_m"] = np.linalg.norm(P - anc, axis=1)
    out["tag"] = tag
    return out


def lias_calibration_table(
    tag: int, *, session: str = "dynamic_fast", root: str | os.PathLike[str] | None = None
) -> pd.DataFrame:
    """One LIAS tag's ranges in the calibration CSV format, for ``roboloc calibrate uwb``.

    A moving platform against motion capture: no ``point_id``; ``t`` (s), ``anchor_id``,
    ``reference`` (the 3-D mocap distance of :func:`lias_link_errors`, m), ``measured`` (the
    UWB range, m), ``reference_system``; rows in recording order (the serial correlation is
    estimated along them).
    """
    e = lias_link_errors(tag, session=session, root=root)
    out = pd.DataFrame(
        {
            "t": e["t"].to_numpy(float),
            "anchor_id": e["anchor_id"].astype(str).to_numpy(),
            "reference": e["true_m"].to_numpy(float),
            "measured": e["range_m"].to_numpy(float),
        }
    )
    out["reference_system"] = "LIAS motion capture (tag pose interpolated to the range stamps)"
    return out.sort_values(["anchor_id", "t"], kind="stable").reset_index(drop=True)


@dataclass(frozen=True)
class LiasLinkCalibration:
    """Result of :func:`lias_link_calibration`.

    Attributes
    ----------
    table : pandas.DataFrame
        One row per (tag, anchor): ``n``, ``n_flagged``, ``d_min``, ``d_max``, ``d_median`` (m),
        ``scale``, ``scale_low``, ``scale_high``, ``bias``, ``bias_low``, ``bias_high`` (m),
        ``sigma`` (residual std, m), ``rho1`` (lag-1 autocorrelation of the residuals),
        ``n_eff``, ``median_error`` (m), the authors' ``auth_bias``, ``auth_scale``
        (= 1 + slope), ``auth_sigma`` and the comparison ``pred_diff_at_median`` =
        (this fit - the authors' model) at ``d_median`` (m), ``auth_pred_minus_median``.
    screening : str
        The outlier rule on the residuals of a first fit.
    notes : tuple of str
    """

    table: pd.DataFrame
    screening: str
    notes: tuple[str, ...]


def lias_link_calibration(
    *,
    session: str = "dynamic_fast",
    tags: tuple[int, ...] = (0, 1, 2),
    root: str | os.PathLike[str] | None = None,
    threshold: float = 5.0,
    confidence: float = 0.95,
) -> LiasLinkCalibration:
    """Per-link ``measured = scale * true + bias`` (ordinary least squares) against the mocap.

    A first fit's residuals are screened with the robust z > ``threshold`` rule
    (:func:`flag_outliers`), then the line is refitted. The intervals are t intervals whose
    standard errors are inflated for the serial correlation of the residuals
    (``n_eff = n (1 - rho1) / (1 + rho1)``): consecutive ranges at ~100 Hz are not independent.

    Returns
    -------
    LiasLinkCalibration
    """
    from roboloc.io.datasets import load_lias_calibration

    auth = load_lias_calibration(root=root)
    rows = []
    rule = ""
    for tag in tags:
        e = lias_link_errors(tag, session=session, root=root)
        for aid, g in e.groupby("anchor_id", sort=True):
            d = g["true_m"].to_numpy(float)
            r = g["range_m"].to_numpy(float)
            if d.size < 20:
                raise DataError(f"LIAS tag {tag} anchor {aid}: only {d.size} ranges")
            b1, b0 = np.polyfit(d, r, 1)
            out = flag_outliers(r - (b1 * d + b0), "mad", threshold=threshold, name=f"t{tag}-{aid}")
            rule = rule or out.rule.split(":")[0]
            _enough_after_screen(f"LIAS tag {tag} anchor {aid}", d.size, out.n_flagged, out.rule, 3)
            k = ~out.mask
            dk, rk = d[k], r[k]
            X = np.column_stack([dk, np.ones_like(dk)])
            beta, *_ = np.linalg.lstsq(X, rk, rcond=None)
            res = rk - X @ beta
            n = rk.size
            s2 = float(res @ res / (n - 2))
            rho = float(np.corrcoef(res[:-1], res[1:])[0, 1])
            n_eff = max(n * (1.0 - rho) / (1.0 + rho), 3.0)
            cov = np.linalg.inv(X.T @ X) * s2 * (n / n_eff)
            se = np.sqrt(np.diag(cov))
            tq = float(sps.t.ppf(0.5 + confidence / 2.0, n_eff - 2))
            ai = int(str(aid).lstrip("a"))
            arow = auth[(auth["tag"] == tag) & (auth["anchor"] == ai)]
            if arow.empty:
                raise DataError(f"LIAS authors' table: no row for tag {tag}, anchor {ai}")
            ab = float(arow["bias_m"].iloc[0])
            asl = float(arow["slope"].iloc[0])
            dmed = float(np.median(dk))
            med_err = float(np.median(rk - dk))
            mine = (beta[0] - 1.0) * dmed + beta[1]
            theirs = asl * dmed + ab
            rows.append(
                {
                    "tag": tag,
                    "anchor_id": str(aid),
                    "n": n,
                    "n_flagged": out.n_flagged,
                    "d_min": float(dk.min()),
                    "d_max": float(dk.max()),
                    "d_median": dmed,
                    "scale": float(beta[0]),
                    "scale_low": float(beta[0] - tq * se[0]),
                    "scale_high": float(beta[0] + tq * se[0]),
                    "bias": float(beta[1]),
                    "bias_low": float(beta[1] - tq * se[1]),
                    "bias_high": float(beta[1] + tq * se[1]),
                    "sigma": math.sqrt(s2),
                    "rho1": rho,
                    "n_eff": n_eff,
                    "median_error": med_err,
                    "auth_bias": ab,
                    "auth_scale": 1.0 + asl,
                    "auth_sigma": float(arow["sigma_m"].iloc[0]),
                    "pred_diff_at_median": float(mine - theirs),
                    "auth_pred_minus_median": float(theirs - med_err),
                }
            )
    notes = (
        "authors' model r = d + bias + slope d, i.e. scale = 1 + slope (load_lias_calibration)",
        "true distance: 3-D, tag position from load_lias (yaw-only rotation of the tag offset) "
        "interpolated linearly to the range stamps",
        "scale and bias are strongly anti-correlated when a link covers a short distance range; "
        "compare the predictions at the link's median distance rather than the coefficients",
    )
    return LiasLinkCalibration(table=pd.DataFrame(rows), screening=rule, notes=notes)
