"""Real-data benchmarks: TUC labyrinth (2-D, UWB + wheels), UTIL flight (3-D, TDOA + IMU).

Both benchmarks calibrate the sensor errors with :mod:`roboloc.calibrate` on a *calibration
subset* of the run against the dataset's own truth (the reference system), write a
:class:`~roboloc.calibrate.noisefile.NoiseModel`, run the filters on the whole run with that
noise model, and report the accuracy on the whole run and on the held-out rest separately.

* :func:`tuc_labyrinth_benchmark` goes through :func:`roboloc.pipeline.localize` (EKF, UKF,
  PF; unicycle motion driven by the wheel odometry; chi-square-gated per-anchor ranges).
* :func:`util_flight_benchmark` goes through :func:`roboloc.pipeline.localize` as well, with
  :func:`util_flight_config`: ``dims = 3``, ``motion.kind = "inertial3d"`` (the 15-state
  model of :mod:`roboloc.models.inertial3d`, IMU as control input averaged to
  ``imu_rate_hz`` increments), one :class:`~roboloc.models.inertial3d.Tdoa3D` per anchor pair
  with the antenna lever arm, and the error-state EKF
  (:class:`~roboloc.filters.eskf.ErrorStateEKF`) or the plain EKF (rotation-vector attitude).

See ``docs/realdata.md`` for the figures and the command that regenerates them.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from roboloc.calibrate import NoiseModel, SensorNoise, describe_errors, fit_families
from roboloc.core.result import FilterResult
from roboloc.errors import ConfigError, DataError
from roboloc.eval.consistency import chi2_bounds, nees
from roboloc.io.datasets import load_tuc_labyrinth, load_util_flight
from roboloc.io.log import Log
from roboloc.models.inertial3d import antenna_moments
from roboloc.models.noise import Gaussian1D
from roboloc.pipeline import RunConfig, localize

__all__ = [
    "TUC_REFERENCE",
    "UTIL_REFERENCE",
    "antenna_track",
    "calibrate_tuc_ranges",
    "calibrate_util",
    "tuc_data_heading",
    "tuc_initial_heading",
    "tuc_labyrinth_benchmark",
    "util_flight_benchmark",
    "util_flight_config",
    "util_noise_model",
]

Array = NDArray[np.float64]

TUC_REFERENCE = {
    "filterpy_ekf_rmse_2d": 0.137,
    "dead_reckoning_rmse_2d": 1.63,
    "least_squares_last4_rmse_2d": 0.19,
}
"""Reference 2-D RMSE (m) of the TUC labyrinth run (whole run), from the dataset README / brief."""

UTIL_REFERENCE = {
    "authors_eskf_rmse_3d": 0.255,
    "authors_eskf_rmse_3d_downsampled": 0.27,
    "authors_eskf_rmse_horizontal": 0.13,
    "authors_eskf_rmse_vertical": 0.23,
    "window_s": (6.4, 60.0),
}
"""The UTIL authors' ESKF on this flight (m, Vicon antenna position, t = 6.4-60 s)."""


# ============================================================================== TUC labyrinth
def _range_errors(log: Log) -> tuple[pd.DataFrame, Array]:
    tr = log.truth
    uw = log.tables["uwb_range"]
    an = log.anchors.set_index("anchor_id")
    gx = np.interp(uw["t"], tr["t"], tr["x"])
    gy = np.interp(uw["t"], tr["t"], tr["y"])
    ax = an.loc[uw["anchor_id"], "x"].to_numpy()
    ay = an.loc[uw["anchor_id"], "y"].to_numpy()
    return uw, uw["range_m"].to_numpy() - np.hypot(gx - ax, gy - ay)


def calibrate_tuc_ranges(
    log: Log, calib_fraction: float = 0.2, *, seed: int = 0
) -> tuple[NoiseModel, float, dict[str, Any]]:
    """Calibrate the UWB range errors of the TUC run on its first ``calib_fraction`` of time.

    Errors are measured minus the distance from the truth (interpolated to the range times)
    to the anchor. Per anchor: :func:`~roboloc.calibrate.describe_errors` (mean = bias, std =
    sigma, BCa intervals, normality tests) and :func:`~roboloc.calibrate.fit_families`
    (BIC-selected family, reported). The noise-model entry ``uwb_range.<anchor>`` is the
    biased Gaussian (mean, std) of that anchor (the EKF / UKF use the first two moments; the
    PF the same Gaussian for a like-for-like comparison); ``uwb_range`` holds the pooled
    sample with its BIC family.

    Parameters
    ----------
    log : Log
        :func:`~roboloc.io.datasets.load_tuc_labyrinth`.
    calib_fraction : float
        Fraction (0, 1) of the run's duration, from its start, used for calibration.
    seed : int
        Bootstrap seed of :func:`describe_errors`.

    Returns
    -------
    noise_model : NoiseModel
    t_cal : float
        End of the calibration subset (s, the log's clock); later data are held out.
    summary : dict
        Per anchor ``{n, bias, sigma, bias_ci, family_bic, verdict}`` and the pooled entry.
    """
    if not 0.0 < float(calib_fraction) < 1.0:
        raise ConfigError(f"calib_fraction: expected a value in (0, 1), got {calib_fraction!r}")
    uw, err = _range_errors(log)
    t = uw["t"].to_numpy()
    t_cal = float(t[0] + calib_fraction * (t[-1] - t[0]))
    cal = t <= t_cal
    proto = (
        f"TUC labyrinth, first {calib_fraction:.0%} of the run (t <= {t_cal:.2f} s): range minus "
        "the distance from the ground truth (linear interpolation) to the anchor"
    )
    sensors: dict[str, SensorNoise] = {}
    summary: dict[str, Any] = {"t_cal": t_cal, "calib_fraction": float(calib_fraction)}
    st = describe_errors(err[cal], rng=seed, name="uwb_range", unit="m")
    fr = fit_families(err[cal], name="uwb_range")
    sensors["uwb_range"] = SensorNoise.from_statistics(st, fr, protocol=proto)
    summary["pooled"] = {
        "n": st.n,
        "bias": st.mean,
        "sigma": st.std,
        "family_bic": fr.selected_bic,
        "verdict": st.verdict,
    }
    for a in sorted(set(uw["anchor_id"].tolist())):
        m = cal & (uw["anchor_id"].to_numpy() == a)
        st = describe_errors(err[m], rng=seed, name=f"uwb_range.{a}", unit="m")
        fr = fit_families(err[m], name=f"uwb_range.{a}")
        sensors[f"uwb_range.{a}"] = SensorNoise.from_statistics(st, protocol=proto)
        summary[str(a)] = {
            "n": st.n,
            "bias": st.mean,
            "sigma": st.std,
            "bias_ci": st.mean_ci_t.as_tuple(),
            "family_bic": fr.selected_bic,
            "verdict": st.verdict,
        }
    nm = NoiseModel(
        sensors,
        protocol=proto,
        data_source="TUC-ProAut/libRSF Data_Indoor_UWB.txt (472342e)",
        reference="the dataset's 2-D ground truth (gt2 lines)",
        notes="written by roboloc.experiments.realdata.calibrate_tuc_ranges",
    )
    return nm, t_cal, summary


def tuc_initial_heading(log: Log, distance: float = 0.05) -> float:
    """Initial heading (rad) from the first ``distance`` m of ground-truth motion.

    The data have no heading; the README suggests this (the robot stands still for 1.4 s, so
    the ranges of that moment alone cannot give it). Ground truth: used only for comparison
    with :func:`tuc_data_heading` (what the benchmark uses) and by ``heading_sigma=``.
    """
    tr = log.truth
    x, y = tr["x"].to_numpy(), tr["y"].to_numpy()
    d = np.hypot(x - x[0], y - y[0])
    far = np.flatnonzero(d > distance)
    if far.size == 0:
        raise DataError(f"truth: the robot never moves {distance} m from its start")
    i = int(far[0])
    return float(math.atan2(y[i] - y[0], x[i] - x[0]))


def _rmse(e: Array) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=-1)))) if e.size else float("nan")


def tuc_data_heading(log: Log, noise_model: NoiseModel | None = None) -> tuple[float, float]:
    """Start heading (rad) and its sd from the data alone (no ground truth): the ranges of the
    first 3 m of travel fitted against odometry dead reckoning
    (:func:`roboloc.pipeline.prior.heading_from_odometry`), with the anchors' noise from
    ``noise_model`` (default: the packaged range noise). What ``roboloc run`` uses when
    ``prior.heading_sigma`` says the heading is unknown (the default).

    Raises
    ------
    DataError
        The fit does not resolve the heading.
    """
    from roboloc.pipeline.build import BuildContext
    from roboloc.pipeline.noise import resolve_noise
    from roboloc.pipeline.prior import heading_from_odometry

    cfg = RunConfig.load(overrides={"sensors": ["uwb_range", "odometry"]})
    noise = resolve_noise(cfg, log, noise_model)
    ctx = BuildContext(
        cfg, log, 2, "unicycle", ("uwb_range", "odometry"), noise, {}, float(cfg.tag_height or 0.0)
    )
    t0 = float(min(log.tables["uwb_range"]["t"].iloc[0], log.tables["odometry"]["t"].iloc[0]))
    reg = heading_from_odometry(ctx, t0)
    if reg is None:
        raise DataError("TUC labyrinth: ranges against odometry do not resolve the start heading")
    return reg


def tuc_labyrinth_benchmark(
    root: str | os.PathLike[str] | None = None,
    *,
    filters: tuple[str, ...] = ("ekf", "ukf", "pf"),
    calib_fraction: float = 0.2,
    gate_prob: float = 0.99,
    heading_sigma: float | None = None,
    n_particles: int = 1000,
    seed: int = 0,
    noise_path: str | os.PathLike[str] | None = None,
    uncalibrated: tuple[str, ...] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Calibrate on the first part of the TUC run, then localize the whole run with ``localize``.

    Configuration: ``sensors = ["uwb_range", "odometry"]`` (motion ``auto`` -> ``Unicycle``
    driven by ``(v, omega)``, its noise the packaged defaults ``sigma_v = sigma_omega = 0.05``,
    ``sigma_pos = 0.01``), the calibrated noise-model file (per-anchor bias and sigma),
    ``sensor.uwb_range.gate_prob = gate_prob``, prior ``multilateration`` for the position; the
    heading unknown (the packaged ``prior.heading_sigma``), so the run takes it from the data
    (:func:`tuc_data_heading`: ranges against odometry, no ground truth). The calibration
    window (first ``calib_fraction``) is disjoint from the held-out score (the rest).

    Parameters
    ----------
    root : path, optional
        Datasets root (see :func:`roboloc.io.datasets.find_dataset`).
    filters : tuple of {"ekf", "ukf", "pf"}
        Filters to run.
    calib_fraction : float
        Calibration subset: this fraction of the run from its start.
    gate_prob : float
        Chi-square gate probability of every range (1 = no gate).
    heading_sigma : float, optional
        Prior sd of a *given* heading: then ``prior.heading`` = :func:`tuc_initial_heading`
        (ground truth, the former set-up; labelled in ``heading_source``). Default None: the
        heading from the data.
    n_particles : int
        Particle filter size.
    seed : int
        Seed of the particle filter and of the calibration bootstrap.
    noise_path : path, optional
        Where to write the noise-model TOML; default a temporary file (its text is returned).
    uncalibrated : tuple of str, optional
        Filters also run with the packaged defaults (no noise file: online per-anchor
        range-bias states), ``filters_uncalibrated``; default every one of ``filters``.
    overrides : mapping, optional
        Further dotted run-config keys for every run, calibrated and not (an ablation, e.g.
        ``{"bias.nlos_scale": 0.3}``; recorded in ``config``).

    Returns
    -------
    dict
        ``{"dataset", "calibration", "noise_model_toml", "config", "t_cal", "heading0",
        "heading_source", "reference", "filters": {name: {"rmse_2d", "rmse_2d_heldout",
        "rmse_2d_calib", "nees_2d", "n_updates", "n_gated", "runtime_s"}},
        "filters_uncalibrated": {...}}`` (m, s).
    """
    extra = dict(overrides or {})
    log = load_tuc_labyrinth(root)
    nm, t_cal, summary = calibrate_tuc_ranges(log, calib_fraction, seed=seed)
    if heading_sigma is None:
        heading, hsd = tuc_data_heading(log, nm)
        source = f"data: ranges against odometry dead reckoning (sd {hsd:.3f} rad)"
        h_over: dict[str, Any] = {}
    else:
        heading = tuc_initial_heading(log)
        source = "ground truth: first 5 cm of motion"
        h_over = {"prior.heading": heading, "prior.heading_sigma": float(heading_sigma)}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(noise_path) if noise_path is not None else Path(tmp) / "tuc_noise.toml"
        nm.save(path)
        toml_text = path.read_text()
        out: dict[str, Any] = {}
        unc: dict[str, Any] = {}
        config: dict[str, Any] = {}
        for name in filters:
            base = {
                "filter": name,
                "sensors": ["uwb_range", "odometry"],
                "seed": int(seed),
                "sensor.uwb_range.gate_prob": float(gate_prob),
                "particles.n_particles": int(n_particles),
                **h_over,
                **extra,
            }
            with_noise = {**base, "noise_file": str(path)}
            cfg = RunConfig.load(overrides=with_noise)
            config = {k: v for k, v in with_noise.items() if k != "filter"}
            est = localize(log, cfg)
            out[name] = _tuc_figures(log, est, t_cal)
            if name in (filters if uncalibrated is None else uncalibrated):
                unc[name] = _tuc_figures(log, localize(log, RunConfig.load(overrides=base)), t_cal)
    return {
        "dataset": "tuc_labyrinth",
        "calibration": summary,
        "noise_model_toml": toml_text,
        "config": config,
        "t_cal": t_cal,
        "heading0": heading,
        "heading_source": source,
        "reference": dict(TUC_REFERENCE),
        "filters": out,
        "filters_uncalibrated": unc,
    }


def _tuc_figures(log: Log, est: Any, t_cal: float) -> dict[str, Any]:
    tr = log.truth
    t = np.asarray(est.t)
    pos = np.asarray(est.mean)[:, :2]
    truth = np.c_[np.interp(t, tr["t"], tr["x"]), np.interp(t, tr["t"], tr["y"])]
    e = pos - truth
    held = t > t_cal
    nz = nees(e, np.asarray(est.cov)[:, :2, :2])
    n_up = sum(int(tr_.accepted.size) for tr_ in est.traces.values())
    n_gated = sum(int((~tr_.accepted).sum()) for tr_ in est.traces.values())
    return {
        "rmse_2d": _rmse(e),
        "rmse_2d_heldout": _rmse(e[held]),
        "rmse_2d_calib": _rmse(e[~held]),
        "nees_2d": float(np.mean(nz)),
        "n_updates": n_up,
        "n_gated": n_gated,
        "runtime_s": float(est.runtime_s),
        "state_names": list(est.state_names),
    }


# ============================================================================== UTIL flight
def _pair_key(log: Log) -> Array:
    td = log.tables["uwb_tdoa"]
    return (td["anchor_a"].astype(str) + "-" + td["anchor_b"].astype(str)).to_numpy()


def _anchor_xyz(log: Log) -> dict[str, Array]:
    an = log.anchors
    return {
        str(a): np.array([x, y, z], dtype=np.float64)
        for a, x, y, z in zip(an["anchor_id"], an["x"], an["y"], an["z"], strict=True)
    }


def consider_parameters(
    err: Array,
    t: Array,
    scale: float,
    window: tuple[float, float],
    bin_s: float = 0.05,
    spread: str = "std",
) -> tuple[float, float]:
    """Correlated sd and time constant of one TDOA pair's errors over a calibration window.

    Parameters
    ----------
    err : (n,) ndarray
        The pair's TDOA errors (m) at times ``t`` (s), all inside ``window``.
    scale : float
        The core (white) scale of the pair's calibrated family (m).
    window : (float, float)
        The calibration window (s).
    bin_s : float
        Bin width (s) of the median-binned error series the autocorrelation is taken of.
    spread : {"std", "mad"}
        s is the sample standard deviation of ``err`` ("std", default) or 1.4826 MAD(err)
        ("mad", robust: without the NLOS tails).

    Returns
    -------
    sigma_b : float
        sqrt(max(s^2 - scale^2, 0)) (m).
    tau : float
        First lag (s, linearly interpolated) where the autocorrelation of the binned,
        mean-removed series drops below 1/e (the time constant of a first-order Gauss-Markov
        process, Maybeck 1979 sec. 4.11); NaN if it never does within 5 s.
    """
    e = np.asarray(err, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    if spread == "std":
        s = float(np.std(e))
    elif spread == "mad":
        s = 1.4826 * float(np.median(np.abs(e - np.median(e))))
    else:
        raise ConfigError(f"spread: expected 'std' or 'mad', got {spread!r}")
    sigma_b = math.sqrt(max(s * s - scale * scale, 0.0))
    nb = max(round((window[1] - window[0]) / bin_s), 1)
    idx = np.clip(((tt - window[0]) / bin_s).astype(int), 0, nb - 1)
    series = np.full(nb, np.nan)
    for i in np.unique(idx):
        series[i] = np.median(e[idx == i])
    ok = np.isfinite(series)
    x = np.where(ok, series - np.nanmean(series), 0.0)
    lags = np.arange(min(int(5.0 / bin_s), nb - 1) + 1)
    ac = np.array(
        [np.sum(x[: nb - k] * x[k:]) / max(int(np.sum(ok[: nb - k] & ok[k:])), 1) for k in lags]
    )
    if ac[0] <= 0.0:
        return sigma_b, float("nan")
    ac = ac / ac[0]
    below = np.flatnonzero(ac < math.exp(-1.0))
    if below.size == 0:
        return sigma_b, float("nan")
    j = int(below[0])
    frac = (ac[j - 1] - math.exp(-1.0)) / (ac[j - 1] - ac[j])
    return sigma_b, float(bin_s * (j - 1 + frac))


def calibrate_util(
    log: Log,
    *,
    tdoa_window: tuple[float, float] = (6.4, 16.0),
    imu_window: tuple[float, float] = (4.5, 6.2),
    min_samples: int = 50,
    families: tuple[str, ...] = ("normal", "student_t"),
    seed: int = 0,
    consider_spread: str = "mad",
) -> tuple[NoiseModel, dict[str, Any]]:
    """Calibrate the UTIL flight's TDOA and IMU errors on calibration windows.

    TDOA (per anchor pair ``a-b``): error = tdoa_m minus |q - b| - |q - a| with q the Vicon
    antenna position (``truth``, interpolated) over ``tdoa_window`` (default: the first 9.6 s
    of the flight, 6.4-16 s). :func:`describe_errors` gives the moments;
    :func:`fit_families` over ``families`` selects the family by BIC (Student t for the heavy
    NLOS tails, normal for clean pairs). Pairs with fewer than ``min_samples`` errors in the
    window (the 3 stray rows) get no entry and are not used.

    TDOA correlation (for the Schmidt consider states, :func:`consider_parameters`): per pair
    the correlated sd ``consider_sigma`` = sqrt(max(s^2 - scale^2, 0)), s the window's
    1.4826 MAD (``consider_spread = "mad"``, default: the heavy NLOS tails are left to the
    gate) or sample sd (``"std"``) and ``scale`` the core scale of the selected family;
    ``tau`` (s) the lag at which the autocorrelation of the pair's error (medians of 0.05 s
    bins) falls below 1/e. Pooled over the pairs (``summary["consider_sigma"]``, the RMS of the
    pairs' values; ``summary["consider_tau"]``, their median): which pair is in an NLOS zone
    changes over the flight, so the early window's per-pair values do not carry over, their
    pooled size does.

    IMU: per-sample standard deviation of the readings about their mean, pooled over the three
    axes, over ``imu_window`` (default 4.5-6.2 s: on the ground with the motors spinning, so
    the vibration is included); entries ``imu.accel`` (m/s^2) / ``imu.gyro`` (rad/s) per
    sample at the IMU rate, bias 0 (the stationary mean mixes bias and tilt; the filter
    estimates the biases).

    Returns
    -------
    noise_model : NoiseModel
    summary : dict
        Per pair ``{n, mean, std, median, family, loc, scale}``; IMU rate and sigmas.
    """
    tr = log.truth
    td = log.tables["uwb_tdoa"]
    t = td["t"].to_numpy()
    q = np.c_[[np.interp(t, tr["t"], tr[c]) for c in ("x", "y", "z")]].T
    anc = _anchor_xyz(log)
    A = np.array([anc[a] for a in td["anchor_a"].astype(str)])
    B = np.array([anc[b] for b in td["anchor_b"].astype(str)])
    err = td["tdoa_m"].to_numpy() - (np.linalg.norm(B - q, axis=1) - np.linalg.norm(A - q, axis=1))
    key = _pair_key(log)
    cal = (t >= tdoa_window[0]) & (t < tdoa_window[1])
    proto = (
        f"UTIL const3-tdoa2-obs-log1, TDOA error against the Vicon antenna position over "
        f"t = {tdoa_window[0]}-{tdoa_window[1]} s; IMU spread over t = {imu_window[0]}-"
        f"{imu_window[1]} s (on the ground, motors on)"
    )
    sensors: dict[str, SensorNoise] = {}
    summary: dict[str, Any] = {"tdoa_window": tdoa_window, "imu_window": imu_window}
    for k in sorted(set(key.tolist())):
        m = cal & (key == k)
        if int(m.sum()) < min_samples:
            continue
        st = describe_errors(err[m], rng=seed, name=f"uwb_tdoa.{k}", unit="m")
        fr = fit_families(err[m], families=families, name=f"uwb_tdoa.{k}")
        sensors[f"uwb_tdoa.{k}"] = SensorNoise.from_statistics(st, fr, protocol=proto)
        p = fr.fits[fr.selected_bic].params
        sd_b, tau = consider_parameters(
            err[m], t[m], float(p["scale"]), tdoa_window, spread=consider_spread
        )
        summary[k] = {
            "n": st.n,
            "mean": st.mean,
            "std": st.std,
            "median": st.quantiles["p50"],
            "family": fr.selected_bic,
            "loc": p["loc"],
            "scale": p["scale"],
            **({"nu": p["nu"]} if "nu" in p else {}),
            "consider_sigma": sd_b,
            "tau": tau,
        }
    if not sensors:
        raise DataError(f"uwb_tdoa: no pair has {min_samples} errors in {tdoa_window}")
    taus = [v["tau"] for v in summary.values() if isinstance(v, dict) and np.isfinite(v["tau"])]
    summary["consider_tau"] = float(np.median(taus)) if taus else float("nan")
    sds = [v["consider_sigma"] for v in summary.values() if isinstance(v, dict)]
    summary["consider_sigma"] = float(np.sqrt(np.mean(np.square(sds))))
    imu = log.tables["imu"]
    ti = imu["t"].to_numpy()
    w = (ti >= imu_window[0]) & (ti < imu_window[1])
    rate = 1.0 / float(np.median(np.diff(ti)))
    summary["imu_rate_hz"] = rate
    for name, cols, unit in (
        ("imu.accel", ["ax", "ay", "az"], "m/s^2"),
        ("imu.gyro", ["gx", "gy", "gz"], "rad/s"),
    ):
        X = imu.loc[w, cols].to_numpy()
        dev = (X - X.mean(axis=0)).reshape(-1)
        st = describe_errors(dev, rng=seed, name=name, unit=unit, n_boot=200)
        sensors[name] = SensorNoise(
            unit=unit,
            n=st.n,
            bias=0.0,
            sigma=st.std,
            sigma_ci=st.std_ci_chi2.as_tuple(),
            noise={"family": "gaussian", "sigma": st.std, "bias": 0.0},
            selected_by="manual",
            verdict=st.verdict,
            protocol=proto + f"; per sample at {rate:.1f} Hz, pooled over the 3 axes",
        )
        summary[name] = {"sigma_per_sample": st.std, "density": st.std / math.sqrt(rate)}
    nm = NoiseModel(
        sensors,
        protocol=proto,
        data_source="utiasDSL/util-uwb-dataset const3-tdoa2-obs-log1 (1a0ab4b)",
        reference="Vicon pose streamed to the drone (estPose), UWB antenna = p + R t_uv",
        notes="written by roboloc.experiments.realdata.calibrate_util",
    )
    return nm, summary


def _tdoa_gaussian(entry: SensorNoise) -> Gaussian1D:
    """The filter's Gaussian for a TDOA entry: the core of its family (location, scale).

    Student t (heavy NLOS tails): N(loc, scale^2), the tails being left to the chi-square
    gate; normal: N(mean, sigma^2).
    """
    fam = dict(entry.noise or {})
    kind = fam.get("family", "gaussian")
    if kind == "student_t":
        return Gaussian1D(sigma=float(fam["scale"]), bias=float(fam.get("bias", 0.0)))
    if kind == "gaussian":
        return Gaussian1D(sigma=float(fam["sigma"]), bias=float(fam.get("bias", 0.0)))
    raise ConfigError(f"noise family {kind!r}: expected 'student_t' or 'gaussian' for uwb_tdoa")


def util_noise_model(noise_model: NoiseModel) -> NoiseModel:
    """The filter's noise model: every TDOA entry replaced by the core Gaussian of its
    calibrated family (:func:`_tdoa_gaussian`; the heavy NLOS tails are left to the
    chi-square gate), the IMU entries unchanged."""
    out: dict[str, SensorNoise] = {}
    for k, e in noise_model.sensors.items():
        if k.startswith("uwb_tdoa."):
            g = _tdoa_gaussian(e)
            e = SensorNoise(
                unit=e.unit,
                n=e.n,
                bias=g.bias,
                sigma=g.sigma,
                noise=g.to_dict(),
                selected_by="manual",
                verdict=e.verdict,
                protocol=e.protocol + "; the filter uses the family's core N(loc, scale^2)",
            )
        out[k] = e
    return NoiseModel(
        out,
        protocol=noise_model.protocol,
        data_source=noise_model.data_source,
        reference=noise_model.reference,
        notes=noise_model.notes,
    )


def util_flight_config(
    *,
    error_state: bool = True,
    imu_rate_hz: float = 100.0,
    gate_prob: float = 0.99,
    prior_window: float = 1.0,
    yaw0: float = 0.0,
    yaw_sigma: float = 0.2,
    accel_bias_sigma0: float = 0.1,
    gyro_bias_sigma0: float = 0.01,
    accel_bias_walk: float = 1e-3,
    gyro_bias_walk: float = 1e-4,
    noise_file: str | None = None,
    tdoa_bias: bool | str | None = None,
    tdoa_tau: float = 5.0,
    tdoa_sigma: float = 0.3,
    tdoa_pair_sigma: Mapping[str, float] | None = None,
    tdoa_consider: str = "analysis",
    baro: bool = True,
) -> RunConfig:
    """The ``roboloc run`` configuration of the UTIL flight (3-D IMU + TDOA).

    * ``dims = 3``, ``sensors = ["imu", "uwb_tdoa"]``, ``motion.kind = "inertial3d"``:
      :class:`~roboloc.models.inertial3d.Inertial3D` (15 states), its noise densities the
      noise model's ``imu.accel`` / ``imu.gyro`` per-sample sigmas over sqrt(f_imu); bias walks
      ``accel_bias_walk`` (m/s^3/sqrt(Hz)), ``gyro_bias_walk`` (rad/s^2/sqrt(Hz)).
    * Controls: the 1 kHz IMU averaged to ``imu_rate_hz`` (``motion.control_rate_hz``).
    * Sensors: :class:`~roboloc.models.inertial3d.Tdoa3D` per pair with the antenna lever arm
      of meta.toml (``tag_lever_arm``), chi-square gate ``gate_prob``.
    * Prior: the antenna multilaterated from the per-pair medians of the first
      ``prior_window`` s (the drone sits on the ground), velocity 0 +- 0.05 m/s, roll / pitch
      from the mean accelerometer (+- 0.05 rad), yaw ``yaw0`` +- ``yaw_sigma`` (the Crazyflie
      is placed facing +x), biases 0 +- the given sigmas.
    * ``filter = "ekf"``: the error-state EKF (``error_state``) or the plain EKF on the
      rotation vector.
    * TDOA pair biases (``bias.uwb_tdoa``): ``tdoa_bias`` None (default) = ``"consider"`` for
      the error-state EKF (Schmidt consider states: stationary Gauss-Markov pair biases of time
      constant ``tdoa_tau`` s and sd ``tdoa_sigma`` m, per pair ``tdoa_pair_sigma`` where
      given; propagated, never estimated, so the covariance accounts for the time-correlated
      NLOS errors; docs/realdata.md "Consistency") and ``"auto"`` (none in 3-D) for the plain
      EKF; any ``bias.uwb_tdoa`` value otherwise. The uncalibrated defaults are physical:
      ``tdoa_sigma`` 0.3 m (``bias.range_sigma0``, an NLOS excess), ``tdoa_tau`` 5 s (the
      time the drone needs to cross an obstacle's NLOS shadow of ~1-2 m at ~0.3 m/s);
      :func:`util_flight_benchmark` calibrates both on the calibration window.
      ``tdoa_consider``: ``"analysis"`` (default: the mean, gain and gate of the filter without
      the bias states, the actual error covariance reported) or ``"schmidt"`` (the
      Schmidt-Kalman gain) (``bias.tdoa_consider``).
    * ``baro`` (default True): the barometer too, with its offset state (``bias.baro =
      "auto"``) started from the data, since it logs height above sea level (docs/robust.md
      "A barometer on another datum") and walking at ``bias.jump_walk``: uncalibrated 0.198
      -> 0.154 m, calibrated 0.179 -> 0.171 m (docs/realdata.md). The compiled error-state
      backend does not take the offset state, so the run takes the reference path (~23 s
      instead of ~3 s); ``baro=False`` is the IMU + TDOA run of before.
    """
    if tdoa_bias is None:
        tdoa_bias = "consider" if error_state else "auto"
    overrides: dict[str, Any] = {
        "filter": "ekf",
        "dims": 3,
        "sensors": ["imu", "uwb_tdoa", *(["baro"] if baro else [])],
        "noise_file": noise_file,
        "motion.kind": "inertial3d",
        "motion.error_state": bool(error_state),
        "motion.control_rate_hz": float(imu_rate_hz),
        "sensor.uwb_tdoa.gate_prob": float(gate_prob),
        "prior.window": float(prior_window),
        "prior.reduce": "median",
        "prior.heading": float(yaw0),
        "prior.heading_sigma": float(yaw_sigma),
        "prior.velocity_sigma": 0.05,
        "prior.attitude_sigma": 0.05,
        "bias.imu": True,
        "bias.accel_sigma0": float(accel_bias_sigma0),
        "bias.gyro_sigma0": float(gyro_bias_sigma0),
        "bias.accel_bias_walk": float(accel_bias_walk),
        "bias.gyro_bias_walk": float(gyro_bias_walk),
        "bias.uwb_tdoa": tdoa_bias,
        "bias.tdoa_tau": float(tdoa_tau),
        "bias.tdoa_sigma": float(tdoa_sigma),
        "bias.tdoa_pair_sigma": {str(k): float(v) for k, v in (tdoa_pair_sigma or {}).items()},
        "bias.tdoa_consider": tdoa_consider,
    }
    return RunConfig.load(overrides=overrides)


def antenna_track(
    result: FilterResult, lever_arm: Array, error_state: bool = False
) -> tuple[Array, Array]:
    """Antenna positions q = p + R(phi) l (T, 3) and their covariances J P J^T (T, 3, 3) of a
    run (:func:`~roboloc.models.inertial3d.antenna_moments`)."""
    return antenna_moments(result.mean, result.cov, lever_arm, error_state=error_state)


def util_flight_benchmark(
    root: str | os.PathLike[str] | None = None,
    *,
    variants: tuple[str, ...] = ("ekf", "eskf"),
    tdoa_window: tuple[float, float] = (6.4, 16.0),
    imu_window: tuple[float, float] = (4.5, 6.2),
    eval_window: tuple[float, float] = (6.4, 60.0),
    imu_rate_hz: float = 100.0,
    gate_prob: float = 0.99,
    seed: int = 0,
    noise_path: str | os.PathLike[str] | None = None,
    calibrated: bool = True,
    consider: bool = True,
    consider_mode: str = "analysis",
    overrides: Mapping[str, Any] | None = None,
    baro: bool = True,
) -> dict[str, Any]:
    """Calibrate on the early flight, run the 3-D IMU + TDOA filter(s), score against Vicon.

    The accuracy is the RMSE of the estimated antenna position against the Vicon antenna
    position (``truth``, interpolated to the filter epochs) over ``eval_window`` (the
    authors' 6.4-60 s), also on its held-out part after ``tdoa_window``; horizontal and
    vertical RMSE; mean 3-D NEES of the antenna position.

    Parameters
    ----------
    variants : tuple of {"ekf", "eskf"}
        Plain EKF on the rotation-vector state and / or the error-state EKF.
    tdoa_window, imu_window : (float, float)
        Calibration windows (s), see :func:`calibrate_util`.
    eval_window : (float, float)
        Scoring window (s).
    imu_rate_hz : float
        Control rate after averaging the 1 kHz IMU.
    gate_prob : float
        Chi-square gate probability of every TDOA (1 = none).
    seed : int
        Calibration bootstrap seed.
    noise_path : path, optional
        Where to write the noise-model TOML (default: a temporary file; text returned).
    calibrated : bool
        Run with the calibrated noise model (default) or with the packaged defaults (no noise
        file; the calibration is still computed and returned, but not used).
    consider : bool
        TDOA pair biases as Schmidt consider states (``bias.uwb_tdoa = "consider"``, the
        error-state EKF only; default) or none (the white TDOA model). Calibrated:
        ``tdoa_tau`` and ``tdoa_sigma`` the calibration's pooled ``consider_tau`` and
        ``consider_sigma`` (:func:`calibrate_util`, calibration window only); uncalibrated:
        :func:`util_flight_config`'s physical defaults.
    consider_mode : {"analysis", "schmidt"}
        The consider covariance analysis (default: the white model's estimate, its actual error
        covariance) or the Schmidt-Kalman gain (``bias.tdoa_consider``).
    overrides : mapping, optional
        Further dotted run-config keys on top of :func:`util_flight_config` for every run (an
        ablation, e.g. ``{"sensor.uwb_tdoa.robust": "student_t"}``; in ``config.run_config``).
    baro : bool
        Use the barometer (:func:`util_flight_config`'s ``baro``; default True).

    Returns
    -------
    dict
        ``{"dataset", "calibration", "noise_model_toml", "reference", "variants": {name:
        {"rmse_3d", "rmse_3d_heldout", "rmse_horizontal", "rmse_vertical", "nees_3d",
        "nees_3d_heldout", "nees_in_bounds", "nees_in_bounds_heldout", "per_axis",
        "n_updates", "n_gated", "runtime_s", "n_epochs", "config"}}}``; ``per_axis`` holds the
        x / y / z RMSE, mean reported sd and mean 1-dof NEES e_i^2 / P_ii over
        ``eval_window``. NEES in bounds: the fraction of epochs whose 3-dof NEES lies within
        the two-sided 95 % chi-square interval (:func:`~roboloc.eval.consistency.chi2_bounds`).
    """
    log = load_util_flight(root, truth_point="antenna")
    nm, summary = calibrate_util(log, tdoa_window=tdoa_window, imu_window=imu_window, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(noise_path) if noise_path is not None else Path(tmp) / "util_noise.toml"
        util_noise_model(nm).save(path)
        toml_text = path.read_text()
        nm = NoiseModel.load(path)  # the run uses what the file says
    tr = log.truth
    lo, hi = chi2_bounds(3)
    cons: dict[str, Any] = {}
    if calibrated:
        cons = {
            "tdoa_tau": float(summary["consider_tau"]),
            "tdoa_sigma": float(summary["consider_sigma"]),
        }
    out: dict[str, Any] = {}
    for v in variants:
        if v not in ("ekf", "eskf"):
            raise ConfigError(f"variants: expected 'ekf' or 'eskf', got {v!r}")
        use = consider and v == "eskf"
        cfg = util_flight_config(
            error_state=(v == "eskf"),
            imu_rate_hz=imu_rate_hz,
            gate_prob=gate_prob,
            tdoa_bias="consider" if use else "auto",
            tdoa_consider=consider_mode,
            baro=baro,
            **(cons if use else {}),
        )
        if overrides:
            cfg = cfg.with_overrides(dict(overrides))
        start = time.perf_counter()
        est = localize(log, cfg, noise_model=nm if calibrated else None)
        wall = time.perf_counter() - start
        res = est.result
        lever = np.asarray(est.resolved["motion_details"]["lever_arm"], dtype=np.float64)
        q, P = antenna_track(res, lever, error_state=(v == "eskf"))
        ev = (res.t >= eval_window[0]) & (res.t <= eval_window[1])
        truth = np.c_[[np.interp(res.t[ev], tr["t"], tr[c]) for c in ("x", "y", "z")]].T
        e = q[ev] - truth
        held = res.t[ev] >= tdoa_window[1]
        n3 = nees(e, P[ev])
        inside = (n3 >= lo) & (n3 <= hi)
        var = np.diagonal(P[ev], axis1=1, axis2=2)
        n_up = sum(int(s.accepted.size) for s in res.traces.values())
        n_gated = sum(int((~s.accepted).sum()) for s in res.traces.values())
        details = dict(est.resolved["motion_details"])
        assert est.model is not None
        tdoa_noise = {
            k.split("/", 1)[1]: {
                "bias": float(s.get("noise", s.get("base", {}).get("noise"))["bias"]),
                "sigma": float(s.get("noise", s.get("base", {}).get("noise"))["sigma"]),
            }
            for k, s in est.model["sensors"].items()
            if k.startswith("uwb_tdoa/")
        }
        out[v] = {
            "rmse_3d": _rmse(e),
            "rmse_3d_heldout": _rmse(e[held]),
            "rmse_horizontal": _rmse(e[:, :2]),
            "rmse_vertical": _rmse(e[:, 2:]),
            "nees_3d": float(np.mean(n3)),
            "nees_3d_heldout": float(np.mean(n3[held])),
            "nees_in_bounds": float(np.mean(inside)),
            "nees_in_bounds_heldout": float(np.mean(inside[held])),
            "per_axis": {
                "rmse": np.sqrt(np.mean(e * e, axis=0)).tolist(),
                "sd": np.mean(np.sqrt(var), axis=0).tolist(),
                "nees": np.mean(e * e / var, axis=0).tolist(),
            },
            "n_updates": n_up,
            "n_gated": n_gated,
            "runtime_s": float(res.runtime_s),
            "wall_s": wall,
            "n_epochs": int(res.t.size),
            "final_bias": res.mean[-1, 9:15].tolist(),
            "backend": str(est.resolved.get("backend", "reference")),
            "config": {
                "filter": v,
                "calibrated": bool(calibrated),
                "consider": (
                    {
                        "tdoa_tau": float(
                            est.resolved["motion_details"].get("tdoa_tau", float("nan"))
                        ),
                        "tdoa_sigma": est.resolved["motion_details"].get("tdoa_sigma"),
                        "mode": consider_mode,
                    }
                    if use
                    else None
                ),
                "imu_rate_hz": float(imu_rate_hz),
                "gate_prob": float(gate_prob),
                "accel_noise_density": float(details["accel_noise_density"]),
                "gyro_noise_density": float(details["gyro_noise_density"]),
                "prior_mean": list(est.resolved["prior_mean"]),
                "prior_std": list(est.resolved["prior_std"]),
                "lever_arm": lever.tolist(),
                "tdoa_noise": tdoa_noise,
                "state_names": list(est.state_names),
                "run_config": cfg.to_dict(),
            },
        }
    return {
        "dataset": "util_flight_const3",
        "calibration": summary,
        "noise_model_toml": toml_text,
        "eval_window": eval_window,
        "reference": dict(UTIL_REFERENCE),
        "variants": out,
    }


def _main() -> None:  # pragma: no cover - the docs' regeneration command
    import json
    import sys
    import tomllib

    # KEY=VALUE arguments (VALUE in TOML syntax) are run-config overrides of every run
    over = {
        a.split("=", 1)[0]: tomllib.loads(f"v = {a.split('=', 1)[1]}")["v"]
        for a in sys.argv[1:]
        if "=" in a
    }
    which = [a for a in sys.argv[1:] if "=" not in a] or ["tuc", "util"]
    res: dict[str, Any] = {}
    if "tuc" in which:
        r = tuc_labyrinth_benchmark(overrides=over)
        r.pop("noise_model_toml")
        res["tuc"] = r
    if "util" in which:  # calibrated / uncalibrated, consider states / white TDOA model
        for cal in (True, False):
            for cons in (True, False):
                r = util_flight_benchmark(
                    calibrated=cal, consider=cons, variants=("eskf",), overrides=over
                )
                r.pop("noise_model_toml")
                name = ("calibrated" if cal else "uncalibrated") + (
                    "_consider" if cons else "_white"
                )
                res[f"util_{name}"] = r
    if "util-schmidt" in which:  # the Schmidt consider filter instead of the analysis
        for cal in (True, False):
            r = util_flight_benchmark(
                calibrated=cal, consider_mode="schmidt", variants=("eskf",), overrides=over
            )
            r.pop("noise_model_toml")
            res[f"util_{'calibrated' if cal else 'uncalibrated'}_schmidt"] = r
    print(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":  # pragma: no cover
    _main()
