"""The default campaign's published figures are pinned.

``docs/comparison/paper_campaign_runs.csv`` and ``paper_campaign_summary.csv`` are the
shipped results of ``roboloc compare examples/paper_campaign.toml`` (written by
``benchmarks/campaign_tables.py``). These tests check, each against an independent answer:

* the shipped summary against the shipped runs (means and medians recomputed with pandas);
* every row of the results table in docs/comparison.md against the shipped summary;
* the figures the README states against the shipped summary;
* that a sample of the campaign's runs, redone now from the campaign file with the same
  per-run seeds, give the shipped rows (so a change of any filter, model, simulator or bound
  that moves a published number fails here until the campaign is re-run and the docs redone).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "comparison"
RUNS = DOCS / "paper_campaign_runs.csv"
SUMMARY = DOCS / "paper_campaign_summary.csv"
SHORT = {"lab": "paper_lab", "two-heights": "paper_lab_two_heights"}


@pytest.fixture(scope="module")
def runs() -> pd.DataFrame:
    return pd.read_csv(RUNS)


@pytest.fixture(scope="module")
def summary() -> pd.DataFrame:
    return pd.read_csv(SUMMARY).set_index("configuration")


def test_summary_is_the_runs(runs: pd.DataFrame, summary: pd.DataFrame) -> None:
    ok = runs[runs["status"] == "ok"]
    g = ok.groupby("configuration")
    assert set(runs["configuration"]) == set(summary.index)
    n_runs = runs.groupby("configuration").size()
    np.testing.assert_array_equal(summary.loc[n_runs.index, "n_runs"], n_runs.to_numpy())
    for col in ("rmse_m", "rmse_over_pcrlb", "nees_in_bounds_frac"):
        mean = g[col].mean()
        np.testing.assert_allclose(summary.loc[mean.index, f"{col}_mean"], mean, rtol=1e-12)
        med = g[col].median()
        np.testing.assert_allclose(summary.loc[med.index, f"{col}_median"], med, rtol=1e-12)
        lo, hi = summary[f"{col}_ci_lo"], summary[f"{col}_ci_hi"]
        m = summary[f"{col}_mean"]
        assert ((lo <= m) & (m <= hi)).all(), col  # a CI of the mean holds the mean


def _g3(v: float) -> str:
    return f"{v:.3g}"


def _doc_rows() -> list[list[str]]:
    text = (ROOT / "docs" / "comparison.md").read_text(encoding="utf-8")
    rows = []
    for line in text.splitlines():
        m = re.match(r"\| ((?:lab|two-heights)/[^ |]+) \|(.*)\|$", line)
        if m:
            rows.append([m.group(1)] + [c.strip() for c in m.group(2).split("|")])
    return rows


def test_docs_table_is_the_shipped_summary(summary: pd.DataFrame) -> None:
    rows = _doc_rows()
    assert len(rows) == len(summary), "one docs row per configuration of the campaign"
    for label, counts, rmse, median, ratio, nees, runtime in rows:
        scen, rest = label.split("/", 1)
        s = summary.loc[f"{SHORT[scen]}/{rest}"]
        assert counts == f"{int(s['n_ok'])} / {int(s['n_runs'])}", label
        want = f"{_g3(s['rmse_m_mean'])} [{_g3(s['rmse_m_ci_lo'])}, {_g3(s['rmse_m_ci_hi'])}]"
        assert rmse == want, label
        assert median == _g3(s["rmse_m_median"]), label
        assert ratio == _g3(s["rmse_over_pcrlb_mean"]), label
        assert nees == _g3(s["nees_in_bounds_frac_mean"]), label
        assert runtime == _g3(s["runtime_s_median"]), label


#: (README phrase holding the figure, configuration, summary column, format)
README_CLAIMS: list[tuple[str, str, str, str]] = [
    (
        "IMU + QR set-up with the EKF gives {} m",
        "paper_lab/ekf/imu+qr/2d/1.0",
        "rmse_m_mean",
        ".2g",
    ),
    ("at 1.0 m/s, {}x the bound", "paper_lab/ekf/imu+qr/2d/1.0", "rmse_over_pcrlb_mean", ".3g"),
    ("UWB ranges alone give {} m", "paper_lab/ekf/uwb_range/2d/1.0", "rmse_m_mean", ".2g"),
    ("IMU + UWB {} m", "paper_lab/ekf/imu+uwb_range/2d/1.0", "rmse_m_mean", ".2g"),
    ("adding the QR fixes {} m", "paper_lab/ekf/imu+uwb_range+qr/2d/1.0", "rmse_m_mean", ".2g"),
    ("the grid filter {} m", "paper_lab_two_heights/grid/uwb_range/3d/1.0", "rmse_m_mean", ".2g"),
    ("against the EKF's {} m", "paper_lab_two_heights/ekf/uwb_range/3d/1.0", "rmse_m_mean", ".2g"),
    (
        "IMU + UWB + QR in 3-D {} m",
        "paper_lab_two_heights/ekf/imu+uwb_range+qr/3d/1.0",
        "rmse_m_mean",
        ".2g",
    ),
    (
        "fails in 3-D (median {} m",
        "paper_lab_two_heights/pf/imu+uwb_range/3d/1.0",
        "rmse_m_median",
        ".2g",
    ),
]


@pytest.mark.parametrize(("phrase", "config", "column", "fmt"), README_CLAIMS)
def test_readme_campaign_figures(
    summary: pd.DataFrame, phrase: str, config: str, column: str, fmt: str
) -> None:
    text = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    want = phrase.format(format(float(summary.loc[config, column]), fmt))
    assert want in text, f"README should say {want!r} ({config} {column})"


#: Runs redone here: one per filter family, both scenarios, 2-D and 3-D.
REDONE = [
    ("paper_lab/ekf/imu+qr/2d/1.0", 0),
    ("paper_lab/ukf/uwb_range/2d/1.0", 1),
    ("paper_lab_two_heights/grid/uwb_range/2d/1.0", 0),
    ("paper_lab/pf/uwb_range/2d/1.0", 0),
    ("paper_lab_two_heights/ekf/imu+uwb_range+qr/3d/1.0", 0),
]


@pytest.fixture(scope="module")
def campaign():  # type: ignore[no-untyped-def]
    from roboloc.compare.campaign import load_campaign

    return load_campaign(ROOT / "examples" / "paper_campaign.toml")


@pytest.mark.parametrize(("label", "replicate"), REDONE)
def test_a_redone_run_gives_the_shipped_row(
    campaign, runs: pd.DataFrame, label: str, replicate: int
) -> None:  # type: ignore[no-untyped-def]
    from roboloc.compare.campaign import Configuration
    from roboloc.compare.runner import run_one

    scen, filt, sensors, dims, speed = label.split("/")
    conf = Configuration(scen, filt, sensors, int(dims.rstrip("d")), float(speed))
    (spec,) = campaign.with_axes(seeds=[replicate]).run_specs([conf])
    shipped = runs[runs["run_id"] == spec.run_id]
    assert len(shipped) == 1, f"{label} #{replicate}: run id {spec.run_id} is not shipped"
    want = shipped.iloc[0]
    assert (want["configuration"], int(want["replicate"])) == (label, replicate)
    got = run_one(spec)
    assert got["status"] == want["status"] == "ok", got["reason"]
    assert got["backend"] == want["backend"]
    for col in ("rmse_m", "cep95_m", "pcrlb_rmse_m", "rmse_over_pcrlb", "nees_in_bounds_frac"):
        np.testing.assert_allclose(got[col], want[col], rtol=1e-6, err_msg=f"{label} {col}")
