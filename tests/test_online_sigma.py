"""Per-measurement sigma on the stream's Python path (OnlineFilter), issue 12."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roboloc.core import Gaussian, StateSpaceModel
from roboloc.filters import KalmanFilter
from roboloc.filters.online import OnlineFilter
from roboloc.models import Gaussian1D, LinearMotion
from roboloc.models.sensors import Barometer
from test_online import _cfg, _last_per_time, _rows


@pytest.fixture(scope="module")
def lab():
    from conftest import REPO
    from roboloc.sim import load_scenario, simulate

    return simulate(load_scenario(REPO / "examples" / "paper_lab.toml"), 2)


def test_online_filter_sigma_is_the_kalman_update_with_r_equal_sigma_squared():
    """Closed form: a scalar KF update with R = sigma^2 (prior var 1, H = 1)."""
    model = StateSpaceModel(
        LinearMotion(np.eye(1), 1e-12 * np.eye(1)),
        {"p": Barometer(state_dim=1, z_index=0, noise=Gaussian1D(0.2))},
    )
    of = OnlineFilter(KalmanFilter(), model, Gaussian([0.0], [[1.0]]), t0=0.0)
    of.process(0.0, "p", [1.0], sigma=0.5)
    k = 1.0 / (1.0 + 0.25)
    np.testing.assert_allclose(of.mean, [k * 1.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(of.cov, [[1.0 - k]], rtol=0, atol=1e-12)
    of2 = OnlineFilter(KalmanFilter(), model, Gaussian([0.0], [[1.0]]), t0=0.0)
    of2.process(0.0, "p", [1.0])  # NaN sigma: the configured R = 0.04
    np.testing.assert_allclose(of2.cov, [[1.0 - 1.0 / 1.04]], rtol=0, atol=1e-12)


def test_python_stream_applies_sigma_as_the_offline_reference(lab):
    """The particle-free Python path of StreamSession (backend reference) with a sigma column
    equals the offline reference run over the same column (1e-9), and differs from a run
    without it."""
    from roboloc.online import StreamSession
    from roboloc.pipeline import localize

    t_max = 20.0
    tables = {k: v[v["t"] <= t_max].reset_index(drop=True) for k, v in lab.tables.items()}
    rng = np.random.default_rng(5)
    sig = rng.uniform(0.05, 0.5, len(tables["uwb_range"]))
    sig[rng.uniform(size=sig.size) < 0.3] = np.nan
    tables["uwb_range"] = tables["uwb_range"].assign(sigma=sig)
    slog = dataclasses.replace(lab, tables=tables)
    s = StreamSession(lab, _cfg(backend="reference"), window_s=0.0, warmup_s=1.0)
    out = s.run(_rows(slog))
    assert s.engine != "compiled"
    t, pos = _last_per_time(out)
    ref = localize(slog, _cfg(backend="reference"))
    np.testing.assert_array_equal(t, ref.t)
    np.testing.assert_allclose(pos, ref.position, rtol=0, atol=1e-9)
    plain = {**tables, "uwb_range": tables["uwb_range"].drop(columns="sigma")}
    est = localize(dataclasses.replace(lab, tables=plain), _cfg(backend="reference"))
    assert np.max(np.abs(est.position - pos)) > 1e-3
