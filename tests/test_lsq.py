"""The least-squares fixes against independent answers: the range Jacobian against central
finite differences, and multilaterate / multilaterate_tdoa against scipy's least_squares on
the same weighted problem."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from roboloc.filters.lsq import multilaterate, multilaterate_tdoa, ranges_and_directions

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
