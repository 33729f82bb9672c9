"""``roboloc demo``: the paper end to end on the built-in lab, written as one report.

The stages (:data:`STAGES`) follow the paper's workflow and carry it on to what it leaves as
future work:

1. the three calibration campaigns of Section V, simulated and analysed with
   :mod:`roboloc.calibrate.protocols`: the process error (V-A, Fig. 3), the IMU on the polar
   pattern (V-C, Fig. 5) and the UWB 5 x 5 grid (V-D, Fig. 6);
2. the noise models they produce (one ``noise.toml``) and the technique advisor's verdicts
   (:func:`roboloc.calibrate.advisor.advise`) for UWB ranging and for IMU dead reckoning;
3. the self-navigation experiment of Section VI at 1.0 and 0.5 m/s
   (:func:`roboloc.experiments.self_navigation.self_navigation_study`) with the filter's IMU
   noise taken from the IMU calibration;
4. the Table I error split of the paper's scalar Kalman filter with the calibrated e_r and e_m
   (:func:`roboloc.experiments.paper.scalar_kalman_study`);
5. the techniques in the lab (EKF, UKF, PF with and without resampling, grid;
   :func:`roboloc.experiments.lab_uwb.lab_uwb_study`) with the calibrated UWB noise;
6. a fresh lab log run through ``roboloc run``'s library path
   (:func:`roboloc.pipeline.localize`) with and without the calibrated noise file: RMSE, NEES
   and each anchor's NIS;
7. the comparison campaign (KF / EKF / UKF / grid / PF x IMU / UWB / both x 2-D / 3-D x seeds)
   through :mod:`roboloc.compare` when that package is installed;
8. the report: ``report.html`` (one self-contained page), ``summary.json`` (every number on
   the page), ``noise.toml`` and ``figures/*.png``.

The output folder is written atomically (complete or absent); every file has mode 0644.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roboloc import __version__
from roboloc.errors import ConfigError
from roboloc.io.atomic import atomic_directory
from roboloc.rng import spawn

__all__ = ["STAGES", "DemoResult", "StageFn", "headline", "run_demo", "write_demo"]

log = logging.getLogger(__name__)

STAGES: dict[str, str] = {
    "process": "process calibration (Section V-A)",
    "imu": "IMU calibration (Section V-C)",
    "uwb": "UWB calibration (Section V-D)",
    "advisor": "noise models and technique advisor",
    "self_navigation": "self-navigation at 1.0 and 0.5 m/s (Section VI)",
    "table1": "Table I error split",
    "lab": "techniques in the lab",
    "calibrated_run": "calibrated run, NEES and NIS",
    "comparison": "comparison campaign",
    "report": "report",
}
"""The demo's stages in order, id -> description; ``on_stage`` receives each description as
the stage starts; ``summary["timings_s"]`` is keyed by the ids."""

StageFn = Callable[[str, int, int], None]
"""``on_stage(name, index, total)``: called when stage ``index`` (0-based) of ``total`` starts."""

ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class _Sizes:
    n_boot: int
    process_reps: int
    imu_reps: int
    uwb_per_point: int
    selfnav_seeds: int
    n_perm: int
    scalar_runs: int
    lab_duration: float
    lab_particles: int
    run_duration: float


_FULL = _Sizes(1000, 20, 20, 100, 30, 10000, 2000, 60.0, 2000, 60.0)
_QUICK = _Sizes(200, 10, 10, 30, 10, 2000, 300, 30.0, 400, 30.0)


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` wrote.

    Attributes
    ----------
    out : Path
        The output folder.
    report : Path
        ``out / "report.html"``.
    summary : dict
        The content of ``summary.json`` (every number of the report).
    elapsed_s : float
        Wall time of the whole demo (s).
    """

    out: Path
    report: Path
    summary: dict[str, Any]
    elapsed_s: float


# --------------------------------------------------------------------------------------------
# summary helpers: plain JSON values (NaN / inf -> None)
# --------------------------------------------------------------------------------------------


def _f(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _pair(lo: Any, hi: Any) -> list[float | None]:
    return [_f(lo), _f(hi)]


def _stats(st: Any, fit: Any = None) -> dict[str, Any]:
    """An ErrorStatistics (and its FitReport) as summary values."""
    sw = next((t for t in st.tests if t.name == "shapiro_wilk"), None)
    d: dict[str, Any] = {
        "n": int(st.n),
        "mean": _f(st.mean),
        "mean_ci": _pair(st.mean_ci_t.low, st.mean_ci_t.high),
        "std": _f(st.std),
        "std_ci": _pair(st.std_ci_chi2.low, st.std_ci_chi2.high),
        "skewness": _f(st.skewness),
        "excess_kurtosis": _f(st.excess_kurtosis),
        "shapiro_p": _f(sw.p_value) if sw is not None else None,
        "normal": bool(st.normal),
        "biased": bool(st.biased),
        "verdict": str(st.verdict),
        "unit": str(st.unit),
    }
    if fit is not None:
        d["family_bic"] = str(fit.selected_bic)
        d["delta_bic"] = {k: _f(v) for k, v in fit.delta_bic().items()}
    return d


def _advice(a: Any) -> dict[str, Any]:
    return {
        "technique": a.technique,
        "name": a.name,
        "scores": {k: _f(v) for k, v in a.scores.items()},
        "alternatives": [t for t, _ in a.alternatives],
        "reasons": list(a.reasons),
        "actions": list(a.actions),
        "findings": {
            f.name: {
                "gaussian": bool(f.gaussian),
                "biased": bool(f.biased),
                "heavy_tails": bool(f.heavy_tails),
                "skewed": bool(f.skewed),
                "multimodal": bool(f.multimodal),
                "evidence": f.evidence,
            }
            for f in a.findings
        },
    }


def _png(fig: Any) -> bytes:
    from roboloc.report.html import png_bytes

    return png_bytes(fig)


# --------------------------------------------------------------------------------------------
# the stages
# --------------------------------------------------------------------------------------------


def _process(sz: _Sizes, rng: Any, S: dict[str, Any], figs: dict[str, bytes]) -> Any:
    from roboloc.calibrate.figures import error_histogram, process_vs_speed
    from roboloc.calibrate.protocols import analyse_process, simulate_process_campaign

    g_sim, g_an = spawn(rng, 2)
    table = simulate_process_campaign(repetitions=sz.process_reps, seed=g_sim)
    pc = analyse_process(table, n_boot=sz.n_boot, seed=g_an)
    err = (table["measured"] - table["reference"]).to_numpy(float)
    is_x = (table["axis"].astype(str) == "x").to_numpy()
    speeds = sorted({float(v) for v in table["speed"]})
    S["process"] = {
        "speeds": speeds,
        "repetitions": sz.process_reps,
        "n_runs": int(is_x.sum()),
        "x": _stats(pc.merged["x"], pc.fits.get("x")),
        "y": _stats(pc.merged["y"], pc.fits.get("y")) if "y" in pc.merged else None,
        "mean_distance_m": float(table.loc[is_x, "distance"].mean()),
        "relation_x": pc.selected["x"],
        "bias_per_m": _f(pc.bias_relation["x"]["slope"]),
        "bias_per_m_ci": _pair(*pc.bias_relation["x"]["slope_ci"]),
        "paper_sigma_r": _f(pc.q["paper_sigma_r"]),
        "random_walk_sigma_rate": _f(pc.q["random_walk_sigma_rate"]),
        "v_ref": _f(pc.v_ref),
        "dt_ref": _f(pc.dt_ref),
    }
    S["process"]["x"]["mean_mm"] = 1000 * (S["process"]["x"]["mean"] or math.nan)
    figs["fig3_process_x"] = _png(
        error_histogram(err[is_x], pc.fits.get("x"), title="process error, x (Fig. 3)")
    )
    figs["process_vs_speed"] = _png(process_vs_speed(pc, "x"))
    return pc


def _imu(sz: _Sizes, rng: Any, S: dict[str, Any], figs: dict[str, bytes]) -> Any:
    from roboloc.calibrate.figures import error_histogram
    from roboloc.calibrate.protocols import ImuTruth, analyse_imu, simulate_imu_campaign

    g_sim, g_an = spawn(rng, 2)
    truth = ImuTruth()
    table = simulate_imu_campaign(repetitions=sz.imu_reps, truth=truth, seed=g_sim)
    ic = analyse_imu(table, n_boot=sz.n_boot, seed=g_an)
    err = (table["measured"] - table["reference"]).to_numpy(float)
    sensor = table["sensor"].astype(str).to_numpy()
    axis = table["axis"].astype(str).to_numpy()
    S["imu"] = {
        "repetitions": sz.imu_reps,
        "n_rays": truth.n_rays,
        "accel_along": _stats(ic.stats["accel.along"], ic.fits.get("accel.along")),
        "gyro": _stats(ic.stats["gyro"], ic.fits.get("gyro")),
        "accel_sigma": _f(ic.accel_sigma),
        "accel_sigma_ci": _pair(*ic.accel_sigma_ci),
        "accel_sigma_true": truth.imu.accel_sigma,
        "accel_bias_x": _f(ic.accel_bias[0]),
        "accel_bias_x_ci": _pair(*ic.accel_bias_ci[0]),
        "accel_bias_x_true": float(truth.imu.accel_bias[0]),
        "gyro_sigma": _f(ic.gyro_sigma),
        "gyro_sigma_ci": _pair(*ic.gyro_sigma_ci),
        "gyro_sigma_true": truth.imu.gyro_sigma,
        "gyro_bias": _f(ic.gyro_bias),
        "gyro_bias_ci": _pair(*ic.gyro_bias_ci),
        "gyro_bias_true": float(truth.imu.gyro_bias[2]),
        "accel_rel_error_percent": 100 * float(ic.stats["accel.along"].std) / truth.outer_radius,
    }
    figs["fig5_accel"] = _png(
        error_histogram(
            err[(sensor == "accel") & (axis == "along")],
            ic.fits.get("accel.along"),
            title="IMU accelerometer: displacement error along the ray (Fig. 5)",
        )
    )
    figs["fig5_gyro"] = _png(
        error_histogram(
            err[sensor == "gyro"],
            ic.fits.get("gyro"),
            title="IMU gyroscope: angle error (Fig. 5)",
            unit="rad",
        )
    )
    return ic


def _uwb(sz: _Sizes, rng: Any, S: dict[str, Any], figs: dict[str, bytes]) -> Any:
    from roboloc.calibrate.figures import error_histogram, spatial_map
    from roboloc.calibrate.protocols import UwbTruth, analyse_uwb, simulate_uwb_campaign

    g_sim, g_an = spawn(rng, 2)
    truth = UwbTruth()
    table = simulate_uwb_campaign(n_per_point=sz.uwb_per_point, truth=truth, seed=g_sim)
    uc = analyse_uwb(table, n_boot=sz.n_boot, seed=g_an)
    err = (table["measured"] - table["reference"]).to_numpy(float)
    keep = ~table.index.isin(list(uc.excluded))
    per = {}
    for a, st in uc.per_anchor.items():
        per[a] = {
            "bias": _f(st.mean),
            "bias_ci": _pair(st.mean_ci_t.low, st.mean_ci_t.high),
            "bias_true": float(truth.anchor_bias[a]),
            "sigma": _f(st.std),
            "n": int(st.n),
            "nlos_flagged": int(uc.nlos.get(a, {}).get("n_flagged", 0)),
        }
    S["uwb"] = {
        "grid": [5, 5],
        "n_per_point": sz.uwb_per_point,
        "n_ranges": len(table),
        "pooled": _stats(uc.pooled, uc.pooled_fit),
        "residual": _stats(uc.residual, uc.residual_fit),
        "sigma_true": float(truth.sigma),
        "per_anchor": per,
        "n_nlos_flagged": len(uc.nlos_flagged),
        "n_los_true_blocked": int((~table["los"].astype(bool)).sum()),
    }
    figs["fig6_uwb"] = _png(
        error_histogram(err[keep], uc.pooled_fit, title="UWB range error, pooled (Fig. 6)")
    )
    anchors = {a.id: (float(a.position[0]), float(a.position[1])) for a in truth.world.anchors}
    figs["uwb_bias_map"] = _png(
        spatial_map(
            uc.spatial, value="bias", anchors=anchors, title="UWB mean range error per point"
        )
    )
    return uc


def _advisor(pc: Any, ic: Any, uc: Any, S: dict[str, Any]) -> tuple[Any, Any]:
    from roboloc.calibrate.advisor import ModelDescription, advise

    nm = uc.noise_model()
    for part in (ic.noise_model(), pc.noise_model()):
        for k, v in part.sensors.items():
            nm = nm.with_sensor(k, v)
    uwb_nm = uc.noise_model()
    a_uwb = advise(uwb_nm, ModelDescription(linear=False, state_dim=4))
    imu_items = {k: v for k, v in nm.sensors.items() if k.startswith("imu.") or k == "process"}
    a_imu = advise(imu_items, ModelDescription(linear=False, state_dim=5))
    S["advisor"] = {
        "uwb": {**_advice(a_uwb), "model": "UWB ranges, constant velocity, 4 states"},
        "imu": {**_advice(a_imu), "model": "IMU dead reckoning (InertialPlanar), 5 states"},
    }
    return nm, uwb_nm


def _selfnav(sz: _Sizes, seed: int, ic: Any, S: dict[str, Any], figs: dict[str, bytes]) -> None:
    from roboloc.eval.consistency import chi2_bounds
    from roboloc.experiments.self_navigation import self_navigation_study
    from roboloc.report.figures import decision_nees_figure, self_navigation_figure

    study = self_navigation_study(
        (1.0, 0.5),
        n_seeds=sz.selfnav_seeds,
        seed=seed,
        n_boot=sz.n_boot,
        n_perm=sz.n_perm,
        filter_sigma=(ic.accel_sigma, ic.gyro_sigma),
    )
    N = study.n_seeds
    lo, hi = chi2_bounds(2, N)
    per: list[dict[str, Any]] = []
    for p, v in enumerate(study.speeds):
        avg = study.nees[p].mean(axis=0)  # (S,) run-averaged NEES per decision point
        per.append(
            {
                "speed": float(v),
                "mean_error_mm": 1000 * float(study.mean[p]),
                "ci_t_mm": [1000 * float(study.ci_t[p, 0]), 1000 * float(study.ci_t[p, 1])],
                "ci_boot_mm": [
                    1000 * float(study.ci_boot[p, 0]),
                    1000 * float(study.ci_boot[p, 1]),
                ],
                "rms_mm": 1000 * float(study.rms[p]),
                "imu_only_time_s": float(study.seg_time[p].mean()),
                "along_mean_mm": 1000 * float(study.along_mean[p]),
                "along_closed_form_mm": 1000 * float(study.along_closed_form[p]),
                "nees_mean": _f(study.nees[p].mean()),
                "nees_points_in_bounds": int(np.count_nonzero((avg >= lo) & (avg <= hi))),
                "n_points": int(avg.size),
            }
        )
    c = study.comparisons[0]
    S["self_navigation"] = {
        "n_seeds": N,
        "imu_model": study.imu.name,
        "filter_sigma": [float(ic.accel_sigma), float(ic.gyro_sigma)],
        "nees_bounds": [lo, hi],
        "speeds": per,
        "diff_mm": 1000 * c.diff,
        "welch_p": _f(c.welch_p),
        "perm_p": _f(c.perm_p),
    }
    figs["fig8_self_navigation"] = _png(self_navigation_figure(study))
    figs["selfnav_nees"] = _png(decision_nees_figure(study))


def _table1(
    sz: _Sizes, rng: Any, pc: Any, uc: Any, S: dict[str, Any], figs: dict[str, bytes]
) -> None:
    from roboloc.experiments.paper import scalar_kalman_study
    from roboloc.report.figures import scalar_kalman_figure

    sigma_r = float(pc.q["paper_sigma_r"])
    sigma_m = float(uc.residual.std)
    st = scalar_kalman_study(
        speed=float(pc.v_ref),
        dt=float(pc.dt_ref),
        sigma_r=sigma_r,
        sigma_m=sigma_m,
        n_runs=sz.scalar_runs,
        seed=rng,
    )
    ss = st.filt.steady_state()
    S["table1"] = {
        "n_runs": st.n_runs,
        "sigma_r": sigma_r,
        "sigma_m": sigma_m,
        "Q": float(st.filt.Q),
        "R": float(st.filt.R),
        "mse_r": float(st.mse_r),
        "mse_m": float(st.mse_m),
        "P_final": float(st.P[-1]),
        "mse_p_final": float(st.mse_p[-1]),
        "C_final": float(st.C[-1]),
        "mse_e_final": float(st.mse_e[-1]),
        "K_final": float(st.K[-1]),
        "K_steady": float(ss.K),
        "reduction": float(st.mse_e[-1] / st.mse_p[-1]),
        "reduction_predicted": float(st.C[-1] / st.P[-1]),
    }
    figs["table1_scalar"] = _png(scalar_kalman_figure(st))


def _lab(sz: _Sizes, rng: Any, uc: Any, S: dict[str, Any], figs: dict[str, bytes]) -> None:
    from roboloc.eval.consistency import nees
    from roboloc.experiments.lab_uwb import lab_uwb_study
    from roboloc.report.figures import ess_figure, nees_time_figure

    bias = float(np.mean([s.mean for s in uc.per_anchor.values()]))
    # the pure SIS run degenerates on purpose (the page shows and names it): its weight-collapse
    # warnings are expected, not news for the terminal
    pf_log = logging.getLogger("roboloc.filters.backends.particle")
    drop = logging.Filter("no-such-logger")  # passes nothing
    pf_log.addFilter(drop)
    try:
        lab = lab_uwb_study(
            duration=sz.lab_duration,
            n_particles=sz.lab_particles,
            sigma=float(uc.residual.std),
            bias=bias,
            seed=rng,
        )
    finally:
        pf_log.removeFilter(drop)
    tech: dict[str, Any] = {}
    series = {}
    for name, r in lab.runs.items():
        ess_final = float(r.ess[-1]) if r.ess is not None else None
        degenerate = ess_final is not None and ess_final < 2.0
        tech[name] = {
            "rmse_m": _f(r.rmse_m),
            "nees_mean": _f(r.nees_mean),
            "nees_in_bounds_frac": _f(r.nees_in_bounds_frac),
            "runtime_s": _f(r.runtime_s),
            "ess_final": ess_final,
            "degenerate": degenerate,
        }
        if not degenerate:
            e = r.position - lab.truth[: r.position.shape[0]]
            series[name] = (r.t, nees(e, r.cov + 1e-12 * np.eye(2)))
    S["lab"] = {
        "duration_s": sz.lab_duration,
        "n_particles": sz.lab_particles,
        "sigma": float(uc.residual.std),
        "bias": bias,
        "techniques": tech,
    }
    figs["lab_nees"] = _png(nees_time_figure(series))
    figs["lab_ess"] = _png(ess_figure(lab.runs))


def _calibrated_run(
    sz: _Sizes, seed: int, uwb_nm: Any, S: dict[str, Any], figs: dict[str, bytes]
) -> None:
    from roboloc.calibrate.protocols import simulate_uwb_log
    from roboloc.eval.association import interpolate_states
    from roboloc.eval.consistency import consistency_summary, nees, nis_summaries
    from roboloc.pipeline import localize
    from roboloc.report.figures import nees_time_figure, nis_figure

    log_seed = int(np.random.SeedSequence([seed, 0xDE30]).generate_state(1)[0])
    lg = simulate_uwb_log(seed=log_seed, duration=sz.run_duration)
    truth = lg.truth
    tt = truth["t"].to_numpy(float)
    xy = truth[["x", "y"]].to_numpy(float)
    out: dict[str, Any] = {"duration_s": sz.run_duration, "log_seed": log_seed}
    series = {}
    cal_est = None
    for label, nm in (("calibrated", uwb_nm), ("uncalibrated", None)):
        est = localize(lg, noise_model=nm)
        pc = list(est.position_columns)[:2]
        pos = est.mean[:, pc]
        cov = est.cov[:, pc][:, :, pc]
        err = pos - interpolate_states(est.t, tt, xy)
        ne = nees(err, cov)
        cs = consistency_summary(ne, 2)
        nis = nis_summaries(est.traces)
        out[label] = {
            "rmse_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
            "nees_mean": _f(cs.mean),
            "nees_in_bounds_frac": _f(cs.in_bounds_frac),
            "filter": str(est.resolved.get("filter", "")),
            "nis": {
                k: {
                    "n": int(v.n),
                    "mean": _f(v.mean),
                    "bounds": _pair(v.lower, v.upper),
                    "in_bounds_frac": _f(v.in_bounds_frac),
                    "mean_in_bounds": bool(v.mean_in_bounds),
                }
                for k, v in nis.items()
            },
        }
        series[f"EKF, {label} noise"] = (est.t, ne)
        if nm is not None:
            cal_est = est
    S["calibrated_run"] = out
    figs["run_nees"] = _png(nees_time_figure(series))
    assert cal_est is not None  # the first loop pass sets it
    figs["run_nis"] = _png(nis_figure(cal_est.traces))


#: The demo's comparison campaign: every filter x IMU (dead reckoning reset at the QR codes,
#: the paper's Section VI set-up) / UWB ranges / both x 2-D / 3-D, in the lab with the anchors
#: at two heights (``examples/paper_lab_two_heights.toml``: 3-D is observable there, not with
#: the four anchors of one plane), each log cut to ``duration`` seconds; ``--quick``: every
#: filter on UWB ranges in 2-D only.
COMPARISON_AXES: dict[str, Any] = {
    "filters": ("kf", "ekf", "ukf", "grid", "pf"),
    "sensors": ("imu+qr", "uwb_range", "imu+uwb_range"),
    "dims": (2, 3),
}
COMPARISON_AXES_QUICK: dict[str, Any] = {
    "filters": ("kf", "ekf", "ukf", "grid", "pf"),
    "sensors": ("uwb_range",),
    "dims": (2,),
}


def _comparison(
    quick: bool,
    seed: int,
    workers: int | None,
    S: dict[str, Any],
    figs: dict[str, bytes],
    files: dict[str, bytes],
    on_progress: ProgressFn | None,
) -> None:
    try:
        from roboloc.compare import Campaign, run_campaign
        from roboloc.resources import example_path
    except ImportError as exc:
        S["comparison"] = {
            "status": "not run",
            "reason": f"the comparison campaign package roboloc.compare is not available ({exc})",
        }
        return
    import shutil
    import tempfile

    from roboloc.report.figures import comparison_figure

    n_seeds, duration, n_particles = (2, 5.0, 200) if quick else (3, 8.0, 200)
    axes = COMPARISON_AXES_QUICK if quick else COMPARISON_AXES
    scenario = example_path("paper_lab_two_heights")
    campaign = Campaign.from_axes(
        scenario,
        filters=axes["filters"],
        sensors=axes["sensors"],
        dims=axes["dims"],
        seeds=n_seeds,
        seed=seed,
        duration=duration,
        overrides={
            # a 3-D inertial filter needs its start heading (the dock's): as examples/paper_campaign
            **(
                {"dims": {"3": {"prior": {"heading": 0.0, "heading_sigma": 0.3}}}}
                if 3 in axes["dims"]
                else {}
            ),
            "filter": {"pf": {"particles": {"n_particles": n_particles}}},
        },
        name="demo_comparison",
        metrics=["rmse_m", "nees_in_bounds_frac", "runtime_s"],
        compare=["rmse_m"],
        n_boot=1000,
    )
    tmp = Path(tempfile.mkdtemp(prefix="roboloc-demo-compare-"))
    try:
        # default one worker, in this process: the campaign is small, and each worker process
        # of the pool would import roboloc and load its compiled kernels again
        res = run_campaign(
            campaign,
            tmp / "campaign",
            workers=1 if workers is None else workers,
            on_progress=on_progress,
            figures=False,
        )
        for name in ("summary.csv", "comparisons.csv", "not_applicable.csv"):
            f = tmp / "campaign" / name
            if f.is_file():
                files[f"comparison/{name}"] = f.read_bytes()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows: list[dict[str, Any]] = []
    for _, r in res.summary.iterrows():
        rows.append(
            {
                "label": f"{r['filter']} / {r['sensors']} / {int(r['dims'])}-D",
                "filter": str(r["filter"]),
                "sensors": str(r["sensors"]),
                "dims": int(r["dims"]),
                "n": int(r["n_ok"]),
                "n_failed": int(r["n_failed"]),
                "rmse_mean": _f(r["rmse_m_mean"]),
                "rmse_median": _f(r["rmse_m_median"]),
                "rmse_ci": _pair(r["rmse_m_ci_lo"], r["rmse_m_ci_hi"]),
                "nees_in_bounds": _f(r["nees_in_bounds_frac_mean"]),
                "runtime_s": _f(r["runtime_s_mean"]),
            }
        )
    rows.sort(key=lambda d: (d["dims"], math.inf if d["rmse_mean"] is None else d["rmse_mean"]))
    comp = res.comparisons
    n_sig = int(comp["significant"].astype(bool).sum()) if len(comp) else 0
    S["comparison"] = {
        "status": "done",
        "scenario": "paper_lab_two_heights",
        "axes": {k: list(v) for k, v in axes.items()},
        "n_seeds": n_seeds,
        "duration_s": duration,
        "pf_particles": n_particles,
        "n_runs": len(res.runs),
        "n_failed": int(sum(d["n_failed"] for d in rows)),
        "rows": rows,
        "n_tests": len(comp),
        "n_significant": n_sig,
        "not_applicable": [
            f"{c.filter} / {c.sensors} / {c.dims}-D: {why}" for c, why in res.not_applicable
        ],
    }
    ok = [d for d in rows if d["rmse_mean"] is not None]
    if ok:
        figs["comparison"] = _png(
            comparison_figure(
                [d["label"] for d in ok],
                [d["rmse_mean"] for d in ok],
                [d["rmse_ci"][0] if d["rmse_ci"][0] is not None else math.nan for d in ok],
                [d["rmse_ci"][1] if d["rmse_ci"][1] is not None else math.nan for d in ok],
            )
        )


# --------------------------------------------------------------------------------------------
# the demo
# --------------------------------------------------------------------------------------------


def run_demo(
    out: str | os.PathLike[str],
    *,
    seed: int = 0,
    overwrite: bool = False,
    quick: bool = False,
    workers: int | None = None,
    on_stage: StageFn | None = None,
    on_progress: ProgressFn | None = None,
) -> DemoResult:
    """Run the paper end to end and write the report folder ``out``.

    Parameters
    ----------
    out : path
        Output folder; must not exist unless ``overwrite`` (checked before any work).
    seed : int
        Master seed (>= 0); every stage gets an independent stream derived from it, so the same
        seed gives the same numbers.
    overwrite : bool
        Replace an existing ``out`` (the old folder stays in place until the new one is
        complete).
    quick : bool
        Smaller Monte Carlo sizes (about a fifth of the work; for tests and a first look).
    workers : int, optional
        Worker processes of the comparison campaign (default 1: serial, in this process).
    on_stage : callable, optional
        ``on_stage(name, index, total)`` when each of :data:`STAGES` starts.
    on_progress : callable, optional
        ``on_progress(done, total)`` inside the comparison campaign (runs done of total).

    Returns
    -------
    DemoResult

    Raises
    ------
    ConfigError
        ``out`` exists and ``overwrite`` is False; a negative seed.
    """
    start = time.perf_counter()
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True to replace it")
    if isinstance(seed, bool) or int(seed) < 0:
        raise ConfigError(f"seed: expected an integer >= 0, got {seed!r}")
    import matplotlib

    matplotlib.use("Agg")
    sz = _QUICK if quick else _FULL
    g = spawn(int(seed), 6)
    S: dict[str, Any] = {"roboloc_version": __version__, "seed": int(seed), "quick": bool(quick)}
    figs: dict[str, bytes] = {}
    timings: dict[str, float] = {}
    timings_start: dict[str, float] = {}
    cpu_start: dict[str, float] = {}
    stage_iter = iter(enumerate(STAGES.items()))

    def stage() -> None:
        i, (sid, name) = next(stage_iter)
        timings_start[sid] = time.perf_counter()
        cpu_start[sid] = time.process_time()
        log.info("stage %d/%d: %s", i + 1, len(STAGES), name)
        if on_stage is not None:
            on_stage(name, i, len(STAGES))

    stage()
    pc = _process(sz, g[0], S, figs)
    stage()
    ic = _imu(sz, g[1], S, figs)
    stage()
    uc = _uwb(sz, g[2], S, figs)
    stage()
    nm, uwb_nm = _advisor(pc, ic, uc, S)
    stage()
    _selfnav(sz, int(seed), ic, S, figs)
    stage()
    _table1(sz, g[3], pc, uc, S, figs)
    stage()
    _lab(sz, g[4], uc, S, figs)
    stage()
    _calibrated_run(sz, int(seed), uwb_nm, S, figs)
    stage()
    files: dict[str, bytes] = {}
    _comparison(quick, int(seed), workers, S, figs, files, on_progress)
    stage()
    names = list(timings_start)
    cpu: dict[str, float] = {}
    for a, b in zip(names, [*names[1:], None], strict=True):
        end = timings_start[b] if b is not None else time.perf_counter()
        cend = cpu_start[b] if b is not None else time.process_time()
        timings[a] = end - timings_start[a]
        cpu[a] = cend - cpu_start[a]
    S["timings_s"] = {k: round(v, 3) for k, v in timings.items() if k != "report"}
    S["cpu_s"] = {k: round(v, 3) for k, v in cpu.items() if k != "report"}

    write_demo(target, S, figs, nm, overwrite=overwrite, files=files)
    elapsed = time.perf_counter() - start
    log.info("demo written to %s in %.1f s", target, elapsed)
    return DemoResult(out=target, report=target / "report.html", summary=S, elapsed_s=elapsed)


def write_demo(
    out: str | os.PathLike[str],
    summary: Mapping[str, Any],
    figures: Mapping[str, bytes],
    noise_model: Any,
    *,
    overwrite: bool = False,
    files: Mapping[str, bytes] | None = None,
) -> Path:
    """Write the demo folder atomically: ``report.html``, ``summary.json``, ``noise.toml``,
    ``figures/<name>.png`` and any ``files`` (relative path -> bytes, e.g. the comparison
    campaign's ``comparison/summary.csv``); files 0644, folders 0755.

    The folder appears complete or not at all; with ``overwrite`` an existing folder is
    replaced only once the new one is complete.
    """
    from roboloc.report.demo import demo_report_html

    page = demo_report_html(summary, figures)
    target = Path(out)
    with atomic_directory(target, overwrite=overwrite) as tmp:
        (tmp / "summary.json").write_text(
            json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8"
        )
        (tmp / "report.html").write_text(page, encoding="utf-8")
        noise_model.save(tmp / "noise.toml")
        fdir = tmp / "figures"
        fdir.mkdir()
        for name, png in figures.items():
            (fdir / f"{name}.png").write_bytes(png)
        for rel, data in (files or {}).items():
            dest = tmp / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(data)
        _chmod_tree(tmp)
    return target


def _chmod_tree(root: Path) -> None:
    """Files 0644, folders 0755 (readable by others, like any file the user writes)."""
    for p in root.rglob("*"):
        os.chmod(p, 0o755 if p.is_dir() else 0o644)


def headline(summary: Mapping[str, Any]) -> list[tuple[str, str]]:
    """A few (label, value) lines for the terminal, computed from the summary."""
    rows: list[tuple[str, str]] = []
    u = summary["uwb"]["residual"]
    rows.append(
        ("UWB range error after bias removal", f"sigma {1000 * (u['std'] or math.nan):.1f} mm")
    )
    adv = summary["advisor"]
    rows.append(("advisor: UWB ranging", adv["uwb"]["name"]))
    rows.append(("advisor: IMU dead reckoning", adv["imu"]["name"]))
    for d in summary["self_navigation"]["speeds"]:
        rows.append(
            (
                f"self-navigation {d['speed']:g} m/s: decision-point error",
                f"{d['mean_error_mm']:.2f} mm "
                f"(95 % CI {d['ci_t_mm'][0]:.2f}-{d['ci_t_mm'][1]:.2f})",
            )
        )
    cr = summary["calibrated_run"]
    rows.append(
        (
            "lab run RMSE, calibrated / uncalibrated noise",
            f"{1000 * cr['calibrated']['rmse_m']:.0f} / "
            f"{1000 * cr['uncalibrated']['rmse_m']:.0f} mm",
        )
    )
    comp = summary["comparison"]
    if comp["status"] == "done" and comp["rows"]:
        for dims in (2, 3):
            best = [d for d in comp["rows"] if d["dims"] == dims and d["rmse_mean"] is not None]
            if best:
                b = best[0]  # rows are sorted by dims, then mean RMSE
                rows.append(
                    (
                        f"comparison, best {dims}-D ({b['n']} seeds)",
                        f"{b['filter']} with {b['sensors']}: RMSE {b['rmse_mean']:.3f} m",
                    )
                )
    else:
        rows.append(("comparison campaign", f"not run: {comp['reason']}"))
    return rows
