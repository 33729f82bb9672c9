"""Real-data benchmarks (``roboloc.experiments.realdata``) against independent references.

TUC labyrinth: roboloc's EKF / UKF / PF through ``localize`` (calibrated on the first 20 % of
the run) must beat a FilterPy EKF built here from scratch (unicycle from the wheel speeds,
sigma 0.05 m/s per wheel, range sigma 0.15 m, 99 % chi-square gate), which is also checked to
be better than dead reckoning and least squares on the last four ranges (the README's
0.137 / 1.63 / 0.19 m). UTIL flight: the 3-D IMU + TDOA EKF / ESKF must beat the dataset
authors' ESKF (0.255 m 3-D RMSE over t = 6.4-60 s against the Vicon antenna position).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from roboloc.calibrate import NoiseModel
from roboloc.experiments.realdata import (
    TUC_REFERENCE,
    UTIL_REFERENCE,
    tuc_initial_heading,
    tuc_labyrinth_benchmark,
    util_flight_benchmark,
)
from roboloc.io.datasets import load_tuc_labyrinth

pytestmark = pytest.mark.dataset

TUC_FOLDER = "tuc_labyrinth_uwb_wheel_odometry"
UTIL_FOLDER = "util_flight_const3_tdoa2_obstacles"


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dict as dotted overrides."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v and k != "noise":
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _need(datasets_dir: Path, folder: str) -> Path:
    if not (datasets_dir / folder).is_dir():
        pytest.skip(f"dataset folder {folder} not found in {datasets_dir}")
    return datasets_dir


# ------------------------------------------------------------------ independent TUC references
def _tuc_arrays(root: Path) -> dict[str, np.ndarray]:
    """Parse the raw file directly (not through roboloc's loader), README's recipe."""
    with open(root / TUC_FOLDER / "Data_Indoor_UWB.txt") as fh:
        rows = [ln.split() for ln in fh]
    R = np.array([r[1:7] for r in rows if r and r[0] == "range2"], float)
    O = np.array([r[1:9] for r in rows if r and r[0] == "odom2diff"], float)
    G = np.array([r[1:4] for r in rows if r and r[0] == "gt2"], float)
    return {"R": R, "O": O, "G": G}


def _filterpy_ekf(
    d: dict[str, np.ndarray],
    heading0: float,
    calib: dict[str, tuple[float, float]] | None = None,
) -> np.ndarray:
    """FilterPy EKF: x = (x, y, heading), wheel speeds as input, gated ranges. -> (T, 2).

    ``calib``: anchor id -> (bias, sigma) of the range (the same calibration roboloc gets);
    default none (sigma 0.15 m, no bias: the README's reference)."""
    from filterpy.kalman import ExtendedKalmanFilter as FPEKF

    R, O = d["R"], d["O"]
    b = O[0, 4]
    vl, vr = O[:, 1], O[:, 2]  # c3, c4; w = (c4 - c3) / (2 b) (README wheel model)
    t = R[:, 0]
    ekf = FPEKF(dim_x=3, dim_z=1)
    # prior: least squares on the ranges of the first 1.3 s (the robot stands still)
    still = t < 1.3
    p0 = _ls_position(R[still, 3:5], R[still, 1], np.array([1.0, 1.0]))
    ekf.x = np.array([p0[0], p0[1], heading0])
    ekf.P = np.diag([0.1**2, 0.1**2, 0.1**2])
    ekf.R = np.array([[0.15**2]])
    gate = 6.634896601021214  # chi2.ppf(0.99, 1)
    M = np.diag([0.05**2, 0.05**2])
    out = np.empty((t.size, 2))
    for k in range(t.size):
        if k > 0:
            dt = t[k] - t[k - 1]
            v = 0.5 * (vl[k - 1] + vr[k - 1])
            w = (vr[k - 1] - vl[k - 1]) / (2.0 * b)
            th = ekf.x[2]
            F = np.array([[1, 0, -v * dt * math.sin(th)], [0, 1, v * dt * math.cos(th)], [0, 0, 1]])
            V = np.array(
                [
                    [0.5 * dt * math.cos(th), 0.5 * dt * math.cos(th)],
                    [0.5 * dt * math.sin(th), 0.5 * dt * math.sin(th)],
                    [-dt / (2 * b), dt / (2 * b)],
                ]
            )
            ekf.x = ekf.x + np.array([v * dt * math.cos(th), v * dt * math.sin(th), w * dt])
            ekf.P = F @ ekf.P @ F.T + V @ M @ V.T
        a = R[k, 3:5]

        def hx(x: np.ndarray, a: np.ndarray = a) -> np.ndarray:
            return np.array([math.hypot(x[0] - a[0], x[1] - a[1])])

        def HJ(x: np.ndarray, a: np.ndarray = a) -> np.ndarray:
            r = max(math.hypot(x[0] - a[0], x[1] - a[1]), 1e-9)
            return np.array([[(x[0] - a[0]) / r, (x[1] - a[1]) / r, 0.0]])

        bias, sig = (0.0, 0.15) if calib is None else calib[str(int(R[k, 5]))]
        H = HJ(ekf.x)
        y = R[k, 1] - bias - hx(ekf.x)[0]
        S = float((H @ ekf.P @ H.T)[0, 0]) + sig**2
        if y * y / S <= gate:
            ekf.update(np.array([R[k, 1] - bias]), HJ, hx, R=np.array([[sig**2]]))
        out[k] = ekf.x[:2]
    return out


def _ls_position(anchors: np.ndarray, ranges: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Gauss-Newton least squares of one 2-D position from ranges (independent code)."""
    p = np.array(x0, float)
    for _ in range(50):
        d = p - anchors
        r = np.linalg.norm(d, axis=1)
        J = d / r[:, None]
        step = np.linalg.lstsq(J, ranges - r, rcond=None)[0]
        p = p + step
        if np.linalg.norm(step) < 1e-10:
            break
    return p


def _ls_last4(d: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on the last four ranges (one per anchor), batched Gauss-Newton."""
    R = d["R"]
    T = R.shape[0]
    idx = np.arange(3, T)
    sel = idx[:, None] - np.arange(4)[None, :]  # (T-3, 4)
    A = R[sel][..., 3:5]
    z = R[sel][..., 1]
    p = A.mean(axis=1)
    for _ in range(30):
        dd = p[:, None, :] - A
        r = np.linalg.norm(dd, axis=-1)
        J = dd / r[..., None]
        JtJ = np.einsum("tki,tkj->tij", J, J)
        Jtr = np.einsum("tki,tk->ti", J, z - r)
        p = p + np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
    return R[idx, 0], p


def _dead_reckoning(d: dict[str, np.ndarray], heading0: float) -> np.ndarray:
    O, G = d["O"], d["G"]
    b = O[0, 4]
    v = 0.5 * (O[:, 1] + O[:, 2])
    w = (O[:, 2] - O[:, 1]) / (2.0 * b)
    x, y, th = G[0, 1], G[0, 2], heading0
    out = np.empty((O.shape[0], 2))
    out[0] = (x, y)
    for k in range(1, O.shape[0]):
        dt = O[k, 0] - O[k - 1, 0]
        x += v[k - 1] * dt * math.cos(th)
        y += v[k - 1] * dt * math.sin(th)
        th += w[k - 1] * dt
        out[k] = (x, y)
    return out


def _rmse_vs_truth(t: np.ndarray, p: np.ndarray, G: np.ndarray) -> float:
    tx = np.interp(t, G[:, 0], G[:, 1])
    ty = np.interp(t, G[:, 0], G[:, 2])
    return float(np.sqrt(np.mean((p[:, 0] - tx) ** 2 + (p[:, 1] - ty) ** 2)))


@pytest.fixture(scope="module")
def tuc_refs(datasets_dir: Path) -> dict[str, float]:
    root = _need(datasets_dir, TUC_FOLDER)
    d = _tuc_arrays(root)
    heading0 = tuc_initial_heading(load_tuc_labyrinth(root))
    t = d["R"][:, 0]
    ekf = _rmse_vs_truth(t, _filterpy_ekf(d, heading0), d["G"])
    dr = _rmse_vs_truth(d["O"][:, 0], _dead_reckoning(d, heading0), d["G"])
    tl, pl = _ls_last4(d)
    ls = _rmse_vs_truth(tl, pl, d["G"])
    return {"filterpy_ekf": ekf, "dead_reckoning": dr, "least_squares": ls}


@pytest.fixture(scope="module")
def tuc_bench(datasets_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = _need(datasets_dir, TUC_FOLDER)
    noise = tmp_path_factory.mktemp("tuc") / "noise.toml"
    bench = tuc_labyrinth_benchmark(root, noise_path=noise, seed=0, uncalibrated=("ekf", "ukf"))
    return bench | {"noise_path": noise}


def test_tuc_references_reproduced(tuc_refs: dict[str, float]) -> None:
    """The independent references land near the README's figures (0.137 / 1.63 / 0.19 m)."""
    assert tuc_refs["filterpy_ekf"] < 0.2
    assert tuc_refs["filterpy_ekf"] < tuc_refs["least_squares"] < tuc_refs["dead_reckoning"]
    assert tuc_refs["dead_reckoning"] > 1.0
    assert abs(tuc_refs["least_squares"] - TUC_REFERENCE["least_squares_last4_rmse_2d"]) < 0.05


@pytest.mark.parametrize("name", ["ekf", "ukf", "pf"])
def test_tuc_roboloc_beats_filterpy_ekf(
    name: str, tuc_bench: dict[str, Any], tuc_refs: dict[str, float]
) -> None:
    r = tuc_bench["filters"][name]
    assert r["rmse_2d"] < tuc_refs["filterpy_ekf"]
    assert r["rmse_2d"] < TUC_REFERENCE["filterpy_ekf_rmse_2d"]
    # held out (after the calibration subset): still better than the reference on the whole run
    assert r["rmse_2d_heldout"] < tuc_refs["filterpy_ekf"]
    assert r["n_gated"] > 0


def test_tuc_noise_model_from_calibration(tuc_bench: dict[str, Any]) -> None:
    """The run used the noise file written by the calibration (per-anchor bias and sigma)."""
    nm = NoiseModel.load(tuc_bench["noise_path"])
    cal = tuc_bench["calibration"]
    for a in ("105", "107", "108", "109"):
        e = nm.sensors[f"uwb_range.{a}"]
        assert e.bias == pytest.approx(cal[a]["bias"])
        assert 0.0 < e.bias < 0.3 and 0.05 < e.sigma < 0.4  # positive range bias (README)
        assert e.n < 0.25 * 1827  # calibration subset only
    assert tuc_bench["t_cal"] < 0.25 * 930.0


# ------------------------------------------------------------------ UTIL flight
@pytest.fixture(scope="module")
def util_bench(datasets_dir: Path) -> dict[str, Any]:
    """Calibrated, TDOA pair biases as consider states, IMU + TDOA (``baro=False``: the
    compiled backend; the consider mechanism's checks)."""
    root = _need(datasets_dir, UTIL_FOLDER)
    return util_flight_benchmark(root, variants=("eskf",), baro=False)


@pytest.fixture(scope="module")
def util_white(datasets_dir: Path) -> dict[str, Any]:
    """Calibrated, white TDOA model (no consider states), IMU + TDOA: the accuracy reference
    of the consider analysis."""
    root = _need(datasets_dir, UTIL_FOLDER)
    return util_flight_benchmark(root, variants=("eskf",), consider=False, baro=False)


@pytest.fixture(scope="module")
def util_calibrated(datasets_dir: Path) -> dict[str, Any]:
    """The default configuration, calibrated: consider states and the barometer."""
    root = _need(datasets_dir, UTIL_FOLDER)
    return util_flight_benchmark(root, variants=("eskf",))


def test_util_flight_calibrated_default_holds_its_figures(
    util_calibrated: dict[str, Any],
) -> None:
    """The README's calibrated row: 0.171 m whole and held out, NEES in bounds 0.96 / 0.98
    (without the barometer 0.179 m; with the Student-t TDOA update too, 0.197 m)."""
    r = util_calibrated["variants"]["eskf"]
    assert "b_baro" in r["config"]["state_names"] and r["config"]["consider"]["mode"] == "analysis"
    _check_util(r)
    assert r["nees_in_bounds"] >= 0.70 and r["nees_in_bounds_heldout"] >= 0.70
    assert r["rmse_3d"] == pytest.approx(0.1708, abs=0.0015)
    assert r["rmse_3d_heldout"] == pytest.approx(0.1708, abs=0.0015)
    assert r["nees_in_bounds"] == pytest.approx(0.961, abs=0.02)


def _check_util(r: dict[str, Any], heldout_max: float = 0.20) -> None:
    assert r["rmse_3d"] <= 0.20 and r["rmse_3d_heldout"] <= heldout_max  # issue 10 target
    assert r["rmse_3d"] < UTIL_REFERENCE["authors_eskf_rmse_3d"]
    assert r["rmse_3d_heldout"] < UTIL_REFERENCE["authors_eskf_rmse_3d"]
    assert r["rmse_horizontal"] < UTIL_REFERENCE["authors_eskf_rmse_horizontal"]
    assert r["rmse_vertical"] < UTIL_REFERENCE["authors_eskf_rmse_vertical"]
    assert 0 < r["n_gated"] < 0.2 * r["n_updates"]


def test_util_flight_eskf_beats_authors_eskf(util_white: dict[str, Any]) -> None:
    r = util_white["variants"]["eskf"]
    _check_util(r)
    # without the barometer: 0.179 m whole and held out (0.197 / 0.198 m with the Student-t
    # TDOA update, the default until 19 Dec: a regression of that size fails here)
    assert r["rmse_3d"] == pytest.approx(0.1792, abs=0.0015)
    assert r["rmse_3d_heldout"] == pytest.approx(0.1788, abs=0.0015)


@pytest.fixture(scope="module")
def util_uncalibrated(datasets_dir: Path) -> dict[str, Any]:
    """The packaged defaults (no noise file), TDOA consider states at 0.3 m, 5 s, and the
    barometer (util_flight_config's default)."""
    root = _need(datasets_dir, UTIL_FOLDER)
    return util_flight_benchmark(root, variants=("eskf",), calibrated=False)


def test_util_flight_uncalibrated_meets_both_targets(util_uncalibrated: dict[str, Any]) -> None:
    """Issue 10 on the UTIL flight with no truth-derived parameter: RMSE <= 0.20 m and NEES in
    its 95 % bounds on >= 70 % of epochs, whole and held out; the README's figures (0.154 /
    0.146 m, 87 % / 87 %; without the barometer 0.198 / 0.167 m) within 1.5 mm / 2 points."""
    r = util_uncalibrated["variants"]["eskf"]
    assert r["config"]["calibrated"] is False and r["config"]["consider"]["mode"] == "analysis"
    assert r["config"]["run_config"].get("noise_file") in (None, "")
    _check_util(r)
    assert r["nees_in_bounds"] >= 0.70 and r["nees_in_bounds_heldout"] >= 0.70
    assert "b_baro" in r["config"]["state_names"]
    assert r["rmse_3d"] == pytest.approx(0.1540, abs=0.0015)
    assert r["rmse_3d_heldout"] == pytest.approx(0.1457, abs=0.0015)
    assert r["nees_in_bounds"] == pytest.approx(0.865, abs=0.02)
    assert r["nees_in_bounds_heldout"] == pytest.approx(0.871, abs=0.02)


def test_util_flight_through_the_cli_gives_the_benchmark_figures(
    datasets_dir: Path,
    tmp_path: Path,
    util_uncalibrated: dict[str, Any],
    capsys: pytest.CaptureFixture[str],
) -> None:
    """What a user types: ``roboloc convert dataset util_flight_const3``, ``roboloc run LOG
    --config util.toml`` (``util_flight_config()`` written out; no noise file, no truth) and
    ``roboloc evaluate EST --truth LOG --window 6.4:60``. evaluate compares the run's antenna
    q = p + R l with the log's antenna truth (the state is the body origin: the 9 cm lever arm
    counted as error before) over the authors' window: the benchmark's 0.154 m and NEES in
    bounds 0.87."""
    import json

    from roboloc.cli.main import main
    from roboloc.experiments.realdata import util_flight_config
    from roboloc.io.toml_write import dumps

    root = _need(datasets_dir, UTIL_FOLDER)
    log, est, cfg = tmp_path / "uf", tmp_path / "est", tmp_path / "util.toml"
    conv = ["convert", "dataset", "util_flight_const3", "--path", str(root), "--out", str(log)]
    assert main(conv) == 0
    cfg.write_text(dumps(util_flight_config().to_dict()))
    assert main(["--quiet", "run", str(log), "--config", str(cfg), "--out", str(est)]) == 0
    m_file = tmp_path / "m.json"
    ev = ["evaluate", str(est), "--truth", str(log), "--window", "6.4:60", "--out", str(m_file)]
    capsys.readouterr()
    assert main(ev) == 0
    out = capsys.readouterr().out
    assert "the antenna q = p + R(phi) l" in " ".join(out.split())
    m = json.loads(m_file.read_text())["metrics"]
    b = util_uncalibrated["variants"]["eskf"]
    assert m["rmse_m"] == pytest.approx(b["rmse_3d"], abs=5e-4)
    assert m["nees_in_bounds_frac"] == pytest.approx(b["nees_in_bounds"], abs=0.01)
    assert m["rmse_m"] <= 0.20 and m["nees_in_bounds_frac"] >= 0.70  # issue 10, via the CLI


def test_util_flight_student_t_tdoa_update_loses(
    datasets_dir: Path, util_white: dict[str, Any]
) -> None:
    """Why ``[sensor.uwb_tdoa] robust`` is "none" by default (docs/accuracy.md "TDOA
    re-measured on its own"): the Student-t update, the same calibrated white-model run
    otherwise, is worse by more than 1 cm (0.197 against 0.179 m), mostly in height."""
    st = util_flight_benchmark(
        _need(datasets_dir, UTIL_FOLDER),
        variants=("eskf",),
        consider=False,
        baro=False,
        overrides={"sensor.uwb_tdoa.robust": "student_t"},
    )["variants"]["eskf"]
    w = util_white["variants"]["eskf"]
    assert w["config"]["run_config"]["sensor"]["uwb_tdoa"]["robust"] == "none"
    assert st["config"]["run_config"]["sensor"]["uwb_tdoa"]["robust"] == "student_t"
    assert st["rmse_3d"] > w["rmse_3d"] + 0.01
    assert st["rmse_vertical"] > w["rmse_vertical"] + 0.01


def test_util_flight_consider_covariance_is_honest(
    util_bench: dict[str, Any], util_white: dict[str, Any]
) -> None:
    """Issue 10 targets with the TDOA pair biases as consider states (consider covariance
    analysis; sigma_b, tau from the calibration window only): 3-dof NEES in the 95 %
    chi-square interval on >= 70 % of the epochs, whole and held out (0.96 / 0.97; white
    model: ~2 %), every axis' mean 1-dof NEES within [0.2, 3] (white: 28-90), and RMSE <= 0.20
    m whole and held out: the estimate is the white model's (to 1e-9)."""
    r, w = util_bench["variants"]["eskf"], util_white["variants"]["eskf"]
    assert r["config"]["consider"]["mode"] == "analysis" and w["config"]["consider"] is None
    assert r["nees_in_bounds"] >= 0.70 and r["nees_in_bounds_heldout"] >= 0.70
    assert w["nees_in_bounds"] < 0.10 and w["nees_3d"] > 50.0
    assert min(r["per_axis"]["nees"]) > 0.2 and max(r["per_axis"]["nees"]) < 3.0
    assert min(w["per_axis"]["nees"]) > 20.0
    assert 1.0 < r["nees_3d"] < 9.35  # mean inside the single-epoch 95 % interval
    _check_util(r)
    for k in ("rmse_3d", "rmse_3d_heldout", "rmse_horizontal", "rmse_vertical"):
        assert r[k] == pytest.approx(w[k], abs=1e-9)
    assert r["n_gated"] == w["n_gated"]  # the white model's gate
    cal = util_bench["calibration"]
    cons = r["config"]["consider"]
    assert cons["tdoa_tau"] == pytest.approx(cal["consider_tau"])
    assert 0.1 < cal["consider_tau"] < 1.0  # the calibration window's correlation time
    assert all(v == pytest.approx(cal["consider_sigma"]) for v in cons["tdoa_sigma"].values())


@pytest.mark.exhaustive
def test_util_flight_ekf_beats_authors_eskf(datasets_dir: Path, util_white: dict[str, Any]) -> None:
    """The plain EKF on the rotation-vector state (slower: ~20 s) gives the same figures."""
    root = _need(datasets_dir, UTIL_FOLDER)
    r = util_flight_benchmark(root, variants=("ekf",), baro=False)["variants"]
    _check_util(r["ekf"])
    assert r["ekf"]["rmse_3d"] == pytest.approx(util_white["variants"]["eskf"]["rmse_3d"], abs=0.01)


def test_util_flight_calibration_window(util_bench: dict[str, Any]) -> None:
    cal = util_bench["calibration"]
    assert tuple(cal["tdoa_window"]) == (6.4, 16.0)
    pairs = [k for k in cal if "-" in k]
    assert len(pairs) == 8  # the 3 stray rows get no entry
    assert {cal[k]["family"] for k in pairs} <= {"normal", "student_t"}
    assert all(cal[k]["n"] < 700 for k in pairs)  # calibration window only
    for k in pairs:  # consider parameters from the calibration window too
        assert cal[k]["consider_sigma"] >= 0.0 and cal[k]["tau"] > 0.0
    cfg = util_bench["variants"]["eskf"]["config"]
    for k in pairs:  # the filter's TDOA noise is the calibrated family's core
        assert cfg["tdoa_noise"][k]["bias"] == pytest.approx(cal[k]["loc"])
        assert cfg["tdoa_noise"][k]["sigma"] == pytest.approx(cal[k]["scale"])
    assert cfg["accel_noise_density"] == pytest.approx(cal["imu.accel"]["density"])


def test_util_flight_default_takes_the_barometer(datasets_dir: Path) -> None:
    """util_flight_config(): the barometer with its offset state started from the data (it
    logs ~190 m above sea level), walking at bias.jump_walk; the compiled error-state backend
    does not take the appended state, so the run says it takes the reference path."""
    from roboloc.experiments.realdata import util_flight_config
    from roboloc.filters.backends import eskf as eskf_backend
    from roboloc.io.datasets import load_util_flight
    from roboloc.pipeline.localize import plan_run

    log = load_util_flight(_need(datasets_dir, UTIL_FOLDER), truth_point="antenna")
    plan = plan_run(log, util_flight_config())
    names = list(plan.state_names)
    assert names[-1] == "b_baro" and "baro" in plan.resolved["sensors"]
    assert plan.resolved["motion_details"]["baro_offset_from"].startswith("data: median")
    assert 189.0 < plan.prior.mean[-1] < 191.0
    assert plan.model.motion.walk == plan.config.bias.jump_walk
    why = eskf_backend.supports(plan.filt, plan.model, plan.prior)
    assert why is not None and "RangeBiasMotion" in why


def test_util_flight_plans_from_the_run_command_options(datasets_dir: Path, tmp_path: Path) -> None:
    """``roboloc run LOG --dims 3 --sensors imu,uwb_tdoa --noise N --config C`` builds the
    15-state inertial model with the error-state EKF and lever-arm TDOA (refused before)."""
    from roboloc.calibrate import SensorNoise
    from roboloc.errors import ConfigError
    from roboloc.experiments.realdata import util_flight_config
    from roboloc.filters.backends import eskf as eskf_backend
    from roboloc.filters.eskf import ErrorStateEKF
    from roboloc.io.datasets import load_util_flight
    from roboloc.io.toml_write import dumps
    from roboloc.models.augment import BiasedTdoa, GaussMarkovBiasMotion
    from roboloc.models.inertial3d import Inertial3D, Tdoa3D
    from roboloc.pipeline import RunConfig, plan_run

    log = load_util_flight(_need(datasets_dir, UTIL_FOLDER), truth_point="antenna")
    d = util_flight_config(baro=False).to_dict()
    for k in ("sensors", "dims", "noise_file"):
        d.pop(k, None)
    (tmp_path / "util.toml").write_text(dumps(d))
    nm = NoiseModel(
        {
            "imu.accel": SensorNoise(sigma=0.3),
            "imu.gyro": SensorNoise(sigma=0.05),
            "uwb_tdoa": SensorNoise(sigma=0.1),
        }
    )
    nm.save(tmp_path / "noise.toml")
    flags = {"dims": 3, "sensors": ["imu", "uwb_tdoa"], "noise_file": str(tmp_path / "noise.toml")}
    plan = plan_run(log, RunConfig.load(tmp_path / "util.toml", overrides=flags))
    gm = plan.model.motion  # the consider states (bias.uwb_tdoa = "consider") wrap the model
    assert isinstance(gm, GaussMarkovBiasMotion)
    mot = gm.base
    assert isinstance(mot, Inertial3D) and mot.dim == 15 and mot.error_state
    f_imu = 1.0 / float(np.median(np.diff(log.tables["imu"]["t"])))
    assert mot.accel_noise == pytest.approx(0.3 / math.sqrt(f_imu), rel=1e-12)
    assert isinstance(plan.filt, ErrorStateEKF) and plan.model.controls == {"imu"}
    assert plan.filt.consider_mode == "analysis"
    assert plan.filt.consider == (15, gm.dim) and gm.n_bias == len(
        log.tables["uwb_tdoa"].groupby(["anchor_a", "anchor_b"])
    )
    assert set(gm.taus) == {5.0} and set(gm.sigmas) == {0.3}  # the physical defaults
    # the consider biases start in their stationary distribution, N(0, sigma^2): with one
    # pair's sigma set apart and the others' at 0.45, the prior sds follow them (not
    # bias.range_sigma0, 0.3)
    names = list(plan.state_names)
    pair = names[15][2:]
    orig = dict(d["bias"])
    d["bias"]["tdoa_pair_sigma"] = {pair: 0.07}
    d["bias"]["tdoa_sigma"] = 0.45
    (tmp_path / "util.toml").write_text(dumps(d))
    p2 = plan_run(log, RunConfig.load(tmp_path / "util.toml", overrides=flags))
    sd = np.sqrt(np.diag(p2.prior.cov))
    assert sd[15] == pytest.approx(0.07) and np.allclose(sd[16:], 0.45)
    np.testing.assert_array_equal(p2.prior.mean[15:], 0.0)
    d["bias"] = orig
    tdoa = [s for k, s in plan.model.sensors.items() if k.startswith("uwb_tdoa/")]
    assert tdoa and all(isinstance(s, BiasedTdoa) and isinstance(s.base, Tdoa3D) for s in tdoa)
    np.testing.assert_array_equal(tdoa[0].base.lever_arm, log.meta["tag_lever_arm"])
    assert plan.resolved["motion_details"]["control_rate_hz"] == 100.0
    # the compiled backend runs it: the consider analysis is compiled (the Schmidt-Kalman
    # mode is not), with the Gaussian TDOA update of the defaults and with the Student t
    assert not plan.filt.robust  # [sensor.uwb_tdoa] robust = "none" by default since 19 Dec
    assert eskf_backend.supports(plan.filt, plan.model, plan.prior) is None
    (tmp_path / "util.toml").write_text(dumps(d))
    st = plan_run(
        log,
        RunConfig.load(
            tmp_path / "util.toml", overrides={**flags, "sensor.uwb_tdoa.robust": "student_t"}
        ),
    )
    assert st.filt.robust and eskf_backend.supports(st.filt, st.model, st.prior) is None
    schmidt = dataclasses.replace(plan.filt, consider_mode="schmidt")
    why = eskf_backend.supports(schmidt, plan.model, plan.prior)
    assert why is not None and "schmidt" in why
    # without consider states (white TDOA model) the compiled backend takes it
    d["bias"]["uwb_tdoa"] = "auto"
    (tmp_path / "util.toml").write_text(dumps(d))
    plan = plan_run(log, RunConfig.load(tmp_path / "util.toml", overrides=flags))
    assert isinstance(plan.model.motion, Inertial3D) and plan.filt.consider is None
    assert eskf_backend.supports(plan.filt, plan.model, plan.prior) is None
    # consider states need the error-state EKF: one-line ConfigError otherwise
    for bad in ({"filter": "ukf"}, {"motion.error_state": False}):
        d2 = util_flight_config(baro=False).to_dict()
        for k in ("sensors", "dims", "noise_file"):
            d2.pop(k, None)
        cfg = RunConfig.load(overrides={**flags, **_flat(d2), **bad})
        with pytest.raises(ConfigError, match=r"consider.*error-state EKF"):
            plan_run(log, cfg)


def test_tuc_heading_from_data_not_truth(tuc_bench: dict[str, Any], datasets_dir: Path) -> None:
    """The benchmark's start heading comes from ranges against odometry (no truth); it lands
    within 0.15 rad of the truth-derived one (-3.105 rad)."""
    root = _need(datasets_dir, TUC_FOLDER)
    assert tuc_bench["heading_source"].startswith("data:")
    assert "prior.heading" not in tuc_bench["config"]
    h_truth = tuc_initial_heading(load_tuc_labyrinth(root))
    dh = math.atan2(
        math.sin(tuc_bench["heading0"] - h_truth), math.cos(tuc_bench["heading0"] - h_truth)
    )
    assert abs(dh) < 0.15


def test_tuc_fair_comparison_same_calibration(
    tuc_bench: dict[str, Any], datasets_dir: Path
) -> None:
    """FilterPy's EKF given the same per-anchor calibration and the same data heading: the
    targets (2-D RMSE <= 0.08 m, held out after the calibration window too) and a fair margin
    (roboloc within 10 % of the calibrated peer); calibration beats the uncalibrated default."""
    root = _need(datasets_dir, TUC_FOLDER)
    d = _tuc_arrays(root)
    nm = NoiseModel.load(tuc_bench["noise_path"])
    calib = {
        a: (float(nm.sensors[f"uwb_range.{a}"].bias), float(nm.sensors[f"uwb_range.{a}"].sigma))
        for a in ("105", "107", "108", "109")
    }
    peer = _rmse_vs_truth(d["R"][:, 0], _filterpy_ekf(d, tuc_bench["heading0"], calib), d["G"])
    for name in ("ekf", "ukf", "pf"):
        r = tuc_bench["filters"][name]
        assert r["rmse_2d"] <= 0.08 and r["rmse_2d_heldout"] <= 0.08
        assert r["rmse_2d"] < 1.1 * peer
    assert (
        tuc_bench["filters"]["ekf"]["rmse_2d"] < tuc_bench["filters_uncalibrated"]["ekf"]["rmse_2d"]
    )


def test_tuc_uncalibrated_default_holds_its_figure(tuc_bench: dict[str, Any]) -> None:
    """The README's uncalibrated labyrinth figures (EKF 0.078 m whole run, 0.079 m held out;
    UKF 0.079 / 0.081 m; with the bias jumps and the multilateration prior coupled to the
    bias states; 0.081 m whole run before the coupling, 0.090 / 0.088 m without the jumps):
    deterministic runs, pinned within 1.5 mm, so losing the jumps (or the slow walk between
    them, or the coupling) fails it. The issue's target is 0.08 m."""
    r = tuc_bench["filters_uncalibrated"]["ekf"]
    assert r["rmse_2d"] <= 0.0778 + 0.0015, r
    assert r["rmse_2d_heldout"] <= 0.0791 + 0.0015, r
    assert r["rmse_2d"] <= 0.08, r
    u = tuc_bench["filters_uncalibrated"]["ukf"]
    assert u["rmse_2d"] <= 0.0792 + 0.0015, u
    assert u["rmse_2d"] <= 0.08, u


def test_tuc_nlos_mode_option_holds_its_documented_figures(
    tuc_bench: dict[str, Any], datasets_dir: Path
) -> None:
    """docs/robust.md "LOS / NLOS mode per link": with ``bias.nlos_scale = 0.3`` (through the
    benchmark's ``overrides``) the calibrated EKF, which has no bias states, is the default's
    to the bit, and the uncalibrated EKF is 0.0809 m (within 1.5 mm), worse than the default
    0.0778 m: the reason the option is off by default."""
    root = _need(datasets_dir, TUC_FOLDER)
    on = tuc_labyrinth_benchmark(
        root, filters=("ekf",), seed=0, uncalibrated=("ekf",), overrides={"bias.nlos_scale": 0.3}
    )
    assert on["config"]["bias.nlos_scale"] == 0.3
    cal, cal0 = on["filters"]["ekf"], tuc_bench["filters"]["ekf"]
    assert cal["rmse_2d"] == cal0["rmse_2d"]
    r, r0 = on["filters_uncalibrated"]["ekf"], tuc_bench["filters_uncalibrated"]["ekf"]
    assert abs(r["rmse_2d"] - 0.0809) <= 0.0015, r
    assert r["rmse_2d"] > r0["rmse_2d"] + 0.001, (r, r0)
