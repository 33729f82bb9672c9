"""metrics.json / save(dir) round trips and the figures' plotted data."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import chi2

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError
from roboloc.eval import METRIC_KEYS, evaluate, gdop_map, pcrlb_for_run
from roboloc.eval.report import (
    plot_error_over_time,
    plot_gdop_map,
    plot_nees,
    plot_nis_histograms,
    write_evaluation,
)
from roboloc.filters import KalmanFilter, run_filter
from roboloc.models import ConstantVelocity, PositionFix

P0 = np.diag([0.3, 0.3, 0.1, 0.1])


@pytest.fixture(scope="module")
def run():
    rng = np.random.default_rng(9)
    motion = ConstantVelocity(dims=2, accel_psd=0.4)
    sensors = {"pos": PositionFix(state_dim=4, dims=2, sigma=0.2)}
    model = StateSpaceModel(motion, sensors)
    T = 60
    t = 0.1 * np.arange(T)
    x = np.empty((T, 4))
    x[0] = np.linalg.cholesky(P0) @ rng.standard_normal(4)
    for k in range(1, T):
        x[k] = motion.sample(x[k - 1][None], None, 0.1, rng)[0]
    stream = Stream.merge({"pos": (t, sensors["pos"].sample(x, rng))})
    res = run_filter(KalmanFilter(), model, Gaussian(np.zeros(4), P0), stream)
    B = pcrlb_for_run(model, stream, t, x, P0)
    return res, evaluate(res, t, x[:, :2], truth_state=x, pcrlb=B, align="se2")


def test_metrics_json_round_trip(run, tmp_path):
    res, ev = run
    p = write_evaluation(ev, tmp_path / "out" / "metrics.json")
    d = json.loads(p.read_text())
    assert d["schema"] == "roboloc.metrics/1"
    assert list(d["metrics"]) == list(METRIC_KEYS)
    for k in ("rmse_m", "ate_m", "nees_mean", "pcrlb_rmse_m", "rmse_over_pcrlb", "runtime_s"):
        assert d["metrics"][k] == pytest.approx(ev.metrics[k], rel=1e-15)
    assert d["metrics"]["nis_mean"]["pos"] == pytest.approx(np.mean(res.traces["pos"].nis))
    assert d["metrics"]["rmse_m"] == pytest.approx(
        np.sqrt(np.mean(np.sum((res.mean[:, :2] - ev.truth.position) ** 2, axis=1)))
    )
    # strict JSON: no NaN tokens anywhere
    assert "NaN" not in p.read_text()
    assert not list((tmp_path / "out").glob(".*tmp"))


def test_save_directory_atomic(run, tmp_path):
    _, ev = run
    out = ev.save(tmp_path / "eval")
    assert sorted(f.name for f in out.iterdir()) == ["arrays.npz", "metrics.json"]
    with np.load(out / "arrays.npz") as a:
        np.testing.assert_array_equal(a["error_over_time"], ev.error_over_time)
        np.testing.assert_array_equal(a["t"], ev.t)
        np.testing.assert_array_equal(a["nees_state"], ev.nees_state)
    with pytest.raises(ConfigError, match="already exists"):
        ev.save(tmp_path / "eval")
    ev.save(tmp_path / "eval", overwrite=True)


def test_error_figure_data(run, tmp_path):
    _, ev = run
    fig = plot_error_over_time(ev, tmp_path / "err.png", n_sigma=3.0)
    try:
        line = fig.axes[0].lines[0]
        np.testing.assert_array_equal(line.get_ydata(), ev.error_over_time)
        bound = fig.axes[0].lines[1].get_ydata()
        np.testing.assert_allclose(bound, 3.0 * ev.pcrlb_pos_sd)
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    assert (tmp_path / "err.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_nees_and_nis_figures(run, tmp_path):
    import matplotlib.pyplot as plt

    res, ev = run
    vals = np.stack([ev.nees_state, ev.nees_state])
    fig = plot_nees(vals, 4, tmp_path / "nees.png", t=ev.t)
    lo, hi = chi2.ppf([0.025, 0.975], 8) / 2
    np.testing.assert_allclose(fig.axes[0].lines[1].get_ydata(), lo)
    np.testing.assert_allclose(fig.axes[0].lines[2].get_ydata(), hi)
    plt.close(fig)
    fig = plot_nis_histograms(res, tmp_path / "nis.png")
    x = fig.axes[0].lines[0].get_xdata()
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), chi2.pdf(x, 2))
    assert sum(p.get_height() * p.get_width() for p in fig.axes[0].patches) == pytest.approx(1.0)
    plt.close(fig)
    anchors = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 5.0], [0.0, 5.0]])
    gx, gy = np.linspace(0, 6, 13), np.linspace(0, 5, 11)
    g = gdop_map(anchors, gx, gy)
    fig = plot_gdop_map(g, gx, gy, anchors, tmp_path / "gdop.png")
    np.testing.assert_allclose(fig.axes[0].lines[0].get_xdata(), anchors[:, 0])
    plt.close(fig)
    for name in ("nees.png", "nis.png", "gdop.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_import_does_not_load_matplotlib():
    code = "import sys, roboloc.eval; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
