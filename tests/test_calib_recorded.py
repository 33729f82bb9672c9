"""Calibration of the recorded UWB data sets against values computed independently here from
the raw files (plain numpy / pandas, the README recipes) and against the authors' table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from roboloc.calibrate.recorded import lias_link_calibration, util_static_calibration

IQR = 1.349


@pytest.fixture(scope="module")
def util(datasets_dir: Path):  # type: ignore[no-untyped-def]
    return util_static_calibration(root=datasets_dir, n_boot=100, families=False)


def _raw_err12(folder: Path) -> np.ndarray:
    pose = next(folder.glob("*_pose.txt"))
    data = next(folder.glob("*_data.csv"))
    P = {}
    for line in pose.read_text().splitlines():
        parts = line.strip().split(",")
        if len(parts) >= 4:
            P[parts[0]] = np.array(parts[1:], dtype=float)
    gt12 = np.linalg.norm(P["an2_p"] - P["tag_p"]) - np.linalg.norm(P["an1_p"] - P["tag_p"])
    df = pd.read_csv(data)
    return df["tdoa12"].dropna().to_numpy(float) - gt12


def test_util_table_matches_raw_files(util, datasets_dir: Path) -> None:  # type: ignore[no-untyped-def]
    root = datasets_dir / "util_static_tdoa"
    assert len(util.table) == 24
    for _, row in util.table.iterrows():
        e = _raw_err12(root / row["test"])
        assert row["n_raw"] == e.size
        q25, q50, q75 = np.quantile(e, (0.25, 0.5, 0.75))
        assert row["median"] == pytest.approx(q50, abs=1e-12)
        assert row["robust_sigma"] == pytest.approx((q75 - q25) / IQR, abs=1e-12)
        med = np.median(e)
        mad = np.median(np.abs(e - med))
        keep = e[np.abs(0.6745 * (e - med) / mad) <= 3.5]
        assert row["n_flagged"] == e.size - keep.size
        assert row["mean"] == pytest.approx(keep.mean(), abs=1e-12)
        assert row["std"] == pytest.approx(keep.std(ddof=1), abs=1e-12)


def test_util_relations_and_readme_numbers(util) -> None:  # type: ignore[no-untyped-def]
    t = util.table.set_index("test")
    dist = util.table[util.table["setup"] == "distTest"]
    # README: LOS distance tests mean err12 between -0.085 and +0.079 m, std 0.047-0.058 m
    assert dist["median"].min() > -0.09 and dist["median"].max() < 0.085
    # weighted least squares of the bias vs distance, independently with numpy.polyfit
    w = dist["n_raw"] / dist["std"] ** 2
    b, a = np.polyfit(dist["d_an1_tag_m"], dist["mean"], 1, w=np.sqrt(w))
    assert util.bias_vs_distance["slope"] == pytest.approx(b, rel=1e-9)
    assert util.bias_vs_distance["intercept"] == pytest.approx(a, rel=1e-9)
    _, hi = util.bias_vs_distance["slope_ci"]
    assert hi < 0  # the bias falls with the An1-tag distance (and changes sign)
    assert (dist["mean"] > 0).any() and (dist["mean"] < 0).any()
    # README NLOS anTag medians (data1): metal -0.214, plastic -0.067, ... metal-mp -3.94
    readme = {
        "nlos/anTag/cardboard/data1": 0.017,
        "nlos/anTag/foam/data1": -0.007,
        "nlos/anTag/plastic/data1": -0.067,
        "nlos/anTag/wooden-cabinet/data1": -0.026,
        "nlos/anTag/wooden-shelf/data1": -0.034,
        "nlos/anTag/metal/data1": -0.214,
        "nlos/anTag/metal/data-mp": -3.94,
    }
    for test, m in readme.items():
        assert t.loc[test, "median"] == pytest.approx(m, abs=0.005), test
    # anAn (obstacle between the anchors) shifts the error by only +-0.03 m vs the LOS reference
    shift = util.nlos_shift.set_index("test")["median_shift"]
    assert abs(shift["nlos/anAn/metal/data1"]) < 0.03
    assert shift["nlos/anTag/metal/data1"] < -0.15


@pytest.fixture(scope="module")
def lias(datasets_dir: Path):  # type: ignore[no-untyped-def]
    return lias_link_calibration(root=datasets_dir)


TAGS = np.array([(-0.0689, -0.1423, 0.0011), (-0.0750, 0.1402, 0.0016), (0.2034, 0.1451, -0.0008)])
ANCHORS = np.array(
    [
        (-3.4203, 3.0053, 1.0442), (0.0016, 3.0110, 1.0446), (3.6056, 2.9795, 1.0463),
        (3.6011, -0.0008, 1.0422), (3.5674, -3.0087, 1.0443), (-0.0072, -2.9652, 1.0444),
        (-3.4673, -2.9587, 1.0445), (-3.4858, -0.0098, 1.0457),
    ]
)  # fmt: skip


def _raw_link_fit(folder: Path, tag: int, anchor: int) -> tuple[float, float]:
    u = pd.read_csv(folder / "Dynamic" / "UWB_dynamic_exp_fast.csv", header=None)
    m = pd.read_csv(folder / "Dynamic" / "motion_capture_dynamic_exp_fast.csv")
    t0 = min(pd.to_datetime(u[0]).min(), pd.to_datetime(m.time).min())
    tu = (pd.to_datetime(u[0]) - t0).dt.total_seconds().to_numpy()
    tm = (pd.to_datetime(m.time) - t0).dt.total_seconds().to_numpy()
    Rm = Rotation.from_quat(m.iloc[:, [5, 6, 7, 4]].to_numpy()).as_matrix()
    yaw = np.arctan2(Rm[:, 1, 0], Rm[:, 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    tl = TAGS[tag]
    P = (
        m[["x", "y", "z"]].to_numpy()
        + np.c_[c * tl[0] - s * tl[1], s * tl[0] + c * tl[1], np.full(len(m), tl[2])]
    )
    order = np.argsort(tm, kind="stable")
    tm, P = tm[order], P[order]
    r = u[1 + 3 * anchor + tag].to_numpy(float)
    ok = np.isfinite(r) & (tu >= tm[0]) & (tu <= tm[-1])
    Pi = np.column_stack([np.interp(tu[ok], tm, P[:, k]) for k in range(3)])
    d = np.linalg.norm(Pi - ANCHORS[anchor], axis=1)
    r = r[ok]
    b1, b0 = np.polyfit(d, r, 1)
    res = r - (b1 * d + b0)
    med = np.median(res)
    mad = np.median(np.abs(res - med))
    keep = np.abs(0.6745 * (res - med) / mad) <= 5.0
    b1, b0 = np.polyfit(d[keep], r[keep], 1)
    return float(b1), float(b0)


@pytest.mark.parametrize(("tag", "anchor"), [(0, 0), (1, 3), (2, 7)])
def test_lias_link_fit_matches_raw_files(lias, datasets_dir: Path, tag: int, anchor: int) -> None:  # type: ignore[no-untyped-def]
    scale, bias = _raw_link_fit(datasets_dir / "lias_planar_uwb_twr_mocap", tag, anchor)
    row = lias.table[(lias.table["tag"] == tag) & (lias.table["anchor_id"] == f"a{anchor}")].iloc[0]
    # the loader drops repeated time stamps (first kept): tiny differences only
    assert row["scale"] == pytest.approx(scale, abs=1e-3)
    assert row["bias"] == pytest.approx(bias, abs=5e-3)
    assert row["scale_low"] < row["scale"] < row["scale_high"]


def test_lias_against_authors_table(lias) -> None:  # type: ignore[no-untyped-def]
    t = lias.table
    assert len(t) == 24
    # every range is too long (README: median error +0.08 ... +0.31 m per pair)
    assert t["median_error"].min() > 0.07 and t["median_error"].max() < 0.32
    # our line and the authors' model agree at each link's median distance within 3.5 cm
    assert t["pred_diff_at_median"].abs().max() < 0.035
    assert t["auth_pred_minus_median"].abs().max() < 0.035
    # the scale factors agree within 0.03 (both > 1: distance-proportional over-ranging)
    assert (t["scale"] - t["auth_scale"]).abs().max() < 0.03
    assert (t["scale"] > 0.99).all()
    pred = t["bias"] + (t["scale"] - 1) * t["d_median"]
    auth = t["auth_bias"] + (t["auth_scale"] - 1) * t["d_median"]
    assert np.corrcoef(pred, auth)[0, 1] > 0.95
    # moving ranges are noisier than the authors' static sigma (README: 0.06-0.09 vs 0.015-0.03)
    assert (t["sigma"] > t["auth_sigma"]).all()


def test_too_few_after_outlier_removal_one_line() -> None:
    """12 errors, 5 of them gross: 7 usable < 8; the message counts the removed and names the
    rule (no data set needed)."""
    from roboloc.errors import DataError

    e = np.array([0.01, -0.02, 0.0, 0.015, -0.01, 0.005, 0.02, 9.5, -8.0, 12.0, 10.0, -9.0])
    n = e.size
    df = pd.DataFrame(
        {
            "test": ["distT1"] * n,
            "pair": ["12"] * n,
            "err_m": e,
            "condition": ["los"] * n,
            "setup": ["distTest"] * n,
            "material": ["none"] * n,
            "d_an1_tag_m": [1.0] * n,
            "d_an2_tag_m": [2.0] * n,
        }
    )
    with pytest.raises(DataError) as ei:
        util_static_calibration(df=df, n_boot=100, families=False)
    msg = str(ei.value)
    assert "\n" not in msg
    assert "util static test distT1: 7 usable samples after removing 5 of 12 as outliers" in msg
    assert "robust z" in msg and "at least 8" in msg
