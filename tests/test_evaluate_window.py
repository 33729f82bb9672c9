"""``roboloc evaluate --window T0:T1`` and the antenna of a 3-D inertial run.

Oracles: the windowed metrics against the RMSE / NEES / NIS counts recomputed here with numpy
from the estimate and the truth; the antenna's moments against finite differences of the
lever-arm map (plain and error-state attitude); the one-line errors of a bad window.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from roboloc.cli.main import main
from roboloc.errors import ConfigError
from roboloc.eval.run import compare, parse_window
from roboloc.io import read_log
from roboloc.io.estimate import read_estimate, write_estimate
from roboloc.models.inertial3d import Inertial3D, antenna_moments, so3_exp
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("window")
    log = simulate_to_dir(ROOT / "examples" / "paper_lab.toml", root / "log", 3)
    est = localize(log, RunConfig.load(overrides={"filter": "ekf"}))
    return log, write_estimate(est, root / "est")


def test_windowed_metrics_are_those_of_the_epochs_inside(lab: tuple[Path, Path]) -> None:
    log_dir, est_dir = lab
    t0, t1 = 5.0, 12.5
    comp = compare(est_dir, log_dir, bound=False, window=(t0, t1))
    m = comp.evaluation.metrics
    est, truth = read_estimate(est_dir), read_log(log_dir).truth
    tt = truth["t"].to_numpy()
    tw = tt[(tt >= t0) & (tt <= t1)]
    k = (est.t >= tw[0]) & (est.t <= tw[-1])  # the epochs the windowed truth brackets
    ref = np.c_[[np.interp(est.t[k], truth["t"], truth[c]) for c in ("x", "y")]].T
    e = est.position[k] - ref
    assert comp.evaluation.details["association"]["n_pairs"] == int(k.sum())
    assert m["rmse_m"] == pytest.approx(math.sqrt(np.mean(np.sum(e * e, axis=1))), rel=1e-12)
    P = est.position_cov[k]
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e)
    assert m["nees_mean"] == pytest.approx(float(np.mean(nees)), rel=1e-9)
    whole = compare(est_dir, log_dir, bound=False).evaluation.metrics
    assert whole["rmse_m"] != pytest.approx(m["rmse_m"], rel=1e-3)  # the window matters
    # the NIS rows count the (accepted) updates inside the window only
    nis = comp.evaluation.details.get("nis") or {}
    checked = 0
    for name, tr in est.traces.items():
        n_in = int(np.count_nonzero((tr.t >= t0) & (tr.t <= t1) & tr.accepted))
        if name in nis and isinstance(nis[name], dict) and "n" in nis[name]:
            assert nis[name]["n"] == n_in
            checked += 1
    assert checked > 0
    assert comp.evaluation.details["window_s"] == [t0, t1]


@pytest.mark.parametrize(
    ("text", "msg"),
    [
        ("12:5", "finite T0 < T1"),
        ("abc", "expected T0:T1"),
        ("1:2:3", "expected T0:T1"),
        ("nan:4", "finite T0 < T1"),
    ],
)
def test_a_bad_window_is_a_one_line_error(text: str, msg: str) -> None:
    with pytest.raises(ConfigError, match=msg):
        parse_window(text)


def test_cli_window_outside_the_truth_says_so(
    lab: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log_dir, est_dir = lab
    argv = ["evaluate", str(est_dir), "--truth", str(log_dir), "--out", str(tmp_path / "m.json")]
    assert main([*argv, "--window", "5000:6000"]) == 1
    err = capsys.readouterr().err.strip()
    assert "no row inside --window 5000:6000 s" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m.json").exists()  # nothing written
    assert main([*argv, "--window", "7:3"]) != 0
    assert "--window" in capsys.readouterr().err
    assert main([*argv, "--window", "1:30"]) == 0
    assert "epochs in 1..30 s" in capsys.readouterr().out


@pytest.mark.parametrize("error_state", [False, True])
def test_antenna_moments_against_finite_differences(error_state: bool) -> None:
    rng = np.random.default_rng(7)
    T, n = 4, 15
    x = rng.normal(size=(T, n))
    x[:, 6:9] *= 0.8
    A = rng.normal(size=(T, n, n))
    P = np.einsum("kij,klj->kil", A, A) * 0.01
    lev = np.array([-0.01245, 0.00127, 0.0908]) * 5.0
    q, Pq = antenna_moments(x, P, lev, error_state=error_state)
    mot = Inertial3D()
    h = 1e-6
    for k in range(T):
        assert q[k] == pytest.approx(x[k, 0:3] + so3_exp(x[k, 6:9]) @ lev, abs=1e-12)
        J = np.zeros((3, n))
        for j in range(n):
            d = np.zeros(n)
            d[j] = h
            if error_state:  # the local attitude error: x (+) d
                xp, xm = mot.retract(x[k], d), mot.retract(x[k], -d)
            else:
                xp, xm = x[k] + d, x[k] - d
            qp = xp[0:3] + so3_exp(xp[6:9]) @ lev
            qm = xm[0:3] + so3_exp(xm[6:9]) @ lev
            J[:, j] = (qp - qm) / (2 * h)
        np.testing.assert_allclose(Pq[k], J @ P[k] @ J.T, rtol=1e-6, atol=1e-12)
