"""The compiled particle filter run in blocks of epochs, and per-measurement noise scales.

Independent answers: a single-block run (any block size must give the same arrays, bit for
bit), the serial and the parallel kernels against each other, and, for the per-measurement
sigma (``Schedule.upd_rscale``), weights and normalisers computed by hand with scipy.stats
from each noise family with its scale parameter(s) multiplied by ``sqrt(rscale)``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import numpy as np
import pytest
from scipy import special, stats

from roboloc.core.belief import Gaussian, ParticleSet
from roboloc.core.model import StateSpaceModel
from roboloc.core.schedule import compile_stream
from roboloc.core.stream import Measurement, Stream
from roboloc.errors import DataError
from roboloc.filters.backends import particle as backend
from roboloc.filters.particle import ParticleFilter
from roboloc.models.motion import ConstantVelocity
from roboloc.models.noise import Gaussian1D, GaussianMixture2, Nlos, StudentT
from roboloc.models.sensors import PositionFix, UwbRange

ANCHORS = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 5.0], [0.0, 5.0]])


def _arrays(r: Any) -> list[Any]:
    out = [r.mean, r.cov, r.mean_pred, r.cov_pred, r.ess, r.resampled]
    for nm in sorted(r.traces):
        tr = r.traces[nm]
        out += [tr.innovation, tr.S, tr.nis, tr.loglik, tr.accepted]
    return out


def _assert_same(a: Any, b: Any) -> None:
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert [(e.kind, e.row) for e in a.events] == [(e.kind, e.row) for e in b.events]


@pytest.fixture(scope="module")
def hard_case() -> tuple[Any, ...]:
    """CV with sharp ranges, a few outliers and two position fixes: gating, resampling,
    regularisation, progressive correction and recovery all happen."""
    rng = np.random.default_rng(11)
    sens: dict[str, Any] = {
        f"r{i}": UwbRange(a, state_dim=4, noise=Gaussian1D(0.05)) for i, a in enumerate(ANCHORS)
    }
    sens["fix"] = PositionFix(4, 2, sigma=0.01)
    model = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    ms = []
    x = np.array([2.0, 2.0, 0.4, 0.2])
    for k in range(60):
        t = 0.1 * k
        x = x + np.array([0.04, 0.02, 0.0, 0.0])
        for i, a in enumerate(ANCHORS):
            z = float(np.hypot(*(x[:2] - a))) + 0.05 * rng.standard_normal()
            if k in (20, 21, 22, 23, 24, 25) and i == 1:
                z += 3.0  # outliers for the gate
            ms.append(Measurement(t, f"r{i}", np.array([z])))
        if k in (30, 45):
            ms.append(Measurement(t, "fix", x[:2] + 0.01 * rng.standard_normal(2)))
    stream = Stream(ms)
    sched = compile_stream(stream, model, "raise")
    prior = Gaussian(np.array([2.5, 1.5, 0.0, 0.0]), np.diag([0.5, 0.5, 0.3, 0.3]) ** 2)
    gates = {nm: 9.0 for nm in sens}
    filt = ParticleFilter(
        3000,
        regularize=True,
        progressive_ess=0.2,
        recover_after=3,
        recover_sd=(1.0, 1.0, 0.5, 0.5),
    )
    return filt, model, prior, sched, gates


def _go(case: tuple[Any, ...], **kw: Any) -> Any:
    filt, model, prior, sched, gates = case
    return backend.run(filt, model, prior, sched, rng=np.random.default_rng(3), gates=gates, **kw)


def test_any_block_size_gives_the_same_run(hard_case: tuple[Any, ...]) -> None:
    whole = _go(hard_case, block=10**9)
    assert whole.resampled.any()
    kinds = {e.kind for e in whole.events}
    assert "recovery" in kinds or any(not tr.accepted.all() for tr in whole.traces.values())
    T = whole.t.shape[0]
    for block in (1, 3, 17, None):
        seen: list[tuple[int, int]] = []
        r = _go(hard_case, block=block, on_progress=lambda d, t, s=seen: s.append((d, t)))
        _assert_same(whole, r)
        assert seen and seen[-1] == (T, T)
        assert all(a[0] < b[0] for a, b in itertools.pairwise(seen))
        if block == 3:
            assert len(seen) == math.ceil(T / 3)


def test_serial_and_parallel_kernels_agree(
    hard_case: tuple[Any, ...], monkeypatch: pytest.MonkeyPatch
) -> None:
    serial = _go(hard_case, block=7)
    monkeypatch.setattr(backend, "PARALLEL_MIN_PARTICLES", 0)
    parallel = _go(hard_case, block=5)
    _assert_same(serial, parallel)


def test_bad_block_is_refused(hard_case: tuple[Any, ...]) -> None:
    with pytest.raises(Exception, match="block"):
        _go(hard_case, block=0)


# --------------------------------------------------------------------------------------------
# per-measurement sigma: upd_rscale scales every family's scale by sqrt(rscale)
# --------------------------------------------------------------------------------------------

ANCHOR = np.array([1.0, -2.0])
Z = 4.3


def _ref_logpdf(fam: Any, e: np.ndarray, sc: float) -> Any:
    """log p(e) of the family with its scale parameter(s) times sc, by scipy.stats."""
    if isinstance(fam, Gaussian1D):
        return stats.norm.logpdf(e, loc=fam.bias, scale=fam.sigma * sc)
    if isinstance(fam, StudentT):
        return stats.t.logpdf(e, df=fam.nu, loc=fam.bias, scale=fam.scale * sc)
    if isinstance(fam, Nlos):
        return stats.gamma.logpdf(e, a=fam.shape_k, scale=fam.scale_theta * sc)
    if isinstance(fam, GaussianMixture2):
        a = math.log1p(-fam.weight2) + stats.norm.logpdf(e, fam.bias1, fam.sigma1 * sc)
        b = math.log(fam.weight2) + stats.norm.logpdf(e, fam.bias2, fam.sigma2 * sc)
        return np.logaddexp(a, b)
    raise AssertionError(fam)


SCALED_FAMILIES = [
    Gaussian1D(0.3, 0.1),
    StudentT(0.2, 3.0, 0.05),
    Nlos(0.4, 0.3),
    GaussianMixture2(0.1, 0.8, 0.3, 0.0, 0.4),
]


def _one_update(fam: Any, rscale: float | None) -> tuple[np.ndarray, Any]:
    rng = np.random.default_rng(7)
    N = 4000
    x = np.column_stack(
        [
            rng.uniform(3.0, 6.0, N),
            rng.uniform(-1.0, 1.0, N),
            rng.standard_normal(N),
            rng.standard_normal(N),
        ]
    )
    model = StateSpaceModel(
        ConstantVelocity(2, 0.5), {"r": UwbRange(ANCHOR, state_dim=4, noise=fam)}
    )
    sched = compile_stream(Stream([Measurement(1.0, "r", np.array([Z]))]), model, "raise")
    if rscale is not None:
        sched = dataclasses.replace(sched, upd_rscale=np.array([rscale]))
    prior = ParticleSet(x, np.zeros(N))
    filt = ParticleFilter(N, ess_threshold=0.0)
    res = backend.run(filt, model, prior, sched, rng=np.random.default_rng(1), t0=1.0)
    return x, res


@pytest.mark.parametrize("fam", SCALED_FAMILIES, ids=lambda f: type(f).__name__)
@pytest.mark.parametrize("rscale", [1.0, 0.36, 4.0])
def test_rscale_scales_the_family(fam: Any, rscale: float) -> None:
    x, res = _one_update(fam, rscale)
    e = Z - np.hypot(x[:, 0] - ANCHOR[0], x[:, 1] - ANCHOR[1])
    lp = _ref_logpdf(fam, e, math.sqrt(rscale))
    w = np.exp(lp - special.logsumexp(lp))
    mean = w @ x
    np.testing.assert_allclose(res.mean[0], mean, rtol=1e-9, atol=1e-11)
    ll = special.logsumexp(lp) - math.log(x.shape[0])
    np.testing.assert_allclose(res.traces["r"].loglik[0], ll, rtol=1e-11, atol=1e-11)
    # the gate's S uses R * rscale
    tr = res.traces["r"]
    dx = np.hypot(x[:, 0] - ANCHOR[0], x[:, 1] - ANCHOR[1])
    var_h = np.var(dx)
    R = float(np.asarray(UwbRange(ANCHOR, state_dim=4, noise=fam).R(x[0]))[0, 0])
    np.testing.assert_allclose(tr.S[0, 0, 0], var_h + R * rscale, rtol=1e-9)


@pytest.mark.parametrize("fam", SCALED_FAMILIES, ids=lambda f: type(f).__name__)
def test_rscale_one_changes_nothing(fam: Any) -> None:
    _, a = _one_update(fam, None)
    _, b = _one_update(fam, 1.0)
    _assert_same(a, b)
    _, c = _one_update(fam, 2.0)
    assert not np.array_equal(a.mean, c.mean)


def test_bad_rscale_names_the_position() -> None:
    with pytest.raises(DataError, match="stream position"):
        _one_update(Gaussian1D(0.3), -1.0)
