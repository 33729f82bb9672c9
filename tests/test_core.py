"""Core value types: rng, validation, beliefs, streams and result files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from roboloc.core import FilterResult, Gaussian, Measurement, ParticleSet, SensorTrace, Stream
from roboloc.errors import (
    ConfigError,
    DataError,
    ModelError,
    RobolocError,
    ShapeError,
    TimeOrderError,
)
from roboloc.rng import as_generator, spawn


# ---------------------------------------------------------------- rng
def test_same_seed_same_bytes_and_generator_passthrough():
    a = as_generator(42).standard_normal(1000)
    b = as_generator(42).standard_normal(1000)
    assert a.tobytes() == b.tobytes()
    assert as_generator(43).standard_normal(1000).tobytes() != a.tobytes()
    g = np.random.default_rng(1)
    assert as_generator(g) is g


@pytest.mark.parametrize("bad", [None, -1, 1.5, "3", True])
def test_seed_must_be_explicit_nonnegative_int(bad):
    with pytest.raises(ConfigError, match="seed"):
        as_generator(bad)


def test_spawn_is_reproducible_and_independent():
    s1 = [g.standard_normal(4000) for g in spawn(7, 3)]
    s2 = [g.standard_normal(4000) for g in spawn(7, 3)]
    for a, b in zip(s1, s2, strict=True):
        assert a.tobytes() == b.tobytes()
    # independent streams: sample correlation consistent with zero (|r| < 4 / sqrt(n))
    r = np.corrcoef(s1[0], s1[1])[0, 1]
    assert abs(r) < 4 / np.sqrt(4000)


def test_errors_form_one_hierarchy():
    for cls in (ConfigError, DataError, ModelError, ShapeError, TimeOrderError):
        assert issubclass(cls, RobolocError)
        assert issubclass(cls, ValueError)


# ---------------------------------------------------------------- Gaussian
def test_gaussian_logpdf_matches_scipy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    cov = A @ A.T + 0.5 * np.eye(3)
    g = Gaussian(rng.normal(size=3), cov)
    x = rng.normal(size=(5, 3))
    ref = stats.multivariate_normal(g.mean, cov).logpdf(x)
    np.testing.assert_allclose(g.logpdf(x), ref, rtol=1e-12)
    np.testing.assert_allclose(g.logpdf(x[0]), ref[0], rtol=1e-12)


def test_gaussian_sample_moments_within_confidence():
    g = Gaussian([1.0, -2.0], [[2.0, 0.6], [0.6, 1.0]])
    x = g.sample(20000, np.random.default_rng(3))
    se = np.sqrt(np.diag(g.cov) / x.shape[0])
    assert np.all(np.abs(x.mean(0) - g.mean) < 4 * se)
    # covariance entries: normal-theory SE of sample covariance sqrt((s_ij^2 + s_ii s_jj) / n)
    c = np.cov(x.T)
    se_c = np.sqrt((g.cov**2 + np.outer(np.diag(g.cov), np.diag(g.cov))) / x.shape[0])
    assert np.all(np.abs(c - g.cov) < 4 * se_c)


@pytest.mark.parametrize(
    ("mean", "cov", "err", "word"),
    [
        ([0, 0], [[1, 0.5], [0.4, 1]], ModelError, "symmetric"),
        ([0, 0], [[1, 2], [2, 1]], ModelError, "semi-definite"),
        ([0, 0], np.eye(3), ShapeError, r"\(2, 2\)"),
        ([0, np.nan], np.eye(2), DataError, "finite"),
        ([[0, 0]], np.eye(2), ShapeError, "mean"),
    ],
)
def test_gaussian_rejects_bad_input_naming_argument(mean, cov, err, word):
    with pytest.raises(err, match=word):
        Gaussian(mean, cov)


def test_gaussian_is_a_value():
    m, c = np.zeros(2), np.eye(2)
    g = Gaussian(m, c)
    with pytest.raises(AttributeError):
        g.mean = np.ones(2)  # type: ignore[misc]


# ---------------------------------------------------------------- ParticleSet
def test_particle_moments_match_weighted_numpy():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(500, 3))
    lw = rng.normal(size=500) * 3 - 1000.0  # far from 0: needs log-domain normalisation
    ps = ParticleSet(x, lw)
    w = np.exp(lw - lw.max())
    w /= w.sum()
    np.testing.assert_allclose(ps.weights.sum(), 1.0, rtol=1e-12)
    np.testing.assert_allclose(ps.mean, np.average(x, axis=0, weights=w), rtol=1e-10)
    np.testing.assert_allclose(ps.cov, np.cov(x.T, aweights=w, bias=True), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ps.ess(), 1.0 / np.sum(w**2), rtol=1e-10)
    assert np.array_equal(ps.map_estimate(), x[np.argmax(lw)])


def test_ess_extremes():
    x = np.zeros((10, 1))
    assert ParticleSet.uniform(x).ess() == pytest.approx(10.0)
    lw = np.full(10, -np.inf)
    lw[3] = 0.0
    assert ParticleSet(x, lw).ess() == pytest.approx(1.0)
    with pytest.raises(DataError, match="weight zero"):
        ParticleSet(x, np.full(10, -np.inf))
    with pytest.raises(ShapeError, match="log_w"):
        ParticleSet(x, np.zeros(9))


# ---------------------------------------------------------------- Stream
def test_stream_rejects_time_going_backwards_with_position():
    ms = [Measurement(0.0, "a", [1.0]), Measurement(0.2, "a", [1.0]), Measurement(0.1, "b", [2.0])]
    with pytest.raises(TimeOrderError, match=r"position 2 .*'b'.*0\.100000 s precedes"):
        Stream(ms)
    with pytest.raises(TimeOrderError, match="uwb row 2"):
        Stream.merge({"uwb": ([0.0, 1.0, 0.5], [1.0, 2.0, 3.0])})


def test_stream_merge_is_time_ordered_and_stable():
    s = Stream.merge({"a": ([0.0, 1.0, 2.0], [1, 2, 3]), "b": ([1.0, 1.5], [[1, 2], [3, 4]])})
    assert list(s.times) == [0.0, 1.0, 1.0, 1.5, 2.0]
    assert [m.sensor for m in s] == ["a", "a", "b", "b", "a"]
    epochs = [(t, [m.sensor for m in ms]) for t, ms in s.epochs()]
    assert epochs == [(0.0, ["a"]), (1.0, ["a", "b"]), (1.5, ["b"]), (2.0, ["a"])]
    with pytest.raises(ShapeError, match="b: expected 2 measurement rows"):
        Stream.merge({"b": ([0.0, 1.0], np.zeros((3, 2)))})


# ---------------------------------------------------------------- FilterResult
def _result(T=6, n=2, m=1):
    rng = np.random.default_rng(0)
    trace = SensorTrace(
        t=np.arange(T, dtype=float),
        row=np.arange(T),
        innovation=rng.normal(size=(T, m)),
        S=np.ones((T, m, m)),
        nis=rng.random(T),
        loglik=rng.normal(size=T),
        accepted=rng.random(T) > 0.3,
    )
    return FilterResult(
        t=np.arange(T, dtype=float),
        mean=rng.normal(size=(T, n)),
        cov=np.tile(np.eye(n), (T, 1, 1)),
        mean_pred=rng.normal(size=(T, n)),
        cov_pred=np.tile(np.eye(n), (T, 1, 1)),
        cross=np.full((T, n, n), np.nan),
        traces={"uwb/A0": trace},
        ess=rng.random(T),
        resampled=np.zeros(T, dtype=bool),
        n_skipped={"uwb/A0": 2},
        filter_name="X",
        runtime_s=0.5,
    )


def test_result_save_load_round_trip(tmp_path):
    r = _result()
    p = r.save(tmp_path / "sub" / "est.npz")
    assert sorted(x.name for x in p.parent.iterdir()) == ["est.npz"]  # no temp file left
    q = FilterResult.load(p)
    for name in ("t", "mean", "cov", "mean_pred", "cov_pred", "cross", "ess", "resampled"):
        np.testing.assert_array_equal(getattr(q, name), getattr(r, name))
    np.testing.assert_array_equal(q.traces["uwb/A0"].accepted, r.traces["uwb/A0"].accepted)
    assert q.n_skipped == {"uwb/A0": 2}
    assert q.n_gated == {"uwb/A0": int(np.sum(~r.traces["uwb/A0"].accepted))}


def test_result_load_rejects_foreign_file(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, a=np.zeros(3))
    with pytest.raises(DataError, match=r"x\.npz.*meta"):
        FilterResult.load(p)
    (tmp_path / "y.npz").write_text("not a zip")
    with pytest.raises(DataError, match=r"y\.npz"):
        FilterResult.load(tmp_path / "y.npz")


# ---------------------------------------------------------------- Stream, columnar storage
def _random_measurements(seed: int) -> list[Measurement]:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 60))
    t = np.sort(rng.integers(0, 12, size=n)) / 4.0
    names = ["imu", "uwb/A1", "uwb/A2", "qr"]
    dims = {"imu": 3, "uwb/A1": 1, "uwb/A2": 1, "qr": 2}
    out = []
    for ti in t:
        nm = names[int(rng.integers(0, 4))]
        z = rng.normal(size=dims[nm])
        if rng.random() < 0.1:
            z[0] = np.nan
        out.append(Measurement(float(ti), nm, z))
    return out


@pytest.mark.parametrize("seed", range(12))
def test_columnar_stream_behaves_like_the_list_it_was_built_from(seed):
    """Iteration, indexing, slicing, epochs and sensors against the plain list (brute force)."""
    ms = _random_measurements(seed)
    s = Stream(ms)

    def same(a, b):
        return a.t == b.t and a.sensor == b.sensor and np.array_equal(a.z, b.z, equal_nan=True)

    assert len(s) == len(ms)
    assert all(same(a, b) for a, b in zip(s, ms, strict=True))
    assert all(same(s[i], ms[i]) for i in range(-len(ms), len(ms)))
    assert s.sensors == tuple(dict.fromkeys(m.sensor for m in ms))
    want_epochs = {}
    for m in ms:
        want_epochs.setdefault(m.t, []).append(m)
    got = list(s.epochs())
    assert [t for t, _ in got] == list(want_epochs)
    for (_, a), b in zip(got, want_epochs.values(), strict=True):
        assert len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    for sl in (slice(2, 9), slice(None, None, 3), slice(5, 2)):
        sub = s[sl]
        assert isinstance(sub, Stream)
        assert all(same(a, b) for a, b in zip(sub, ms[sl], strict=True))
    # columns round trip through from_arrays, and through the names
    r = Stream.from_arrays(s.times, s.codes, s.values, names=s.names, width=s.widths)
    assert all(same(a, b) for a, b in zip(r, ms, strict=True))
    r2 = Stream.from_arrays(s.times, [m.sensor for m in ms], s.values, width=s.widths)
    assert all(same(a, b) for a, b in zip(r2, ms, strict=True))
    assert Stream(s).sensors == s.sensors


def test_stream_merge_equals_measurement_by_measurement():
    rng = np.random.default_rng(9)
    ta, tb = np.sort(rng.integers(0, 20, 30)) / 10.0, np.sort(rng.integers(0, 20, 15)) / 10.0
    za, zb = rng.normal(size=30), rng.normal(size=(15, 2))
    s = Stream.merge({"a": (ta, za), "b": (tb, zb)})
    ms = [Measurement(t, "a", [z]) for t, z in zip(ta, za, strict=True)]
    ms += [Measurement(t, "b", z) for t, z in zip(tb, zb, strict=True)]
    ms = [ms[i] for i in np.argsort([m.t for m in ms], kind="stable")]
    assert [(m.t, m.sensor, m.z.tolist()) for m in s] == [(m.t, m.sensor, m.z.tolist()) for m in ms]


def test_stream_columns_are_read_only_and_bad_columns_name_the_argument():
    s = Stream.merge({"a": ([0.0, 1.0], [1.0, 2.0])})
    with pytest.raises(ValueError):
        s[0].z[0] = 5.0
    with pytest.raises(ValueError):
        s.times[0] = 3.0
    with pytest.raises(ShapeError, match="from_arrays z"):
        Stream.from_arrays([0.0, 1.0], ["a", "a"], np.zeros((3, 1)))
    with pytest.raises(DataError, match="from_arrays sensor: position 1 has code 2"):
        Stream.from_arrays([0.0, 1.0], [0, 2], np.zeros(2), names=["a", "b"])
    with pytest.raises(DataError, match="from_arrays width: position 0"):
        Stream.from_arrays([0.0], ["a"], np.zeros((1, 1)), width=[2])
    with pytest.raises(DataError, match="from_arrays t: position 1"):
        Stream.from_arrays([0.0, np.inf], ["a", "a"], np.zeros(2))
    with pytest.raises(TimeOrderError, match=r"stream position 1 \(sensor 'b'\)"):
        Stream.from_arrays([1.0, 0.5], ["a", "b"], np.zeros(2))
    with pytest.raises(DataError, match="finite time"):
        Stream.merge({"a": ([0.0, np.nan], [1.0, 2.0])})
