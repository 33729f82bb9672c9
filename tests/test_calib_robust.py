"""UWB calibration on uncleaned data: range-dependent error model, outliers, NLOS, provenance.

Independent answers: closed-form least squares (``numpy.polyfit``) and the Gaussian
log-likelihood written out here; the simulator's known offset / scale / sigma recovered within
the reported intervals, with interval coverage over many seeds checked against binomial bounds;
the chi-square false-positive rate of AIC for a nested model (P(chi2_1 > 2)); the simulator's
NLOS truth; the CSV rows and the file's bytes written by the test itself.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from roboloc.calibrate import NoiseModel
from roboloc.calibrate.cli import calibrate_from_cli, simulate_campaign_to_dir
from roboloc.calibrate.noisefile import RangeModel, SensorNoise
from roboloc.calibrate.protocols import UwbTruth, analyse_uwb, simulate_uwb_campaign
from roboloc.calibrate.rangemodel import fit_range_error, screen_range_rows
from roboloc.errors import ConfigError, DataError

OFFSET = {"A1": -0.10, "A2": 0.05, "A3": 0.12}
SCALE = {"A1": 0.030, "A2": 0.012, "A3": 0.0}
SIGMA = {"A1": 0.03, "A2": 0.05, "A3": 0.04}


def _binom_ok(hits: int, n: int, p: float = 0.95, tail: float = 1e-3) -> bool:
    lo = stats.binom.ppf(tail / 2, n, p)
    hi = stats.binom.isf(tail / 2, n, p)
    return bool(lo <= hits <= hi)


def _moving_table(
    seed: int, n: int = 1500, nlos_frac: float = 0.0, point_id: bool = False
) -> pd.DataFrame:
    """Ranges from a moving platform (no point_id): error offset + scale d + N(0, sigma^2),
    optionally a random NLOS subset with a positive delay excess 0.3 m + Exp(0.2 m)."""
    g = np.random.default_rng(seed)
    rows = []
    for a in OFFSET:
        d = g.uniform(0.5, 12.0, n)
        e = OFFSET[a] + SCALE[a] * d + SIGMA[a] * g.standard_normal(n)
        nl = g.random(n) < nlos_frac
        e = e + np.where(nl, 0.3 + g.exponential(0.2, n), 0.0)
        rows.append(
            pd.DataFrame(
                {"anchor_id": a, "reference": d, "measured": d + e, "nlos": nl, "t": np.arange(n)}
            )
        )
    df = pd.concat(rows, ignore_index=True)
    if point_id:
        df["point_id"] = np.arange(len(df)) // 50
    return df


# --------------------------------------------------------------------------------------------
# the range-error model
# --------------------------------------------------------------------------------------------


def test_range_fit_matches_closed_form() -> None:
    g = np.random.default_rng(3)
    d = g.uniform(1.0, 10.0, 400)
    e = 0.05 + 0.01 * d + 0.04 * g.standard_normal(400)
    rf = fit_range_error(d, e, correlated=False)
    slope, icpt = np.polyfit(d, e, 1)
    lin = rf.fits["linear"]
    assert lin.offset == pytest.approx(icpt, abs=1e-12)
    assert lin.scale == pytest.approx(slope, abs=1e-12)
    n = d.size
    for m, pred, k in (
        ("none", np.zeros(n), 1),
        ("constant", np.full(n, e.mean()), 2),
        ("linear", icpt + slope * d, 3),
    ):
        rss = float(np.sum((e - pred) ** 2))
        ll = float(np.sum(stats.norm.logpdf(e, pred, math.sqrt(rss / n))))
        f = rf.fits[m]
        assert f.loglik == pytest.approx(ll, rel=1e-10)
        assert f.aic == pytest.approx(2 * k - 2 * ll, rel=1e-10)
        assert f.bic == pytest.approx(k * math.log(n) - 2 * ll, rel=1e-10)
        assert f.sigma == pytest.approx(math.sqrt(rss / (n - (k - 1))), rel=1e-10)
    # t interval of the slope from the textbook formula
    res = e - (icpt + slope * d)
    s2 = float(res @ res) / (n - 2)
    se = math.sqrt(s2 / float(np.sum((d - d.mean()) ** 2)))
    tq = stats.t.ppf(0.975, n - 2)
    assert lin.scale_ci == pytest.approx((slope - tq * se, slope + tq * se), rel=1e-9)
    assert rf.selected == "linear" and rf.n_eff == n


def test_range_fit_rejects_bad_input() -> None:
    with pytest.raises(DataError, match="d has 3 values, e has 2"):
        fit_range_error([1, 2, 3], [0.1, 0.2])
    with pytest.raises(ConfigError, match="criterion"):
        fit_range_error([1, 2, 3, 4], [0.1, 0.2, 0.1, 0.3], criterion="cv")  # type: ignore[arg-type]
    # one distance only: no scale term, said so
    rf = fit_range_error(np.full(50, 3.0), np.random.default_rng(0).normal(0.1, 0.05, 50))
    assert "linear" not in rf.fits and any("does not vary" in n for n in rf.notes)


def test_range_model_cis_cover_truth() -> None:
    """offset / scale t intervals and the sigma chi-square interval cover the simulated truth
    at their nominal 95 % over 300 seeds (binomial bounds)."""
    hits = {"offset": 0, "scale": 0, "sigma": 0}
    n_seeds = 300
    for seed in range(n_seeds):
        g = np.random.default_rng(10_000 + seed)
        d = g.uniform(1.0, 10.0, 200)
        e = 0.05 + 0.01 * d + 0.04 * g.standard_normal(200)
        f = fit_range_error(d, e, correlated=False).fits["linear"]
        assert f.offset_ci is not None and f.scale_ci is not None
        hits["offset"] += f.offset_ci[0] <= 0.05 <= f.offset_ci[1]
        hits["scale"] += f.scale_ci[0] <= 0.01 <= f.scale_ci[1]
        hits["sigma"] += f.sigma_ci[0] <= 0.04 <= f.sigma_ci[1]
    for k, h in hits.items():
        assert _binom_ok(h, n_seeds), (k, h / n_seeds)


def test_serial_correlation_keeps_coverage() -> None:
    """AR(1) errors (rho 0.6) along a smooth trajectory: the n_eff intervals keep their 95 %
    coverage, the naive ones do not."""
    hits = naive = 0
    n_seeds = 200
    for seed in range(n_seeds):
        g = np.random.default_rng(20_000 + seed)
        n, rho = 1500, 0.6
        d = 5.0 + 3.0 * np.sin(2 * np.pi * np.arange(n) / 700.0 + g.uniform(0, 2 * np.pi))
        z = 0.04 * math.sqrt(1 - rho**2) * g.standard_normal(n)
        w = np.empty(n)
        w[0] = 0.04 * g.standard_normal()
        for i in range(1, n):
            w[i] = rho * w[i - 1] + z[i]
        e = 0.05 + 0.01 * d + w
        f = fit_range_error(d, e)
        f0 = fit_range_error(d, e, correlated=False)
        lo, hi = f.fits["linear"].scale_ci or (math.nan, math.nan)
        hits += lo <= 0.01 <= hi
        lo0, hi0 = f0.fits["linear"].scale_ci or (math.nan, math.nan)
        naive += lo0 <= 0.01 <= hi0
        assert f.n_eff < 0.5 * n
    assert _binom_ok(hits, n_seeds), hits / n_seeds
    assert naive / n_seeds < 0.85, naive / n_seeds


def test_model_selection_rates() -> None:
    """A constant truth: BIC keeps 'constant' (the extra term passes only when chi2_1 > log n),
    AIC adds the scale term at the chi-square rate P(chi2_1 > 2) = 15.7 %; a real scale is
    always found; a zero-mean error selects 'none'."""
    n_seeds, n = 300, 300
    aic_lin = bic_lin = bic_none = 0
    for seed in range(n_seeds):
        g = np.random.default_rng(30_000 + seed)
        d = g.uniform(1.0, 10.0, n)
        e = 0.08 + 0.04 * g.standard_normal(n)
        rf = fit_range_error(d, e, correlated=False)
        a = rf.criteria("aic")
        aic_lin += a["linear"] < a["constant"]
        bic_lin += rf.selected == "linear"
        z = fit_range_error(d, 0.04 * g.standard_normal(n), correlated=False)
        bic_none += z.selected == "none"
    p_aic = float(stats.chi2.sf(2.0, 1))
    assert _binom_ok(aic_lin, n_seeds, p_aic), aic_lin / n_seeds
    p_bic = float(stats.chi2.sf(math.log(n), 1))
    assert bic_lin <= stats.binom.isf(1e-3, n_seeds, p_bic), bic_lin
    assert bic_none >= stats.binom.ppf(1e-3, n_seeds, 1 - p_bic), bic_none
    g = np.random.default_rng(1)
    d = g.uniform(1.0, 10.0, n)
    assert fit_range_error(d, 0.02 + 0.01 * d + 0.04 * g.standard_normal(n)).selected == "linear"


# --------------------------------------------------------------------------------------------
# NLOS screening and the per-anchor models through analyse_uwb
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trend_cal() -> tuple[pd.DataFrame, object]:
    df = _moving_table(5)
    return df, analyse_uwb(df, n_boot=100, families=False, seed=1)


def test_los_trend_is_not_nlos(trend_cal) -> None:  # type: ignore[no-untyped-def]
    """Clean LOS ranges whose error grows with distance: at most 5 % flagged per anchor, the
    bias has the right sign, the sigma is the spread about the mean, and offset / scale /
    sigma are recovered within their intervals with 'linear' selected where scale != 0."""
    df, cal = trend_cal
    for a in OFFSET:
        g = df[df["anchor_id"] == a]
        e = (g["measured"] - g["reference"]).to_numpy()
        assert cal.nlos[a]["n_flagged"] / len(g) <= 0.05, cal.nlos[a]
        s = cal.per_anchor[a]
        assert s.mean == pytest.approx(float(e.mean()), abs=1e-12)
        assert s.std == pytest.approx(float(e.std(ddof=1)), rel=1e-9)
        rf = cal.range_fits[a]
        f = rf.fits["linear"]
        assert f.offset_ci[0] <= OFFSET[a] <= f.offset_ci[1], (a, f.offset_ci)
        assert f.scale_ci[0] <= SCALE[a] <= f.scale_ci[1], (a, f.scale_ci)
        assert f.sigma_ci[0] <= SIGMA[a] <= f.sigma_ci[1], (a, f.sigma_ci)
        assert rf.selected == ("linear" if SCALE[a] else "constant"), (a, rf.criteria("bic"))
    assert cal.spatial.empty and cal.per_point_anchor.empty  # no point_id
    assert set(cal.per_bin["anchor_id"]) == set(OFFSET) and (cal.per_bin["n"] >= 20).all()
    # the binned means follow the fitted line (independent: the bins' own means)
    b = cal.per_bin[cal.per_bin["anchor_id"] == "A1"]
    assert np.abs(b["mean"] - b["predicted"]).max() < 4 * SIGMA["A1"] / math.sqrt(b["n"].min())


@pytest.mark.parametrize("family", ["student_t4", "skew_normal4", "laplace"])
def test_heavy_tailed_or_skewed_los_is_not_nlos(family: str) -> None:
    """LOS errors that are not normal (heavy tails, skew: real UWB) plus a range trend: the
    mixture may beat the normal, but without a separated positive excess nothing is NLOS."""
    g = np.random.default_rng(12)
    n = 3000
    d = g.uniform(1.0, 10.0, n)
    noise = {
        "student_t4": 0.04 * stats.t.rvs(4, size=n, random_state=g),
        "skew_normal4": stats.skewnorm.rvs(4, scale=0.06, size=n, random_state=g),
        "laplace": g.laplace(0.0, 0.04, n),
    }[family]
    df = pd.DataFrame({"anchor_id": "A1", "reference": d, "measured": d + 0.1 + 0.01 * d + noise})
    cal = analyse_uwb(df, n_boot=100, families=False)
    assert cal.nlos["A1"]["n_flagged"] / n <= 0.05, cal.nlos["A1"]["rule"]


def test_nlos_subset_still_flagged() -> None:
    """The same trend with 20 % NLOS samples (+0.3 m + Exp(0.2 m)): >= 95 % of them flagged,
    <= 2 % of the LOS samples, and the LOS model recovered."""
    df = _moving_table(6, nlos_frac=0.2)
    cal = analyse_uwb(df, n_boot=100, families=False, seed=2)
    for a in OFFSET:
        g = df[df["anchor_id"] == a]
        nl = g["nlos"].to_numpy()
        flagged = cal.nlos[a]["n_flagged"]
        mask = g.index.isin(cal.nlos_flagged)
        assert int(mask.sum()) == flagged
        f = cal.range_fits[a].fits["linear"]
        assert mask[nl].mean() >= 0.95, (a, mask[nl].mean())
        assert mask[~nl].mean() <= 0.02, (a, mask[~nl].mean())
        assert f.offset_ci[0] <= OFFSET[a] <= f.offset_ci[1], (a, f.offset_ci)
        assert f.scale_ci[0] <= SCALE[a] <= f.scale_ci[1], (a, f.scale_ci)
        assert abs(flagged - int(nl.sum())) <= 0.05 * nl.sum()


def test_nlos_on_far_distances_is_not_a_scale() -> None:
    """A link whose blocked samples all lie at the far distances (60 % NLOS): a robust line
    would absorb the NLOS shift as a scale; the screen keeps the LOS cluster instead."""
    g = np.random.default_rng(8)
    n = 1500
    d = np.sort(g.uniform(1.5, 8.5, n))
    far = d > 4.3
    e = 0.14 + 0.05 * g.standard_normal(n) + np.where(far, 0.3 + g.exponential(0.2, n), 0.0)
    df = pd.DataFrame({"anchor_id": "A4", "reference": d, "measured": d + e})
    df = df.sample(frac=1.0, random_state=1).reset_index(drop=True)
    cal = analyse_uwb(df, n_boot=100, families=False)
    assert cal.nlos["A4"]["n_flagged"] / n == pytest.approx(far.mean(), abs=0.03)
    assert cal.per_anchor["A4"].mean_ci_t.contains(0.14)
    assert cal.range_fits["A4"].selected == "constant"


def test_paper_grid_with_scale_term_roundtrips_noise_file(tmp_path: Path) -> None:
    """Simulated grid with a per-anchor scale: noise.toml stores offset / scale / sigma per
    anchor with intervals and the criteria; they load back exactly and cover the truth."""
    truth = {
        "anchor_bias": {"A1": 0.10, "A2": 0.18, "A3": 0.05, "A4": 0.14},
        "anchor_scale": {"A1": 0.02, "A2": 0.0, "A3": -0.01, "A4": 0.0},
        "anchor_sigma": {"A1": 0.03, "A2": 0.05, "A3": 0.04, "A4": 0.06},
        "nlos_extra_mean": 0.0,
    }
    simulate_campaign_to_dir("uwb", tmp_path / "c", seed=4, truth=truth, n_per_point=60)
    p = calibrate_from_cli("uwb", tmp_path / "c", tmp_path / "noise.toml", n_boot=100)
    nm = NoiseModel.load(p)
    doc = json.loads((tmp_path / "calibration.json").read_text())
    for a in truth["anchor_bias"]:
        e = nm.sensors[f"uwb_range.{a}"]
        rm = e.range_model
        assert rm is not None and rm.criterion == "bic"
        assert set(rm.bic) == {"none", "constant", "linear"} == set(rm.aic)
        assert rm.selected == min(rm.bic, key=rm.bic.__getitem__)
        sc = truth["anchor_scale"][a]
        assert rm.selected == ("linear" if sc else "constant"), (a, rm.bic)
        assert rm.offset_ci[0] <= truth["anchor_bias"][a] <= rm.offset_ci[1], (a, rm)
        if sc:
            assert rm.scale_ci[0] <= sc <= rm.scale_ci[1], (a, rm)
        assert rm.sigma_ci[0] <= truth["anchor_sigma"][a] <= rm.sigma_ci[1], (a, rm)
        assert rm.mean(rm.d_min) == pytest.approx(rm.offset + rm.scale * rm.d_min)
        assert nm.range_model_for(f"uwb_range.{a}") == rm
        # per-anchor sigma (constant model) and its family
        assert e.sigma is not None and e.sigma_ci is not None
        assert nm.noise_for(f"uwb_range.{a}").mean == pytest.approx(e.bias)
        assert doc["range_models"][a]["selected"] == rm.selected
        assert doc["parameters"]["anchor_sigma"][a] == pytest.approx(e.sigma)
    # a simulated campaign keeps the paper's protocol text and says it is simulated
    assert "simulated" in nm.reference and "laser" in nm.reference
    assert "Section V-D" in nm.protocol and "simulated" in nm.protocol
    # round trip is exact
    assert NoiseModel.load(nm.save(tmp_path / "again.toml")) == nm


def test_old_noise_files_still_load(tmp_path: Path) -> None:
    """A file from before the range model (per-anchor bias only) loads, and noise_for moves
    the parent's family to the anchor's bias as before; a bad range_model key is refused."""
    p = tmp_path / "old.toml"
    p.write_text(
        "version = 1\n"
        'reference = "Bosch laser"\n'
        '[sensors.uwb_range]\nunit = "m"\nsigma = 0.05\n'
        '[sensors.uwb_range.noise]\nfamily = "gaussian"\nsigma = 0.05\nbias = 0.1\n'
        '[sensors."uwb_range.A1"]\nunit = "m"\nn = 100\nbias = 0.2\nbias_ci = [0.18, 0.22]\n'
    )
    nm = NoiseModel.load(p)
    assert nm.sensors["uwb_range.A1"].range_model is None and nm.data_sha256 == ""
    fam = nm.noise_for("uwb_range.A1")
    assert fam.mean == pytest.approx(0.2) and math.sqrt(fam.var) == pytest.approx(0.05)
    p.write_text(
        p.read_text() + '[sensors."uwb_range.A1".range_model]\nsigma = 0.05\nslope = 0.01\n'
    )
    with pytest.raises(ConfigError, match=r"range_model\.slope: unknown key"):
        NoiseModel.load(p)
    with pytest.raises(ConfigError, match=r"range_model\.selected"):
        RangeModel(selected="quadratic", sigma=0.1)
    with pytest.raises(ConfigError, match=r"range_model\.sigma"):
        SensorNoise(range_model=RangeModel(sigma=0.0))


# --------------------------------------------------------------------------------------------
# outliers, bad input, provenance through calibrate_from_cli
# --------------------------------------------------------------------------------------------


def _clean_csv(seed: int = 0, n: int = 120) -> pd.DataFrame:
    g = np.random.default_rng(seed)
    d = g.uniform(1.0, 5.0, 2 * n)
    return pd.DataFrame(
        {
            "anchor_id": np.repeat(["A1", "A2"], n),
            "reference": d,
            "measured": d + 0.1 + 0.05 * g.standard_normal(2 * n),
        }
    )


def test_glitch_rows_are_excluded_not_refused(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A 216 m range among 3 m ones, a negative range, a NaN and a gross error: excluded with a
    count and reason in calibration.json and on the log; the bias is that of the clean rows."""
    df = _clean_csv()
    clean = df.copy()
    df = df.astype({"measured": object})
    df.loc[3, "measured"] = 216.3
    df.loc[10, "measured"] = -0.4
    df.loc[20, "measured"] = ""
    df.loc[130, "measured"] = float(df.loc[130, "reference"]) + 9.0  # A2: 9 m too long
    path = tmp_path / "glitch.csv"
    df.to_csv(path, index=False)
    with caplog.at_level(logging.WARNING, logger="roboloc.calibrate.cli"):
        out = calibrate_from_cli(
            "uwb", path, tmp_path / "noise.toml", figures=tmp_path / "figs", n_boot=100
        )
    doc = json.loads((tmp_path / "calibration.json").read_text())
    names = {Path(f).name for f in doc["figures"]}
    assert {"uwb_hist.png", "uwb_qq.png", "uwb_range_vs_distance.png"} <= names
    o = doc["outliers"]
    assert o["n_rows"] == 240 and o["n_excluded"] == 4
    assert o["by_reason"] == {"above_max": 1, "gross": 1, "nan": 1, "non_positive": 1}
    assert o["by_anchor"] == {
        "A1": {"above_max": 1, "nan": 1, "non_positive": 1},
        "A2": {"gross": 1},
    }
    lines = {r["index"] + 2: r["reason"] for r in o["rows"]}
    assert lines == {5: "above_max", 12: "non_positive", 22: "nan", 132: "gross"}
    assert any("excluded 4 of 240 rows as outliers" in m for m in caplog.messages)
    nm = NoiseModel.load(out)
    keep = clean.drop(index=[3, 10, 20, 130])
    e = keep["measured"] - keep["reference"]
    for a in ("A1", "A2"):
        assert nm.sensors[f"uwb_range.{a}"].bias == pytest.approx(
            float(e[keep["anchor_id"] == a].mean()), abs=1e-12
        )


@pytest.mark.parametrize(
    ("mutate", "pattern"),
    [
        (lambda d: d.assign(measured=d["measured"] * 1000.0), "mixed units"),
        (lambda d: d.assign(measured=-d["measured"]), "must be > 0 m"),
    ],
)
def test_bulk_implausible_file_refused(tmp_path: Path, mutate, pattern) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "bulk.csv"
    mutate(_clean_csv()).to_csv(p, index=False)
    with pytest.raises(DataError, match=pattern) as ei:
        calibrate_from_cli("uwb", p, tmp_path / "noise.toml", n_boot=100)
    assert "\n" not in str(ei.value) and "240 rows" in str(ei.value)
    assert not (tmp_path / "noise.toml").exists()


def test_too_few_usable_samples_one_line(tmp_path: Path) -> None:
    df = _clean_csv(n=12).astype({"measured": object})
    df.loc[[0, 1], "measured"] = ""
    df.loc[[2, 3], "measured"] = 250.0
    df.loc[4, "measured"] = -1.0
    p = tmp_path / "few.csv"
    df.to_csv(p, index=False)
    with pytest.raises(DataError) as ei:
        calibrate_from_cli("uwb", p, tmp_path / "noise.toml", n_boot=100)
    msg = str(ei.value)
    assert "\n" not in msg
    assert "anchor 'A1' has 7 usable samples after removing 5 outliers" in msg
    assert "2 NaN" in msg and "2 range or reference above 100 m" in msg and "1 range" in msg
    assert "at least 8" in msg


def test_provenance_states_the_real_input(tmp_path: Path) -> None:
    df = _clean_csv()
    p = tmp_path / "mine.csv"
    df.to_csv(p, index=False)
    nm = NoiseModel.load(calibrate_from_cli("uwb", p, tmp_path / "noise.toml", n_boot=100))
    sha = hashlib.sha256(p.read_bytes()).hexdigest()
    assert nm.data_source == str(p) and nm.data_sha256 == sha
    assert nm.reference == "unspecified"
    for text in (nm.reference, nm.protocol, *(e.protocol for e in nm.sensors.values())):
        assert "laser" not in text.lower() and "lab" not in text.lower(), text
        assert "Section V" not in text
    doc = json.loads((tmp_path / "calibration.json").read_text())
    prov = doc["provenance"]
    assert prov["sha256"] == sha and prov["input_name"] == "mine.csv" and not prov["simulated"]
    assert prov["reference_system"] == "unspecified"
    # the reference system as given in the CSV
    df.assign(reference_system="Vicon, 12 cameras").to_csv(p, index=False)
    nm = NoiseModel.load(calibrate_from_cli("uwb", p, tmp_path / "noise.toml", n_boot=100))
    assert nm.reference == "Vicon, 12 cameras"
    assert nm.data_sha256 == hashlib.sha256(p.read_bytes()).hexdigest()
    # process / IMU from a user's CSV do not claim the laser either
    simulate_campaign_to_dir("process", tmp_path / "pc", seed=2, distances=(1.0, 2.0))
    pc = pd.read_csv(tmp_path / "pc" / "data.csv")
    pc.to_csv(tmp_path / "proc.csv", index=False)
    nmp = NoiseModel.load(
        calibrate_from_cli("process", tmp_path / "proc.csv", tmp_path / "p.toml", n_boot=100)
    )
    assert nmp.reference == "unspecified"
    nms = NoiseModel.load(
        calibrate_from_cli("process", tmp_path / "pc", tmp_path / "p.toml", n_boot=100)
    )
    assert "simulated" in nms.reference


def test_screen_range_rows_codes() -> None:
    r = screen_range_rows([3.0, np.nan, 2.0, 3.0, 150.0], [3.1, 3.0, -1.0, 216.0, 150.2])
    assert r.tolist() == ["", "nan", "non_positive", "above_max", "above_max"]


def test_point_id_grid_still_mapped() -> None:
    tab = simulate_uwb_campaign(3, 3, 30, truth=UwbTruth(nlos_extra_mean=0.0), seed=3)
    cal = analyse_uwb(tab, n_boot=100, families=False)
    assert len(cal.spatial) == 9 and len(cal.per_point_anchor) == 36
    assert cal.simulated_grid and "3 x 3 grid" in cal.describe_protocol()


_SCENARIO = """
name = "calib_loop"
dims = 2
duration = 10.0
tag_height = 0.4
[world]
preset = "paper_lab"
anchor_height = 2.2
[trajectory]
kind = "smooth_random"
speed = 0.5
rate_hz = 50.0
[reference]
sigma = 0.001
[sensors.uwb_range]
rate_hz = 10.0
noise = { family = "gaussian", sigma = 0.08, bias = 0.07 }
"""


def test_scenario_campaign_uses_the_scenario_setup(tmp_path: Path) -> None:
    """simulate_campaign_to_dir('uwb', scenario=FILE): the grid protocol with the scenario's
    anchors, tag height, reference sigma and noise; calibrating it recovers that noise."""
    from roboloc.sim.scenario import load_scenario

    sp = tmp_path / "s.toml"
    sp.write_text(_SCENARIO)
    sc = load_scenario(sp)
    simulate_campaign_to_dir("uwb", tmp_path / "c", seed=3, scenario=sp, n_per_point=40)
    tab = pd.read_csv(tmp_path / "c" / "data.csv")
    for a in sc.world.anchors:
        pos = tab.loc[tab["anchor_id"] == a.id, ["anchor_x", "anchor_y", "anchor_z"]].iloc[0]
        np.testing.assert_allclose(pos.to_numpy(float), a.position)
        # reference = distance from the surveyed point at the scenario's tag height
        g = tab[tab["anchor_id"] == a.id]
        dz = sc.tag_height - a.position[2]
        d = np.sqrt((g["x"] - a.position[0]) ** 2 + (g["y"] - a.position[1]) ** 2 + dz**2)
        np.testing.assert_allclose(g["reference"], d, rtol=1e-12)
    p = calibrate_from_cli("uwb", tmp_path / "c", tmp_path / "noise.toml", n_boot=100)
    nm = NoiseModel.load(p)
    for a in sc.world.anchors:
        e = nm.sensors[f"uwb_range.{a.id}"]
        assert e.bias_ci[0] <= 0.07 <= e.bias_ci[1], (a.id, e.bias_ci)
        assert e.sigma_ci[0] <= 0.08 <= e.sigma_ci[1], (a.id, e.sigma_ci)
        assert e.range_model is not None and e.range_model.selected == "constant"
    assert "simulated" in nm.reference
    with pytest.raises(ConfigError, match="scenario"):
        simulate_campaign_to_dir("imu", tmp_path / "i", seed=1, scenario=sp)


def test_fresh_log_carries_the_scale_term() -> None:
    """simulate_uwb_log adds offset + scale x true distance per anchor: regressing its range
    errors (against the log's own truth and anchors) on the distance recovers both."""
    from roboloc.calibrate.protocols import simulate_uwb_log

    tr = UwbTruth(anchor_scale={"A1": 0.02, "A3": -0.01})
    log = simulate_uwb_log(tr, seed=4, duration=60.0)
    rng = log.tables["uwb_range"]
    tc = log.tables["truth_clean"]
    px = np.interp(rng["t"], tc["t"], tc["x"])
    py = np.interp(rng["t"], tc["t"], tc["y"])
    anc = log.anchors.set_index("anchor_id").loc[rng["anchor_id"], ["x", "y", "z"]].to_numpy()
    d = np.sqrt((px - anc[:, 0]) ** 2 + (py - anc[:, 1]) ** 2 + (tr.tag_height - anc[:, 2]) ** 2)
    e = rng["range_m"].to_numpy() - d
    for a in ("A1", "A2", "A3", "A4"):
        m = (rng["anchor_id"] == a).to_numpy()
        f = fit_range_error(d[m], e[m], correlated=False).fits["linear"]
        sc = tr.anchor_scale.get(a, 0.0)
        assert f.scale_ci[0] <= sc <= f.scale_ci[1], (a, f.scale_ci)
        assert f.offset_ci[0] <= tr.anchor_bias[a] <= f.offset_ci[1], (a, f.offset_ci)
    assert log.meta["anchor_scale"] == {"A1": 0.02, "A3": -0.01}
    with pytest.raises(ConfigError, match="anchor_sigma"):
        simulate_uwb_log(UwbTruth(anchor_sigma={"A1": 0.1}), seed=1, duration=2.0)
