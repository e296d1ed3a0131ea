"""Rooms: the shell (floor, walls, ceiling, doors, windows, posters, rugs) and the layout of
furniture and clutter, all deterministic given a random generator.

World frame: z up, floor at z = 0, the room spans [0, width] x [0, depth] x [0, height].
A suite divides that rectangle into rooms with interior walls (`Partition`), each with a
doorway; every room of it is a `Zone`. Footprints are kept in a 2D occupancy grid so that
objects do not intersect and the camera path can find free floor.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenes.synth.objects import MOVABLE, SMALL_MOVABLE, STATIC_FURNITURE, ObjectModel, build
from scenes.synth.primitives import Part, box, quad, rotation_z
from scenes.synth.textures import Texture, random_texture

CELL = 0.05  # occupancy grid cell, metres
SUPPORTS = ("table", "desk", "bed", "sideboard", "cabinet", "shelf")  # classes small objects may stand on
PARTITION_THICKNESS = 0.1  # interior walls of a suite, metres
MIN_ROOM_SIDE = 2.5  # a suite's rooms measure at least this between wall faces, metres
UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Wall:
    """Wall k: points origin + a * along (a in [0, length]) + z * up, facing `inward`."""

    origin: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    length: float

    def point(self, a: float, offset: float = 0.0, z: float = 0.0) -> np.ndarray:
        return self.origin + a * self.along + offset * self.inward + np.array([0.0, 0.0, z])

    def position_of(self, p: np.ndarray) -> float:
        """The along-position a of point p (2 or 3 coordinates) projected on the wall."""
        return float((np.asarray(p)[:2] - self.origin[:2]) @ self.along[:2])

    @property
    def yaw_facing_in(self) -> float:
        """Yaw that turns an object's local +y (its front) towards the room."""
        return float(np.arctan2(-self.inward[0], self.inward[1]))


def _plan_point(axis: int, along: float, across: float, z: float = 0.0) -> np.ndarray:
    """(3,) point at `across` on `axis` (0: x, 1: y), `along` on the other axis, height z."""
    out = np.array([0.0, 0.0, z])
    out[axis], out[1 - axis] = across, along
    return out


@dataclass
class Partition:
    """An interior wall of a suite: a full-height slab PARTITION_THICKNESS thick centred on the
    line x = at (axis 0) or y = at (axis 1), running along the other axis from `lo` to `hi`
    (from wall face to wall face), with a doorway open from `door_lo` to `door_hi` along it and
    from the floor to `door_height`; the slab above the doorway is its lintel."""

    axis: int
    at: float
    lo: float
    hi: float
    door_lo: float
    door_hi: float
    door_height: float

    @property
    def length(self) -> float:
        return self.hi - self.lo

    def footprint(self, a0: float | None = None, a1: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(2,) low and high corners of its floor plan from along-position a0 to a1 (all of it,
        doorway included, by default)."""
        half = PARTITION_THICKNESS / 2
        p = _plan_point(self.axis, self.lo if a0 is None else a0, self.at - half)[:2]
        q = _plan_point(self.axis, self.hi if a1 is None else a1, self.at + half)[:2]
        return np.minimum(p, q), np.maximum(p, q)

    def solids(self, height: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """(3,) low and high corners of its solid boxes: the wall either side of the doorway
        and the lintel over it."""
        out = []
        for a0, a1, z0 in ((self.lo, self.door_lo, 0.0), (self.door_hi, self.hi, 0.0),
                           (self.door_lo, self.door_hi, self.door_height)):
            lo, hi = self.footprint(a0, a1)
            out.append((np.array([lo[0], lo[1], z0]), np.array([hi[0], hi[1], height])))
        return out

    def doorway(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,) low and high corners of the doorway's opening through the slab."""
        lo, hi = self.footprint(self.door_lo, self.door_hi)
        return np.array([lo[0], lo[1], 0.0]), np.array([hi[0], hi[1], self.door_height])


@dataclass
class Zone:
    """One room of a suite (the whole rectangle for a room or hall): its floor between the
    wall faces, [lo, hi] (2,) metres, its four walls facing in, and the textures of its floor
    and walls (None where the room's shell draws them, as for a room or hall)."""

    lo: np.ndarray
    hi: np.ndarray
    walls: list[Wall]
    floor_texture: Texture | None = None
    wall_texture: Texture | None = None

    @property
    def area(self) -> float:
        return float(np.prod(self.hi - self.lo))

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the points (N, 2+) lie on this zone's floor."""
        xy = np.atleast_2d(xy)[:, :2]
        return np.all((xy >= self.lo) & (xy <= self.hi), axis=1)


@dataclass
class Placement:
    """An object instance: `uid` stable across configurations, pose yaw + position
    (x, y, z of the footprint centre at the bottom), and the uid it stands on (or None)."""

    uid: int
    model: ObjectModel
    yaw: float
    position: np.ndarray
    support: int | None = None

    def world_from_object(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = rotation_z(self.yaw)
        out[:3, 3] = self.position
        return out

    def copy(self) -> Placement:
        return Placement(self.uid, self.model, self.yaw, self.position.copy(), self.support)


@dataclass
class Room:
    width: float
    depth: float
    height: float
    spacing: float
    shell: list[tuple[str, Part]] = field(default_factory=list)  # (class, part) in world coordinates
    # the four outer walls (`make_walls`), then a suite's partition faces, one per room side
    walls: list[Wall] = field(default_factory=list)
    windows: list[np.ndarray] = field(default_factory=list)  # (3,) centres, used to aim sunlight
    partitions: list[Partition] = field(default_factory=list)  # interior walls (suites only)
    zones: list[Zone] = field(default_factory=list)  # the rooms; one, the whole rectangle, unless a suite

    @property
    def shape(self) -> tuple[int, int]:
        return int(np.ceil(self.width / CELL)), int(np.ceil(self.depth / CELL))

    def blocked(self) -> np.ndarray:
        """(nx, ny) bool floor cells under the partitions' walls (their doorways stay free)."""
        out = np.zeros(self.shape, dtype=bool)
        for p in self.partitions:
            for a0, a1 in ((p.lo, p.door_lo), (p.door_hi, p.hi)):
                lo, hi = p.footprint(a0, a1)
                out |= footprint_mask(self.shape, (lo + hi) / 2, 0.0, (hi - lo) / 2)
        return out


@dataclass
class Layout:
    room: Room
    placements: list[Placement]
    reserved: np.ndarray  # (nx, ny) bool: floor kept free (in front of doors; a suite's doorways and walkways)

    def by_uid(self) -> dict[int, Placement]:
        return {p.uid: p for p in self.placements}


def make_walls(w: float, d: float) -> list[Wall]:
    return [
        Wall(np.array([w, 0.0, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), w),
        Wall(np.array([0.0, d, 0.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), w),
        Wall(np.array([0.0, 0.0, 0.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]), d),
        Wall(np.array([w, d, 0.0]), np.array([0, -1.0, 0]), np.array([-1.0, 0, 0]), d),
    ]


def footprint_mask(shape: tuple[int, int], center: np.ndarray, yaw: float, half: np.ndarray,
                   margin: float = 0.0) -> np.ndarray:
    """(nx, ny) bool grid cells whose centres fall in the rotated rectangle (+ margin)."""
    nx, ny = shape
    r = np.hypot(*(half + margin))
    i0, i1 = max(0, int((center[0] - r) / CELL)), min(nx, int((center[0] + r) / CELL) + 1)
    j0, j1 = max(0, int((center[1] - r) / CELL)), min(ny, int((center[1] + r) / CELL) + 1)
    out = np.zeros(shape, dtype=bool)
    if i0 >= i1 or j0 >= j1:
        return out
    xs = (np.arange(i0, i1) + 0.5) * CELL - center[0]
    ys = (np.arange(j0, j1) + 0.5) * CELL - center[1]
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * xx + s * yy, -s * xx + c * yy
    out[i0:i1, j0:j1] = (np.abs(lx) <= half[0] + margin) & (np.abs(ly) <= half[1] + margin)
    return out


def occupancy(layout: Layout, placements: list[Placement] | None = None, margin: float = 0.0) -> np.ndarray:
    """(nx, ny) bool cells covered by floor-standing objects (+ margin) and by a suite's
    partitions (`Room.blocked`), so that camera paths go from room to room by the doorways."""
    occ = layout.room.blocked()
    for p in placements if placements is not None else layout.placements:
        if p.support is None:
            occ |= footprint_mask(layout.room.shape, p.position[:2], p.yaw, p.model.half_extent, margin)
    return occ


def inside_room(room: Room, center: np.ndarray, yaw: float, half: np.ndarray, margin: float = 0.02) -> bool:
    """Whether the rotated footprint (+ margin) lies inside the outer walls and off every
    partition, its doorway included (nothing stands in a doorway or reaches through it)."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    ex, ey = c * half[0] + s * half[1], s * half[0] + c * half[1]
    if not ((margin + ex <= center[0] <= room.width - margin - ex)
            and (margin + ey <= center[1] <= room.depth - margin - ey)):
        return False
    reach = np.array([ex, ey]) + margin
    for p in room.partitions:
        lo, hi = p.footprint()
        if np.all(center[:2] + reach > lo) and np.all(center[:2] - reach < hi):
            return False
    return True


SuitePlan = tuple[list[Partition], list[tuple[np.ndarray, np.ndarray]]]  # partitions, rooms' (lo, hi)


def build_room(rng: np.random.Generator, spacing: float, width: float, depth: float,
               height: float, suite: SuitePlan | None = None) -> tuple[Room, np.ndarray]:
    """Shell with wall decorations; returns the room and the floor cells kept free. suite:
    interior walls and the rooms they make (`plan_suite`), each room with its own floor and
    walls; doors and windows go on the outer walls, posters on any wall."""
    room = Room(width, depth, height, spacing, walls=make_walls(width, depth))
    s = spacing
    if suite is None:
        floor_tex, ceil_tex = random_texture(rng, "floor"), random_texture(rng, "ceiling")
        wall_tex = random_texture(rng, "wall")
        room.shell.append(("floor", quad(np.zeros(3), np.array([width, 0, 0]), np.array([0, depth, 0]), s)
                           .textured(floor_tex)))
        room.shell.append(("ceiling", quad(np.array([0, depth, height]), np.array([width, 0, 0]),
                                           np.array([0, -depth, 0]), s).textured(ceil_tex)))
        accent = int(rng.integers(4)) if rng.random() < 0.4 else -1
        accent_tex = random_texture(rng, "wall")
        for k, wall in enumerate(room.walls):
            tex = accent_tex if k == accent else wall_tex
            room.shell.append(("wall", quad(wall.origin, wall.along * wall.length, np.array([0, 0, height]), s)
                               .textured(tex)))
        room.zones = [Zone(np.zeros(2), np.array([width, depth]), room.walls)]
        reserved = np.zeros(room.shape, dtype=bool)
        used: dict[int, list[tuple[float, float]]] = {k: [] for k in range(4)}
    else:
        reserved, used = _suite_shell(rng, room, *suite)
    n_rooms = len(room.zones)

    def free_interval(k: int, width_needed: float) -> float | None:
        length = room.walls[k].length
        for _ in range(20):
            a = rng.uniform(0.15, length - width_needed - 0.15) if length > width_needed + 0.3 else None
            if a is None:
                return None
            if all(a + width_needed < u0 - 0.1 or a > u1 + 0.1 for u0, u1 in used[k]):
                used[k].append((a, a + width_needed))
                return a
        return None

    door_tex = random_texture(rng, "wood" if rng.random() < 0.6 else "paint")
    for _ in range(int(rng.integers(1, 3))):
        k = int(rng.integers(4))
        dw, dh = rng.uniform(0.8, 0.95), rng.uniform(2.0, min(2.15, height - 0.1))
        a = free_interval(k, dw)
        if a is None:
            continue
        room.shell += [("door", p) for p in _wall_box(room.walls[k], a, a + dw, 0.0, dh, 0.025, s, door_tex)]
        handle = random_texture(rng, "metal")
        ha = a + dw - 0.1 if rng.random() < 0.5 else a + 0.1
        room.shell += [("door", p) for p in _wall_box(room.walls[k], ha - 0.06, ha + 0.06, 1.0, 1.04, 0.07, s, handle)]
        center = room.walls[k].point(a + dw / 2, 0.5)
        reserved |= footprint_mask(room.shape, center[:2], room.walls[k].yaw_facing_in, np.array([dw / 2 + 0.1, 0.5]))
    frame_tex = Texture("plain", np.array([[0.92, 0.92, 0.9], [0.8, 0.8, 0.8]]), {"grain": 0.2},
                        int(rng.integers(1 << 30)))
    for _ in range(int(rng.integers(0, 1 + 2 * n_rooms))):
        k = int(rng.integers(4))
        ww, wh = rng.uniform(0.7, 1.6), rng.uniform(0.9, 1.3)
        z0 = rng.uniform(0.8, max(0.81, height - wh - 0.25))
        a = free_interval(k, ww)
        if a is None:
            continue
        wall = room.walls[k]
        room.shell += [("window", p) for p in _wall_box(wall, a, a + ww, z0, z0 + wh, 0.04, s, frame_tex)]
        sky = np.array([0.75, 0.85, 0.95]) * rng.uniform(0.8, 1.1)
        glass = Texture("fabric", np.clip(np.stack([sky, sky * 0.8]), 0, 1), {"size": 0.4}, int(rng.integers(1 << 30)))
        o = wall.point(a + 0.06, 0.045, z0 + 0.06)
        room.shell.append(("window", quad(o, wall.along * (ww - 0.12), np.array([0, 0, wh - 0.12]), s).textured(glass)))
        room.windows.append(wall.point(a + ww / 2, 0.0, z0 + wh / 2))
    for _ in range(int(rng.integers(n_rooms, 1 + 4 * n_rooms))):
        k = int(rng.integers(len(room.walls)))
        pw = rng.uniform(0.3, 1.0)
        ph = pw * rng.uniform(0.6, 1.5)
        z0 = rng.uniform(1.0, max(1.01, height - ph - 0.3))
        a = free_interval(k, pw)
        if a is None:
            continue
        wall = room.walls[k]
        o = wall.point(a, 0.006, z0)
        room.shell.append(("poster", quad(o, wall.along * pw, np.array([0, 0, ph]), s)
                           .textured(random_texture(rng, "poster"))))
    for zone in room.zones:
        if rng.random() >= 0.5:
            continue
        (x0, y0), (x1, y1) = zone.lo, zone.hi
        rw, rd = rng.uniform(1.2, min(3.0, x1 - x0 - 0.8)), rng.uniform(0.8, min(2.2, y1 - y0 - 0.8))
        cx, cy = rng.uniform(x0 + rw / 2 + 0.3, x1 - rw / 2 - 0.3), rng.uniform(y0 + rd / 2 + 0.3, y1 - rd / 2 - 0.3)
        room.shell += [("rug", p.textured(random_texture(rng, "fabric")))
                       for p in box(np.array([cx - rw / 2, cy - rd / 2, 0.0]),
                                    np.array([cx + rw / 2, cy + rd / 2, 0.008]), s, skip=("-z",))]
    return room, reserved


def plan_suite(rng: np.random.Generator, width: float, depth: float, height: float) -> SuitePlan:
    """Interior walls that split [0, width] x [0, depth] into 2-4 rooms, each at least
    MIN_ROOM_SIDE between wall faces: a room at a time is cut in two by a wall across it
    (longer sides are cut more often), so the walls run parallel or meet as a T, and one
    doorway in each wall joins every room to the rest. A wall does not end on another's
    doorway. Returns the partitions and each room's floor (lo, hi) between wall faces."""
    t = PARTITION_THICKNESS
    size = np.array([width, depth])
    cells = [(np.zeros(2), size.copy())]  # rooms' bounds on the walls' centre lines
    partitions: list[Partition] = []
    n_rooms = int(rng.integers(2, 5))
    for _ in range(50):
        if len(cells) >= n_rooms:
            break
        options = [(i, axis) for i, (lo, hi) in enumerate(cells) for axis in (0, 1)
                   if hi[axis] - lo[axis] >= 2 * (MIN_ROOM_SIDE + t)]
        if not options:
            break
        extent = np.array([cells[i][1][axis] - cells[i][0][axis] for i, axis in options])
        i, axis = options[int(rng.choice(len(options), p=extent / extent.sum()))]
        lo, hi = cells[i]
        at = float(rng.uniform(lo[axis] + MIN_ROOM_SIDE + t, hi[axis] - MIN_ROOM_SIDE - t))
        along = 1 - axis
        ends = [float(lo[along]), float(hi[along])]
        if any(q.axis == along and abs(q.at - e) < 1e-9 and q.lo <= at <= q.hi
               and q.door_lo - 0.4 - t / 2 < at < q.door_hi + 0.4 + t / 2 for q in partitions for e in ends):
            continue  # it would end on that wall's doorway
        a0 = ends[0] + (t / 2 if ends[0] > 1e-9 else 0.0)
        a1 = ends[1] - (t / 2 if ends[1] < size[along] - 1e-9 else 0.0)
        dw = rng.uniform(0.8, 1.0)
        d0 = rng.uniform(a0 + 0.3, a1 - 0.3 - dw)
        dh = rng.uniform(2.0, min(2.1, height - 0.2))
        partitions.append(Partition(axis, at, a0, a1, d0, d0 + dw, dh))
        first_hi, second_lo = hi.copy(), lo.copy()
        first_hi[axis] = second_lo[axis] = at
        cells[i:i + 1] = [(lo, first_hi), (second_lo, hi)]
    floors = []
    for lo, hi in cells:
        inner_lo = lo + np.where(lo > 1e-9, t / 2, 0.0)
        inner_hi = hi - np.where(hi < size - 1e-9, t / 2, 0.0)
        floors.append((inner_lo, inner_hi))
    return partitions, floors


def _side_walls(lo: np.ndarray, hi: np.ndarray) -> list[Wall]:
    """The four walls of the floor [lo, hi], facing in, in `make_walls`' order."""
    walls = make_walls(*(hi - lo))
    for w in walls:
        w.origin = w.origin + np.array([lo[0], lo[1], 0.0])
    return walls


def _facing_quad(origin: np.ndarray, e1: np.ndarray, e2: np.ndarray, facing: np.ndarray, s: float) -> Part:
    """`quad` over origin + [0, 1] e1 + [0, 1] e2, wound so that its normal points along `facing`."""
    if np.cross(e1, e2) @ facing < 0:
        e1, e2 = e2, e1
    return quad(origin, e1, e2, s)


def _wall_with_openings(wall: Wall, openings: list[tuple[float, float, float]], height: float,
                        s: float) -> list[Part]:
    """The wall's surface up to `height` with doorways (a0, a1, top) left open below `top`."""
    up = UP * height
    parts, a = [], 0.0
    for a0, a1, top in sorted(openings):
        if a0 > a:
            parts.append(quad(wall.point(a), wall.along * (a0 - a), up, s))
        parts.append(quad(wall.point(a0, 0.0, top), wall.along * (a1 - a0), UP * (height - top), s))
        a = a1
    if wall.length > a:
        parts.append(quad(wall.point(a), wall.along * (wall.length - a), up, s))
    return parts


def _walkway(shape: tuple[int, int], door: np.ndarray, middle: np.ndarray, axis: int,
             half_width: float = 0.45) -> np.ndarray:
    """(nx, ny) bool cells of an L-shaped lane `half_width` either side of its line from a
    doorway (x, y) in a wall normal to `axis` straight into the room, then to its middle."""
    turn = door.copy()
    turn[axis] = middle[axis]
    out = np.zeros(shape, dtype=bool)
    for a, b in ((door, turn), (turn, middle)):
        out |= footprint_mask(shape, (a + b) / 2, 0.0, np.abs(b - a) / 2 + half_width)
    return out


def _suite_shell(rng: np.random.Generator, room: Room, partitions: list[Partition],
                 floors: list[tuple[np.ndarray, np.ndarray]]
                 ) -> tuple[np.ndarray, dict[int, list[tuple[float, float]]]]:
    """A suite's shell: the ceiling; each room's floor and walls (its stretches of the outer
    walls and its faces of the partitions, doorways left open) in its own textures; each
    doorway's reveals. The partition faces join `room.walls`. Returns the floor kept free
    (either side of each doorway, and a walkway from each doorway to the middle of either
    room it opens into, so that furniture never cuts a room off from the rest) and, per wall
    of `room.walls`, the stretches nothing may hang on (where a partition meets an outer wall,
    a doorway)."""
    s, height, t = room.spacing, room.height, PARTITION_THICKNESS
    room.partitions = partitions
    room.shell.append(("ceiling", quad(np.array([0, room.depth, height]), np.array([room.width, 0, 0]),
                                       np.array([0, -room.depth, 0]), s).textured(random_texture(rng, "ceiling"))))
    used: dict[int, list[tuple[float, float]]] = {k: [] for k in range(4)}
    reserved = np.zeros(room.shape, dtype=bool)
    for p in partitions:
        for end in (p.lo, p.hi):
            end_point = _plan_point(p.axis, end, p.at)
            for k, wall in enumerate(room.walls[:4]):
                if abs((end_point[:2] - wall.origin[:2]) @ wall.inward[:2]) < 1e-6:
                    a = wall.position_of(end_point)
                    used[k].append((a - t / 2, a + t / 2))
    for lo, hi in floors:
        floor_tex, wall_tex = random_texture(rng, "floor"), random_texture(rng, "wall")
        accent = int(rng.integers(4)) if rng.random() < 0.3 else -1
        accent_tex = random_texture(rng, "wall")
        walls = _side_walls(lo, hi)
        room.zones.append(Zone(lo, hi, walls, floor_tex, wall_tex))
        room.shell.append(("floor", quad(np.array([lo[0], lo[1], 0.0]), np.array([hi[0] - lo[0], 0, 0]),
                                         np.array([0, hi[1] - lo[1], 0]), s).textured(floor_tex)))
        for j, wall in enumerate(walls):
            axis = int(np.argmax(np.abs(wall.inward[:2])))
            across = wall.origin[axis]
            openings = []
            for p in partitions:
                if p.axis == axis and abs(abs(across - p.at) - t / 2) < 1e-6:
                    a0, a1 = sorted((wall.position_of(_plan_point(axis, p.door_lo, across)),
                                     wall.position_of(_plan_point(axis, p.door_hi, across))))
                    if a0 >= -1e-6 and a1 <= wall.length + 1e-6:
                        openings.append((a0, a1, p.door_height))
                        door = _plan_point(axis, (p.door_lo + p.door_hi) / 2, p.at)[:2]
                        reserved |= _walkway(room.shape, door, (lo + hi) / 2, axis)
            tex = accent_tex if j == accent else wall_tex
            room.shell += [("wall", part.textured(tex)) for part in _wall_with_openings(wall, openings, height, s)]
            if 1e-9 < across < (room.width, room.depth)[axis] - 1e-9:  # a partition's face
                room.walls.append(wall)
                used[len(room.walls) - 1] = [(a0, a1) for a0, a1, _ in openings]
    trim = random_texture(rng, "wood" if rng.random() < 0.5 else "paint")
    for p in partitions:
        corner, far = p.doorway()
        a, n = 1 - p.axis, p.axis
        u_along, u_across = np.eye(3)[a], np.eye(3)[n]
        dw, dh = p.door_hi - p.door_lo, p.door_height
        across = u_across * t
        room.shell += [  # the doorway's reveals: its sides, the lintel's underside, the sill
            ("wall", _facing_quad(corner, across, UP * dh, u_along, s).textured(trim)),
            ("wall", _facing_quad(corner + u_along * dw, across, UP * dh, -u_along, s).textured(trim)),
            ("wall", _facing_quad(corner + UP * dh, u_along * dw, across, -UP, s).textured(trim)),
            ("floor", _facing_quad(corner, u_along * dw, across, UP, s).textured(trim)),
        ]
        center = (corner[:2] + far[:2]) / 2
        reserved |= footprint_mask(room.shape, center, 0.0 if a == 0 else np.pi / 2,
                                   np.array([dw / 2 + 0.1, 0.5 + t / 2]))
    return reserved, used


def _wall_box(wall: Wall, a0: float, a1: float, z0: float, z1: float, thickness: float, s: float,
              tex: Texture) -> list[Part]:
    """A slab on the wall between along-positions a0..a1 and heights z0..z1, protruding
    `thickness` into the room."""
    p0, p1 = wall.point(a0, 0.0, z0), wall.point(a1, thickness, z1)
    lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
    return [p.textured(tex) for p in box(lo, hi, s)]


def place_static(rng: np.random.Generator, room: Room, occ: np.ndarray, model: ObjectModel,
                 uid: int, zone: Zone | None = None) -> Placement | None:
    """Put a static object against a wall (most classes) or free-standing (tables, beds), in
    `zone` (one of `room.zones`) when given."""
    walls = room.walls if zone is None else zone.walls
    (x0, y0), (x1, y1) = ((0.0, 0.0), (room.width, room.depth)) if zone is None else (zone.lo, zone.hi)
    for _ in range(40):
        against_wall = model.cls not in ("table",) or rng.random() < 0.3
        if against_wall:
            k = int(rng.integers(len(walls)))
            wall = walls[k]
            hx = model.half_extent[0]
            if wall.length < 2 * hx + 0.1:
                continue
            a = rng.uniform(hx + 0.05, wall.length - hx - 0.05)
            center = wall.point(a, model.half_extent[1] + 0.01)
            yaw = wall.yaw_facing_in
        else:
            yaw = float(rng.uniform(0, np.pi))
            center = np.array([rng.uniform(x0 + 0.5, x1 - 0.5), rng.uniform(y0 + 0.5, y1 - 0.5), 0.0])
        if not inside_room(room, center, yaw, model.half_extent, 0.005):
            continue
        mask = footprint_mask(room.shape, center[:2], yaw, model.half_extent, 0.05)
        if (mask & occ).any():
            continue
        occ |= footprint_mask(room.shape, center[:2], yaw, model.half_extent, 0.0)
        return Placement(uid, model, yaw, np.array([center[0], center[1], 0.0]))
    return None


def place_movable(rng: np.random.Generator, room: Room, occ: np.ndarray, model: ObjectModel, uid: int,
                  supports: list[Placement], tries: int = 60, zone: Zone | None = None) -> Placement | None:
    """Put a movable object on free floor (of `zone` when given, else anywhere in the room) or,
    for small ones, on top of a static object. `occ` is updated when the object stands on the
    floor."""
    (x0, y0), (x1, y1) = ((0.0, 0.0), (room.width, room.depth)) if zone is None else (zone.lo, zone.hi)
    for _ in range(tries):
        yaw = float(rng.uniform(0, 2 * np.pi))
        if model.cls in SMALL_MOVABLE and supports and rng.random() < 0.35:
            sup = supports[int(rng.integers(len(supports)))]
            room_x = sup.model.half_extent - model.half_extent.max() - 0.03
            if np.any(room_x <= 0):
                continue
            local = np.array([rng.uniform(-room_x[0], room_x[0]), rng.uniform(-room_x[1], room_x[1])])
            xy = rotation_z(sup.yaw)[:2, :2] @ local + sup.position[:2]
            return Placement(uid, model, yaw, np.array([xy[0], xy[1], sup.position[2] + sup.model.top]), sup.uid)
        center = np.array([rng.uniform(x0 + 0.2, x1 - 0.2), rng.uniform(y0 + 0.2, y1 - 0.2), 0.0])
        if not inside_room(room, center, yaw, model.half_extent):
            continue
        mask = footprint_mask(room.shape, center[:2], yaw, model.half_extent, 0.04)
        if (mask & occ).any():
            continue
        occ |= footprint_mask(room.shape, center[:2], yaw, model.half_extent, 0.0)
        return Placement(uid, model, yaw, center)
    return None


def random_movable_class(rng: np.random.Generator) -> str:
    weights = {"chair": 3.0, "stool": 1.0, "box": 2.5, "bin": 1.5, "bag": 1.5, "lamp": 1.0, "plant": 1.2,
               "suitcase": 0.8, "cushion": 1.0}
    names = [m for m in MOVABLE if m in weights]
    p = np.array([weights[n] for n in names])
    return str(rng.choice(names, p=p / p.sum()))


# What `generate_layout` makes of each kind: a room of 3 x 3 m to 36 m^2, 2.4-3.0 m high;
# an open-plan hall of 150 m^2 or more (12.5-16 x 8-12 m), 3.0-4.5 m high; a suite, 45-90 m^2
# (8-12 x 5.5-8 m), 2.4-3.0 m high, split by 1-3 interior walls into 2-4 rooms joined by
# doorways, as a flat or an office floor is (`plan_suite`)
KINDS = ("room", "hall", "suite")
HALL_MIN_AREA = 150.0
SUITE_AREA = (45.0, 90.0)


def generate_layout(rng: np.random.Generator, max_vertices: int = 150_000, min_vertices: int = 30_000,
                    target_vertices: float | None = None, max_size: tuple[float, float] = (7.0, 6.5),
                    max_spacing: float = 0.042, kind: str = "room") -> Layout:
    """A furnished room, hall or suite of rooms (`KINDS`): size, interior walls (a suite's),
    spacing, shell, static furniture, movable clutter, as many pieces of each as each room's
    floor area calls for. The mesh density aims at `target_vertices` (random in 50k..115k by
    default) within the vertex bounds; a hall's or suite's spacing may grow past `max_spacing`
    to stay within them."""
    suite = None
    if kind == "hall":
        width = rng.uniform(12.5, 16.0)
        depth = rng.uniform(max(8.0, HALL_MIN_AREA / width), 12.0)
        height = rng.uniform(3.0, 4.5)
    elif kind == "room":
        width, depth = rng.uniform(3.0, max_size[0]), rng.uniform(3.0, max_size[1])
        if width * depth > 36.0:
            depth = 36.0 / width
        height = rng.uniform(2.4, 3.0)
    elif kind == "suite":
        width = rng.uniform(8.0, 12.0)
        depth = float(np.clip(rng.uniform(5.5, 8.0), SUITE_AREA[0] / width, SUITE_AREA[1] / width))
        height = rng.uniform(2.4, 3.0)
        suite = plan_suite(rng, width, depth, height)
    else:
        raise ValueError(f"unknown layout kind {kind!r}; one of {', '.join(KINDS)}")
    shell_area = 2 * width * depth + 2 * (width + depth) * height
    if suite is not None:
        shell_area += sum(2 * p.length * height for p in suite[0])
    target = rng.uniform(50_000, 115_000)
    if target_vertices is not None:
        target = target_vertices
    top = max_spacing if kind == "room" else max(max_spacing, float(np.sqrt(1.45 * shell_area / max_vertices)))
    spacing = float(np.clip(np.sqrt(1.45 * shell_area / target), 0.025, top))
    state = rng.bit_generator.state
    for _ in range(6):
        rng.bit_generator.state = state  # same layout, different density
        layout = _layout_at(rng, width, depth, height, spacing, suite)
        n = count_vertices(layout)
        if n > max_vertices:
            spacing *= np.sqrt(n / (0.9 * max_vertices))
        elif n < min_vertices:
            spacing *= np.sqrt(n / (1.2 * min_vertices))
        else:
            return layout
    return layout


def count_vertices(layout: Layout) -> int:
    return (sum(len(p.vertices) for _, p in layout.room.shell)
            + sum(len(p.model.part.vertices) for p in layout.placements))


def _layout_at(rng: np.random.Generator, width: float, depth: float, height: float, spacing: float,
               suite: SuitePlan | None = None) -> Layout:
    """The shell, then room by room (`Room.zones`) its static furniture and its clutter."""
    room, reserved = build_room(rng, spacing, width, depth, height, suite)
    occ = reserved.copy()
    placements: list[Placement] = []
    uid = 0
    pool = list(STATIC_FURNITURE)
    for zone in room.zones:
        area = zone.area
        mine: list[Placement] = []
        n_static = int(rng.integers(3, 4 + int(area / 5)))
        for _ in range(n_static):
            cls = str(rng.choice(pool))
            if cls in ("bed", "wardrobe", "sofa") and any(p.model.cls == cls for p in mine):
                cls = str(rng.choice(["cabinet", "shelf", "table", "desk", "sideboard"]))
            model = build(cls, rng, spacing)
            p = place_static(rng, room, occ, model, uid, zone)
            if p is not None:
                mine.append(p)
                uid += 1
        supports = [p for p in mine if p.model.top is not None and p.model.cls in SUPPORTS]
        n_movable = int(rng.integers(5, 7 + int(area / 4)))
        for _ in range(n_movable):
            model = build(random_movable_class(rng), rng, spacing)
            p = place_movable(rng, room, occ, model, uid, supports, zone=zone)
            if p is not None:
                mine.append(p)
                uid += 1
        placements += mine
    return Layout(room, placements, reserved)
