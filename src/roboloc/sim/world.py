"""The simulated environment: rooms and floors, radio anchors, obstacles and QR markers.

A :class:`World` is plain geometry. It answers the one question the simulator needs from it,
whether the straight path between the robot's tag and a radio node is blocked
(:meth:`World.line_of_sight`, vectorised over many tag positions), and how much extra path a
blocked link picks up (:meth:`World.nlos_bias`, the sum of the blocking obstacles' material
biases). :meth:`World.paper_lab` builds the lab of the paper (Section V-D: 8.692 m x 5.866 m,
four UWB anchors, one on each wall; Section VI: QR codes at the decision points of the polar
pattern of Fig. 4 / 7).

Coordinates are metres in a right-handed world frame: x east, y north, z up, origin at a corner
of the floor of the first room.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import ConfigError, ShapeError

__all__ = [
    "PAPER_LAB_ANCHOR_HEIGHT",
    "PAPER_LAB_SIZE",
    "Anchor",
    "Obstacle",
    "QrMarker",
    "Room",
    "World",
    "segment_hits_box",
    "segment_hits_wall",
]

Array = NDArray[np.float64]

PAPER_LAB_SIZE = (8.692, 5.866)
"""Lab floor size (x, y) in metres, paper Section V-D."""

PAPER_LAB_ANCHOR_HEIGHT = 2.0
"""Assumed anchor height (m) in :meth:`World.paper_lab`; the paper does not state it."""

_EPS = 1e-12


def _vec(x: ArrayLike, name: str, n: int | tuple[int, ...]) -> Array:
    a = np.asarray(x, dtype=np.float64)
    ns = (n,) if isinstance(n, int) else n
    if a.ndim != 1 or a.shape[0] not in ns:
        raise ShapeError(
            f"{name}: expected a vector of length {' or '.join(map(str, ns))}, got shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{name}: expected finite coordinates, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class Room:
    """An axis-aligned room (or corridor) on one floor.

    Parameters
    ----------
    name : str
        Room name.
    min_xy, max_xy : array_like, shape (2,)
        Opposite floor corners (m), ``min_xy < max_xy``.
    floor : int
        Floor index (0 = ground floor).
    floor_z : float
        Height of the floor surface (m).
    height : float
        Ceiling height above the floor (m), > 0.
    """

    name: str
    min_xy: Array
    max_xy: Array
    floor: int = 0
    floor_z: float = 0.0
    height: float = 3.0

    def __post_init__(self) -> None:
        lo = _vec(self.min_xy, f"room {self.name!r} min_xy", 2)
        hi = _vec(self.max_xy, f"room {self.name!r} max_xy", 2)
        if np.any(hi <= lo):
            raise ConfigError(
                f"room {self.name!r}: expected min_xy < max_xy, got {lo.tolist()} / {hi.tolist()}"
            )
        if not self.height > 0:
            raise ConfigError(f"room {self.name!r} height: expected > 0 m, got {self.height}")
        object.__setattr__(self, "min_xy", lo)
        object.__setattr__(self, "max_xy", hi)
        object.__setattr__(self, "floor_z", float(self.floor_z))
        object.__setattr__(self, "height", float(self.height))

    @property
    def center(self) -> Array:
        """Floor centre (x, y, floor_z), shape (3,)."""
        c = 0.5 * (self.min_xy + self.max_xy)
        return np.array([c[0], c[1], self.floor_z])

    @property
    def size(self) -> Array:
        """(length x, width y) in metres."""
        return self.max_xy - self.min_xy

    def contains(self, p: ArrayLike) -> NDArray[np.bool_]:
        """Whether points ``p (..., 2 or 3)`` lie inside the room (z checked if given)."""
        q = np.asarray(p, dtype=np.float64)
        inside = np.all((q[..., :2] >= self.min_xy) & (q[..., :2] <= self.max_xy), axis=-1)
        if q.shape[-1] >= 3:
            z = q[..., 2]
            inside &= (z >= self.floor_z) & (z <= self.floor_z + self.height)
        return np.asarray(inside)


@dataclass(frozen=True)
class Anchor:
    """A fixed radio node: a UWB anchor or an RSSI beacon.

    Parameters
    ----------
    id : str
        Identifier used in the log (``anchors.csv: anchor_id``).
    position : array_like, shape (3,)
        Antenna position (m).
    floor : int
        Floor index.
    kind : {"uwb", "ble"}
        UWB anchor or RSSI (e.g. BLE) beacon.
    """

    id: str
    position: Array
    floor: int = 0
    kind: Literal["uwb", "ble"] = "uwb"

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec(self.position, f"anchor {self.id!r} position", 3))
        if self.kind not in ("uwb", "ble"):
            raise ConfigError(
                f"anchor {self.id!r} kind: expected 'uwb' or 'ble', got {self.kind!r}"
            )


@dataclass(frozen=True)
class Obstacle:
    """Something that blocks radio line of sight.

    Two shapes: an axis-aligned ``"box"`` (``a`` = min corner, ``b`` = max corner, both (3,))
    and a vertical ``"wall"`` segment (``a``, ``b`` = its end points on the floor plan, both (2,),
    spanning heights ``z_min`` .. ``z_max``). Build them with :meth:`box` and :meth:`wall`.

    Parameters
    ----------
    kind : {"box", "wall"}
        Shape.
    a, b : array_like
        Corners (box, (3,)) or end points (wall, (2,)), metres.
    z_min, z_max : float
        Vertical extent of a wall (m); ignored for a box.
    nlos_bias : float
        Extra measured path (m, >= 0) a radio link picks up when it crosses this obstacle;
        added to UWB ranges (and to the TDOA of the affected anchor) on top of the sensor's
        random NLOS delay.
    material : str
        Free-form label ("concrete", "metal", "glass" ...).
    name : str
        Optional name.
    """

    kind: Literal["box", "wall"]
    a: Array
    b: Array
    z_min: float = 0.0
    z_max: float = 3.0
    nlos_bias: float = 0.0
    material: str = "generic"
    name: str = ""

    def __post_init__(self) -> None:
        label = f"obstacle {self.name or self.kind!r}"
        if self.kind == "box":
            a = _vec(self.a, f"{label} min", 3)
            b = _vec(self.b, f"{label} max", 3)
            if np.any(b <= a):
                raise ConfigError(f"{label}: expected min < max, got {a.tolist()} / {b.tolist()}")
        elif self.kind == "wall":
            a = _vec(self.a, f"{label} start", 2)
            b = _vec(self.b, f"{label} end", 2)
            if np.allclose(a, b):
                raise ConfigError(f"{label}: start and end coincide at {a.tolist()}")
            if not self.z_max > self.z_min:
                raise ConfigError(
                    f"{label}: expected z_min < z_max, got {self.z_min} / {self.z_max}"
                )
        else:
            raise ConfigError(f"obstacle kind: expected 'box' or 'wall', got {self.kind!r}")
        if not (np.isfinite(self.nlos_bias) and self.nlos_bias >= 0):
            raise ConfigError(f"{label} nlos_bias: expected a number >= 0 m, got {self.nlos_bias}")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "z_min", float(self.z_min))
        object.__setattr__(self, "z_max", float(self.z_max))
        object.__setattr__(self, "nlos_bias", float(self.nlos_bias))

    @classmethod
    def box(
        cls,
        min_corner: ArrayLike,
        max_corner: ArrayLike,
        *,
        nlos_bias: float = 0.0,
        material: str = "generic",
        name: str = "",
    ) -> Obstacle:
        """An axis-aligned box between ``min_corner`` and ``max_corner`` (each (3,), m)."""
        return cls(
            "box",
            np.asarray(min_corner),
            np.asarray(max_corner),
            0.0,
            0.0,
            nlos_bias,
            material,
            name,
        )

    @classmethod
    def wall(
        cls,
        start: ArrayLike,
        end: ArrayLike,
        *,
        z_min: float = 0.0,
        z_max: float = 3.0,
        nlos_bias: float = 0.0,
        material: str = "generic",
        name: str = "",
    ) -> Obstacle:
        """A vertical wall from ``start`` to ``end`` (each (2,), m) between ``z_min``, ``z_max``."""
        return cls(
            "wall", np.asarray(start), np.asarray(end), z_min, z_max, nlos_bias, material, name
        )

    def blocks(self, p: ArrayLike, q: ArrayLike) -> NDArray[np.bool_]:
        """Whether the segments ``p -> q`` cross this obstacle; ``p, q (..., 3)`` broadcast."""
        if self.kind == "box":
            return segment_hits_box(p, q, self.a, self.b)
        return segment_hits_wall(p, q, self.a, self.b, self.z_min, self.z_max)


def segment_hits_box(p: ArrayLike, q: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> NDArray[np.bool_]:
    """Whether segments ``p -> q`` intersect the closed box ``[lo, hi]`` (slab method).

    Parameters
    ----------
    p, q : array_like, shape (..., 3)
        Segment end points (m); broadcast against each other.
    lo, hi : array_like, shape (3,)
        Box corners (m).

    Returns
    -------
    ndarray of bool, shape (...)
        A segment that only touches the box surface tangentially counts as a hit.
    """
    P = np.asarray(p, dtype=np.float64)
    Q = np.asarray(q, dtype=np.float64)
    P, Q = np.broadcast_arrays(P, Q)
    d = Q - P
    lo_ = np.asarray(lo, dtype=np.float64)
    hi_ = np.asarray(hi, dtype=np.float64)
    t0 = np.zeros(P.shape[:-1])
    t1 = np.ones(P.shape[:-1])
    hit = np.ones(P.shape[:-1], dtype=bool)
    for k in range(3):
        dk = d[..., k]
        pk = P[..., k]
        par = np.abs(dk) < _EPS
        hit &= ~(par & ((pk < lo_[k]) | (pk > hi_[k])))
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (lo_[k] - pk) / np.where(par, 1.0, dk)
            tb = (hi_[k] - pk) / np.where(par, 1.0, dk)
        tn = np.where(par, -np.inf, np.minimum(ta, tb))
        tf = np.where(par, np.inf, np.maximum(ta, tb))
        t0 = np.maximum(t0, tn)
        t1 = np.minimum(t1, tf)
    return np.asarray(hit & (t0 <= t1))


def segment_hits_wall(
    p: ArrayLike, q: ArrayLike, a: ArrayLike, b: ArrayLike, z_min: float, z_max: float
) -> NDArray[np.bool_]:
    """Whether segments ``p -> q`` cross the vertical wall ``a -> b`` between ``z_min``, ``z_max``.

    Parameters
    ----------
    p, q : array_like, shape (..., 3)
        Segment end points (m).
    a, b : array_like, shape (2,)
        Wall end points on the floor plan (m).
    z_min, z_max : float
        Wall bottom and top (m).

    Returns
    -------
    ndarray of bool, shape (...)
        Segments parallel to the wall never hit it (grazing).
    """
    P = np.asarray(p, dtype=np.float64)
    Q = np.asarray(q, dtype=np.float64)
    P, Q = np.broadcast_arrays(P, Q)
    A = np.asarray(a, dtype=np.float64)
    e = np.asarray(b, dtype=np.float64) - A
    d = Q[..., :2] - P[..., :2]
    w = A - P[..., :2]
    den = d[..., 0] * e[1] - d[..., 1] * e[0]
    par = np.abs(den) < _EPS
    safe = np.where(par, 1.0, den)
    s = (w[..., 0] * e[1] - w[..., 1] * e[0]) / safe  # along the segment
    u = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / safe  # along the wall
    z = P[..., 2] + s * (Q[..., 2] - P[..., 2])
    hit = ~par & (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1) & (z >= z_min) & (z <= z_max)
    return np.asarray(hit)


@dataclass(frozen=True)
class QrMarker:
    """A QR code on the floor at a decision point (paper Section VI).

    Parameters
    ----------
    id : str
        Marker id (``qr.csv: marker_id``).
    position : array_like, shape (2,) or (3,)
        Marker position (m); a 2-D position lies on the floor of ``floor``.
    floor : int
        Floor index.
    """

    id: str
    position: Array
    floor: int = 0

    def __post_init__(self) -> None:
        p = _vec(self.position, f"marker {self.id!r} position", (2, 3))
        if p.shape[0] == 2:
            p = np.array([p[0], p[1], 0.0])
        object.__setattr__(self, "position", p)


@dataclass(frozen=True)
class World:
    """Rooms, radio nodes, obstacles and markers.

    Parameters
    ----------
    rooms : sequence of Room
        At least one room; floors are the distinct ``Room.floor`` values.
    anchors : sequence of Anchor
        UWB anchors (ids unique across anchors and beacons).
    obstacles : sequence of Obstacle
        Radio obstacles.
    markers : sequence of QrMarker
        QR markers.
    beacons : sequence of Anchor
        RSSI beacons (``kind="ble"``).
    name : str
        World name.
    """

    rooms: tuple[Room, ...]
    anchors: tuple[Anchor, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    markers: tuple[QrMarker, ...] = ()
    beacons: tuple[Anchor, ...] = ()
    name: str = "world"
    _ids: dict[str, Anchor] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        for attr in ("rooms", "anchors", "obstacles", "markers", "beacons"):
            object.__setattr__(self, attr, tuple(getattr(self, attr)))
        if not self.rooms:
            raise ConfigError("world rooms: expected at least one room, got none")
        ids: dict[str, Anchor] = {}
        for a in (*self.anchors, *self.beacons):
            if a.id in ids:
                raise ConfigError(f"world: duplicate anchor / beacon id {a.id!r}")
            ids[a.id] = a
        object.__setattr__(self, "_ids", ids)
        seen: set[str] = set()
        for m in self.markers:
            if m.id in seen:
                raise ConfigError(f"world: duplicate marker id {m.id!r}")
            seen.add(m.id)

    # -- queries -------------------------------------------------------------------------

    @property
    def floors(self) -> tuple[int, ...]:
        """Sorted distinct floor indices."""
        return tuple(sorted({r.floor for r in self.rooms}))

    @property
    def bounds(self) -> Array:
        """Floor-plan bounding box ``[[x_min, y_min], [x_max, y_max]]`` of all rooms (m)."""
        lo = np.min([r.min_xy for r in self.rooms], axis=0)
        hi = np.max([r.max_xy for r in self.rooms], axis=0)
        return np.stack([lo, hi])

    @property
    def center(self) -> Array:
        """Centre of the first room's floor, shape (3,)."""
        return self.rooms[0].center

    def anchor(self, anchor_id: str) -> Anchor:
        """The anchor or beacon named ``anchor_id``."""
        if anchor_id not in self._ids:
            raise ConfigError(f"anchor {anchor_id!r}: unknown; the world has {sorted(self._ids)}")
        return self._ids[anchor_id]

    def anchor_positions(self) -> Array:
        """UWB anchor positions, shape (A, 3)."""
        return np.array([a.position for a in self.anchors]).reshape(-1, 3)

    def _node(self, anchor: Anchor | str | ArrayLike) -> Array:
        if isinstance(anchor, Anchor):
            return anchor.position
        if isinstance(anchor, str):
            return self.anchor(anchor).position
        return _vec(anchor, "anchor", 3)

    def blocked_by(self, p: ArrayLike, anchor: Anchor | str | ArrayLike) -> NDArray[np.bool_]:
        """Which obstacles block each link, shape (..., n_obstacles)."""
        P = np.asarray(p, dtype=np.float64)
        if P.shape[-1] != 3:
            raise ShapeError(f"p: expected positions (..., 3), got shape {P.shape}")
        q = self._node(anchor)
        if not self.obstacles:
            return np.zeros((*P.shape[:-1], 0), dtype=bool)
        return np.stack([o.blocks(P, q) for o in self.obstacles], axis=-1)

    def line_of_sight(self, p: ArrayLike, anchor: Anchor | str | ArrayLike) -> NDArray[np.bool_]:
        """Whether the straight path from each tag position to ``anchor`` is unobstructed.

        Parameters
        ----------
        p : array_like, shape (..., 3)
            Tag positions (m).
        anchor : Anchor, str or array_like (3,)
            The radio node (object, id or position).

        Returns
        -------
        ndarray of bool, shape (...)
            False where any obstacle intersects the segment (vectorised over ``p``).
        """
        return np.asarray(~np.any(self.blocked_by(p, anchor), axis=-1))

    def nlos_bias(self, p: ArrayLike, anchor: Anchor | str | ArrayLike) -> Array:
        """Sum of the ``nlos_bias`` (m) of the obstacles blocking each link, shape (...)."""
        blk = self.blocked_by(p, anchor)
        bias = np.array([o.nlos_bias for o in self.obstacles], dtype=np.float64)
        return np.asarray(blk.astype(np.float64) @ bias if bias.size else blk.sum(axis=-1) * 0.0)

    # -- presets -------------------------------------------------------------------------

    @classmethod
    def paper_lab(
        cls,
        *,
        anchor_height: float = PAPER_LAB_ANCHOR_HEIGHT,
        outer_radius: float = 0.5,
        n_rays: int = 8,
    ) -> World:
        """The paper's lab (Section V-D): 8.692 m x 5.866 m, one UWB anchor on each wall.

        The anchors sit at the middle of each wall at ``anchor_height`` (assumed 2.0 m; the
        paper gives no height): ``A1`` south (y = 0), ``A2`` east (x = 8.692), ``A3`` north
        (y = 5.866), ``A4`` west (x = 0). QR markers mark the decision points of the polar
        pattern (Fig. 4 / 7) centred in the lab: ``QR0`` at the centre and ``QR1`` ..
        ``QR{n_rays}`` on the outer circle of radius ``outer_radius`` at angles
        ``2 pi (k - 1) / n_rays`` from the x axis. The room height is assumed 3.0 m and there
        are no obstacles.
        """
        lx, ly = PAPER_LAB_SIZE
        h = float(anchor_height)
        room = Room("lab", np.array([0.0, 0.0]), np.array([lx, ly]), floor=0, height=3.0)
        anchors = (
            Anchor("A1", np.array([lx / 2, 0.0, h])),
            Anchor("A2", np.array([lx, ly / 2, h])),
            Anchor("A3", np.array([lx / 2, ly, h])),
            Anchor("A4", np.array([0.0, ly / 2, h])),
        )
        c = room.center
        markers = [QrMarker("QR0", c)]
        for k in range(n_rays):
            ang = 2.0 * np.pi * k / n_rays
            markers.append(
                QrMarker(f"QR{k + 1}", c + outer_radius * np.array([np.cos(ang), np.sin(ang), 0]))
            )
        return cls(rooms=(room,), anchors=anchors, markers=tuple(markers), name="paper_lab")

    def with_items(
        self,
        *,
        rooms: Sequence[Room] = (),
        anchors: Sequence[Anchor] = (),
        obstacles: Sequence[Obstacle] = (),
        markers: Sequence[QrMarker] = (),
        beacons: Sequence[Anchor] = (),
    ) -> World:
        """A new world with the given items appended."""
        return World(
            rooms=(*self.rooms, *rooms),
            anchors=(*self.anchors, *anchors),
            obstacles=(*self.obstacles, *obstacles),
            markers=(*self.markers, *markers),
            beacons=(*self.beacons, *beacons),
            name=self.name,
        )
