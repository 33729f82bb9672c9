"""The multilateration prior carries the uncertainty of the biases it was solved with.

A position multilaterated from ranges with each anchor's bias at its assumed value is off by
G (db + v), db the biases' errors: :func:`roboloc.pipeline.prior.full_prior` adds G S_b G'
to the position block and -G S_b as the position / bias cross-covariance. Checked here:

* the gain is the derivative of the multilateration solution with respect to the ranges
  (finite differences of :func:`~roboloc.filters.lsq.multilaterate` /
  :func:`~roboloc.filters.lsq.multilaterate_tdoa`, an independent computation);
* a Monte Carlo over random biases and noise: the joint (position, bias) error's NEES
  averages to its dimension within the chi-square interval, which the range-noise-only
  covariance fails by far;
* the pipeline: on the paper lab, whose cabinet biases anchor A2 by 0.6 m from the start,
  the prior position of ``roboloc run``'s plan covers the truth (before this change its
  NEES was 17-101 on these seeds, so the filter gated the first QR fixes).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import chi2

from roboloc.filters.lsq import multilaterate, multilaterate_tdoa
from roboloc.io.log import read_log
from roboloc.pipeline import RunConfig
from roboloc.pipeline.localize import plan_run
from roboloc.pipeline.prior import (
    BiasCoupling,
    _couple_biases,
    _range_jacobian,
    _tdoa_jacobian,
    _wls_gain,
)
from roboloc.sim import simulate_to_dir
from roboloc.sim.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[1]
# the paper lab's anchors (2.0 m high) and its tag height
ANCHORS = np.array([[4.346, 0.0, 2.0], [8.692, 2.933, 2.0], [4.346, 5.866, 2.0], [0.0, 2.933, 2.0]])
TAG = 0.3


def _ranges(p: np.ndarray, A: np.ndarray) -> np.ndarray:
    return np.sqrt(np.sum((p - A[:, :2]) ** 2, axis=1) + (TAG - A[:, 2]) ** 2)


@pytest.mark.parametrize("rows", [[0, 1, 2], [0, 1, 2, 3], [0, 1, 1, 2, 3]])
def test_range_gain_is_the_solutions_derivative(rows: list[int]) -> None:
    A = ANCHORS[rows]
    p = np.array([3.1, 2.2])
    s = np.linspace(0.08, 0.12, len(rows))
    r = _ranges(p, A)  # consistent ranges: the Gauss-Newton gain is then the exact derivative
    g0 = multilaterate(A, r, s, dims=2, tag_height=TAG)
    G = _wls_gain(_range_jacobian(g0.mean, A, 2, TAG), s)
    h = 1e-6
    fd = np.empty_like(G)
    for k in range(len(rows)):
        dr = np.zeros(len(rows))
        dr[k] = h
        up = multilaterate(A, r + dr, s, dims=2, tag_height=TAG, x0=g0.mean).mean
        dn = multilaterate(A, r - dr, s, dims=2, tag_height=TAG, x0=g0.mean).mean
        fd[:, k] = (up - dn) / (2 * h)
    np.testing.assert_allclose(G, fd, atol=1e-6)
    # and the gain reproduces the Gauss-Newton covariance: G diag(s^2) G' = (J' W J)^-1
    np.testing.assert_allclose(G @ np.diag(s**2) @ G.T, g0.cov, rtol=1e-9, atol=1e-12)


def test_tdoa_gain_is_the_solutions_derivative() -> None:
    ia, ib = [0, 0, 0], [1, 2, 3]
    Aa, Ab = ANCHORS[ia], ANCHORS[ib]
    p = np.array([5.2, 3.4])
    z = _ranges(p, Ab) - _ranges(p, Aa)
    s = np.full(3, 0.08)
    g0 = multilaterate_tdoa(Aa, Ab, z, s, dims=2, tag_height=TAG)
    G = _wls_gain(_tdoa_jacobian(g0.mean, Aa, Ab, 2, TAG), s)
    h = 1e-6
    for k in range(3):
        dz = np.zeros(3)
        dz[k] = h
        up = multilaterate_tdoa(Aa, Ab, z + dz, s, dims=2, tag_height=TAG, x0=g0.mean).mean
        dn = multilaterate_tdoa(Aa, Ab, z - dz, s, dims=2, tag_height=TAG, x0=g0.mean).mean
        np.testing.assert_allclose(G[:, k], (up - dn) / (2 * h), atol=1e-6)


def _joint_prior(
    r: np.ndarray, A: np.ndarray, keys: tuple[str, ...], sigma: float, sb: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The prior of (x, y, b_A1 .. b_A4) the pipeline builds from these first ranges, and
    the range-noise-only position covariance it had before."""
    s = np.full(r.size, sigma)
    g = multilaterate(A, r, s, dims=2, tag_height=TAG)
    names = ["x", "y", "b_A1", "b_A2", "b_A3", "b_A4"]
    cov = np.zeros((6, 6))
    cov[:2, :2] = g.cov
    cov[2:, 2:] = sb**2 * np.eye(4)
    gain = _wls_gain(_range_jacobian(g.mean, A, 2, TAG), s)
    _couple_biases(cov, names, 2, BiasCoupling(keys, gain), set())
    return g.mean, cov, g.cov


@pytest.mark.parametrize("rows", [[0, 1, 2], [0, 1, 1, 3]])
def test_joint_prior_error_is_consistent_monte_carlo(rows: list[int]) -> None:
    """Biases ~ N(0, sb^2) per anchor (the bias states' prior), noise ~ N(0, sigma^2): the
    error of (position, biases) against the prior's covariance is chi-square(6) in mean.
    ``[0, 1, 1, 3]``: two ranges of one anchor share its bias."""
    rng = np.random.default_rng(20261217)
    A = ANCHORS[rows]
    keys = tuple(f"A{i + 1}" for i in rows)
    sigma, sb, n = 0.03, 0.1, 1500
    nees, nees_pos_uncoupled = np.empty(n), np.empty(n)
    for k in range(n):
        p = np.array([4.3, 2.9]) + rng.uniform(-1.5, 1.5, 2)
        b = sb * rng.standard_normal(4)
        r = _ranges(p, A) + b[rows] + sigma * rng.standard_normal(len(rows))
        mean, cov, cov_noise = _joint_prior(r, A, keys, sigma, sb)
        e = np.concatenate([mean - p, 0.0 - b])  # the bias states start at their mean, 0
        nees[k] = e @ np.linalg.solve(cov, e)
        nees_pos_uncoupled[k] = e[:2] @ np.linalg.solve(cov_noise, e[:2])
    lo, hi = chi2.ppf([0.0005, 0.9995], 6 * n) / n
    assert lo <= nees.mean() <= hi, (nees.mean(), lo, hi)
    # the range-noise-only position covariance, for contrast, is far too small
    assert nees_pos_uncoupled.mean() > 3.0 * chi2.ppf(0.9995, 2 * n) / n


def _lab_plan_prior(tmp: Path, seed: int) -> tuple[float, float]:
    data = tomllib.loads((ROOT / "examples" / "paper_lab.toml").read_text())
    data["trajectory"]["n_rays"] = 1  # the prior uses the first ranges only
    sc = parse_scenario(data, file="examples/paper_lab.toml", base_dir=ROOT / "examples")
    out = tmp / f"lab{seed}"
    simulate_to_dir(sc, out, seed, fmt="parquet")
    bias = json.loads((out / "truth_model.json").read_text())["bias_process"]["uwb_range"]
    assert bias["A2"]["start_bias_m"] == pytest.approx(0.6)  # behind the cabinet from t = 0
    cfg = RunConfig.load(overrides={"sensors": ["imu", "uwb_range", "qr"]})
    plan = plan_run(read_log(out), cfg)
    truth = pd.read_parquet(out / "truth.parquet")
    e = plan.prior.mean[:2] - np.array([truth["x"].iloc[0], truth["y"].iloc[0]])
    return float(np.hypot(*e)), float(e @ np.linalg.solve(plan.prior.cov[:2, :2], e))


@pytest.mark.parametrize("seed", [3, 5, 10])
def test_lab_prior_covers_the_truth_with_a_biased_anchor(tmp_path: Path, seed: int) -> None:
    err, nees = _lab_plan_prior(tmp_path, seed)
    assert err > 0.3  # A2's 0.6 m bias does put the position off
    assert nees < chi2.ppf(0.999, 2), (err, nees)
