"""Trajectory readers (TUM, CSV, estimate, log), the TUM writer, evo's association rule and the
RPE against hand computations and brute force."""

from __future__ import annotations

import os

import numpy as np
import pytest

from roboloc.errors import ConfigError, DataError, TimeOrderError
from roboloc.eval.association import match_nearest
from roboloc.eval.rpe import Delta, parse_delta, relative_pose_error, rpe_pairs
from roboloc.eval.trajectory import (
    Trajectory,
    detect_kind,
    quat_from_yaw,
    read_trajectory,
    rotations,
    write_tum,
)


def test_tum_round_trip_is_bit_exact_and_0644(tmp_path):
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.01, 0.1, 50))
    p = rng.normal(size=(50, 3))
    q = quat_from_yaw(rng.uniform(-3, 3, 50))
    out = write_tum(Trajectory(t, p, q), tmp_path / "a.tum")
    assert (os.stat(out).st_mode & 0o777) == 0o644
    back = read_trajectory(out)
    assert back.kind == "tum" and back.dims == 3
    np.testing.assert_array_equal(back.t, t)
    np.testing.assert_array_equal(back.position, p)
    np.testing.assert_array_equal(back.quat, q)
    # 2-D without heading: z = 0 and the identity quaternion, as evo expects; read back 2-D
    out2 = write_tum(Trajectory(t, p[:, :2]), tmp_path / "b.tum")
    rows = np.loadtxt(out2)
    np.testing.assert_array_equal(rows[:, 3], 0.0)
    np.testing.assert_array_equal(rows[:, 4:], np.tile([0, 0, 0, 1.0], (50, 1)))
    assert read_trajectory(out2).dims == 2


def test_csv_columns_aliases_yaw_and_quaternion(tmp_path):
    f = tmp_path / "a.csv"
    f.write_text("Time,X,Y,yaw\n0,1,2,0.5\n0.1,1.5,2.5,-0.5\n")
    tr = read_trajectory(f)
    assert tr.kind == "csv" and tr.dims == 2
    np.testing.assert_array_equal(tr.position, [[1, 2], [1.5, 2.5]])
    R = rotations(tr.quat, 2)
    np.testing.assert_allclose(
        R[0, :2, :2], [[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]]
    )
    g = tmp_path / "b.csv"
    g.write_text("t,x,y,z,qx,qy,qz,qw\n0,1,2,3,0,0,0,1\n1,1,2,3,0,0,1,0\n")
    tr = read_trajectory(g)
    assert tr.dims == 3
    np.testing.assert_allclose(rotations(tr.quat, 2)[1], np.diag([-1.0, -1.0, 1.0]), atol=1e-15)


@pytest.mark.parametrize(
    "name, text, match",
    [
        ("u.csv", "t,x,y,speed\n0,1,2,3\n", r"u\.csv: unknown column 'speed'"),
        ("m.csv", "t,x\n0,1\n", r"m\.csv: missing column 'y'"),
        ("r.csv", "t,x,y\n0,1,2\n1,a,2\n", r"r\.csv row 3: not a number"),
        ("n.csv", "t,x,y\n0,1,2\n1,2\n", r"n\.csv row 3: 2 values for 3 columns"),
        ("q.csv", "t,x,y,qx,qy\n0,1,2,0,0\n", r"q\.csv: a quaternion needs all of"),
        ("e.csv", "", r"e\.csv: empty CSV file"),
        ("inf.csv", "t,x,y\n0,1,2\n1,inf,2\n", r"inf\.csv row 3: a value is not finite"),
        ("a.tum", "0 1 2 3 0 0 0 1\n1 1 2\n", r"a\.tum line 2: expected 8 values"),
        ("b.tum", "# only a comment\n", r"b\.tum: no trajectory rows"),
        ("c.txt", "0 1 2 3 0 0 0 0\n", r"c\.txt line 1: quaternion .* is zero"),
    ],
)
def test_bad_files_are_one_line_errors_naming_file_and_row(tmp_path, name, text, match):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(DataError, match=match) as exc:
        read_trajectory(f)
    assert "\n" not in str(exc.value)


def test_unsorted_unreadable_and_missing(tmp_path):
    f = tmp_path / "s.tum"
    f.write_text("# t x y z qx qy qz qw\n1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(TimeOrderError, match=r"s\.tum line 3: t=0.5 s does not follow"):
        read_trajectory(f)
    b = tmp_path / "bin.tum"
    b.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(DataError, match=r"bin\.tum: cannot read the file"):
        read_trajectory(b)
    with pytest.raises(DataError, match=r"nope\.tum: no such file or folder"):
        read_trajectory(tmp_path / "nope.tum")
    (tmp_path / "dir").mkdir()
    with pytest.raises(DataError, match="neither a roboloc estimate"):
        detect_kind(tmp_path / "dir")


def test_match_nearest_equals_evo_matching_time_indices():
    sync = pytest.importorskip("evo.core.sync")
    rng = np.random.default_rng(1)
    for _ in range(300):
        a = np.unique(np.round(np.sort(rng.uniform(0, 10, rng.integers(2, 60))), 2))
        b = np.unique(np.round(np.sort(rng.uniform(-1, 11, rng.integers(2, 60))), 2))
        md = float(rng.choice([0.0, 0.01, 0.05, 0.3]))
        try:
            ie, ir = match_nearest(a, b, md)
        except DataError:
            ie = ir = np.zeros(0, dtype=np.int64)
        if a.size <= b.size:
            i1, i2 = sync.matching_time_indices(a, b, md)
            assert (list(ie), list(ir)) == (i1, i2)
        else:
            i1, i2 = sync.matching_time_indices(b, a, md)
            assert (list(ir), list(ie)) == (i1, i2)
    with pytest.raises(DataError, match=r"--t-max-diff 0.001 s: .* --t-offset"):
        match_nearest([0.0, 1.0], [5.0, 6.0], 0.001)
    with pytest.raises(ConfigError, match="--t-max-diff"):
        match_nearest([0.0], [0.0], -1.0)


def test_parse_delta():
    assert parse_delta("1m") == Delta(1.0, "m")
    assert parse_delta("0.5s") == Delta(0.5, "s")
    assert parse_delta("2") == Delta(2.0, "m")
    assert parse_delta(" 1.5 S ") == Delta(1.5, "s")
    for bad in ("-1m", "0s", "1km", "abc", "1.5f"):
        with pytest.raises(ConfigError, match="--delta"):
            parse_delta(bad)


def test_rpe_pairs_by_path_and_time_by_hand():
    t = np.arange(6) * 0.1
    p = np.array([[0, 0], [0.4, 0], [0.8, 0], [1.2, 0], [1.6, 0], [2.0, 0.0]])
    # path 0.4, 0.8 -> no, 1.2 >= 1 at step 3; then from 3: 0.4, 0.8 -> end
    np.testing.assert_array_equal(rpe_pairs(t, p, Delta(1.0, "m")), [[0, 3]])
    np.testing.assert_array_equal(rpe_pairs(t, p, Delta(0.2, "s")), [[0, 2], [2, 4]])
    np.testing.assert_array_equal(rpe_pairs(t, p, Delta(2, "f")), [[0, 2], [2, 4]])
    assert rpe_pairs(t, p, Delta(5.0, "m")).shape == (0, 2)


def test_rpe_brute_force_se3_and_world_frame():
    """E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with explicit 4x4 matrices."""
    rng = np.random.default_rng(3)
    n = 40
    t = np.arange(n) * 0.1
    q = np.cumsum(rng.normal(0.1, 0.05, (n, 3)), axis=0)
    p = q + 0.05 * rng.normal(size=(n, 3))
    yq = rng.uniform(-3, 3, n)
    yp = yq + 0.1 * rng.normal(size=n)
    Qq, Qp = quat_from_yaw(yq), quat_from_yaw(yp)
    res = relative_pose_error(t, q, p, Delta(0.5, "s"), ref_quat=Qq, est_quat=Qp)
    assert not isinstance(res, str)

    def se3(R, x):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, x
        return T

    RQ, RP = rotations(Qq, n), rotations(Qp, n)
    tr, ang = [], []
    for i, j in res.pairs:
        A = np.linalg.inv(se3(RQ[i], q[i])) @ se3(RQ[j], q[j])
        B = np.linalg.inv(se3(RP[i], p[i])) @ se3(RP[j], p[j])
        E = np.linalg.inv(A) @ B
        tr.append(np.linalg.norm(E[:3, 3]))
        ang.append(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
    np.testing.assert_allclose(res.trans, tr, rtol=1e-10)
    np.testing.assert_allclose(res.rot_deg, ang, rtol=1e-6, atol=1e-6)
    # without headings: differences of world-frame displacements
    w = relative_pose_error(t, q, p, Delta(0.5, "s"))
    assert not isinstance(w, str) and w.rot_deg is None
    i, j = w.pairs.T
    np.testing.assert_allclose(w.trans, np.linalg.norm((p[j] - p[i]) - (q[j] - q[i]), axis=1))
    assert isinstance(relative_pose_error(t, q, p, Delta(1e3, "m")), str)
