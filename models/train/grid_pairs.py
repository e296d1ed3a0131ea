"""Training pairs for the grid encoder: a camera frame of a room and a render of the room's
registered mesh from a nearby pose, with the cells of one that see the same surface as a cell
of the other.

The render side is what the service learns a scene's vertex embeddings from; the camera side
is what queries look like (sensor noise, another configuration of the room, other light). A
quarter of the pairs are two renders, a tenth of the camera frames lose their depth channels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import Intrinsics, backproject_pixels, invert_rigid, project, transform_points
from core.render import MeshRenderer
from methods.gatsloc.encoder import COARSE_STRIDE, FINE_STRIDE, GridInput, cell_centres, grid_input, net_size
from scenes import open_dataset
from scenes.dataset import Dataset, SequenceRef


@dataclass
class Room:
    dataset: Dataset
    scene: str
    frames: list[tuple[SequenceRef, str]]
    renderer: MeshRenderer | None = None

    def mesh_renderer(self) -> MeshRenderer:
        if self.renderer is None:
            m = self.dataset.reference_mesh(self.scene)
            self.renderer = MeshRenderer(m.vertices, m.faces, m.colors)
        return self.renderer


@dataclass
class Pair:
    """Two network inputs and, per level, (N, 2) int64 rows (cell in a, cell in b)."""

    a: GridInput
    b: GridInput
    fine: np.ndarray
    coarse: np.ndarray


def rooms_of(paths: list[str], split: str = "train") -> list[Room]:
    """The rooms of each dataset root; 'ROOT:xN' lists each of its rooms N times (drawn N times
    as often). A 7-Scenes root gives its train half only."""
    rooms = []
    for spec in paths:
        path, _, times = spec.partition(":x")
        repeat = int(times) if times else 1
        ds = open_dataset(path)
        by_scene: dict[str, list[tuple[SequenceRef, str]]] = {}
        for seq in ds.sequences(split if "7scenes" in path else None):
            by_scene.setdefault(seq.scene, []).extend((seq, n) for n in ds.frame_names(seq))
        for scene, frames in sorted(by_scene.items()):
            if frames:
                rooms.extend([Room(ds, scene, frames)] * repeat)
    return rooms


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def perturbed(pose: np.ndarray, rng: np.random.Generator, metres: float, degrees: float) -> np.ndarray:
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ random_rotation(rng, degrees)
    out[:3, 3] = pose[:3, 3] + np.clip(rng.normal(0, metres, 3), -2 * metres, 2 * metres)
    return out


def jitter_color(color: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    c = color.astype(np.float32) / 255.0
    c = c ** rng.uniform(0.7, 1.4)
    c = c * rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, 3)
    c = c + rng.normal(0, rng.uniform(0, 0.03), c.shape)
    return np.clip(c * 255.0, 0, 255).astype(np.uint8)


def correspondences(a: GridInput, pose_a: np.ndarray, b: GridInput, pose_b: np.ndarray,
                    stride: int, limit: int, rng: np.random.Generator) -> np.ndarray:
    """Cells of a whose centre pixel's surface point is seen, unoccluded, in a cell of b."""
    ha, wa = a.x.shape[2] // stride, a.x.shape[3] // stride
    hb, wb = b.x.shape[2] // stride, b.x.shape[3] // stride
    uv = cell_centres(ha, wa, stride)
    iu, iv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = iv < a.depth.shape[0]
    z = np.zeros(len(uv))
    z[inside] = a.depth[iv[inside], iu[inside]]
    ok = z > 0
    world = transform_points(pose_a, backproject_pixels(uv, z, a.intrinsics))
    in_b = transform_points(invert_rigid(pose_b), world)
    uvb, zb = project(in_b, b.intrinsics)
    hdb, wdb = b.depth.shape
    front = zb > 0.05
    uvb = np.where(front[:, None], uvb, -1.0)
    ub, vb = np.floor(uvb[:, 0] + 0.5).astype(int), np.floor(uvb[:, 1] + 0.5).astype(int)
    ok &= front & (ub >= 0) & (vb >= 0) & (ub < wdb) & (vb < hdb)
    seen = np.zeros(len(uv))
    seen[ok] = b.depth[vb[ok], ub[ok]]
    ok &= (seen > 0) & (np.abs(seen - zb) < np.maximum(0.05, 0.03 * zb))
    cell_b = (vb // stride) * wb + ub // stride
    ok &= (vb // stride < hb) & (ub // stride < wb)
    rows = np.flatnonzero(ok)
    if len(rows) > limit:
        rows = rng.choice(rows, limit, replace=False)
    return np.stack([rows, cell_b[rows]], axis=1).astype(np.int64)


class PairSampler:
    """Draws pairs from rooms at random; `min_cells` fine correspondences or it draws again."""

    def __init__(self, rooms: list[Room], seed: int = 0, limit: int = 384, min_cells: int = 48) -> None:
        if not rooms:
            raise ValueError("no rooms with frames to train on")
        self.rooms, self.limit, self.min_cells = rooms, limit, min_cells
        self.rng = np.random.default_rng(seed)

    def __iter__(self):  # type: ignore[no-untyped-def]
        while True:
            yield self.draw()

    def render(self, room: Room, pose: np.ndarray, intr: Intrinsics) -> GridInput:
        r = room.mesh_renderer().render(pose, intr, with_vertex=False)
        return grid_input(r.color, r.depth, intr)

    def draw(self) -> Pair:
        rng = self.rng
        for _ in range(50):
            room = self.rooms[rng.integers(len(self.rooms))]
            seq, name = room.frames[rng.integers(len(room.frames))]
            frame = room.dataset.load_frame(seq, name)
            if frame.world_from_camera is None or not np.all(np.isfinite(frame.world_from_camera)):
                continue
            w, h = net_size(frame.intrinsics.width, frame.intrinsics.height)
            intr_b = frame.intrinsics.scaled(w, h)
            f = rng.uniform(0.85, 1.2)
            intr_b = Intrinsics(intr_b.fx * f, intr_b.fy * f, intr_b.cx, intr_b.cy, w, h)
            pose_b = perturbed(frame.world_from_camera, rng, 0.25, 25.0)
            if rng.random() < 0.25:
                pose_a = perturbed(frame.world_from_camera, rng, 0.1, 10.0)
                a = self.render(room, pose_a, intr_b)
            else:
                pose_a = frame.world_from_camera
                depth = frame.depth if rng.random() > 0.1 else None
                a = grid_input(jitter_color(frame.color, rng), frame.depth, frame.intrinsics)
                if depth is None:
                    a.x[:, 3:] = 0.0
            b = self.render(room, pose_b, intr_b)
            fine = correspondences(a, pose_a, b, pose_b, FINE_STRIDE, self.limit, rng)
            if len(fine) < self.min_cells:
                continue
            coarse = correspondences(a, pose_a, b, pose_b, COARSE_STRIDE, self.limit, rng)
            return Pair(a, b, fine, coarse)
        raise RuntimeError("no pair with enough overlap in 50 draws")
