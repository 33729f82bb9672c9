"""Divergence detection and recovery of the Gaussian filters, provoked.

A deliberately wrong, overconfident prior (5 m off with sd 2 cm): the windowed NIS test
(chi-square bound on the NIS sum, Bar-Shalom et al. 2001) fires and the run is reported; with
the multilateration re-initialisation it recovers and ends on the truth, while the plain run
does not within the same time. The reference and the compiled path give the same events and
the same moments (1e-9). The sd limit and the NIS test are also checked against their
definitions on hand-made results.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import chi2

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.core.schedule import compile_stream
from roboloc.errors import ConfigError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.robust import DivergenceCheck, divergence_hits, multilateration_reinit
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import ConstantVelocity, UwbRange
from roboloc.models.noise import Gaussian1D

A2 = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]


def _truth(t: np.ndarray) -> np.ndarray:
    return np.stack([4.0 + 2.0 * np.sin(0.2 * t), 3.0 + 1.5 * np.cos(0.2 * t)], axis=-1)


def _setup(T: int = 200, seed: int = 0) -> tuple[StateSpaceModel, Stream, np.ndarray]:
    sens = {f"uwb/{i}": UwbRange(a, state_dim=4, noise=Gaussian1D(0.1)) for i, a in enumerate(A2)}
    model = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    rng = np.random.default_rng(seed)
    times = 0.1 * np.arange(T)
    x = _truth(times)
    ms = [
        Measurement(float(t), f"uwb/{i}", [float(np.hypot(*(x[k] - a))) + 0.1 * rng.normal()])
        for k, t in enumerate(times)
        for i, a in enumerate(A2)
    ]
    return model, Stream(ms), x


WRONG = Gaussian(np.array([0.5, 0.5, 0.0, 0.0]), np.diag([4e-4, 4e-4, 1e-4, 1e-4]))


@pytest.mark.parametrize("cls", [ExtendedKalmanFilter, UnscentedKalmanFilter])
def test_wrong_prior_is_flagged_then_recovered_on_both_paths(cls: type) -> None:
    model, stream, x = _setup()
    filt = cls()
    plain = {
        b: run_filter(filt, model, WRONG, stream, backend=b) for b in ("reference", "compiled")
    }
    ev = [[(e.kind, e.row) for e in r.events] for r in plain.values()]
    assert ev[0] == ev[1] and ev[0], "the wrong prior must be flagged on both paths"
    assert all(k == "divergence" for k, _ in ev[0])
    first = plain["compiled"].events[0]
    assert first.row < 30 and "reported only" in first.detail

    template = Gaussian(np.zeros(4), np.diag([1.0, 1.0, 0.5, 0.5]))
    reinit = multilateration_reinit(model.sensors, template)
    rec = {
        b: run_filter(filt, model, WRONG, stream, backend=b, reinit=reinit)
        for b in ("reference", "compiled")
    }
    a, b = rec["reference"], rec["compiled"]
    np.testing.assert_allclose(b.mean, a.mean, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b.cov, a.cov, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b.cov_pred, a.cov_pred, atol=1e-9, rtol=0)
    for s in a.traces:
        np.testing.assert_allclose(b.traces[s].nis, a.traces[s].nis, atol=1e-9, rtol=0)
        np.testing.assert_array_equal(b.traces[s].row, a.traces[s].row)
    assert [(e.kind, e.row) for e in a.events] == [(e.kind, e.row) for e in b.events]
    kinds = [e.kind for e in b.events]
    assert kinds[:2] == ["divergence", "recovery"]
    k = b.events[1].row
    assert b.t.shape == plain["compiled"].t.shape and b.mean.shape[0] == x.shape[0]
    # the re-initialised row is the multilateration fix, close to the truth
    assert np.linalg.norm(b.mean[k, :2] - x[k]) < 0.3
    err_rec = np.linalg.norm(b.mean[:, :2] - x, axis=1)
    err_plain = np.linalg.norm(plain["compiled"].mean[:, :2] - x, axis=1)
    assert np.sqrt(np.mean(err_rec[k + 10 :] ** 2)) < 0.15
    assert np.sqrt(np.mean(err_rec[k + 10 :] ** 2)) < np.sqrt(np.mean(err_plain[k + 10 :] ** 2))


def test_a_consistent_run_raises_no_divergence() -> None:
    model, stream, x = _setup(seed=3)
    prior = Gaussian(np.array([*x[0], 0.4, 0.0]), np.diag([0.01, 0.01, 0.1, 0.1]))
    for cls in (ExtendedKalmanFilter, UnscentedKalmanFilter):
        res = run_filter(cls(), model, prior, stream)
        assert not res.events_of("divergence")


def test_nis_window_and_sd_limit_by_their_definitions() -> None:
    model, stream, _x = _setup(T=30)
    sched = compile_stream(stream, model)
    res = run_filter(ExtendedKalmanFilter(divergence=None), model, WRONG, stream)
    assert res.events == ()
    check = DivergenceCheck(window=8, nis_prob=0.999, max_sd=0.05, sd_indices=(0, 1))
    hits = divergence_hits(res, sched, check, check.thresholds(1))
    nis = np.concatenate([res.traces[f"uwb/{i}"].nis[:, None] for i in range(4)], axis=1).ravel()
    # by hand: epochs are 4 updates; first epoch whose last 8 NIS exceed chi2(0.999, 8)
    thr = chi2.ppf(0.999, 8)
    first = next(k for k in range(1, 30) if nis[4 * k - 4 : 4 * k + 4].sum() > thr)
    nis_rows = [k for k, why, _ in hits if why.startswith("NIS")]
    assert nis_rows[0] == first
    for a, b in itertools.pairwise(nis_rows):
        assert 4 * (b - a) >= 8  # the window restarts after a hit
    sd = np.sqrt(res.cov[:, 0, 0] + res.cov[:, 1, 1])
    sd_rows = [k for k, why, hard in hits if why.startswith("state sd") and hard]
    over = sd > 0.05
    assert sd_rows == [k for k in range(30) if over[k] and (k == 0 or not over[k - 1])]


def test_reinit_with_wrong_dimension_is_a_config_error() -> None:
    model, stream, _ = _setup(T=40)
    with pytest.raises(ConfigError, match="reinit"):
        run_filter(
            ExtendedKalmanFilter(),
            model,
            WRONG,
            stream,
            reinit=lambda t, recent: Gaussian(np.zeros(2), np.eye(2)),
        )


def test_reinit_without_a_fix_is_reported() -> None:
    model, stream, _ = _setup(T=60)
    res = run_filter(ExtendedKalmanFilter(), model, WRONG, stream, reinit=lambda t, r: None)
    ev = res.events_of("divergence")
    assert ev and all("reinit found no fix" in e.detail for e in ev)
    assert not res.events_of("recovery")


def test_bad_divergence_settings() -> None:
    for kw in ({"window": -1}, {"nis_prob": 1.0}, {"max_sd": 0.0}, {"reinit_window": -1.0}):
        with pytest.raises(ConfigError, match="divergence"):
            DivergenceCheck(**kw)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="sd_indices"):
        DivergenceCheck(sd_indices=(7,)).indices(4)
    assert math.isinf(DivergenceCheck().max_sd)


def _outlier_stream(stream: Stream, every: int, size: float) -> Stream:
    """Every ``every``-th range of anchor 0 made ``size`` m long (NLOS-like outliers)."""
    out, j = [], 0
    for m in stream:
        z = np.asarray(m.z, dtype=float)
        if m.sensor == "uwb/0":
            j += 1
            if j % every == 0:
                z = z + size
        out.append(Measurement(m.t, m.sensor, z))
    return Stream(out)


def test_a_window_of_gated_outliers_is_not_an_inconsistency() -> None:
    # a consistent run whose anchor 0 reads 2 m long on every 3rd range: the gate rejects
    # those, the accepted updates stay consistent. The NIS sum over all updates exceeds the
    # chi-square bound in many windows (computed here by hand), and none of them is reported
    model, stream, x = _setup(seed=3)
    prior = Gaussian(np.array([*x[0], 0.4, 0.0]), np.diag([0.01, 0.01, 0.1, 0.1]))
    bad = _outlier_stream(stream, 3, 2.0)
    gate = {f"uwb/{i}": 0.999 for i in range(4)}
    check = DivergenceCheck()
    for cls in (ExtendedKalmanFilter, UnscentedKalmanFilter):
        res = run_filter(cls(divergence=check), model, prior, bad, gate_prob=gate)
        tr = res.traces["uwb/0"]
        assert (~tr.accepted).sum() >= 60  # the outliers were gated
        nis = np.stack([res.traces[f"uwb/{i}"].nis for i in range(4)], axis=1).ravel()
        acc = np.stack([res.traces[f"uwb/{i}"].accepted for i in range(4)], axis=1).ravel()
        W = check.window
        sums = np.convolve(nis, np.ones(W), "valid")
        assert np.count_nonzero(sums > chi2.ppf(check.nis_prob, W)) > 20
        # the accepted updates of every window within their bound: the run is consistent
        na = np.convolve(np.where(acc, nis, 0.0), np.ones(W), "valid")
        da = np.convolve(acc.astype(float), np.ones(W), "valid").astype(int)
        assert np.all(na <= chi2.ppf(check.nis_prob, np.maximum(da, 1)))
        assert not res.events_of("inconsistency") and not res.events_of("divergence")


def test_an_overconfident_filter_is_still_reported() -> None:
    # the filter's R is 1/16 of the data's: every update accepted (no gate) with NIS ~16,
    # below reinit_nis (100): soft hits, reported as inconsistencies
    model, stream, x = _setup(seed=3)
    tight = StateSpaceModel(
        model.motion,
        {
            k: UwbRange(A2[i], state_dim=4, noise=Gaussian1D(0.025))
            for i, k in enumerate(model.sensors)
        },
    )
    prior = Gaussian(np.array([*x[0], 0.4, 0.0]), np.diag([0.01, 0.01, 0.1, 0.1]))
    for cls in (ExtendedKalmanFilter, UnscentedKalmanFilter):
        res = run_filter(cls(divergence=DivergenceCheck()), tight, prior, stream)
        assert all(tr.accepted.all() for tr in res.traces.values())
        assert res.events_of("inconsistency") and not res.events_of("recovery")
