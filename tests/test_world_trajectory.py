"""World geometry (line of sight against brute-force oracles) and trajectories (decision points,
speeds, polar radius, IMU signals integrating back to the path, finite-difference checks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from roboloc.errors import ConfigError, ShapeError
from roboloc.sim import (
    GRAVITY,
    PAPER_LAB_SIZE,
    Obstacle,
    Room,
    SpeedProfile,
    World,
    polar_pattern,
    segment_hits_box,
    segment_hits_wall,
    smooth_random,
    straight_line,
    waypoints,
)

# ------------------------------------------------------------------------------- oracles


def _box_oracle(
    p: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int = 4001
) -> tuple[bool, float]:
    """Dense sampling of the segment: (any sample inside the box, min distance to the box)."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    pts = p + s * (q - p)
    d = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    dist = np.linalg.norm(d, axis=1)
    return bool(np.any(dist == 0.0)), float(dist.min())


def test_segment_box_matches_dense_sampling() -> None:
    rng = np.random.default_rng(0)
    agree = 0
    for _ in range(400):
        lo = rng.uniform(-1, 1, 3)
        hi = lo + rng.uniform(0.1, 1.0, 3)
        p = rng.uniform(-2, 2, 3)
        q = rng.uniform(-2, 2, 3)
        hit = bool(segment_hits_box(p, q, lo, hi))
        inside, dist = _box_oracle(p, q, lo, hi)
        if inside:
            assert hit
            agree += 1
        elif dist > 1e-3:
            assert not hit
            agree += 1
    assert agree > 380  # only a few near-grazing cases are skipped


def test_segment_wall_closed_form_and_rotation_invariance() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        c, y0, y1, z0, z1 = 0.3, -0.5, 0.8, 0.2, 2.0
        p = rng.uniform(-2, 2, 3)
        q = rng.uniform(-2, 2, 3)
        # independent closed form for the wall x = c between y0..y1, z0..z1
        dx = q[0] - p[0]
        s = (c - p[0]) / dx
        y, z = p[1] + s * (q[1] - p[1]), p[2] + s * (q[2] - p[2])
        expect = 0 <= s <= 1 and y0 <= y <= y1 and z0 <= z <= z1
        got = bool(segment_hits_wall(p, q, [c, y0], [c, y1], z0, z1))
        assert got == expect
        # rotate the whole scene about z: the answer must not change
        a = rng.uniform(0, 2 * np.pi)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        w0 = (R @ [c, y0, 0])[:2]
        w1 = (R @ [c, y1, 0])[:2]
        assert bool(segment_hits_wall(R @ p, R @ q, w0, w1, z0, z1)) == expect


def test_line_of_sight_is_vectorised_and_sums_biases() -> None:
    room = Room("r", np.array([0.0, 0.0]), np.array([10.0, 10.0]))
    box = Obstacle.box([4, 4, 0], [6, 6, 3], nlos_bias=0.2, name="pillar")
    wall = Obstacle.wall([2, 0], [2, 10], z_min=0, z_max=1.0, nlos_bias=0.1)
    w = World(rooms=(room,), obstacles=(box, wall))
    anchor = np.array([9.0, 9.0, 2.0])
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(0, 10, 500), rng.uniform(0, 10, 500), np.full(500, 0.3)])
    los = w.line_of_sight(p, anchor)
    assert los.shape == (500,)
    each = np.array([bool(w.line_of_sight(pi, anchor)) for pi in p])
    assert np.array_equal(los, each)
    ob = np.array([_box_oracle(pi, anchor, box.a, box.b)[0] for pi in p])
    bias = w.nlos_bias(p, anchor)
    # the wall spans z 0..1 only; links rise from 0.3 m to 2 m, so check its part independently
    s = (2.0 - p[:, 0]) / (anchor[0] - p[:, 0])
    zc = p[:, 2] + s * (anchor[2] - p[:, 2])
    wl = (s >= 0) & (s <= 1) & (zc <= 1.0)
    np.testing.assert_allclose(bias, 0.2 * ob + 0.1 * wl)
    assert np.array_equal(los, ~(ob | wl))
    assert 50 < np.sum(~los) < 450  # the test covers both cases


def test_paper_lab_geometry() -> None:
    w = World.paper_lab()
    lx, ly = PAPER_LAB_SIZE
    assert (lx, ly) == (8.692, 5.866)
    a = w.anchor_positions()
    # one anchor in the middle of each wall
    walls = {(lx / 2, 0.0), (lx, ly / 2), (lx / 2, ly), (0.0, ly / 2)}
    assert {(round(x, 9), round(y, 9)) for x, y in a[:, :2]} == {
        (round(x, 9), round(y, 9)) for x, y in walls
    }
    assert np.all(a[:, 2] == 2.0)
    c = np.array([lx / 2, ly / 2])
    r = [np.linalg.norm(m.position[:2] - c) for m in w.markers]
    assert r[0] == 0.0 and np.allclose(r[1:], 0.5) and len(r) == 9
    assert np.all(w.line_of_sight(np.array([[1.0, 1.0, 0.3]]), "A1"))


def test_world_rejects_bad_items() -> None:
    room = Room("r", np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    with pytest.raises(ConfigError, match="min_xy < max_xy"):
        Room("bad", np.array([1.0, 0.0]), np.array([0.0, 1.0]))
    with pytest.raises(ConfigError, match="nlos_bias"):
        Obstacle.box([0, 0, 0], [1, 1, 1], nlos_bias=-1.0)
    with pytest.raises(ShapeError):
        Obstacle.box([0, 0], [1, 1])
    from roboloc.sim import Anchor

    with pytest.raises(ConfigError, match="duplicate"):
        World(rooms=(room,), anchors=(Anchor("A", np.zeros(3)), Anchor("A", np.ones(3))))


# --------------------------------------------------------------------------- trajectories


def _imu_back(tr, p0, v0, yaw0):  # type: ignore[no-untyped-def]
    """Integrate the ideal IMU signals (trapezoid) back to yaw, velocity and position."""
    yaw = yaw0 + cumulative_trapezoid(tr.angular_rate[:, 2], tr.t, initial=0.0)
    c, s = np.cos(yaw), np.sin(yaw)
    f = tr.specific_force
    a = np.column_stack([c * f[:, 0] - s * f[:, 1], s * f[:, 0] + c * f[:, 1], f[:, 2] - GRAVITY])
    v = v0 + cumulative_trapezoid(a, tr.t, axis=0, initial=0.0)
    p = p0 + cumulative_trapezoid(v, tr.t, axis=0, initial=0.0)
    return yaw, v, p


def test_speed_profile_closed_form() -> None:
    prof = SpeedProfile(2.0, 1.0, 2.0)
    ta = math.pi / 4
    assert prof.ta == pytest.approx(ta) and prof.tc == pytest.approx(2.0 - ta)
    tau = np.linspace(0, prof.duration, 20001)
    s, v, a = prof(tau)
    assert s[-1] == 2.0 and v[0] == 0.0 and v[-1] == pytest.approx(0.0, abs=1e-12)
    assert v.max() == pytest.approx(1.0) and a.max() == pytest.approx(2.0, rel=1e-6)
    np.testing.assert_allclose(cumulative_trapezoid(v, tau, initial=0), s, atol=1e-7)
    np.testing.assert_allclose(cumulative_trapezoid(a, tau, initial=0), v, atol=1e-7)
    short = SpeedProfile(0.1, 1.0, 2.0)
    assert not short.reaches_speed
    assert short.vp == pytest.approx(math.sqrt(2 * 2.0 * 0.1 / math.pi))


@pytest.mark.parametrize("speed", [0.5, 0.7, 0.9, 1.1, 1.2])
def test_straight_line_speeds(speed: float) -> None:
    tr = straight_line([1.0, 2.0], 0.3, speed, length=4.0, rate=100.0)
    v = np.linalg.norm(tr.velocity, axis=1)
    assert v.max() == pytest.approx(speed, rel=1e-12)
    # the cruise is at the configured speed, along the heading, and y deviation is zero
    cruise = v > speed * (1 - 1e-12)
    assert cruise.sum() > 100
    u = tr.velocity[cruise] / v[cruise, None]
    np.testing.assert_allclose(
        u, np.tile([math.cos(0.3), math.sin(0.3), 0.0], (cruise.sum(), 1)), atol=1e-12
    )
    np.testing.assert_allclose(
        tr.decision_points[-1], [1 + 4 * math.cos(0.3), 2 + 4 * math.sin(0.3), 0.0]
    )
    assert np.abs(tr.position[tr.decision_index] - tr.decision_points).max() < 1e-3


def test_straight_line_duration() -> None:
    tr = straight_line([0.0, 0.0], 0.0, 1.0, duration=5.0, rate=100.0, accel=2.0)
    assert tr.duration == pytest.approx(5.0, abs=0.01 + 1e-12)
    ta = math.pi / 4
    assert tr.decision_points[-1, 0] == pytest.approx(1.0 * (5.0 - ta))
    with pytest.raises(ConfigError, match="exactly one"):
        straight_line([0, 0], 0.0, 1.0, length=1.0, duration=2.0)
    with pytest.raises(ConfigError, match="speed"):
        straight_line([0, 0], 0.0, -1.0, length=1.0)


@pytest.mark.parametrize("speed", [0.5, 1.0])
def test_polar_pattern_decision_points_radius_speed(speed: float) -> None:
    c = np.array([4.346, 2.933])
    tr = polar_pattern(c, 0.5, 8, speed, rate=100.0)
    # planned: centre, then (outer_k, centre) for k = 0..7
    pts = [np.r_[c, 0.0]]
    for k in range(8):
        a = 2 * np.pi * k / 8
        pts += [np.r_[c + 0.5 * np.array([np.cos(a), np.sin(a)]), 0.0], np.r_[c, 0.0]]
    np.testing.assert_allclose(tr.decision_points, np.array(pts), atol=1e-12)
    at = tr.position[tr.decision_index]
    assert np.abs(at - np.array(pts)).max() < 1e-3
    # decision times are grid times and strictly increasing; the robot is at rest there
    assert np.all(np.diff(tr.decision_times) > 0)
    np.testing.assert_allclose(tr.t[tr.decision_index], tr.decision_times)
    assert np.abs(tr.velocity[tr.decision_index]).max() < 1e-9
    r = np.linalg.norm(tr.position[:, :2] - c, axis=1)
    assert r.max() == pytest.approx(0.5, abs=1e-12)
    # radial motion only: velocity parallel to the radius vector
    moving = np.linalg.norm(tr.velocity, axis=1) > 1e-6
    cross = (tr.position[moving, 0] - c[0]) * tr.velocity[moving, 1] - (
        tr.position[moving, 1] - c[1]
    ) * tr.velocity[moving, 0]
    assert np.abs(cross).max() < 1e-9
    assert np.linalg.norm(tr.velocity, axis=1).max() == pytest.approx(speed, rel=1e-12)
    # turns in place: yaw changes only when not translating
    assert np.all(np.abs(tr.yaw_rate[moving]) < 1e-12)
    assert np.abs(tr.yaw_rate).max() > 0.5
    # accelerations exist (the IMU has something to measure), bounded by accel = 4 m/s^2
    amax = np.linalg.norm(tr.acceleration, axis=1).max()
    assert 1.0 < amax <= 4.0 + 1e-9


def test_polar_fast_runs_peak_lower() -> None:
    tr = polar_pattern([0, 0], 0.5, 4, 1.2, rate=100.0, accel=4.0)
    vmax = np.linalg.norm(tr.velocity, axis=1).max()
    # the peak falls between samples: the sampled maximum is within 1e-3 below it
    peak = math.sqrt(2 * 4.0 * 0.5 / math.pi)
    assert peak * (1 - 1e-3) < vmax <= peak < 1.2


@pytest.mark.parametrize(
    "make",
    [
        lambda: polar_pattern([4.0, 3.0, 0.3], 0.5, 8, 1.0, rate=400.0),
        lambda: waypoints([[0, 0, 0.3], [3, 0, 0.3], [3, 2, 0.3], [3, 2, 3.8]], 1.0, rate=400.0),
        lambda: smooth_random([[0, 0], [8, 5]], 20.0, 1.0, 400.0, np.random.default_rng(4), z=0.3),
    ],
    ids=["polar", "waypoints_lift", "smooth_random"],
)
def test_imu_signals_integrate_back_to_the_trajectory(make) -> None:  # type: ignore[no-untyped-def]
    tr = make()
    yaw, v, p = _imu_back(tr, tr.position[0], tr.velocity[0], tr.yaw[0])
    d = (yaw - tr.yaw + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(d).max() < 1e-4
    assert np.abs(v - tr.velocity).max() < 2e-4
    assert np.abs(p - tr.position).max() < 1e-3
    # independent check of the analytic derivatives by finite differences
    vd = np.gradient(tr.position, tr.t, axis=0)
    assert np.abs(vd - tr.velocity)[1:-1].max() < 1e-3
    ad = np.gradient(tr.velocity, tr.t, axis=0)
    assert np.abs(ad - tr.acceleration)[1:-1].max() < 2e-2
    # at rest, the accelerometer reads +g on the body z axis
    assert np.allclose(tr.specific_force[0], [0, 0, GRAVITY])


def test_waypoints_hit_points_and_lift() -> None:
    pts = np.array([[2.0, 2.0, 0.0], [9.5, 3.0, 0.0], [9.5, 3.0, 3.5], [2.0, 4.0, 3.5]])
    tr = waypoints(pts, 0.8, rate=100.0, accel=1.0, dwell=1.0)
    np.testing.assert_allclose(tr.decision_points, pts)
    assert np.abs(tr.position[tr.decision_index] - pts).max() < 1e-3
    assert np.linalg.norm(tr.velocity, axis=1).max() == pytest.approx(0.8, rel=1e-12)
    lift = tr.velocity[:, 2] > 0.1
    assert lift.any()
    assert np.all(np.abs(tr.velocity[lift, :2]) < 1e-12)  # a vertical leg
    assert tr.specific_force[:, 2].max() > GRAVITY + 0.5  # the lift accelerates upwards
    with pytest.raises(ShapeError):
        waypoints([[0.0, 0.0]], 1.0)


def test_smooth_random_bounds_speed_and_determinism() -> None:
    b = [[0.0, 0.0], [8.692, 5.866]]
    tr = smooth_random(b, 40.0, 1.0, 100.0, np.random.default_rng(11), margin=0.3)
    again = smooth_random(b, 40.0, 1.0, 100.0, np.random.default_rng(11), margin=0.3)
    other = smooth_random(b, 40.0, 1.0, 100.0, np.random.default_rng(12), margin=0.3)
    assert np.array_equal(tr.position, again.position)
    assert not np.allclose(tr.position, other.position)
    assert tr.position[:, 0].min() >= 0.3 - 1e-9 and tr.position[:, 0].max() <= 8.392 + 1e-9
    assert tr.position[:, 1].min() >= 0.3 - 1e-9 and tr.position[:, 1].max() <= 5.566 + 1e-9
    v = np.linalg.norm(tr.velocity, axis=1)
    assert v.max() == pytest.approx(1.0, rel=1e-9)
    assert np.mean(np.abs(v - 1.0) < 1e-9) > 0.9  # constant cruise speed
    # arc length driven = speed * (duration - Ta)
    ds = np.linalg.norm(np.diff(tr.position, axis=0), axis=1).sum()
    assert ds == pytest.approx(1.0 * (40.0 - math.pi / 4), rel=1e-4)
    # heading along the tangent
    moving = v > 0.1
    h = np.arctan2(tr.velocity[moving, 1], tr.velocity[moving, 0])
    assert np.abs((h - tr.yaw[moving] + np.pi) % (2 * np.pi) - np.pi).max() < 1e-9


def test_clip_extends_at_rest_and_truncates() -> None:
    tr = straight_line([0, 0], 0.0, 1.0, length=2.0, rate=50.0)
    longer = tr.clip(tr.duration + 3.0)
    assert longer.t.size == tr.t.size + 150
    assert np.all(longer.position[-150:] == tr.position[-1])
    shorter = tr.clip(1.0)
    assert shorter.t.size == 51 and shorter.decision_times.size == 1
