"""Compiled (numba) building blocks shared by every compiled backend.

One definition per model kind: the motion functions reproduce ``f``/``F``/``Q`` of the motion
models and the sensor functions ``h``/``H`` of the sensor models, dispatched on the integer
kind codes of :mod:`roboloc.models._spec` and reading the spec's flat ``params`` vector. The
kernels of the Gaussian, particle and grid backends call these, so a new model kind is added
here once. Everything is compiled with ``cache=True`` on first use.

Signatures (all arrays float64, C-contiguous; nothing is allocated, nothing is validated)::

    motion_f(kind, p, x (n,), u (k,), dt, out (n,))        out = f(x, u, dt)   (out is not x)
    motion_F(kind, p, x (n,), u (k,), dt, out (n, n))      out = df/dx at x
    motion_Q(kind, p, x (n,), u (k,), dt, out (n, n))      out = Q(x, u, dt)
    sensor_h(kind, p, x (n,), out (m,))                    out = h(x) (noise.mean included)
    sensor_H(kind, p, x (n,), out (m, n))                  out = dh/dx at x
    wrap_angle(a) -> float                                 a wrapped to [-pi, pi)
    chol(A (k, k), L (k, k), k) -> bool                    lower Cholesky; False if not PD
    cho_solve_vec(L, b (k,), out (k,), k)                  out = (L L^T)^-1 b

``p`` is the spec's ``params``; ``n`` is ``x.shape[0]`` (the full state, with any appended
random-walk states, which every motion kind handles the same way: copied by ``f``, identity in
``F``, variance ``p[1] dt`` in ``Q``). ``u`` is the held control, zeros when there is none
(the models treat ``u = None`` as zeros); its length is the spec's ``n_control`` (at least 1).

numba's on-disk cache keys a kernel on its own source file only: after editing this module,
delete the cache files of the kernels that call it (``__pycache__/<module>.*.nbi`` and
``.nbc`` beside them), otherwise a cached kernel keeps its old copy of these functions.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numba import njit

from roboloc.models._spec import (
    MOTION_CONSTANT_TURN_RATE,
    MOTION_CONSTANT_VELOCITY,
    MOTION_INERTIAL,
    MOTION_INERTIAL3D,
    MOTION_INERTIAL_BIAS,
    MOTION_LINEAR,
    MOTION_RANDOM_WALK,
    MOTION_UNICYCLE,
    SENSOR_LINEAR,
    SENSOR_POSITION,
    SENSOR_RANGE,
    SENSOR_RSSI,
    SENSOR_STATE_ENTRY,
    SENSOR_TDOA,
    SENSOR_WHEEL,
)

__all__ = [
    "LOG_2PI",
    "arc_terms",
    "cho_solve_vec",
    "chol",
    "motion_F",
    "motion_Q",
    "motion_f",
    "sensor_H",
    "sensor_h",
    "so3_log9",
    "wrap_angle",
]

#: ``@_nonrt``: compiled without numba's reference counting (these functions allocate
#: nothing), so calling them with array arguments costs no atomic refcount updates
#: (~25 ns per call otherwise, more than the arithmetic of a range update).
_nonrt: Any = functools.partial(njit, cache=True, _nrt=False)
_inline_nonrt: Any = functools.partial(njit, cache=True, inline="always", _nrt=False)

LOG_2PI = math.log(2.0 * math.pi)
_PI = math.pi
_TWO_PI = 2.0 * math.pi
_RANGE_EPS = 1e-9  # roboloc.models.sensors.RANGE_EPS
_SMALL_ARC = 1e-2  # roboloc.models.motion._SMALL_ARC
_LN10 = math.log(10.0)


# --------------------------------------------------------------------------------------------
# scalars and small dense linear algebra
# --------------------------------------------------------------------------------------------


@_inline_nonrt
def wrap_angle(a: float) -> float:
    """a (rad) wrapped to [-pi, pi), as ``(a + pi) % (2 pi) - pi``."""
    return (a + _PI) % _TWO_PI - _PI


@_nonrt
def chol(A: np.ndarray, L: np.ndarray, k: int) -> bool:
    """Lower Cholesky factor of A[:k, :k] into L; False if A is not positive definite."""
    for i in range(k):
        for j in range(i + 1):
            s = A[i, j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        for j in range(i + 1, k):
            L[i, j] = 0.0
    return True


@_nonrt
def cho_solve_vec(L: np.ndarray, b: np.ndarray, out: np.ndarray, k: int) -> None:
    """Solve (L L^T) out = b by forward and back substitution."""
    for i in range(k):
        s = b[i]
        for p in range(i):
            s -= L[i, p] * out[p]
        out[i] = s / L[i, i]
    for i in range(k - 1, -1, -1):
        s = out[i]
        for p in range(i + 1, k):
            s -= L[p, i] * out[p]
        out[i] = s / L[i, i]


@_nonrt
def _sinc(x: float) -> float:
    """numpy's sinc, sin(pi x) / (pi x), with its x = 0 convention."""
    y = _PI * (x if x != 0.0 else 1.0e-20)
    return math.sin(y) / y


@_nonrt
def arc_terms(a: float) -> tuple[float, float, float, float]:
    """S = sin(a)/a, C = (1 - cos a)/a, dS/da, dC/da as :func:`roboloc.models.motion.arc_terms`."""
    S = _sinc(a / _PI)
    C = math.sin(0.5 * a) * _sinc(0.5 * a / _PI)
    if abs(a) < _SMALL_ARC:
        a2 = a * a
        dS = a * (-1.0 / 3.0 + a2 * (1.0 / 30.0 - a2 / 840.0))
        dC = 0.5 + a2 * (-1.0 / 8.0 + a2 / 144.0)
    else:
        dS = (a * math.cos(a) - math.sin(a)) / a**2
        dC = (a * math.sin(a) - 2.0 * math.sin(0.5 * a) ** 2) / a**2
    return S, C, dS, dC


# --------------------------------------------------------------------------------------------
# SO(3) on 3x3 matrices held as 9-tuples (row-major): no allocation, so the motion functions
# stay free of reference counting. The 3-D strapdown motion (MOTION_INERTIAL3D) uses them.
# --------------------------------------------------------------------------------------------


@_inline_nonrt
def _so3_series(v0: float, v1: float, v2: float, al: float, be: float) -> Any:
    """``I + al [v]x + be [v]x^2`` as a 9-tuple (``[v]x^2 = v v^T - |v|^2 I``)."""
    t2 = v0 * v0 + v1 * v1 + v2 * v2
    d = 1.0 - be * t2
    return (
        d + be * v0 * v0,
        -al * v2 + be * v0 * v1,
        al * v1 + be * v0 * v2,
        al * v2 + be * v1 * v0,
        d + be * v1 * v1,
        -al * v0 + be * v1 * v2,
        -al * v1 + be * v2 * v0,
        al * v0 + be * v2 * v1,
        d + be * v2 * v2,
    )


@_inline_nonrt
def _so3_exp(v0: float, v1: float, v2: float) -> Any:
    """Exp(v) (Rodrigues) with ``so3_exp``'s small-angle series below 1e-4 rad."""
    t2 = v0 * v0 + v1 * v1 + v2 * v2
    t = math.sqrt(t2)
    if t < 1e-4:
        return _so3_series(v0, v1, v2, 1.0 - t2 / 6.0, 0.5 - t2 / 24.0)
    return _so3_series(v0, v1, v2, math.sin(t) / t, (1.0 - math.cos(t)) / t2)


@_inline_nonrt
def _so3_jr(v0: float, v1: float, v2: float) -> Any:
    """Right Jacobian J_r(v) (``right_jacobian``)."""
    t2 = v0 * v0 + v1 * v1 + v2 * v2
    t = math.sqrt(t2)
    if t < 1e-4:
        return _so3_series(v0, v1, v2, -(0.5 - t2 / 24.0), 1.0 / 6.0 - t2 / 120.0)
    return _so3_series(v0, v1, v2, -(1.0 - math.cos(t)) / t2, (t - math.sin(t)) / (t2 * t))


@_inline_nonrt
def _so3_jr_inv(v0: float, v1: float, v2: float) -> Any:
    """Inverse right Jacobian J_r^-1(v) (``right_jacobian_inv``)."""
    t2 = v0 * v0 + v1 * v1 + v2 * v2
    t = math.sqrt(t2)
    if t < 1e-4:
        c = 1.0 / 12.0 + t2 / 720.0
    else:
        c = 1.0 / t2 - (1.0 + math.cos(t)) / (2.0 * t * math.sin(t))
    return _so3_series(v0, v1, v2, 0.5, c)


@_inline_nonrt
def _m33(A: Any, B: Any) -> Any:
    """A @ B of two 9-tuples."""
    return (
        A[0] * B[0] + A[1] * B[3] + A[2] * B[6],
        A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
        A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
        A[3] * B[0] + A[4] * B[3] + A[5] * B[6],
        A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
        A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
        A[6] * B[0] + A[7] * B[3] + A[8] * B[6],
        A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
        A[6] * B[2] + A[7] * B[5] + A[8] * B[8],
    )


@_inline_nonrt
def _t33(A: Any) -> Any:
    """A^T of a 9-tuple."""
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


@_inline_nonrt
def _skew33(v0: float, v1: float, v2: float) -> Any:
    """[v]x as a 9-tuple."""
    return (0.0, -v2, v1, v2, 0.0, -v0, -v1, v0, 0.0)


@_nonrt
def so3_log9(R: Any) -> tuple[float, float, float]:
    """Log(R) of a 9-tuple, ``|phi| <= pi``, through the unit quaternion: ``so3_log``'s route
    (well conditioned at every angle, unlike the arccos of the trace)."""
    tr = R[0] + R[4] + R[8]
    m0 = 1.0 + 2.0 * R[0] - tr
    m1 = 1.0 + 2.0 * R[4] - tr
    m2 = 1.0 + 2.0 * R[8] - tr
    m3 = 1.0 + tr
    ii, mi = 0, m0
    if m1 > mi:
        ii, mi = 1, m1
    if m2 > mi:
        ii, mi = 2, m2
    if m3 > mi:
        ii, mi = 3, m3
    d = math.sqrt(max(mi, 1e-300))
    if ii == 3:
        q0, q1, q2, q3 = (R[7] - R[5]) / d, (R[2] - R[6]) / d, (R[3] - R[1]) / d, d
    elif ii == 0:
        q0, q1, q2, q3 = d, (R[1] + R[3]) / d, (R[2] + R[6]) / d, (R[7] - R[5]) / d
    elif ii == 1:
        q0, q1, q2, q3 = (R[1] + R[3]) / d, d, (R[5] + R[7]) / d, (R[2] - R[6]) / d
    else:
        q0, q1, q2, q3 = (R[2] + R[6]) / d, (R[5] + R[7]) / d, d, (R[3] - R[1]) / d
    nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    sg = -1.0 if q3 < 0.0 else 1.0
    q0 = sg * (q0 / nq)
    q1 = sg * (q1 / nq)
    q2 = sg * (q2 / nq)
    q3 = sg * (q3 / nq)
    sv = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    th = 2.0 * math.atan2(sv, q3)
    k = 2.0 if sv < 1e-12 else th / sv
    return k * q0, k * q1, k * q2


@_inline_nonrt
def _ins3_biases(p: np.ndarray, x: np.ndarray) -> Any:
    """(b_a, b_g) of an Inertial3D state (zeros without bias states, ``p[7] = 0``)."""
    if p[7] > 0.0:
        return (x[9], x[10], x[11]), (x[12], x[13], x[14])
    return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)


@_nonrt
def _ins3_terms(p: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float) -> Any:
    """The pieces of ``Inertial3D.f`` shared by f, F and Q: R = Exp(phi), delta, Exp(delta/2),
    Exp(delta), the mid-interval attitude Rm, the bias-corrected specific force w, the
    world-frame acceleration a and phi' = Log(R Exp(delta))."""
    ba, bg = _ins3_biases(p, x)
    R = _so3_exp(x[6], x[7], x[8])
    d0 = (u[3] - bg[0]) * dt
    d1 = (u[4] - bg[1]) * dt
    d2 = (u[5] - bg[2]) * dt
    Eh = _so3_exp(0.5 * d0, 0.5 * d1, 0.5 * d2)
    Ed = _so3_exp(d0, d1, d2)
    Rm = _m33(R, Eh)
    w0, w1, w2 = u[0] - ba[0], u[1] - ba[1], u[2] - ba[2]
    a0 = Rm[0] * w0 + Rm[1] * w1 + Rm[2] * w2
    a1 = Rm[3] * w0 + Rm[4] * w1 + Rm[5] * w2
    a2 = Rm[6] * w0 + Rm[7] * w1 + Rm[8] * w2 - p[6]
    phi2 = so3_log9(_m33(R, Ed))
    return R, (d0, d1, d2), Eh, Ed, Rm, (w0, w1, w2), (a0, a1, a2), phi2


@_nonrt
def _ins3_f(p: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray) -> None:
    """out[:9] = ``Inertial3D.f`` (either error_state: the nominal state's propagation); the
    caller copied the other states."""
    _, _, _, _, _, _, a, phi2 = _ins3_terms(p, x, u, dt)
    h2 = 0.5 * dt * dt
    for i in range(3):
        out[i] = x[i] + x[3 + i] * dt + h2 * a[i]
        out[3 + i] = x[3 + i] + a[i] * dt
        out[6 + i] = phi2[i]


@_nonrt
def _ins3_F(p: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray) -> None:
    """The base blocks of ``Inertial3D.F`` into ``out``, which the caller set to the identity:
    over the rotation vector, or (``p[8] > 0``, error_state=True) over the local attitude
    error (``-R [w_m]x``, ``Exp(delta)^T``, ``-dt J_r(delta)``)."""
    R, d, Eh, Ed, Rm, w, _, phi2 = _ins3_terms(p, x, u, dt)
    wm = (
        Eh[0] * w[0] + Eh[1] * w[1] + Eh[2] * w[2],
        Eh[3] * w[0] + Eh[4] * w[1] + Eh[5] * w[2],
        Eh[6] * w[0] + Eh[7] * w[1] + Eh[8] * w[2],
    )
    local = p[8] > 0.0
    RK = _m33(R, _skew33(wm[0], wm[1], wm[2]))
    if local:
        A = RK  # -(dA / dtheta)
        Fpp = _t33(Ed)
        Jinv2 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    else:
        Jphi = _so3_jr(x[6], x[7], x[8])
        A = _m33(RK, Jphi)  # -(dA / dphi)
        Jinv2 = _so3_jr_inv(phi2[0], phi2[1], phi2[2])
        Fpp = _m33(_m33(Jinv2, _t33(Ed)), Jphi)
    h2 = 0.5 * dt * dt
    for i in range(3):
        out[i, 3 + i] = dt
        for j in range(3):
            out[i, 6 + j] = h2 * -A[3 * i + j]
            out[3 + i, 6 + j] = dt * -A[3 * i + j]
            out[6 + i, 6 + j] = Fpp[3 * i + j]
    if p[7] > 0.0:
        Abg = _m33(_m33(Rm, _skew33(w[0], w[1], w[2])), _so3_jr(0.5 * d[0], 0.5 * d[1], 0.5 * d[2]))
        Jd = _so3_jr(d[0], d[1], d[2])
        Fbg = Jd if local else _m33(Jinv2, Jd)
        hdt = 0.5 * dt
        for i in range(3):
            for j in range(3):
                out[i, 9 + j] = -h2 * Rm[3 * i + j]
                out[3 + i, 9 + j] = -dt * Rm[3 * i + j]
                out[i, 12 + j] = h2 * (hdt * Abg[3 * i + j])
                out[3 + i, 12 + j] = dt * (hdt * Abg[3 * i + j])
                out[6 + i, 12 + j] = -dt * Fbg[3 * i + j]


@_nonrt
def _ins3_Q(p: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray) -> None:
    """The base blocks of ``Inertial3D.Q`` into ``out``, which the caller zeroed (the gyro
    noise map ``J_r^-1(phi') J_r(delta)``, or ``J_r(delta)`` with ``p[8] > 0``)."""
    _, d, _, _, _, _, _, phi2 = _ins3_terms(p, x, u, dt)
    Jd = _so3_jr(d[0], d[1], d[2])
    G = Jd if p[8] > 0.0 else _m33(_so3_jr_inv(phi2[0], phi2[1], phi2[2]), Jd)
    sa2 = p[2] * p[2]
    qg = p[3] * p[3] * dt
    for i in range(3):
        out[i, i] = sa2 * dt**3 / 3.0
        out[i, 3 + i] = sa2 * dt**2 / 2.0
        out[3 + i, i] = sa2 * dt**2 / 2.0
        out[3 + i, 3 + i] = sa2 * dt
        for j in range(3):
            out[6 + i, 6 + j] = qg * (
                G[3 * i] * G[3 * j] + G[3 * i + 1] * G[3 * j + 1] + G[3 * i + 2] * G[3 * j + 2]
            )
    if p[7] > 0.0:
        for i in range(3):
            out[9 + i, 9 + i] = p[4] * p[4] * dt
            out[12 + i, 12 + i] = p[5] * p[5] * dt


# --------------------------------------------------------------------------------------------
# motion kinds
# --------------------------------------------------------------------------------------------


@_nonrt
def _inertial_terms(psi: float, ax: float, ay: float, gz: float, dt: float):  # type: ignore[no-untyped-def]
    a1 = psi + 0.5 * gz * dt
    a2 = psi + gz * dt / 3.0
    c, s = math.cos(a1), math.sin(a1)
    cp, sp = math.cos(a2), math.sin(a2)
    return c * ax - s * ay, s * ax + c * ay, c, s, cp * ax - sp * ay, sp * ax + cp * ay, cp, sp


@_nonrt
def _inertial_controls(kind: int, x: np.ndarray, u: np.ndarray) -> tuple[float, float, float]:
    if kind == MOTION_INERTIAL_BIAS:
        return u[0] - x[5], u[1] - x[6], u[2] - x[7]
    return u[0], u[1], u[2]


@_nonrt
def motion_f(
    kind: int, p: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray
) -> None:
    """out = f(x, u, dt) for the motion kind (see the module docstring)."""
    n = x.shape[0]
    for i in range(n):
        out[i] = x[i]
    if kind == MOTION_CONSTANT_VELOCITY:
        d = int(p[2])
        for i in range(d):
            out[i] = x[i] + x[d + i] * dt + u[i] * (0.5 * dt * dt)
            out[d + i] = x[d + i] + u[i] * dt
    elif kind == MOTION_RANDOM_WALK:
        d = int(p[2])
        for i in range(d):
            out[i] = x[i] + u[i] * dt
    elif kind == MOTION_UNICYCLE:
        v = p[2] * u[0] + p[3] * u[1]
        w = p[4] * u[0] + p[5] * u[1]
        th = x[2]
        S, C, _, _ = arc_terms(w * dt)
        ct, st = math.cos(th), math.sin(th)
        out[0] = x[0] + v * dt * (ct * S - st * C)
        out[1] = x[1] + v * dt * (st * S + ct * C)
        out[2] = wrap_angle(th + w * dt)
    elif kind == MOTION_CONSTANT_TURN_RATE:
        th, v, w = x[2], x[3], x[4]
        S, C, _, _ = arc_terms(w * dt)
        ct, st = math.cos(th), math.sin(th)
        out[0] = x[0] + v * dt * (ct * S - st * C)
        out[1] = x[1] + v * dt * (st * S + ct * C)
        out[2] = wrap_angle(th + w * dt)
    elif kind in (MOTION_INERTIAL, MOTION_INERTIAL_BIAS):
        ax, ay, gz = _inertial_controls(kind, x, u)
        psi = x[4]
        awx, awy, _, _, apx, apy, _, _ = _inertial_terms(psi, ax, ay, gz, dt)
        out[0] = x[0] + (x[2] * dt + 0.5 * apx * dt**2)
        out[1] = x[1] + (x[3] * dt + 0.5 * apy * dt**2)
        out[2] = x[2] + awx * dt
        out[3] = x[3] + awy * dt
        out[4] = wrap_angle(psi + gz * dt)
    elif kind == MOTION_INERTIAL3D:
        _ins3_f(p, x, u, dt, out)
    elif kind == MOTION_LINEAR:
        nb = int(p[0])
        k = int(p[2])
        b0 = 3 + 2 * nb * nb
        for i in range(nb):
            s = 0.0
            for j in range(nb):
                s += p[3 + i * nb + j] * x[j]
            if k > 0:
                bu = 0.0
                for j in range(k):
                    bu += p[b0 + i * k + j] * u[j]
                s += bu
            out[i] = s


@_nonrt
def motion_F(
    kind: int, p: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray
) -> None:
    """out = df/dx at x (n, n)."""
    n = x.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
        out[i, i] = 1.0
    if kind == MOTION_CONSTANT_VELOCITY:
        d = int(p[2])
        for i in range(d):
            out[i, d + i] = dt
    elif kind == MOTION_UNICYCLE:
        v = p[2] * u[0] + p[3] * u[1]
        w = p[4] * u[0] + p[5] * u[1]
        S, C, _, _ = arc_terms(w * dt)
        ct, st = math.cos(x[2]), math.sin(x[2])
        out[0, 2] = -(v * dt * (st * S + ct * C))
        out[1, 2] = v * dt * (ct * S - st * C)
    elif kind == MOTION_CONSTANT_TURN_RATE:
        th, v, w = x[2], x[3], x[4]
        S, C, dS, dC = arc_terms(w * dt)
        ct, st = math.cos(th), math.sin(th)
        out[0, 2] = -v * dt * (st * S + ct * C)
        out[1, 2] = v * dt * (ct * S - st * C)
        out[0, 3] = dt * (ct * S - st * C)
        out[1, 3] = dt * (st * S + ct * C)
        out[0, 4] = v * dt * dt * (ct * dS - st * dC)
        out[1, 4] = v * dt * dt * (st * dS + ct * dC)
        out[2, 4] = dt
    elif kind in (MOTION_INERTIAL, MOTION_INERTIAL_BIAS):
        ax, ay, gz = _inertial_controls(kind, x, u)
        awx, awy, _, _, apx, apy, _, _ = _inertial_terms(x[4], ax, ay, gz, dt)
        out[0, 2] = dt
        out[1, 3] = dt
        out[0, 4] = -0.5 * dt**2 * apy
        out[1, 4] = 0.5 * dt**2 * apx
        out[2, 4] = -dt * awy
        out[3, 4] = dt * awx
        if kind == MOTION_INERTIAL_BIAS:
            # G goes into the block F[:5, 5:8] directly, then is scaled by -dt
            ax, ay, gz = _inertial_controls(kind, x, u)
            awx, awy, c, s, apx, apy, cp, sp = _inertial_terms(x[4], ax, ay, gz, dt)
            h = 0.5 * dt
            g = (
                (h * cp, -h * sp, -h * dt / 3.0 * apy),
                (h * sp, h * cp, h * dt / 3.0 * apx),
                (c, -s, -h * awy),
                (s, c, h * awx),
                (0.0, 0.0, 1.0),
            )
            for i in range(5):
                for j in range(3):
                    out[i, 5 + j] = -dt * g[i][j]
    elif kind == MOTION_INERTIAL3D:
        _ins3_F(p, x, u, dt, out)
    elif kind == MOTION_LINEAR:
        nb = int(p[0])
        for i in range(nb):
            for j in range(nb):
                out[i, j] = p[3 + i * nb + j]


@_nonrt
def motion_Q(
    kind: int, p: np.ndarray, x: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray
) -> None:
    """out = Q(x, u, dt) (n, n)."""
    n = x.shape[0]
    nb = int(p[0])
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
    for i in range(nb, n):
        out[i, i] = p[1] * dt
    if kind == MOTION_CONSTANT_VELOCITY:
        d = int(p[2])
        for i in range(d):
            q = p[3 + i]
            out[i, i] = q * dt**3 / 3.0
            out[i, d + i] = q * dt**2 / 2.0
            out[d + i, i] = q * dt**2 / 2.0
            out[d + i, d + i] = q * dt
    elif kind == MOTION_RANDOM_WALK:
        d = int(p[2])
        for i in range(d):
            out[i, i] = p[3] ** 2 * dt
    elif kind == MOTION_UNICYCLE:
        v = p[2] * u[0] + p[3] * u[1]
        w = p[4] * u[0] + p[5] * u[1]
        S, C, dS, dC = arc_terms(w * dt)
        ct, st = math.cos(x[2]), math.sin(x[2])
        # G = df/du / dt (3, 2), rows x, y, yaw; columns v, omega
        gu = (
            (ct * S - st * C, v * dt * (ct * dS - st * dC)),
            (st * S + ct * C, v * dt * (st * dS + ct * dC)),
            (0.0, 1.0),
        )
        # Sc = M diag(sigma_u^2) M^T
        s0, s1 = p[6] ** 2, p[7] ** 2
        c00 = p[2] * s0 * p[2] + p[3] * s1 * p[3]
        c01 = p[2] * s0 * p[4] + p[3] * s1 * p[5]
        c11 = p[4] * s0 * p[4] + p[5] * s1 * p[5]
        for i in range(3):
            for j in range(3):
                gi0, gi1 = gu[i][0], gu[i][1]
                gj0, gj1 = gu[j][0], gu[j][1]
                t0 = c00 * gj0 + c01 * gj1
                t1 = c01 * gj0 + c11 * gj1
                out[i, j] = dt * (gi0 * t0 + gi1 * t1)
        sp2 = p[8] ** 2 * dt
        out[0, 0] += sp2
        out[1, 1] += sp2
    elif kind == MOTION_CONSTANT_TURN_RATE:
        th = x[2]
        ct, st = math.cos(th), math.sin(th)
        qa, qw = p[2], p[3]
        d3, d2 = dt**3 / 3.0, dt**2 / 2.0
        out[0, 0] = qa * d3 * ct * ct
        out[0, 1] = qa * d3 * ct * st
        out[1, 0] = out[0, 1]
        out[1, 1] = qa * d3 * st * st
        out[0, 3] = qa * d2 * ct
        out[3, 0] = out[0, 3]
        out[1, 3] = qa * d2 * st
        out[3, 1] = out[1, 3]
        out[3, 3] = qa * dt
        out[2, 2] = qw * d3
        out[2, 4] = qw * d2
        out[4, 2] = out[2, 4]
        out[4, 4] = qw * dt
        out[0, 0] += p[4] ** 2 * dt
        out[1, 1] += p[4] ** 2 * dt
    elif kind in (MOTION_INERTIAL, MOTION_INERTIAL_BIAS):
        ax, ay, gz = _inertial_controls(kind, x, u)
        awx, awy, c, s, apx, apy, cp, sp = _inertial_terms(x[4], ax, ay, gz, dt)
        h = 0.5 * dt
        g = (
            (h * cp, -h * sp, -h * dt / 3.0 * apy),
            (h * sp, h * cp, h * dt / 3.0 * apx),
            (c, -s, -h * awy),
            (s, c, h * awx),
            (0.0, 0.0, 1.0),
        )
        for i in range(5):
            for j in range(5):
                acc = 0.0
                for a in range(3):
                    acc += g[i][a] * p[2 + a] * g[j][a]
                out[i, j] = dt * acc
        if kind == MOTION_INERTIAL_BIAS:
            for a in range(3):
                out[5 + a, 5 + a] = p[5 + a] * dt
    elif kind == MOTION_INERTIAL3D:
        _ins3_Q(p, x, u, dt, out)
    elif kind == MOTION_LINEAR:
        nb = int(p[0])
        q0 = 3 + nb * nb
        for i in range(nb):
            for j in range(nb):
                out[i, j] = p[q0 + i * nb + j]


# --------------------------------------------------------------------------------------------
# sensor kinds
# --------------------------------------------------------------------------------------------


@_nonrt
def _anchor_diff(
    x: np.ndarray, a0: float, a1: float, a2: float, alen: int, dims: int, th: float
) -> tuple[float, float, float, float]:
    """p - a as (dx, dy, dz, |p - a|); dz = 0 for a 2-D pair, tag_height - a_z for a 2-D
    position with a 3-D anchor (as ``roboloc.models.sensors._diff``)."""
    dx = x[0] - a0
    dy = x[1] - a1
    dz = 0.0
    if alen == dims:
        if dims == 3:
            dz = x[2] - a2
    else:
        dz = th - a2
    return dx, dy, dz, math.sqrt(dx * dx + dy * dy + dz * dz)


@_nonrt
def sensor_h(kind: int, p: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out[:m] = h(x) for the sensor kind (see the module docstring)."""
    if kind == SENSOR_RANGE:
        d = _anchor_diff(x, p[0], p[1], p[2], int(p[3]), int(p[4]), p[5])[3]
        out[0] = d + p[6]
        bi = int(p[7])
        if bi >= 0:
            out[0] = out[0] + x[bi]
    elif kind == SENSOR_TDOA:
        alen, dims, th = int(p[6]), int(p[7]), p[8]
        da = _anchor_diff(x, p[0], p[1], p[2], alen, dims, th)[3]
        db = _anchor_diff(x, p[3], p[4], p[5], alen, dims, th)[3]
        out[0] = (db - da) + p[9]
        bi = int(p[10])
        if bi >= 0:
            out[0] = out[0] + x[bi]
    elif kind == SENSOR_POSITION:
        for i in range(int(p[0])):
            out[i] = x[i]
    elif kind == SENSOR_STATE_ENTRY:
        out[0] = x[int(p[0])] + p[1]
    elif kind == SENSOR_WHEEL:
        out[0] = x[int(p[0])] + p[2]
        out[1] = x[int(p[1])] + p[3]
    elif kind == SENSOR_RSSI:
        d = _anchor_diff(x, p[0], p[1], p[2], int(p[3]), int(p[4]), p[5])[3]
        dd = max(d, p[9])
        out[0] = (p[6] - 10.0 * p[7] * math.log10(dd / p[8])) + p[10]
    elif kind == SENSOR_LINEAR:
        m, nn = int(p[0]), int(p[1])
        for i in range(m):
            s = 0.0
            for j in range(nn):
                s += p[2 + i * nn + j] * x[j]
            out[i] = s


@_nonrt
def sensor_H(kind: int, p: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out[:m, :n] = dh/dx at x."""
    n = x.shape[0]
    for i in range(out.shape[0]):
        for j in range(n):
            out[i, j] = 0.0
    if kind == SENSOR_RANGE:
        dims = int(p[4])
        dx, dy, dz, d = _anchor_diff(x, p[0], p[1], p[2], int(p[3]), dims, p[5])
        dn = max(d, _RANGE_EPS)
        out[0, 0] = dx / dn
        out[0, 1] = dy / dn
        if dims == 3:
            out[0, 2] = dz / dn
        bi = int(p[7])
        if bi >= 0:
            out[0, bi] = 1.0
    elif kind == SENSOR_TDOA:
        alen, dims, th = int(p[6]), int(p[7]), p[8]
        ax, ay, az, da = _anchor_diff(x, p[0], p[1], p[2], alen, dims, th)
        bx, by, bz, db = _anchor_diff(x, p[3], p[4], p[5], alen, dims, th)
        dna = max(da, _RANGE_EPS)
        dnb = max(db, _RANGE_EPS)
        out[0, 0] = bx / dnb - ax / dna
        out[0, 1] = by / dnb - ay / dna
        if dims == 3:
            out[0, 2] = bz / dnb - az / dna
        bi = int(p[10])
        if bi >= 0:
            out[0, bi] = 1.0
    elif kind == SENSOR_POSITION:
        for i in range(int(p[0])):
            out[i, i] = 1.0
    elif kind == SENSOR_STATE_ENTRY:
        out[0, int(p[0])] = 1.0
    elif kind == SENSOR_WHEEL:
        out[0, int(p[0])] = 1.0
        out[1, int(p[1])] = 1.0
    elif kind == SENSOR_RSSI:
        dims = int(p[4])
        dx, dy, dz, d = _anchor_diff(x, p[0], p[1], p[2], int(p[3]), dims, p[5])
        if d >= p[9]:
            c = -10.0 * p[7] / (_LN10 * d**2)
            out[0, 0] = c * dx
            out[0, 1] = c * dy
            if dims == 3:
                out[0, 2] = c * dz
    elif kind == SENSOR_LINEAR:
        m, nn = int(p[0]), int(p[1])
        for i in range(m):
            for j in range(nn):
                out[i, j] = p[2 + i * nn + j]
