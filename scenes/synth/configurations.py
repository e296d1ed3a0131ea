"""Configurations of a room, as in RIO10: 01 is the scanned reference, later ones move,
remove and add movable objects, change the lighting and now and then nudge a static object.

`assemble` turns a configuration into flat mesh arrays with per-vertex appearance, class
colour, movable flag and object id; `shade` is the lighting model shared by the baked mesh
colours and the frame renderer (which calls its two parts, `light_terms` and `irradiance`, to
shadow each light's term in between).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenes.synth import looks
from scenes.synth.objects import CLASSES, build, class_color
from scenes.synth.primitives import rotation_z, vertex_normals
from scenes.synth.rooms import (
    SUPPORTS,
    Layout,
    Placement,
    footprint_mask,
    inside_room,
    occupancy,
    place_movable,
    random_movable_class,
)


@dataclass
class Light:
    """kind 'point' (position (3,) world) or 'directional' (direction (3,) the light travels
    along); color (3,) in [0, 1]; intensity scalar."""

    kind: str
    vector: np.ndarray
    color: np.ndarray
    intensity: float

    def to_json(self) -> dict:
        return {"kind": self.kind, "vector": self.vector.round(4).tolist(), "color": self.color.round(4).tolist(),
                "intensity": round(float(self.intensity), 4)}


@dataclass
class Lighting:
    ambient: np.ndarray  # (3,) ambient radiance
    lights: list[Light]

    def to_json(self) -> dict:
        return {"ambient": self.ambient.round(4).tolist(), "lights": [light.to_json() for light in self.lights]}


@dataclass
class Configuration:
    """Placements of every object present, the lighting, and what changed w.r.t. 01."""

    index: int
    placements: list[Placement]
    lighting: Lighting
    changes: dict = field(default_factory=dict)


@dataclass
class SceneArrays:
    """Flat mesh of one configuration. vertices (N, 3) float32 world; faces (M, 3) int32;
    albedo (N, 3) float32 in [0, 1]; semantic (N, 3) uint8; movable (N,) bool;
    object_id (N,) int32 (-1 for the room shell); normals (N, 3) float32."""

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    semantic: np.ndarray
    movable: np.ndarray
    object_id: np.ndarray
    normals: np.ndarray


def _color_temperature(rng: np.random.Generator, spread: float = 1.0) -> np.ndarray:
    warm = rng.uniform(-1, 1) * spread
    return np.clip(np.array([1.0 + 0.18 * warm, 1.0 + 0.02 * warm, 1.0 - 0.22 * warm]), 0.6, 1.2)


def random_lighting(rng: np.random.Generator, layout: Layout) -> Lighting:
    """The ambient light, one lamp or more under the ceiling and now and then the sun through a
    window, in the current look's ranges (`scenes.synth.looks`)."""
    room, look = layout.room, looks.current()
    ambient = rng.uniform(*look.ambient) * _color_temperature(rng, look.warmth)
    lights = []
    for _ in range(int(rng.integers(*look.point_lights))):
        pos = np.array([rng.uniform(0.2, 0.8) * room.width, rng.uniform(0.2, 0.8) * room.depth, room.height - 0.1])
        lights.append(Light("point", pos, _color_temperature(rng, look.warmth), float(rng.uniform(*look.intensity))))
    if room.windows and rng.random() < 0.6:
        w = room.windows[int(rng.integers(len(room.windows)))]
        center = np.array([room.width / 2, room.depth / 2, 0.0])
        direction = center - w
        direction[2] = -np.linalg.norm(direction[:2]) * rng.uniform(0.4, 1.2)
        direction /= np.linalg.norm(direction)
        lights.append(Light("directional", direction, np.array([1.0, 0.97, 0.9]), float(rng.uniform(0.15, 0.45))))
    return Lighting(ambient, lights)


def light_terms(points: np.ndarray, normals: np.ndarray, lighting: Lighting) -> list[np.ndarray]:
    """Per light, (N,) float32 Lambert term at world points (N, 3) with unit normals (N, 3)
    facing the viewer, point lights falling off with distance; no shadows. Works column by
    column, so (3, N) float32 planes passed as `.T` are read contiguously."""
    px, py, pz = (points[:, k].astype(np.float32, copy=False) for k in range(3))
    nx, ny, nz = (normals[:, k].astype(np.float32, copy=False) for k in range(3))
    terms = []
    for light in lighting.lights:
        if light.kind == "point":
            lx, ly, lz = light.vector.astype(np.float32)
            tx, ty, tz = lx - px, ly - py, lz - pz
            dist2 = tx * tx
            dist2 += ty * ty
            dist2 += tz * tz
            lam = nx * tx
            lam += ny * ty
            lam += nz * tz
            # cosine, times 1.6 / (1 + (d / 3)^2)
            lam /= np.maximum(np.sqrt(dist2), np.float32(1e-6))
            np.maximum(lam, 0.0, out=lam)
            dist2 *= np.float32(1 / 9)
            dist2 += np.float32(1.0)
            lam *= np.float32(1.6)
            lam /= dist2
        else:
            dx, dy, dz = light.vector.astype(np.float32)
            lam = nx * -dx
            lam -= ny * dy
            lam -= nz * dz
            np.maximum(lam, 0.0, out=lam)
        terms.append(lam)
    return terms


def irradiance(lighting: Lighting, terms: list[np.ndarray], n: int) -> np.ndarray:
    """(n, 3) float32 ambient plus each light's intensity * colour * its (n,) term, as the
    transpose of contiguous (3, n) planes."""
    out = np.empty((3, n), dtype=np.float32)
    out[:] = lighting.ambient.astype(np.float32)[:, None]
    for light, term in zip(lighting.lights, terms, strict=False):
        for c in range(3):
            out[c] += term * np.float32(light.intensity * light.color[c])
    return out.T


def shade(points: np.ndarray, normals: np.ndarray, lighting: Lighting) -> np.ndarray:
    """(N, 3) irradiance at world points with unit normals facing the viewer (Lambert +
    ambient, point lights falling off with distance), without shadows."""
    return irradiance(lighting, light_terms(points, normals, lighting), len(points))


def reference_configuration(rng: np.random.Generator, layout: Layout) -> Configuration:
    return Configuration(1, [p.copy() for p in layout.placements], random_lighting(rng, layout),
                         {"moved": [], "removed": [], "added": [], "static_shifted": [], "lighting_changed": False})


def changed_configuration(rng: np.random.Generator, layout: Layout, reference: Configuration, index: int,
                          next_uid: int) -> Configuration:
    """A later configuration: at least two movable objects moved or removed (every config
    differs from the reference), some added, new lighting, maybe a static object nudged."""
    placements = [p.copy() for p in reference.placements]
    movable = [p for p in placements if p.model.movable]
    statics = [p for p in placements if not p.model.movable]
    order = rng.permutation(len(movable))
    n_change = min(len(movable), max(2, int(rng.binomial(len(movable), 0.5))))
    moved, removed, added, shifted = [], [], [], []
    chosen = [movable[i] for i in order[:n_change]]
    keep = [p for p in placements if p not in chosen]
    occ = occupancy(layout, keep)
    occ |= layout.reserved
    supports = [p for p in statics if p.model.top is not None and p.model.cls in SUPPORTS]
    for p in chosen:
        if rng.random() < 0.2:
            removed.append({"uid": p.uid, "class": p.model.cls})
            continue
        new = place_movable(rng, layout.room, occ, p.model, p.uid, supports)
        if new is None:
            removed.append({"uid": p.uid, "class": p.model.cls})
            continue
        d = new.position - p.position
        moved.append({"uid": p.uid, "class": p.model.cls, "translation": d.round(4).tolist(),
                      "rotation_deg": round(float(np.degrees((new.yaw - p.yaw + np.pi) % (2 * np.pi) - np.pi)), 2)})
        keep.append(new)
    next_uid_local = next_uid
    for _ in range(int(rng.integers(0, 3))):
        model = build(random_movable_class(rng), rng, layout.room.spacing)
        new = place_movable(rng, layout.room, occ, model, next_uid_local, supports)
        if new is not None:
            keep.append(new)
            added.append({"uid": new.uid, "class": model.cls})
            next_uid_local += 1
    if statics and rng.random() < 0.35:
        s = statics[int(rng.integers(len(statics)))]
        shift = rotation_z(s.yaw)[:, 0] * rng.uniform(0.03, 0.1) * rng.choice([-1, 1])
        riders = [p for p in keep if p.support == s.uid]
        trial = s.position + shift
        others = occupancy(layout, [p for p in keep if p.uid != s.uid])
        mask = footprint_mask(layout.room.shape, trial[:2], s.yaw, s.model.half_extent, 0.0)
        if inside_room(layout.room, trial, s.yaw, s.model.half_extent, 0.005) and not (mask & others).any():
            s.position = trial
            for r in riders:  # what stands on it moves with it
                r.position = r.position + shift
                if r.uid not in {m["uid"] for m in moved + added}:
                    moved.append({"uid": r.uid, "class": r.model.cls, "translation": shift.round(4).tolist(),
                                  "rotation_deg": 0.0, "carried_by": s.uid})
            shifted.append({"uid": s.uid, "class": s.model.cls, "translation": shift.round(4).tolist()})
    changes = {"moved": moved, "removed": removed, "added": added, "static_shifted": shifted, "lighting_changed": True}
    return Configuration(index, sorted(keep, key=lambda p: p.uid), random_lighting(rng, layout), changes)


def assemble(layout: Layout, config: Configuration) -> SceneArrays:
    """Flat arrays of the room shell and every placed object of `config`."""
    verts, faces, albedo, sem, mov, oid = [], [], [], [], [], []
    offset = 0

    def add(v, f, a, cls, uid):
        nonlocal offset
        verts.append(v.astype(np.float32))
        faces.append((f + offset).astype(np.int32))
        albedo.append(a.astype(np.float32))
        sem.append(np.tile(class_color(cls), (len(v), 1)))
        mov.append(np.full(len(v), CLASSES[cls][1]))
        oid.append(np.full(len(v), uid, dtype=np.int32))
        offset += len(v)

    for cls, part in layout.room.shell:
        add(part.vertices, part.faces, part.albedo, cls, -1)
    for p in config.placements:
        m = p.world_from_object()
        v = p.model.part.vertices @ m[:3, :3].T + m[:3, 3]
        add(v, p.model.part.faces, p.model.part.albedo, p.model.cls, p.uid)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    return SceneArrays(v, f, np.concatenate(albedo), np.concatenate(sem).astype(np.uint8),
                       np.concatenate(mov).astype(bool), np.concatenate(oid), vertex_normals(v.astype(np.float64), f))


def baked_colors(arrays: SceneArrays, lighting: Lighting) -> np.ndarray:
    """(N, 3) uint8 vertex colours as a scan under `lighting` would record them."""
    irradiance = shade(arrays.vertices, arrays.normals, lighting)
    return (np.clip(arrays.albedo * irradiance, 0, 1) ** (1 / 1.1) * 255 + 0.5).astype(np.uint8)
