"""Rooms: the shell (floor, walls, ceiling, doors, windows, posters, rugs) and the layout of
furniture and clutter, all deterministic given a random generator.

World frame: z up, floor at z = 0, the room spans [0, width] x [0, depth] x [0, height].
Footprints are kept in a 2D occupancy grid so that objects do not intersect and the camera
path can find free floor.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenes.synth.objects import MOVABLE, SMALL_MOVABLE, STATIC_FURNITURE, ObjectModel, build
from scenes.synth.primitives import Part, box, quad, rotation_z
from scenes.synth.textures import Texture, random_texture

CELL = 0.05  # occupancy grid cell, metres
SUPPORTS = ("table", "desk", "bed", "sideboard", "cabinet", "shelf")  # classes small objects may stand on


@dataclass
class Wall:
    """Wall k: points origin + a * along (a in [0, length]) + z * up, facing `inward`."""

    origin: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    length: float

    def point(self, a: float, offset: float = 0.0, z: float = 0.0) -> np.ndarray:
        return self.origin + a * self.along + offset * self.inward + np.array([0.0, 0.0, z])

    @property
    def yaw_facing_in(self) -> float:
        """Yaw that turns an object's local +y (its front) towards the room."""
        return float(np.arctan2(-self.inward[0], self.inward[1]))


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
    walls: list[Wall] = field(default_factory=list)
    windows: list[np.ndarray] = field(default_factory=list)  # (3,) centres, used to aim sunlight

    @property
    def shape(self) -> tuple[int, int]:
        return int(np.ceil(self.width / CELL)), int(np.ceil(self.depth / CELL))


@dataclass
class Layout:
    room: Room
    placements: list[Placement]
    reserved: np.ndarray  # (nx, ny) bool: floor kept free (in front of doors)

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
    """(nx, ny) bool cells covered by floor-standing objects (+ margin)."""
    occ = np.zeros(layout.room.shape, dtype=bool)
    for p in placements if placements is not None else layout.placements:
        if p.support is None:
            occ |= footprint_mask(layout.room.shape, p.position[:2], p.yaw, p.model.half_extent, margin)
    return occ


def inside_room(room: Room, center: np.ndarray, yaw: float, half: np.ndarray, margin: float = 0.02) -> bool:
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    ex, ey = c * half[0] + s * half[1], s * half[0] + c * half[1]
    return ((margin + ex <= center[0] <= room.width - margin - ex)
            and (margin + ey <= center[1] <= room.depth - margin - ey))


def build_room(rng: np.random.Generator, spacing: float, width: float, depth: float,
               height: float) -> tuple[Room, np.ndarray]:
    """Shell with wall decorations; returns the room and the floor cells kept free."""
    room = Room(width, depth, height, spacing, walls=make_walls(width, depth))
    s = spacing
    floor_tex, ceil_tex = random_texture(rng, "floor"), random_texture(rng, "ceiling")
    wall_tex = random_texture(rng, "wall")
    room.shell.append(("floor", quad(np.zeros(3), np.array([width, 0, 0]), np.array([0, depth, 0]), s)
                       .textured(floor_tex)))
    room.shell.append(("ceiling", quad(np.array([0, depth, height]), np.array([width, 0, 0]), np.array([0, -depth, 0]),
                                       s).textured(ceil_tex)))
    accent = int(rng.integers(4)) if rng.random() < 0.4 else -1
    accent_tex = random_texture(rng, "wall")
    for k, wall in enumerate(room.walls):
        tex = accent_tex if k == accent else wall_tex
        room.shell.append(("wall", quad(wall.origin, wall.along * wall.length, np.array([0, 0, height]), s)
                           .textured(tex)))
    reserved = np.zeros(room.shape, dtype=bool)
    used: dict[int, list[tuple[float, float]]] = {k: [] for k in range(4)}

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
    for _ in range(int(rng.integers(0, 3))):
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
    for _ in range(int(rng.integers(1, 5))):
        k = int(rng.integers(4))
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
    if rng.random() < 0.5:
        rw, rd = rng.uniform(1.2, min(3.0, width - 0.8)), rng.uniform(0.8, min(2.2, depth - 0.8))
        cx, cy = rng.uniform(rw / 2 + 0.3, width - rw / 2 - 0.3), rng.uniform(rd / 2 + 0.3, depth - rd / 2 - 0.3)
        room.shell += [("rug", p.textured(random_texture(rng, "fabric")))
                       for p in box(np.array([cx - rw / 2, cy - rd / 2, 0.0]),
                                    np.array([cx + rw / 2, cy + rd / 2, 0.008]), s, skip=("-z",))]
    return room, reserved


def _wall_box(wall: Wall, a0: float, a1: float, z0: float, z1: float, thickness: float, s: float,
              tex: Texture) -> list[Part]:
    """A slab on the wall between along-positions a0..a1 and heights z0..z1, protruding
    `thickness` into the room."""
    p0, p1 = wall.point(a0, 0.0, z0), wall.point(a1, thickness, z1)
    lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
    return [p.textured(tex) for p in box(lo, hi, s)]


def place_static(rng: np.random.Generator, room: Room, occ: np.ndarray, model: ObjectModel,
                 uid: int) -> Placement | None:
    """Put a static object against a wall (most classes) or free-standing (tables, beds)."""
    for _ in range(40):
        against_wall = model.cls not in ("table",) or rng.random() < 0.3
        if against_wall:
            k = int(rng.integers(4))
            wall = room.walls[k]
            hx = model.half_extent[0]
            if wall.length < 2 * hx + 0.1:
                continue
            a = rng.uniform(hx + 0.05, wall.length - hx - 0.05)
            center = wall.point(a, model.half_extent[1] + 0.01)
            yaw = wall.yaw_facing_in
        else:
            yaw = float(rng.uniform(0, np.pi))
            center = np.array([rng.uniform(0.5, room.width - 0.5), rng.uniform(0.5, room.depth - 0.5), 0.0])
        if not inside_room(room, center, yaw, model.half_extent, 0.005):
            continue
        mask = footprint_mask(room.shape, center[:2], yaw, model.half_extent, 0.05)
        if (mask & occ).any():
            continue
        occ |= footprint_mask(room.shape, center[:2], yaw, model.half_extent, 0.0)
        return Placement(uid, model, yaw, np.array([center[0], center[1], 0.0]))
    return None


def place_movable(rng: np.random.Generator, room: Room, occ: np.ndarray, model: ObjectModel, uid: int,
                  supports: list[Placement], tries: int = 60) -> Placement | None:
    """Put a movable object on free floor or, for small ones, on top of a static object.
    `occ` is updated when the object stands on the floor."""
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
        center = np.array([rng.uniform(0.2, room.width - 0.2), rng.uniform(0.2, room.depth - 0.2), 0.0])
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
# an open-plan hall of 150 m^2 or more (12.5-16 x 8-12 m), 3.0-4.5 m high
KINDS = ("room", "hall")
HALL_MIN_AREA = 150.0


def generate_layout(rng: np.random.Generator, max_vertices: int = 150_000, min_vertices: int = 30_000,
                    target_vertices: float | None = None, max_size: tuple[float, float] = (7.0, 6.5),
                    max_spacing: float = 0.042, kind: str = "room") -> Layout:
    """A furnished room (or hall, `KINDS`): size, spacing, shell, static furniture, movable
    clutter, as many pieces of each as the floor area calls for. The mesh density aims at
    `target_vertices` (random in 50k..115k by default) within the vertex bounds; a hall's
    spacing may grow past `max_spacing` to stay within them."""
    if kind == "hall":
        width = rng.uniform(12.5, 16.0)
        depth = rng.uniform(max(8.0, HALL_MIN_AREA / width), 12.0)
        height = rng.uniform(3.0, 4.5)
    elif kind == "room":
        width, depth = rng.uniform(3.0, max_size[0]), rng.uniform(3.0, max_size[1])
        if width * depth > 36.0:
            depth = 36.0 / width
        height = rng.uniform(2.4, 3.0)
    else:
        raise ValueError(f"unknown layout kind {kind!r}; one of {', '.join(KINDS)}")
    shell_area = 2 * width * depth + 2 * (width + depth) * height
    target = rng.uniform(50_000, 115_000)
    if target_vertices is not None:
        target = target_vertices
    top = max_spacing if kind == "room" else max(max_spacing, float(np.sqrt(1.45 * shell_area / max_vertices)))
    spacing = float(np.clip(np.sqrt(1.45 * shell_area / target), 0.025, top))
    state = rng.bit_generator.state
    for _ in range(6):
        rng.bit_generator.state = state  # same layout, different density
        layout = _layout_at(rng, width, depth, height, spacing)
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


def _layout_at(rng: np.random.Generator, width: float, depth: float, height: float, spacing: float) -> Layout:
    room, reserved = build_room(rng, spacing, width, depth, height)
    occ = reserved.copy()
    area = width * depth
    placements: list[Placement] = []
    uid = 0
    n_static = int(rng.integers(3, 4 + int(area / 5)))
    pool = list(STATIC_FURNITURE)
    for _ in range(n_static):
        cls = str(rng.choice(pool))
        if cls in ("bed", "wardrobe", "sofa") and any(p.model.cls == cls for p in placements):
            cls = str(rng.choice(["cabinet", "shelf", "table", "desk", "sideboard"]))
        model = build(cls, rng, spacing)
        p = place_static(rng, room, occ, model, uid)
        if p is not None:
            placements.append(p)
            uid += 1
    supports = [p for p in placements if p.model.top is not None and p.model.cls in SUPPORTS]
    n_movable = int(rng.integers(5, 7 + int(area / 4)))
    for _ in range(n_movable):
        model = build(random_movable_class(rng), rng, spacing)
        p = place_movable(rng, room, occ, model, uid, supports)
        if p is not None:
            placements.append(p)
            uid += 1
    return Layout(room, placements, reserved)
