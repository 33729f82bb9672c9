"""The one compiled Gaussian measurement update (``filters.backends._gaussian_update``) on its
own, called from Python with plain arrays.

Independent answer: the reference updates of :mod:`roboloc.filters.kalman`
(``_linearized_update``: Joseph form; ``_gain_update``: P - K S K^T), with the Student-t (VB)
weight of :mod:`roboloc.filters.robust`, on random positive-definite covariances; the
per-measurement noise scale ``rscale`` against the reference given R * rscale, and rscale = 1
against the unscaled call bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from roboloc.filters.backends import _gaussian_update as gu
from roboloc.filters.kalman import _gain_update, _linearized_update
from roboloc.filters.robust import StudentT

ATOL = 1e-9


def _spd(rng: np.random.Generator, k: int, scale: float) -> np.ndarray:
    A = rng.standard_normal((k, k))
    return scale * (A @ A.T + 0.5 * np.eye(k))


def _problem(seed: int, n: int, ms: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    P = _spd(rng, n, 0.3)
    H = rng.standard_normal((ms, n))
    R = _spd(rng, ms, 0.05)
    y = 0.4 * rng.standard_normal(ms)
    return {"m": rng.standard_normal(n), "P": P, "H": H, "R": R, "y": y}


def _compiled(
    p: dict[str, Any],
    *,
    joseph: bool = True,
    rscale: float = 1.0,
    robust: StudentT | None = None,
    gate: float = np.inf,
    mm: int | None = None,
) -> tuple[Any, ...]:
    """kalman_update from Python, on arrays padded to ``mm`` rows (as the kernels pass)."""
    P = p["P"].copy()
    n, ms = P.shape[0], p["H"].shape[0]
    mm = ms if mm is None else mm
    pad = np.zeros((mm, mm))
    H = np.zeros((mm, n))
    H[:ms] = p["H"]
    R, Rinv = pad.copy(), pad.copy()
    R[:ms, :ms] = p["R"]
    if robust is not None:
        Rinv[:ms, :ms] = np.linalg.inv(p["R"])
    y = np.zeros(mm)
    y[:ms] = p["y"]
    Pxz, Szz = np.zeros((n, mm)), pad.copy()
    gu.linearized_moments(P, H, ms, Pxz, Szz)
    ws = gu.update_workspace(n, mm)
    S, dx = pad.copy(), np.zeros(n)
    dof, it = (np.inf, 0) if robust is None else (float(robust.dof), int(robust.iterations))
    code, acc, nis, ll, jit = gu.kalman_update(
        P, y, Pxz, Szz, H, R, Rinv, rscale, dof, it, gate, joseph, ms, ws, S, dx
    )
    return code, acc, nis, ll, jit, p["m"] + dx, P, S[:ms, :ms]


def _reference(
    p: dict[str, Any],
    *,
    joseph: bool = True,
    rscale: float = 1.0,
    robust: StudentT | None = None,
    gate: float | None = None,
) -> tuple[Any, ...]:
    R = p["R"] * rscale
    if joseph:
        m, P, info = _linearized_update(p["m"], p["P"], p["H"], R, p["y"], gate, "z", robust)
    else:
        Pxz = p["P"] @ p["H"].T
        Szz = p["H"] @ Pxz
        m, P, info = _gain_update(p["m"], p["P"], Pxz, Szz, R, p["y"], gate, "z", robust)
    return m, P, info


@pytest.mark.parametrize("joseph", [True, False], ids=["joseph", "gain_form"])
@pytest.mark.parametrize("seed,n,ms", [(0, 4, 1), (1, 5, 2), (2, 8, 3), (3, 15, 1)])
def test_update_equals_reference(seed: int, n: int, ms: int, joseph: bool) -> None:
    p = _problem(seed, n, ms)
    for robust in (None, StudentT(3.0, 6)):
        for rscale in (1.0, 0.3, 7.5):
            code, acc, nis, ll, jit, m, P, S = _compiled(
                p, joseph=joseph, rscale=rscale, robust=robust, mm=ms + 1
            )
            rm, rP, info = _reference(p, joseph=joseph, rscale=rscale, robust=robust)
            assert code == 0 and acc and info.accepted and jit == info.jitter == 0.0
            np.testing.assert_allclose(m, rm, rtol=0, atol=ATOL)
            np.testing.assert_allclose(P, rP, rtol=0, atol=ATOL)
            np.testing.assert_allclose(S, info.S, rtol=0, atol=ATOL)
            assert nis == pytest.approx(info.nis, abs=ATOL)
            assert ll == pytest.approx(info.loglik, abs=ATOL)


def test_rscale_one_is_the_unscaled_update_bit_for_bit() -> None:
    p = _problem(5, 6, 2)
    a = _compiled(p, robust=StudentT(4.0, 5))
    b = _compiled({**p, "R": p["R"] * 1.0}, rscale=1.0, robust=StudentT(4.0, 5))
    for x, y in zip(a, b, strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    scaled = _compiled(p, rscale=2.0)
    assert not np.allclose(scaled[6], a[6]), "rscale changed nothing"


def test_gate_rejects_and_leaves_the_covariance() -> None:
    p = _problem(7, 4, 1)
    p["y"] = np.array([25.0])
    code, acc, nis, ll, _jit, m, P, _S = _compiled(p, gate=3.84)
    _, _, info = _reference(p, gate=3.84)
    assert code == 0 and not acc and not info.accepted
    assert nis == pytest.approx(info.nis, abs=ATOL) and nis > 3.84
    assert ll == pytest.approx(info.loglik, abs=ATOL)
    assert m.tobytes() == p["m"].tobytes() and P.tobytes() == p["P"].tobytes()


def test_failures_are_reported_not_raised() -> None:
    p = _problem(8, 4, 1)
    p["P"] = np.zeros((4, 4))
    p["R"] = np.array([[0.0]])  # S = 0: no factor even with jitter
    code, acc, *_ = _compiled(p)
    assert code == gu.S_NOT_PD and not acc
    p = _problem(9, 4, 1)
    p["y"] = np.array([np.inf])
    code, acc, *_ = _compiled(p)
    assert code == gu.NOT_FINITE
