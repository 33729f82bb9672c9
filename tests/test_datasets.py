"""Dataset loaders: registry and lookup, raw-file cross-checks, README reference figures.

Every loader is checked against an independent parse of the raw files written here with plain
numpy / pandas / csv (following each README's own snippet), and the README's reference figures
are recomputed from the loaded objects and compared within the README's rounding. Converted logs
must pass the log validator (write_log -> read_log round trip).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from roboloc.errors import ConfigError, DataError, TimeOrderError
from roboloc.io import read_log, write_log
from roboloc.io.datasets import (
    DATASETS,
    ENV_VAR,
    LIAS_ANCHORS,
    LIAS_TAGS,
    UTIL_TAG_LEVER_ARM,
    candidate_roots,
    find_dataset,
    fingerprints_long,
    load_dataset,
    load_lias,
    load_lias_calibration,
    load_tuc_labyrinth,
    load_uci_ble,
    load_uji_wifi,
    load_util_flight,
    load_util_static,
    load_util_static_features,
    load_util_static_tests,
)
from roboloc.models.motion import DifferentialDrive

G0 = 9.80665


def _folder(datasets_dir: Path, name: str) -> Path:
    return datasets_dir / DATASETS[name].folder


# ------------------------------------------------------------------------------------------
# registry and lookup


def test_registry_entries_are_complete() -> None:
    assert set(DATASETS) == {
        "tuc_labyrinth",
        "util_flight_const3",
        "util_static_tdoa",
        "lias_planar",
        "ujiindoorloc_b0f1",
        "uci_ble",
    }
    for name, info in DATASETS.items():
        assert info.name == name
        assert re.fullmatch(r"[0-9a-f]{40}", info.source_commit), name
        assert info.source_repository.startswith("github.com/"), name
        assert callable(info.loader)
        assert info.returns in ("Log", "DataFrame")
        assert info.licence and info.sensors and info.ground_truth


@pytest.mark.dataset
def test_registry_matches_readmes(datasets_dir: Path) -> None:
    top = (datasets_dir / "README.md").read_text(encoding="utf-8")
    for info in DATASETS.values():
        assert f"`{info.folder}`" in top, info.folder
        readme = (datasets_dir / info.folder / "README.md").read_text(encoding="utf-8")
        assert info.source_commit in readme, info.name
        assert info.source_repository in readme, info.name
        licence_word = info.licence.split()[0].split("(")[0]
        assert licence_word.lower() in readme.lower(), (info.name, licence_word)


def test_find_dataset_lookup_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    (a / "uci_ble_rssi_ibeacon").mkdir(parents=True)
    (b / "uci_ble_rssi_ibeacon").mkdir(parents=True)
    monkeypatch.setenv(ENV_VAR, str(b))
    # explicit root beats the environment variable; the folder itself is accepted as root
    assert find_dataset("uci_ble", root=a) == a / "uci_ble_rssi_ibeacon"
    assert find_dataset("uci_ble", root=a / "uci_ble_rssi_ibeacon") == a / "uci_ble_rssi_ibeacon"
    assert find_dataset("uci_ble") == b / "uci_ble_rssi_ibeacon"
    assert find_dataset("uci_ble_rssi_ibeacon") == b / "uci_ble_rssi_ibeacon"  # folder name
    assert candidate_roots() == [b]
    with pytest.raises(DataError, match=r"searched \(\$ROBOLOC_DATASETS\): .*b/lias_planar"):
        find_dataset("lias_planar")
    with pytest.raises(DataError, match="unknown; known names"):
        find_dataset("nope")
    monkeypatch.delenv(ENV_VAR)
    monkeypatch.chdir(tmp_path / "a")
    roots = candidate_roots()
    assert roots[-3:] == [
        tmp_path / "shared" / "datasets",
        tmp_path / "a" / "shared" / "datasets",
        tmp_path / "a" / "datasets",  # where `roboloc datasets fetch` writes by default
    ]
    with pytest.raises(DataError) as exc:
        find_dataset("uci_ble", root=tmp_path / "empty")
    assert str(tmp_path / "empty" / "uci_ble_rssi_ibeacon") in str(exc.value)


@pytest.mark.dataset
def test_find_dataset_default_is_beside_the_repo(
    datasets_dir: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv(ENV_VAR, raising=False)
    monkeypatch.chdir(tmp_path)  # the checkout holding the package is found, not the cwd
    for name, info in DATASETS.items():
        assert find_dataset(name) == datasets_dir / info.folder


# ------------------------------------------------------------------------------------------
# TU Chemnitz labyrinth


def _tuc_raw(datasets_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    path = _folder(datasets_dir, "tuc_labyrinth") / "Data_Indoor_UWB.txt"
    with path.open() as fh:
        rows = [line.split() for line in fh]
    R = np.array([r[1:7] for r in rows if r[0] == "range2"], float)
    O = np.array([r[1:9] for r in rows if r[0] == "odom2diff"], float)
    G = np.array([r[1:4] for r in rows if r[0] == "gt2"], float)
    return R, O, G


@pytest.fixture(scope="module")
def tuc(datasets_dir: Path):
    return load_tuc_labyrinth(root=datasets_dir)


@pytest.mark.dataset
def test_tuc_matches_raw_file(tuc, datasets_dir: Path) -> None:
    R, O, G = _tuc_raw(datasets_dir)
    assert len(R) == len(O) == len(G) == 7273  # README: 7,273 epochs of each type
    u = tuc["uwb_range"]
    np.testing.assert_array_equal(u["t"], R[:, 0])
    np.testing.assert_array_equal(u["range_m"], R[:, 1])
    assert u["anchor_id"].tolist() == [str(int(a)) for a in R[:, 5]]
    counts = u["anchor_id"].value_counts()
    assert counts.min() == 1812 and counts.max() == 1827  # README: 1,812-1,827 per anchor
    anc = tuc.anchors.set_index("anchor_id")
    expect = {"105": (-0.02, -0.01), "107": (-0.02, 2.365), "108": (2.385, 2.36)}
    expect["109"] = (2.385, -0.005)
    for a, (x, y) in expect.items():
        assert (anc.loc[a, "x"], anc.loc[a, "y"], anc.loc[a, "z"]) == (x, y, 0.0)
    v, w = (O[:, 1] + O[:, 2]) / 2, (O[:, 2] - O[:, 1]) / (2 * O[:, 4])  # README snippet
    o = tuc["odometry"]
    np.testing.assert_array_equal(o["t"], O[:, 0])
    np.testing.assert_allclose(o["v"], v, rtol=0, atol=1e-15)
    np.testing.assert_allclose(o["omega"], w, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(tuc.truth[["t", "x", "y"]].to_numpy(), G)
    assert list(tuc.truth.columns) == ["t", "x", "y"]  # no heading in the data
    # wheels + DifferentialDrive(wheel_base = 2 b) reproduce (v, omega)
    assert tuc.meta["wheel_base"] == 2 * 0.0785
    dd = DifferentialDrive(wheel_base=tuc.meta["wheel_base"], sigma_wheel=0.05)
    wh = tuc["wheels"][["v_left", "v_right"]].to_numpy()
    np.testing.assert_allclose(dd.wheel_to_unicycle(wh), np.c_[v, w], rtol=0, atol=1e-12)


@pytest.mark.dataset
def test_tuc_reference_figures(tuc) -> None:
    u, g = tuc["uwb_range"], tuc.truth
    anc = tuc.anchors.set_index("anchor_id")
    x = np.interp(u["t"], g["t"], g["x"])
    y = np.interp(u["t"], g["t"], g["y"])
    a = u["anchor_id"].to_numpy()
    err = u["range_m"].to_numpy() - np.hypot(x - anc.loc[a, "x"], y - anc.loc[a, "y"])
    readme_median = {"105": 0.11, "107": 0.07, "108": 0.17, "109": 0.08}
    spreads = []
    for anchor, med in readme_median.items():
        e = err[a == anchor]
        assert abs(np.median(e) - med) <= 0.005, anchor
        p5, p95 = np.percentile(e, [5, 95])
        spreads.append(p95 - p5)
    # README: 5-95 % spread 0.27-0.46 m (per anchor)
    assert round(min(spreads), 2) == 0.27 and round(max(spreads), 2) == 0.46
    o = tuc["odometry"]
    dt = np.diff(o["t"].to_numpy())
    # zero-order hold: v stamped t_k drives [t_k, t_k+1]
    odo_len = np.sum(np.abs(o["v"].to_numpy()[:-1]) * dt)
    gt_len = np.sum(np.hypot(np.diff(g["x"]), np.diff(g["y"])))
    assert round(odo_len, 1) == 281.8 and round(gt_len, 1) == 278.5
    # robot stands still until t = 1.408 s; first odometry and first displacement start there
    moving = np.flatnonzero(np.abs(o["v"]) + np.abs(o["omega"]) > 0)[0]
    assert round(o["t"].iloc[moving], 3) == 1.408
    first_move = np.flatnonzero(np.hypot(g["x"] - g["x"][0], g["y"] - g["y"][0]) > 0)[0]
    assert g["t"].iloc[first_move - 1] == o["t"].iloc[moving]
    # wheel model sign: the ground-truth heading rate regresses positively on omega (README
    # +0.93; this finite-difference estimate gives ~0.88) and negatively on the naive model
    d = np.diff(g[["x", "y"]].to_numpy(), axis=0)
    step = np.hypot(d[:, 0], d[:, 1])
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    rate = np.diff(heading) / np.diff(g["t"].to_numpy())[1:]
    keep = (step[1:] > 0.002) & (step[:-1] > 0.002)
    w = o["omega"].to_numpy()[1:-1]
    slope = np.polyfit(w[keep], rate[keep], 1)[0]
    wh = tuc["wheels"]
    naive = ((wh["v_right"] - wh["v_left"]) * -1 / 0.0785).to_numpy()[1:-1]  # (c3 - c4) / b
    assert 0.8 < slope < 1.0
    assert np.polyfit(naive[keep], rate[keep], 1)[0] < 0


@pytest.mark.dataset
def test_tuc_round_trip_passes_the_validator(tuc, tmp_path: Path) -> None:
    back = read_log(write_log(tuc, tmp_path / "tuc"))
    assert back.equals(tuc)


# ------------------------------------------------------------------------------------------
# UTIL flight


@pytest.fixture(scope="module")
def util_flight(datasets_dir: Path):
    return load_util_flight(root=datasets_dir)


@pytest.mark.dataset
def test_util_flight_matches_raw_files(util_flight, datasets_dir: Path) -> None:
    folder = _folder(datasets_dir, "util_flight_const3")
    acc = pd.read_csv(folder / "accel.csv")
    gyr = pd.read_csv(folder / "gyro.csv")
    td = pd.read_csv(folder / "tdoa.csv")
    pose = pd.read_csv(folder / "pose_vicon.csv")
    baro = pd.read_csv(folder / "baro.csv")
    L = util_flight
    # README row counts
    assert (len(L["uwb_tdoa"]), len(L["imu"]), len(L.truth), len(L["baro"])) == (
        29349,
        68483,
        13645,
        3424,
    )
    assert L.anchors["anchor_id"].tolist() == [str(i) for i in range(8)]
    imu = L["imu"]
    np.testing.assert_allclose(imu[["ax", "ay", "az"]], acc.iloc[:, 1:].to_numpy() * G0, rtol=1e-15)
    np.testing.assert_allclose(imu[["gx", "gy", "gz"]], np.deg2rad(gyr.iloc[:, 1:]), rtol=1e-15)
    assert np.all(np.abs(imu["t"] - acc["t_s"]) < 2e-4)
    assert np.all(np.abs(imu["t"] - gyr["t_s"]) < 2e-4)
    tdoa = L["uwb_tdoa"]
    np.testing.assert_array_equal(tdoa["t"], td["t_s"])
    np.testing.assert_array_equal(tdoa["tdoa_m"], td["tdoa_m"])
    assert tdoa["anchor_a"].tolist() == td["idA"].astype(str).tolist()
    assert tdoa["anchor_b"].tolist() == td["idB"].astype(str).tolist()
    pairs = set(zip(td["idA"], td["idB"], strict=True))
    main = {(7, 0)} | {(i, i + 1) for i in range(7)}
    assert main <= pairs and sum(~td[["idA", "idB"]].apply(tuple, axis=1).isin(main)) == 3
    np.testing.assert_array_equal(L["baro"]["height_m"], baro["asl_m"])
    np.testing.assert_array_equal(L.truth[["x", "y", "z"]], pose[["tag_x_m", "tag_y_m", "tag_z_m"]])
    # yaw against scipy's ZYX Euler angles of the Vicon quaternion (x, y, z, w)
    yaw = Rotation.from_quat(pose[["qx", "qy", "qz", "qw"]].to_numpy()).as_euler("ZYX")[:, 0]
    np.testing.assert_allclose(L.truth["yaw"], yaw, rtol=0, atol=1e-9)


@pytest.mark.dataset
def test_util_flight_lever_arm_and_body_truth(util_flight, datasets_dir: Path) -> None:
    body = load_util_flight(root=datasets_dir, truth_point="body")
    assert body.meta["truth_point"] == "body"
    Rm = Rotation.from_quat(
        pd.read_csv(_folder(datasets_dir, "util_flight_const3") / "pose_vicon.csv")[
            ["qx", "qy", "qz", "qw"]
        ].to_numpy()
    )
    p = body.truth[["x", "y", "z"]].to_numpy()
    tag = p + Rm.apply(np.asarray(UTIL_TAG_LEVER_ARM))
    # the README's derived antenna columns are p + R(q) t_uv (written with 1e-6 m resolution)
    np.testing.assert_allclose(util_flight.truth[["x", "y", "z"]], tag, rtol=0, atol=1.5e-6)
    with pytest.raises(ConfigError, match="truth_point"):
        load_util_flight(root=datasets_dir, truth_point="imu")  # type: ignore[arg-type]


@pytest.mark.dataset
def test_util_flight_tdoa_error_reference(util_flight, datasets_dir: Path) -> None:
    L = util_flight
    anc = L.anchors.set_index("anchor_id")[["x", "y", "z"]]
    td, g = L["uwb_tdoa"], L.truth
    U = np.column_stack([np.interp(td["t"], g["t"], g[c]) for c in "xyz"])
    pa = anc.loc[td["anchor_a"]].to_numpy()
    pb = anc.loc[td["anchor_b"]].to_numpy()
    err = td["tdoa_m"].to_numpy() - (
        np.linalg.norm(pb - U, axis=1) - np.linalg.norm(pa - U, axis=1)
    )
    # the README's own snippet on the raw files gives the same errors
    folder = _folder(datasets_dir, "util_flight_const3")
    ranc = pd.read_csv(folder / "anchors.csv").set_index("anchor_id")[["x_m", "y_m", "z_m"]]
    pose = pd.read_csv(folder / "pose_vicon.csv")
    rtd = pd.read_csv(folder / "tdoa.csv")
    RU = np.c_[[np.interp(rtd.t_s, pose.t_s, pose[c]) for c in ["tag_x_m", "tag_y_m", "tag_z_m"]]].T
    gt = np.linalg.norm(ranc.loc[rtd.idB].values - RU, axis=1) - np.linalg.norm(
        ranc.loc[rtd.idA].values - RU, axis=1
    )
    np.testing.assert_allclose(err, rtd.tdoa_m - gt, rtol=0, atol=1e-12)
    readme = {
        ("0", "1"): (-0.071, 0.490, -0.045),
        ("1", "2"): (-0.095, 0.266, -0.054),
        ("2", "3"): (0.021, 0.216, 0.011),
        ("3", "4"): (-0.001, 0.217, 0.018),
        ("4", "5"): (0.025, 0.115, 0.035),
        ("5", "6"): (0.123, 0.322, 0.013),
        ("6", "7"): (0.068, 0.433, 0.110),
        ("7", "0"): (-0.146, 0.503, -0.075),
    }
    for (a, b), (mean, std, med) in readme.items():
        e = err[(td["anchor_a"] == a).to_numpy() & (td["anchor_b"] == b).to_numpy()]
        got = (np.mean(e), np.std(e), np.median(e))
        np.testing.assert_allclose(got, (mean, std, med), rtol=0, atol=6e-4, err_msg=f"{a},{b}")


@pytest.mark.dataset
def test_util_flight_imu_and_flight_reference(util_flight, datasets_dir: Path) -> None:
    imu = util_flight["imu"]
    g = load_util_flight(root=datasets_dir, truth_point="body").truth  # README: body figures
    still = imu[imu["t"] < 4.0]
    acc_g = still[["ax", "ay", "az"]].to_numpy() / G0
    np.testing.assert_allclose(acc_g.mean(axis=0), (0.0143, 0.0070, 1.0000), rtol=0, atol=6e-5)
    assert np.all(np.abs(acc_g.std(axis=0) - 0.0012) < 0.0003)
    gyro_dps = np.rad2deg(still[["gx", "gy", "gz"]].to_numpy())
    # README gyro mean (0.014, 0.006, 0.007) deg/s is the mean over t < 2 s; over t < 4 s it is
    # (0.012, 0.013, 0.010), the same within the standard error (~0.002 deg/s)
    first2 = np.rad2deg(imu.loc[imu["t"] < 2.0, ["gx", "gy", "gz"]].to_numpy())
    np.testing.assert_allclose(first2.mean(axis=0), (0.014, 0.006, 0.007), rtol=0, atol=6e-4)
    np.testing.assert_allclose(gyro_dps.mean(axis=0), (0.014, 0.006, 0.007), rtol=0, atol=8e-3)
    s = gyro_dps.std(axis=0)
    # README: std "~0.12-0.16 deg/s"; the z axis reads 0.114
    assert round(s.min(), 2) >= 0.11 and round(s.max(), 2) <= 0.16
    # README: take-off at ~6.4 s, up to 1.7 m, ~68 s, 34 m path; 20 % repeated poses
    body_z = g["z"].to_numpy()
    takeoff = g["t"].to_numpy()[np.argmax(body_z > body_z[0] + 0.05)]
    assert round(takeoff, 1) == 6.4
    assert round(body_z.max(), 1) == 1.7
    assert round(g["t"].iloc[-1]) == 68
    p = g[["x", "y", "z"]].to_numpy()
    assert round(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) == 34
    repeats = np.all(np.diff(p, axis=0) == 0, axis=1).mean()
    assert round(repeats, 1) == 0.2


@pytest.mark.dataset
def test_util_flight_validates_as_a_log(util_flight, tmp_path: Path) -> None:
    back = read_log(write_log(util_flight, tmp_path / "util", fmt="parquet"))
    assert back.equals(util_flight)


# ------------------------------------------------------------------------------------------
# UTIL static


@pytest.fixture(scope="module")
def util_static(datasets_dir: Path) -> pd.DataFrame:
    return load_util_static(root=datasets_dir)


@pytest.mark.dataset
def test_util_static_matches_summary(util_static: pd.DataFrame, datasets_dir: Path) -> None:
    folder = _folder(datasets_dir, "util_static_tdoa")
    summary = pd.read_csv(folder / "summary_all_98_tests.csv")
    summary["folder"] = summary["file"].str.rsplit("/", n=1).str[0]
    staged = summary[summary["folder"].isin(set(util_static["test"]))].set_index("folder")
    assert len(staged) == 24 == util_static["test"].nunique()  # README: 24 of the 98 tests
    tests = load_util_static_tests(root=datasets_dir).set_index("test")
    for test, row in staged.iterrows():
        df = util_static[util_static["test"] == test]
        e12 = df.loc[df["pair"] == "12", "err_m"].to_numpy()
        e21 = df.loc[df["pair"] == "21", "err_m"].to_numpy()
        assert (len(e12), len(e21)) == (row["n12"], row["n21"]), test
        got = [np.mean(e12), np.std(e12), np.median(e12), np.mean(e21), np.std(e21)]
        want = row[["mean_err12", "std_err12", "median_err12", "mean_err21", "std_err21"]]
        np.testing.assert_allclose(got, want.to_numpy(float), rtol=1e-4, atol=1e-6, err_msg=test)
        geo = tests.loc[test]
        np.testing.assert_allclose(
            geo[["d_an1_tag_m", "d_an2_tag_m", "d_an1_an2_m", "tdoa12_ref_m"]].to_numpy(float),
            row[["d_an1_tag", "d_an2_tag", "d_an1_an2", "gt_tdoa12"]].to_numpy(float),
            rtol=0,
            atol=2e-5,
            err_msg=test,
        )
        assert geo["condition"] == row["condition"] and geo["setup"] == row["test"]
        assert geo["material"] == ("" if pd.isna(row["material"]) else row["material"])
        first = df[df["pair"] == "12"]
        np.testing.assert_allclose(first["snr_an1"].mean(), row["mean_snr_an1"], rtol=1e-5)


@pytest.mark.dataset
def test_util_static_matches_readme_snippet(util_static: pd.DataFrame, datasets_dir: Path) -> None:
    folder = _folder(datasets_dir, "util_static_tdoa")
    for test in ("los/distTest/distT1", "nlos/anTag/metal/data-mp", "los/distTest/distT12"):
        name = test.split("/")[-1]
        if name.startswith("data"):
            name = f"{test.split('/')[2]}-{test.split('/')[1]}-{name}"
        with open(folder / test / f"{name}_pose.txt") as fh:
            P = {line.split(",")[0]: np.array(line.split(",")[1:], float) for line in fh}
        gt12 = np.linalg.norm(P["an2_p"] - P["tag_p"]) - np.linalg.norm(P["an1_p"] - P["tag_p"])
        raw = pd.read_csv(folder / test / f"{name}_data.csv")
        df = util_static[util_static["test"] == test]
        np.testing.assert_allclose(
            df.loc[df["pair"] == "12", "err_m"], raw["tdoa12"].dropna().values - gt12, atol=1e-12
        )
        np.testing.assert_allclose(
            df.loc[df["pair"] == "21", "err_m"], raw["tdoa21"].dropna().values + gt12, atol=1e-12
        )


@pytest.mark.dataset
def test_util_static_readme_figures(util_static: pd.DataFrame, datasets_dir: Path) -> None:
    e12 = util_static[util_static["pair"] == "12"]
    by_test = e12.groupby("test")["err_m"]
    stats = pd.DataFrame({"mean": by_test.mean(), "std": by_test.std(ddof=0)})
    stats["median"] = by_test.median()
    dist = stats[stats.index.str.startswith("los/distTest")]
    assert round(dist["mean"].min(), 3) == -0.085 and round(dist["mean"].max(), 3) == 0.079
    assert dist["std"].min() >= 0.0465 and dist["std"].max() < 0.0585  # README 0.047-0.058
    n = e12.groupby("test").size()[dist.index]
    assert n.min() >= 1900 and n.max() <= 2550  # README: ~1930-2500 samples each
    angle = stats[stats.index.str.startswith("los/angleTest")]
    assert angle["mean"].min() >= 0.0145 and angle["mean"].max() < 0.0935
    medians = {
        "cardboard": 0.017,
        "foam": -0.007,
        "plastic": -0.067,
        "wooden-cabinet": -0.026,
        "wooden-shelf": -0.034,
        "metal": -0.214,
    }
    for material, med in medians.items():
        got = stats.loc[f"nlos/anTag/{material}/data1", "median"]
        assert abs(got - med) <= 5e-4, material
    assert round(stats.loc["nlos/anTag/metal/data1", "std"], 2) == 0.28
    assert round(stats.loc["nlos/anTag/metal/data-mp", "median"], 2) == -3.94
    # anAn (obstacle between the anchors) shifts the error by only +-0.03 m vs los-data
    shift = stats.loc["nlos/anAn/metal/data1", "mean"] - stats.loc["nlos/los-data", "mean"]
    assert abs(shift) <= 0.03
    # the distance-dependent bias changes sign around d(An1, tag) = d(An2, tag)
    geo = load_util_static_tests(root=datasets_dir).set_index("test").loc[dist.index]
    far = geo["d_an1_tag_m"] > geo["d_an2_tag_m"] + 0.6
    near = geo["d_an1_tag_m"] < geo["d_an2_tag_m"] - 0.6
    assert (dist["mean"][far] < 0).all() and (dist["mean"][near] > 0).any()
    # angle An1-tag-An2: 180 deg (T1) -> 15 deg (T12)
    assert round(geo_angle(datasets_dir, "los/angleTest/angleT12")) == 15
    assert geo_angle(datasets_dir, "los/angleTest/angleT1") > 170
    # snr_an1 drops behind metal (~23) and wooden cabinet, snr_an2 stays high (~130)
    snr = util_static[util_static["pair"] == "12"].groupby("test")[["snr_an1", "snr_an2"]].mean()
    assert snr.loc["nlos/los-data", "snr_an1"] > 130
    assert snr.loc["nlos/anTag/metal/data1", "snr_an1"] < 30
    assert snr.loc["nlos/anTag/wooden-cabinet/data1", "snr_an1"] < 100
    assert snr.loc[snr.index.str.startswith("nlos"), "snr_an2"].min() > 120


def geo_angle(datasets_dir: Path, test: str) -> float:
    tests = load_util_static_tests(root=datasets_dir, tests=[test])
    return float(tests["angle_deg"].iloc[0])


@pytest.mark.dataset
def test_util_static_features_are_per_column(datasets_dir: Path) -> None:
    test = "los/distTest/distT12"
    f = load_util_static_features(root=datasets_dir, tests=[test])
    raw = pd.read_csv(_folder(datasets_dir, "util_static_tdoa") / test / "distT12_data.csv")
    for col in raw.columns:
        np.testing.assert_array_equal(f.loc[f["column"] == col, "value"], raw[col].dropna())
    with pytest.raises(DataError, match="unknown test"):
        load_util_static(root=datasets_dir, tests=["los/nope"])


# ------------------------------------------------------------------------------------------
# LIAS


def _lias_readme_truth(folder: Path) -> tuple[pd.DataFrame, pd.DataFrame, np.ndarray, np.ndarray]:
    """The README's snippet, verbatim in substance."""
    u = pd.read_csv(folder / "Dynamic/UWB_dynamic_exp_fast.csv", header=None)
    m = pd.read_csv(folder / "Dynamic/motion_capture_dynamic_exp_fast.csv")
    tu_dt, tm_dt = pd.to_datetime(u[0]), pd.to_datetime(m.time)
    t0 = min(tu_dt.min(), tm_dt.min())
    tu = (tu_dt - t0).dt.total_seconds().values
    tm = (tm_dt - t0).dt.total_seconds().values
    return u, m, tu, tm


@pytest.mark.dataset
def test_lias_dynamic_matches_readme_snippet(datasets_dir: Path) -> None:
    folder = _folder(datasets_dir, "lias_planar")
    u, m, tu, tm = _lias_readme_truth(folder)
    assert (len(u), len(m)) == (13481, 17234)
    assert u.iloc[:, 22:25].isna().sum().tolist() == [10, 10, 10]  # last anchor: 10 empty cells
    Rm = Rotation.from_quat(m.iloc[:, [5, 6, 7, 4]].values).as_matrix()
    yaw = np.arctan2(Rm[:, 1, 0], Rm[:, 0, 0])
    tagL = np.asarray(LIAS_TAGS)
    anchors = np.asarray(list(LIAS_ANCHORS.values()))
    for k in range(3):
        log = load_lias("dynamic_fast", k, root=datasets_dir)
        c, s = np.cos(yaw), np.sin(yaw)
        tw = (
            m[["x", "y", "z"]].values
            + np.c_[
                c * tagL[k, 0] - s * tagL[k, 1],
                s * tagL[k, 0] + c * tagL[k, 1],
                np.full(len(m), tagL[k, 2]),
            ]
        )
        keep = ~pd.Series(tm).duplicated().to_numpy()
        assert log.meta["dropped_repeated_t"]["truth"] == int((~keep).sum()) == 145
        np.testing.assert_allclose(log.truth["t"], tm[keep], rtol=0, atol=1e-9)
        np.testing.assert_allclose(log.truth[["x", "y", "z"]], tw[keep], rtol=0, atol=1e-12)
        np.testing.assert_allclose(log.truth["yaw"], yaw[keep], rtol=0, atol=1e-12)
        r = log["uwb_range"]
        for a in range(8):
            col = u[1 + 3 * a + k]
            ok = col.notna().to_numpy()
            sel = r[r["anchor_id"] == f"a{a}"]
            np.testing.assert_allclose(sel["t"], tu[ok], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(sel["range_m"], col[ok])
        np.testing.assert_array_equal(log.anchors[["x", "y", "z"]], anchors)


@pytest.mark.dataset
def test_lias_reference_figures(datasets_dir: Path) -> None:
    cal = load_lias_calibration(root=datasets_dir)
    assert len(cal) == 24
    med, rob, pred = [], [], []
    for k in range(3):
        log = load_lias("dynamic_fast", k, root=datasets_dir)
        r, g = log["uwb_range"], log.truth
        anc = log.anchors.set_index("anchor_id")[["x", "y", "z"]]
        P = np.column_stack([np.interp(r["t"], g["t"], g[c]) for c in "xyz"])
        d = np.linalg.norm(P - anc.loc[r["anchor_id"]].to_numpy(), axis=1)
        e = r["range_m"].to_numpy() - d
        for a in range(8):
            sel = (r["anchor_id"] == f"a{a}").to_numpy()
            q25, q75 = np.percentile(e[sel], [25, 75])
            med.append(np.median(e[sel]))
            rob.append((q75 - q25) / 1.349)
            c = log.meta["calibration"][f"a{a}"]
            row = cal[(cal["tag"] == k) & (cal["anchor"] == a)].iloc[0]
            assert (c["bias_m"], c["slope"]) == (row["bias_m"], row["slope"])
            pred.append(np.median(c["bias_m"] + c["slope"] * d[sel]) - med[-1])
    # README: median error +0.08...+0.31 m per pair (every range too long), robust sigma
    # 0.06-0.09 m, the authors' bias + slope d predicts the per-pair median within +-0.03 m
    assert round(min(med), 2) == 0.08 and round(max(med), 2) == 0.31
    assert round(min(rob), 2) == 0.06 and round(max(rob), 2) == 0.09
    assert round(max(np.abs(pred)), 2) <= 0.03
    # static files: sigma ~ 0.015-0.03 m (robust, per link; 1 cm range resolution)
    for session in ("static_8_14_pos1_deg_0", "static_8_14_pos5_deg_0"):
        sig = []
        for k in range(3):
            r = load_lias(session, k, root=datasets_dir)["uwb_range"]
            for _, v in r.groupby("anchor_id")["range_m"]:
                q25, q75 = np.percentile(v, [25, 75])
                sig.append((q75 - q25) / 1.349)
        sig_arr = np.asarray(sig)
        assert 0.015 <= round(float(np.median(sig_arr)), 3) <= 0.03
        assert np.mean((sig_arr > 0.0145) & (sig_arr < 0.0305)) >= 0.75


@pytest.mark.dataset
def test_lias_static_and_round_trip(datasets_dir: Path, tmp_path: Path) -> None:
    log = load_lias("static_8_14_pos1_deg_0", 2, root=datasets_dir)
    assert log.meta["static"] is True and len(log.truth) == 2
    yaw = np.deg2rad(-0.019)
    tx, ty, tz = LIAS_TAGS[2]
    x = -1.9298 + np.cos(yaw) * tx - np.sin(yaw) * ty
    y = -1.2368 + np.sin(yaw) * tx + np.cos(yaw) * ty
    np.testing.assert_allclose(log.truth[["x", "y"]].iloc[0], (x, y), atol=1e-12)
    assert log.truth["z"].iloc[0] == pytest.approx(0.964 + tz)
    # one duplicated millisecond stamp in the file: 8 (t, anchor) rows dropped
    assert log.meta["dropped_repeated_t"]["uwb_range"] == 8
    for session, tag in (("static_8_14_pos1_deg_0", 2), ("dynamic_fast", 0)):
        log = load_lias(session, tag, root=datasets_dir)
        assert read_log(write_log(log, tmp_path / f"{session}_{tag}")).equals(log)
    with pytest.raises(ConfigError, match="session"):
        load_lias("dynamic_slow", 0, root=datasets_dir)
    with pytest.raises(ConfigError, match="tag"):
        load_lias("dynamic_fast", 3, root=datasets_dir)


# ------------------------------------------------------------------------------------------
# fingerprints


@pytest.mark.dataset
def test_uji_wifi_matches_raw_and_readme(datasets_dir: Path) -> None:
    folder = _folder(datasets_dir, "ujiindoorloc_b0f1")
    for split, fname, n in (
        ("train", "trainingData_B0_F1.csv", 1356),
        ("validation", "validationData_B0_F1.csv", 208),
    ):
        df = load_uji_wifi(split, root=datasets_dir)
        with open(folder / fname, newline="") as fh:
            rows = list(csv.reader(fh))
        header, body = rows[0], np.array(rows[1:], dtype=float)
        waps = [h for h in header if h.startswith("WAP")]
        assert len(df) == n and len(waps) == 167 == len(df.attrs["rssi_columns"])
        raw = body[:, : len(waps)]
        got = df[waps].to_numpy()
        np.testing.assert_array_equal(np.isnan(got), raw == 100)
        np.testing.assert_array_equal(got[raw != 100], raw[raw != 100])
        np.testing.assert_array_equal(df["x"], body[:, header.index("LONGITUDE")])
        np.testing.assert_array_equal(df["y"], body[:, header.index("LATITUDE")])
        assert (df["building"] == 0).all() and (df["floor"] == 1).all()
        if split == "train":
            assert np.nanmin(got) == -100 and np.nanmax(got) == -34  # README: -100 ... -34
            assert len(df[["space_id", "relative_position"]].drop_duplicates()) == 67
        else:
            assert (df[["space_id", "relative_position", "user_id"]] == 0).all().all()
    long = fingerprints_long(load_uji_wifi("validation", root=datasets_dir), "ap_id")
    assert len(long) == int((~np.isnan(df[waps].to_numpy())).sum())


@pytest.mark.dataset
def test_uci_ble_matches_raw_and_readme(datasets_dir: Path) -> None:
    path = _folder(datasets_dir, "uci_ble") / "iBeacon_RSSI_Labeled.csv"
    df = load_uci_ble(root=datasets_dir)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][2:] == [f"b{3001 + i}" for i in range(13)]
    body = rows[1:]
    assert len(df) == len(body) == 1420 and df["location"].nunique() == 105  # README
    raw = np.array([r[2:] for r in body], dtype=float)
    got = df[df.attrs["rssi_columns"]].to_numpy()
    np.testing.assert_array_equal(np.isnan(got), raw <= -198)  # -200 / -199 / -198 sentinels
    np.testing.assert_array_equal(got[~np.isnan(got)], raw[raw > -198])
    assert df["location"].tolist() == [r[0] for r in body]
    first = df.iloc[0]
    assert (first["location"], first["cell_col"], first["cell_row"]) == ("O02", 15, 2)
    assert first["time"] == pd.Timestamp("2016-10-18 11:15:21")  # month-day-year
    assert df["time"].notna().all() and df.attrs["dates_without_seconds"] == 115
    assert load_dataset("uci_ble", root=datasets_dir).equals(df)


# ------------------------------------------------------------------------------------------
# malformed input (synthetic files in tmp_path; no dataset needed)


def test_malformed_tuc_names_file_and_line(tmp_path: Path) -> None:
    folder = tmp_path / "tuc_labyrinth_uwb_wheel_odometry"
    folder.mkdir()
    good = [
        "range2 0.1 2.9 0.1 -0.02 -0.01 105",
        "odom2diff 0.1 0 0 0 0.0785 0.01 0.01 0.01",
        "gt2 0.1 1.0 2.0",
    ]
    (folder / "Data_Indoor_UWB.txt").write_text("\n".join([*good, "gt2 0.2 1.0 x"]) + "\n")
    with pytest.raises(DataError, match=r"Data_Indoor_UWB.txt line 4: gt2: expected a number"):
        load_tuc_labyrinth(root=tmp_path)
    (folder / "Data_Indoor_UWB.txt").write_text("\n".join([*good, "gt3 0.2 1 2"]) + "\n")
    with pytest.raises(DataError, match="line 4: unknown measurement tag 'gt3'"):
        load_tuc_labyrinth(root=tmp_path)
    (folder / "Data_Indoor_UWB.txt").write_text("\n".join([*good, "gt2 0.05 1 2"]) + "\n")
    with pytest.raises(TimeOrderError, match="line 4: gt2 time"):
        load_tuc_labyrinth(root=tmp_path)
    (folder / "Data_Indoor_UWB.txt").write_text("\n".join([*good, "range2 0.2 2 0.1 0 0 105"]))
    with pytest.raises(DataError, match="line 4: anchor 105"):
        load_tuc_labyrinth(root=tmp_path)


def test_malformed_csv_names_file_line_and_column(tmp_path: Path) -> None:
    util = tmp_path / "util_flight_const3_tdoa2_obstacles"
    util.mkdir()
    (util / "anchors.csv").write_text(
        "anchor_id,x_m,y_m,z_m,qx,qy,qz,qw\n0,0,0,0,0,0,0,1\n1,1,0,0,0,0,0,1\n"
    )
    (util / "tdoa.csv").write_text("t_s,idA,idB,tdoa_m\n0.1,0,1,0.5\n0.2,0,1,abc\n")
    with pytest.raises(DataError, match=r"tdoa.csv line 3 column 'tdoa_m': expected a finite"):
        load_util_flight(root=tmp_path)
    (util / "tdoa.csv").write_text("t_s,idA,idB,tdoa_m\n0.1,0,1,0.5\n0.2,0,9,0.4\n")
    with pytest.raises(DataError, match=r"tdoa.csv line 3 column 'idB': anchor '9'"):
        load_util_flight(root=tmp_path)
    (util / "tdoa.csv").write_text("t_s,idA,idB,tdoa_m\n0.1,0,1,0.5\n0.05,0,1,0.4\n")
    with pytest.raises(TimeOrderError, match=r"tdoa.csv line 3"):
        load_util_flight(root=tmp_path)
    (util / "tdoa.csv").write_text("t_s,idA,idB,tdoa\n0.1,0,1,0.5\n")
    with pytest.raises(DataError, match=r"tdoa.csv line 1: expected header"):
        load_util_flight(root=tmp_path)
    ble = tmp_path / "uci_ble_rssi_ibeacon"
    ble.mkdir()
    head = "location,date," + ",".join(f"b{3001 + i}" for i in range(13))
    row = ",".join(["-200"] * 13)
    (ble / "iBeacon_RSSI_Labeled.csv").write_text(
        f"{head}\nK04,10-18-2016 11:15:21,{row}\nK4,10-18-2016 11:15:21,{row}\n"
    )
    with pytest.raises(DataError, match=r"line 3 column 'location'"):
        load_uci_ble(root=tmp_path)
    (ble / "iBeacon_RSSI_Labeled.csv").write_text(f"{head}\nK04,2016-10-18 11:15:21,{row}\n")
    with pytest.raises(DataError, match=r"line 2 column 'date'"):
        load_uci_ble(root=tmp_path)
    lias = tmp_path / "lias_planar_uwb_twr_mocap" / "Static" / "8.14"
    lias.mkdir(parents=True)
    cells = ",".join(["1.0"] * 24)
    (lias / "UWB_static_exp_8_14_pos1_deg_0.csv").write_text(
        f"2022-08-14 11:43:11.724,{cells}\n2022-08-14 11:43:1x.726,{cells}\n"
    )
    with pytest.raises(DataError, match=r"pos1_deg_0.csv line 2 column 0: expected a time"):
        load_lias("static_8_14_pos1_deg_0", 0, root=tmp_path)
