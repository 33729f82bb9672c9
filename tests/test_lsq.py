"""The least-squares fixes against independent answers: the range Jacobian against central
finite differences, and multilaterate / multilaterate_tdoa against scipy's least_squares on
the same weighted problem."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from roboloc.filters.lsq import (
    multilaterate,
    multilaterate_many,
    multilaterate_tdoa,
    ranges_and_directions,
)

ANCHORS = np.array([[0.0, 0.0, 2.5], [8.7, 0.0, 0.5], [8.7, 5.9, 2.5], [0.0, 5.9, 0.5]])


@pytest.mark.parametrize("dims", [2, 3])
def test_ranges_and_directions_by_finite_differences(dims: int) -> None:
    rng = np.random.default_rng(4)
    A = ANCHORS[:, :dims]
    dz = 0.3 - ANCHORS[:, 2] if dims == 2 else np.zeros(4)
    for _ in range(5):
        p = rng.uniform([0.5, 0.5, 0.1][:dims], [8.0, 5.0, 2.0][:dims])
        dist, J = ranges_and_directions(p, A, dz)
        want = np.sqrt(np.sum((p - A) ** 2, axis=1) + dz**2)
        np.testing.assert_allclose(dist, want, rtol=1e-14)
        h = 1e-6
        fd = np.stack(
            [
                (
                    ranges_and_directions(p + h * e, A, dz)[0]
                    - ranges_and_directions(p - h * e, A, dz)[0]
                )
                / (2 * h)
                for e in np.eye(dims)
            ],
            axis=1,
        )
        np.testing.assert_allclose(J, fd, atol=1e-8)


def test_multilaterate_equals_scipy_least_squares() -> None:
    rng = np.random.default_rng(7)
    truth = np.array([3.1, 2.2])
    sig = np.array([0.05, 0.1, 0.2, 0.1])
    bias = np.array([0.0, 0.3, 0.0, -0.1])
    dz = 0.3 - ANCHORS[:, 2]
    r = np.sqrt(np.sum((truth - ANCHORS[:, :2]) ** 2, axis=1) + dz**2) + bias
    r += sig * rng.normal(size=4)
    got = multilaterate(ANCHORS, r, sig, dims=2, tag_height=0.3, bias=bias)

    def f(p: np.ndarray) -> np.ndarray:
        return (np.sqrt(np.sum((p - ANCHORS[:, :2]) ** 2, axis=1) + dz**2) + bias - r) / sig

    ref = least_squares(f, np.array([4.0, 3.0]), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(got.mean, ref.x, atol=1e-9)
    np.testing.assert_allclose(got.cov, np.linalg.inv(ref.jac.T @ ref.jac), rtol=1e-6)


def test_multilaterate_tdoa_equals_scipy_least_squares() -> None:
    rng = np.random.default_rng(8)
    truth = np.array([2.5, 3.7])
    ia, ib = np.array([0, 0, 0, 1, 1, 2]), np.array([1, 2, 3, 2, 3, 3])
    A, B = ANCHORS[ia], ANCHORS[ib]

    def tdoa(p: np.ndarray) -> np.ndarray:
        q = np.append(p, 0.3)  # the tag at 0.3 m below the 3-D anchors
        return np.linalg.norm(q - B, axis=1) - np.linalg.norm(q - A, axis=1)

    z = tdoa(truth) + 0.05 * rng.normal(size=ia.size)
    got = multilaterate_tdoa(A, B, z, 0.05, dims=2, tag_height=0.3)
    ref = least_squares(
        lambda p: (tdoa(p) - z) / 0.05,
        ANCHORS[:, :2].mean(axis=0),
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    np.testing.assert_allclose(got.mean, ref.x, atol=1e-8)
    np.testing.assert_allclose(got.cov, np.linalg.inv(ref.jac.T @ ref.jac), rtol=1e-5)


@pytest.mark.parametrize("dims", [2, 3])
def test_multilaterate_many_equals_multilaterate_problem_by_problem(dims: int) -> None:
    """Every subset of >= dims + 1 of eight anchors (some NLOS-biased), from the linear start
    and from starts on both sides: the vectorised Gauss-Newton lands where one
    ``multilaterate`` per problem lands (within 1e-5 of the fix's sd; measured <= 3.2e-6 sd,
    1.7e-7 m, the round-off of a flat cost), and a problem whose normal equations are
    singular is reported as not ok. Independent answer: the one-problem solver, itself
    checked against scipy above."""
    import itertools

    rng = np.random.default_rng(11)
    A8 = np.array(
        [
            [0.0, 0.0, 2.8],
            [10.0, 0.0, 1.2],
            [10.0, 6.0, 2.8],
            [0.0, 6.0, 1.2],
            [0.0, 0.0, 6.0],
            [10.0, 0.0, 4.5],
            [10.0, 6.0, 6.0],
            [0.0, 6.0, 4.5],
        ]
    )
    p = np.array([3.0, 2.0, 0.3])
    rows = np.repeat(np.arange(8), 3)  # three ranges per anchor
    A = A8[rows]
    dz = 0.3 - A[:, 2] if dims == 2 else np.zeros(A.shape[0])
    true = np.sqrt(np.sum((p[:dims] - A[:, :dims]) ** 2, axis=1) + dz**2)
    r = true + 0.05 * rng.standard_normal(A.shape[0]) + np.where(rows >= 4, 1.0, 0.0)
    s = np.full(A.shape[0], 0.1)
    b = np.full(A.shape[0], 0.02)
    masks, starts = [], []
    for k in range(dims + 1, 9):
        for sub in itertools.combinations(range(8), k):
            m = np.isin(rows, sub)
            for x0 in (None, np.r_[5.0, 3.0, -2.0][:dims], np.r_[5.0, 3.0, 8.0][:dims]):
                masks.append(m)
                starts.append(np.full(dims, np.nan) if x0 is None else x0)
    X, ok = multilaterate_many(
        A, r, s, np.array(masks), np.array(starts), dims=dims, tag_height=0.3, bias=b
    )
    n_ok = 0
    for q, (m, x0) in enumerate(zip(masks, starts, strict=True)):
        try:
            g = multilaterate(
                A[m], r[m], s[m], dims=dims, tag_height=0.3, bias=b[m],
                x0=None if np.isnan(x0[0]) else x0,
            )  # fmt: skip
        except Exception:
            continue
        want_ok = bool(np.all(np.isfinite(g.mean)))
        assert ok[q] is np.bool_(want_ok) or ok[q] == want_ok, q
        if want_ok:
            sd = np.sqrt(np.diag(g.cov))  # round-off on a flat cost moves the stop by < 1e-5 sd
            assert np.all(np.abs(X[q] - g.mean) <= 1e-5 * sd), (q, X[q] - g.mean, sd)
            n_ok += 1
    assert n_ok >= 400  # the rest: layouts multilaterate refuses (anchors_layout_check)
    # a problem without rows: singular (zero) normal equations, not ok, NaN
    one = np.zeros((1, A.shape[0]), dtype=bool)
    X1, ok1 = multilaterate_many(A, r, s, one, np.full((1, dims), 1.0), dims=dims, tag_height=0.3)
    assert not ok1[0] and np.all(np.isnan(X1[0]))
