"""The poses at which a box-like room's shell looks the same: its twins of a pose.

A frame that sees little but the shell of a rectangular room (walls, floor, ceiling, a corner)
fits the depth as well at the poses the rectangle's symmetries take it to: turned half a turn
about the room's centre, and turned a quarter turn about the point that maps one end of a wall
onto its other end (one corner onto the next). In a scene of several such rooms (a flat, a
suite of offices) a frame of one room's corner fits every corner of every room as well.
Retrieval may find only one of these poses, the wrong one when the index holds no view near
the true pose (a camera lower, higher or more tilted than its views), and a margin over the
verified candidates alone then calls the answer unambiguous. `verify_poses` also verifies the
answer's twins (`Twins.of` the answer, times it), the margin counts them, and a twin that fits
clearly better is the answer: where the frame shows what tells the corners apart (furniture, a
door, a poster, a longer wall), the other twins score worse and the margin stands.

The footprint rectangle is the smallest one around the mesh's vertices seen along gravity; the
rooms are rectangles along its axes, each measured from points inside it by a level fan of rays
just under the ceiling, where only the room's own walls stop them (`room_rectangles`), once at
registration (`measure_rooms`). A scene that is no such box (a real scan's irregular outline
and open top) gets twins that fit nothing and no rooms, which leave the margin as it was.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.render import MeshRenderer


def footprint_rectangle(points: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(corner (3,), u (3,), v (3,), length along u, length along v): the smallest-area
    rectangle around points (N, 3) projected on the plane normal to `up`; its corner lies at
    the points' lowest height along up. u, v, up form a right-handed frame."""
    from scipy.spatial import ConvexHull

    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    seed = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, seed)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    pts = np.asarray(points, np.float64)
    flat = np.stack([pts @ e1, pts @ e2], axis=1)
    hull = flat[ConvexHull(flat).vertices]
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
    best: tuple[float, float, np.ndarray, np.ndarray] | None = None
    for a in angles:   # the smallest rectangle has a side along an edge of the hull
        c, s = np.cos(a), np.sin(a)
        rot = np.array([[c, s], [-s, c]])
        q = hull @ rot.T
        lo, hi = q.min(axis=0), q.max(axis=0)
        area = float(np.prod(hi - lo))
        if best is None or area < best[0]:
            best = (area, a, lo, hi)
    assert best is not None
    _, a, lo, hi = best
    c, s = np.cos(a), np.sin(a)
    u = c * e1 + s * e2
    v = -s * e1 + c * e2
    corner = lo[0] * u + lo[1] * v + float((pts @ up).min()) * up
    return corner, u, v, float(hi[0] - lo[0]), float(hi[1] - lo[1])


def twin_turns(points: np.ndarray, up: np.ndarray, min_side: float = 1.0) -> np.ndarray:
    """(S, 4, 4) world transforms T, each taking a pose to one of its twins (T @ pose), of the
    footprint rectangle of points (N, 3) (`rectangle_turns`); none for a footprint with a side
    under min_side."""
    corner, u, v, length, width = footprint_rectangle(points, up)
    return rectangle_turns(corner, u, v, length, width, min_side)


def rectangle_turns(corner: np.ndarray, u: np.ndarray, v: np.ndarray, length: float, width: float,
                    min_side: float = 1.0) -> np.ndarray:
    """(S, 4, 4) the twin turns of the rectangle corner + [0, length] u + [0, width] v: half a
    turn about u x v through its centre, and a quarter turn either way about the point that
    maps the ends of each of its four walls onto each other (for a wall of length L, L / 2 in
    from its middle: the centre of the square of side L on it). Turns that coincide (a square
    room's) come once. None for a rectangle with a side under min_side."""
    if min(length, width) < min_side:
        return np.zeros((0, 4, 4))
    up = np.cross(u, v)
    pivots: list[tuple[float, float, float]] = [(length / 2, width / 2, np.pi)]
    for a, b in ((length / 2, length / 2), (length / 2, width - length / 2),
                 (width / 2, width / 2), (length - width / 2, width / 2)):
        pivots += [(a, b, np.pi / 2), (a, b, -np.pi / 2)]
    out: list[np.ndarray] = []
    for a, b, angle in pivots:
        t = _turn_about(up, angle, corner + a * u + b * v)
        if not any(np.allclose(t, o, atol=1e-6) for o in out):
            out.append(t)
    return np.stack(out)


# a room is measured by a fan of level rays this far under the ceiling above a point in it,
# over the doorways and the furniture: only the room's own walls stop them there
UNDER_CEILING = 0.12
FAN_RAYS = 180
# a wall's hits face back along its normal (the cosine, either way round) and lie within
# SAME_PLANE metres of one plane; a wall is found from MIN_WALL_RAYS of them
FACING_COS = 0.95
SAME_PLANE = 0.03
MIN_WALL_RAYS = 3
# the rooms of a scene are measured from points this far apart over its footprint, 1 m over its
# floor; a room is a rectangle that at least ROOM_VOTES of them measure alike, each wall within
# SAME_WALL metres (a point in a cupboard measures the cupboard, once)
ROOM_PROBE_SPACING = 0.5
ROOM_VOTES = 3
SAME_WALL = 0.15
# two turns are one when their rotations agree and they move a point by no more than this apart
SAME_TURN = 0.2


@dataclass
class Twins:
    """The twin turns of a scene: those of its whole footprint rectangle (`turns`), and where
    the scene is several box-like rooms (a flat, a suite of offices: `rooms`, rectangles along
    the footprint's axes u and v, found by `measure_rooms`), the turns that take each corner of
    the room a pose stands in onto every other corner of every room, walls onto walls: a frame
    of a corner fits the same corner of the next room as well, which the whole outline does
    not predict."""

    turns: np.ndarray                       # (S, 4, 4)
    rooms: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)   # (lo, hi) in (u, v)
    up: np.ndarray | None = None
    u: np.ndarray | None = None
    v: np.ndarray | None = None

    @classmethod
    def of_scene(cls, points: np.ndarray, up: np.ndarray, rooms: np.ndarray | None = None) -> Twins:
        """The twins of the scene whose static surfaces' vertices are points (N, 3), with the
        rooms (R, 4) that `measure_rooms` found along the axes of the same points' footprint,
        if any."""
        corner, u, v, length, width = footprint_rectangle(points, up)
        listed = [] if rooms is None else [(np.asarray(r[:2], np.float64), np.asarray(r[2:], np.float64))
                                           for r in np.asarray(rooms, np.float64).reshape(-1, 4)]
        return cls(rectangle_turns(corner, u, v, length, width), listed, np.cross(u, v), u, v)

    def of(self, pose: np.ndarray) -> np.ndarray:
        """(T, 4, 4) the turns that take pose (4, 4) world_from_camera to its twins: the
        footprint's, then the corner-to-corner turns from the room around its centre (the
        smallest of `rooms` that holds it) that the footprint's do not already give."""
        if not self.rooms or self.u is None or self.v is None:
            return self.turns
        uv = np.array([pose[:3, 3] @ self.u, pose[:3, 3] @ self.v])
        holding = [k for k, (lo, hi) in enumerate(self.rooms) if (uv >= lo - 0.1).all() and (uv <= hi + 0.1).all()]
        if not holding:
            return self.turns
        return self._by_room[min(holding, key=lambda k: float(np.prod(self.rooms[k][1] - self.rooms[k][0])))]

    def __post_init__(self) -> None:
        self._by_room = [self._room_turns(k) for k in range(len(self.rooms))] \
            if self.u is not None and self.v is not None else []

    def _room_turns(self, own: int) -> np.ndarray:
        """(T, 4, 4) the footprint's turns and those taking each corner of room `own` onto
        every other corner of every room, once each."""
        out = list(self.turns)
        for p, a in _corners(self.rooms[own]):
            for k, room in enumerate(self.rooms):
                for q, b in _corners(room):
                    if k == own and np.allclose(p, q):
                        continue
                    t = self._corner_turn(p, a, q, b)
                    if not out or not _same_turn(t, np.asarray(out)).any():
                        out.append(t)
        return np.asarray(out).reshape(-1, 4, 4)

    def _corner_turn(self, p: np.ndarray, a: float, q: np.ndarray, b: float) -> np.ndarray:
        """(4, 4) the turn about up that takes the corner at p (u, v), its walls at angle a,
        onto the corner at q, its walls at angle b."""
        assert self.u is not None and self.v is not None and self.up is not None
        world_p = p[0] * self.u + p[1] * self.v
        world_q = q[0] * self.u + q[1] * self.v
        t = _turn_about(self.up, b - a, np.zeros(3))
        t[:3, 3] = world_q - t[:3, :3] @ world_p
        return t


def _same_turn(t: np.ndarray, others: np.ndarray) -> np.ndarray:
    """(K,) whether each of others (K, 4, 4) is the turn t (4, 4): the same rotation, and
    translations within SAME_TURN."""
    rot = np.abs(others[:, :3, :3] - t[:3, :3]).reshape(len(others), -1).max(axis=1) < 1e-6
    same: np.ndarray = rot & (np.linalg.norm(others[:, :3, 3] - t[:3, 3], axis=1) < SAME_TURN)
    return same


def _corners(room: tuple[np.ndarray, np.ndarray]) -> list[tuple[np.ndarray, float]]:
    """The room's corners (u, v) counter-clockwise from its lowest, each with the angle of its
    walls (the corner at the lowest u and v: 0, its walls along +u and +v)."""
    lo, hi = room
    return [(np.array([lo[0], lo[1]]), 0.0), (np.array([hi[0], lo[1]]), 0.5 * np.pi),
            (np.array([hi[0], hi[1]]), np.pi), (np.array([lo[0], hi[1]]), 1.5 * np.pi)]


def measure_rooms(points: np.ndarray, up: np.ndarray, renderer: MeshRenderer) -> np.ndarray:
    """(R, 4) the rooms (`scene_rooms`) of the scene whose static surfaces' vertices are points
    (N, 3) and whose ray caster is renderer, each (lo u, lo v, hi u, hi v) along the axes of
    its footprint rectangle: what registration keeps for `Twins.of_scene`."""
    corner, u, v, length, width = footprint_rectangle(points, up)
    rooms = scene_rooms(renderer, corner, u, v, length, width)
    return np.array([np.concatenate([lo, hi]) for lo, hi in rooms], np.float64).reshape(-1, 4)


def scene_rooms(renderer: MeshRenderer, corner: np.ndarray, u: np.ndarray, v: np.ndarray, length: float,
                width: float, min_side: float = 1.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """The box-like rooms of a scene whose footprint rectangle is corner + [0, length] u +
    [0, width] v (`footprint_rectangle`): (lo, hi) in (u, v) of each rectangle that
    `room_rectangle` measures alike from at least ROOM_VOTES points ROOM_PROBE_SPACING apart
    over the footprint, 1 m over its floor; sides under min_side are no room. An empty list for
    a scan without a ceiling."""
    up = np.cross(u, v)
    base = np.asarray(corner, np.float64) + 1.0 * up
    grid = [(a, b) for a in np.arange(ROOM_PROBE_SPACING / 2, length, ROOM_PROBE_SPACING)
            for b in np.arange(ROOM_PROBE_SPACING / 2, width, ROOM_PROBE_SPACING)]
    probes = np.array([base + a * u + b * v for a, b in grid]).reshape(-1, 3)
    found: list[tuple[np.ndarray, list[np.ndarray]]] = []
    for rect in room_rectangles(renderer, probes, up, u, v):
        if rect is None or min(rect[3], rect[4]) < min_side:
            continue
        lo = np.array([rect[0] @ u, rect[0] @ v])
        box = np.concatenate([lo, lo + [rect[3], rect[4]]])
        for key, members in found:
            if np.abs(key - box).max() < SAME_WALL:
                members.append(box)
                break
        else:
            found.append((box, [box]))
    rooms = []
    for _, members in found:
        if len(members) >= ROOM_VOTES:
            m = np.median(np.asarray(members), axis=0)
            rooms.append((m[:2], m[2:]))
    return rooms


def room_rectangle(renderer: MeshRenderer, centre: np.ndarray, up: np.ndarray, u: np.ndarray, v: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None:
    """(corner, u, v, length, width) of the room around the point centre (3,)
    (`room_rectangles`), or None."""
    return room_rectangles(renderer, np.asarray(centre, np.float64)[None], up, u, v)[0]


def room_rectangles(renderer: MeshRenderer, centres: np.ndarray, up: np.ndarray, u: np.ndarray, v: np.ndarray
                    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None]:
    """For each point of centres (N, 3), (corner, u, v, length, width) of the room around it:
    the rectangle along u and v whose walls the level fan of rays UNDER_CEILING under the
    ceiling above the point meets. Each wall is the distance along its normal where most of
    the fan's hits on surfaces facing back along that normal lie (within SAME_PLANE): a side
    wall's hits face elsewhere, and a doorway or a window under the fan takes a few rays
    away. None under an open sky (a scan without a ceiling) or where a wall has fewer than
    MIN_WALL_RAYS hits. Two ray casts for all the points."""
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    up = np.asarray(up, np.float64)
    rise = renderer.first_hit(c, np.repeat(up[None], len(c), axis=0)).astype(np.float64)
    under = np.flatnonzero(np.isfinite(rise) & (rise > UNDER_CEILING))
    out: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float] | None] = [None] * len(c)
    if len(under) == 0:
        return out
    origins = c[under] + (rise[under] - UNDER_CEILING)[:, None] * up
    theta = np.linspace(0.0, 2.0 * np.pi, FAN_RAYS, endpoint=False)
    dirs = np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v
    t, normals = renderer.first_hit_normals(np.repeat(origins, FAN_RAYS, axis=0), np.tile(dirs, (len(origins), 1)))
    t = t.astype(np.float64).reshape(len(origins), FAN_RAYS)
    normals = normals.astype(np.float64).reshape(len(origins), FAN_RAYS, 3)
    for i, j in enumerate(under):
        sides = []
        for axis in (u, v, -u, -v):
            along = dirs @ axis
            # a face hit from the probe's side faces it, whichever way the mesh winds it
            facing = np.isfinite(t[i]) & (np.abs(normals[i] @ axis) > FACING_COS) & (along > 0.1)
            d = np.sort(t[i, facing] * along[facing])
            if len(d) < MIN_WALL_RAYS:
                break
            near = np.searchsorted(d, d + SAME_PLANE, side="right") - np.arange(len(d))
            sides.append(float(np.median(d[(d >= d[np.argmax(near)]) & (d <= d[np.argmax(near)] + SAME_PLANE)])))
        if len(sides) == 4:
            corner = origins[i] - sides[2] * u - sides[3] * v
            out[j] = (corner, u, v, sides[0] + sides[2], sides[1] + sides[3])
    return out


def _turn_about(axis: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by angle (radians) about the unit axis through pivot."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = pivot - rot @ pivot
    return out
