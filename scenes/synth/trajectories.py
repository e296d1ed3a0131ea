"""Handheld camera paths: a person walking round the room holding an RGB-D device.

The eye walks a smooth path through a few spread-out waypoints of the free floor (grid
shortest paths, smoothed, evenly resampled) at 1.0 to 1.8 m; the gaze drifts between points
of interest (furniture, the room's middle) with smooth yaw and pitch noise and some roll.
Poses that would see almost nothing (mostly invalid depth, a wall at arm's length) are
rejected: the next path sample or a gaze towards the room's middle is tried instead.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from core.geometry import Intrinsics, look_at
from core.render import MeshRenderer
from scenes.synth.rooms import CELL


@dataclass
class ViewCheck:
    """A pose is kept when at least `min_valid` of a coarse render has depth within range and
    the median depth is at least `min_median` metres."""

    min_valid: float = 0.75
    min_median: float = 0.9
    min_range: float = 0.45
    max_range: float = 6.0
    probe_width: int = 80

    def accept(self, renderer: MeshRenderer, world_from_camera: np.ndarray, intr: Intrinsics) -> bool:
        w = self.probe_width
        h = max(2, int(round(w * intr.height / intr.width)))
        raw = renderer.cast(world_from_camera, intr.scaled(w, h))
        z = raw["depth"]
        ok = np.isfinite(z) & (z >= self.min_range) & (z <= self.max_range)
        if ok.mean() < self.min_valid:
            return False
        return float(np.median(z[np.isfinite(z)])) >= self.min_median


def _smooth_signal(rng: np.random.Generator, t: np.ndarray, amplitude: float, n_terms: int = 3,
                   max_freq: float = 3.0) -> np.ndarray:
    out = np.zeros_like(t)
    for _ in range(n_terms):
        f = rng.uniform(0.5, max_freq)
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) / n_terms
    return amplitude * out


def camera_pose(eye: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """world_from_camera (4, 4) of an OpenCV camera at `eye` (z-up world) looking along
    `yaw` (radians from +x) tilted up by `pitch` and rolled about its axis by `roll`."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    pose = look_at(eye, eye + forward, np.array([0.0, 0.0, 1.0]))
    c, s = np.cos(roll), np.sin(roll)
    pose[:3, :3] = pose[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return pose


def handheld_trajectory(rng: np.random.Generator, room_size: tuple[float, float], occupied: np.ndarray,
                        n_frames: int, renderer: MeshRenderer, intr: Intrinsics,
                        check: ViewCheck | None = None, targets: np.ndarray | None = None) -> list[np.ndarray]:
    """`n_frames` world_from_camera (4, 4) poses along a smooth handheld path (a new path
    segment starts when one runs out of acceptable views). targets: (K, 3) points worth
    looking at (object centres).

    occupied: (nx, ny) bool floor cells taken by furniture (CELL metres each); the eye keeps
    at least 0.3 m from them and from the walls.
    """
    poses: list[np.ndarray] = []
    for _ in range(8):
        poses += _path_segment(rng, room_size, occupied, n_frames - len(poses), renderer, intr, check or ViewCheck(),
                               targets)
        if len(poses) >= n_frames:
            return poses
    raise RuntimeError(f"trajectory found only {len(poses)} of {n_frames} acceptable views")


def envelope_poses(rng: np.random.Generator, room_height: float, occupied: np.ndarray, n_frames: int,
                   renderer: MeshRenderer, intr: Intrinsics, check: ViewCheck | None = None,
                   max_pitch_deg: float = 60.0, max_roll_deg: float = 60.0) -> list[np.ndarray]:
    """`n_frames` independent poses over the whole envelope a camera can take in the room:
    eyes anywhere over the free floor from 0.25 m above it to 0.25 m under the ceiling, any
    heading, pitch and roll up to the limits (a robot's low camera, a ceiling mount, a phone
    held sideways)."""
    check = check or ViewCheck()
    region, _ = _walkable(occupied, 0.3)
    cells = np.argwhere(region)
    poses: list[np.ndarray] = []
    for _ in range(200 * n_frames):
        if len(poses) >= n_frames:
            return poses
        ij = cells[rng.integers(len(cells))]
        eye = np.array([(ij[0] + rng.uniform()) * CELL, (ij[1] + rng.uniform()) * CELL,
                        rng.uniform(0.25, max(0.3, room_height - 0.25))])
        pose = camera_pose(eye, rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(-max_pitch_deg, max_pitch_deg)),
                           np.radians(rng.uniform(-max_roll_deg, max_roll_deg)))
        if check.accept(renderer, pose, intr):
            poses.append(pose)
    raise RuntimeError(f"found only {len(poses)} of {n_frames} acceptable envelope views")


def _walkable(occupied: np.ndarray, clearance_m: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    """The largest connected region of floor cells at least `clearance_m` from furniture and
    walls (relaxed when the room is cramped), and the clearance map (metres)."""
    free = ~occupied
    free[:, :1] = free[:, -1:] = False
    free[:1, :] = free[-1:, :] = False
    clearance = ndimage.distance_transform_edt(free) * CELL
    for c in (clearance_m, 0.28, 0.2, 0.12):
        labels, n = ndimage.label(clearance >= c, structure=np.ones((3, 3)))
        if n:
            sizes = ndimage.sum(np.ones_like(labels), labels, index=np.arange(1, n + 1))
            region = labels == (1 + int(np.argmax(sizes)))
            if region.sum() >= 40:
                return region, clearance
    return clearance >= clearance.max() * 0.7, clearance


def _grid_path(region: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]]:
    """Shortest 8-connected path of cells from a to b inside `region` (breadth first)."""
    nx, ny = region.shape
    parent = -np.ones(nx * ny, dtype=np.int64)
    start, goal = a[0] * ny + a[1], b[0] * ny + b[1]
    parent[start] = start
    queue = deque([start])
    steps = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    while queue:
        cur = queue.popleft()
        if cur == goal:
            break
        i, j = divmod(cur, ny)
        for di, dj in steps:
            u, v = i + di, j + dj
            if 0 <= u < nx and 0 <= v < ny and region[u, v]:
                k = u * ny + v
                if parent[k] < 0:
                    parent[k] = cur
                    queue.append(k)
    if parent[goal] < 0:
        return [a]
    path, cur = [], goal
    while cur != start:
        path.append(divmod(int(cur), ny))
        cur = int(parent[cur])
    path.append(a)
    return path[::-1]


def _walk(rng: np.random.Generator, region: np.ndarray, n_points: int) -> np.ndarray:
    """(n_points, 2) metres: a smooth walk through 4-7 spread-out waypoints of `region`,
    evenly spaced along its length."""
    cells = np.argwhere(region)
    n_way = int(rng.integers(4, 8))
    way = [cells[int(rng.integers(len(cells)))]]
    for _ in range(n_way - 1):
        cand = cells[rng.integers(len(cells), size=min(40, len(cells)))]
        d = np.min(np.linalg.norm(cand[:, None, :] - np.array(way)[None], axis=2), axis=1)
        way.append(cand[int(np.argmax(d * rng.uniform(0.6, 1.0, len(d))))])
    pts = [np.array(way[0], dtype=np.float64)]
    for a, b in zip(way[:-1], way[1:], strict=True):
        pts += [np.array(c, dtype=np.float64) for c in _grid_path(region, tuple(a), tuple(b))[1:]]
    pts = np.array(pts)
    if len(pts) < 3:
        pts = np.array([pts[0] + rng.normal(0, 2.0, 2) for _ in range(8)])
    smooth = ndimage.gaussian_filter1d(pts, sigma=6.0, axis=0, mode="nearest")
    seg = np.linalg.norm(np.diff(smooth, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] < 1e-6:
        arc = np.linspace(0.0, 1.0, len(smooth))
    at = np.linspace(0.0, arc[-1], n_points)
    xy = np.stack([np.interp(at, arc, smooth[:, 0]), np.interp(at, arc, smooth[:, 1])], 1)
    return (xy + 0.5) * CELL


def _path_segment(rng: np.random.Generator, room_size: tuple[float, float], occupied: np.ndarray,
                  n_frames: int, renderer: MeshRenderer, intr: Intrinsics, check: ViewCheck,
                  targets: np.ndarray | None = None, oversample: int = 3) -> list[np.ndarray]:
    width, depth = room_size
    region, clearance = _walkable(occupied)
    n_cand = n_frames * oversample
    xy = _walk(rng, region, n_cand)
    t = np.linspace(0.0, 1.0, n_cand)
    room_center = np.array([width / 2, depth / 2, 1.0])
    if targets is None or len(targets) == 0:
        targets = room_center[None]
    # the gaze drifts between points of interest (furniture, the room's middle)
    n_gaze = int(rng.integers(3, 7))
    gaze = np.concatenate([targets[rng.integers(len(targets), size=n_gaze)], room_center[None]])
    gaze = gaze[rng.permutation(len(gaze))]
    knots = np.linspace(0.0, 1.0, len(gaze))
    gaze_t = np.stack([np.interp(t, knots, gaze[:, k]) for k in range(3)], 1)
    gaze_t = ndimage.gaussian_filter1d(gaze_t, sigma=max(1.0, n_cand / 25), axis=0, mode="nearest")
    height = np.clip(rng.uniform(1.15, 1.6) + _smooth_signal(rng, t, 0.18, max_freq=2.0), 1.0, 1.8)
    yaw_noise = _smooth_signal(rng, t, np.radians(rng.uniform(10, 35)), max_freq=3.0)
    pitch_noise = _smooth_signal(rng, t, np.radians(8), max_freq=3.0)
    roll = _smooth_signal(rng, t, np.radians(rng.uniform(2, 10)), max_freq=3.0)

    poses: list[np.ndarray] = []
    for k in range(0, n_cand, oversample):
        # try this path sample and the next ones, then bend the gaze to the room's middle
        accepted = None
        for j in range(k, min(k + oversample, n_cand)):
            eye = np.array([xy[j, 0], xy[j, 1], height[j]])
            for target in (gaze_t[j], room_center):
                d = target - eye
                # look past nearby targets rather than down at them, as people filming a room do
                reach = max(float(np.linalg.norm(d[:2])), 1.8)
                yaw = np.arctan2(d[1], d[0]) + (yaw_noise[j] if target is not room_center else 0.0)
                pitch = np.clip(np.arctan2(d[2], reach) + pitch_noise[j], np.radians(-40), np.radians(12))
                pose = camera_pose(eye, yaw, pitch, roll[j])
                if check.accept(renderer, pose, intr):
                    accepted = pose
                    break
            if accepted is not None:
                break
        if accepted is not None:
            poses.append(accepted)
        if len(poses) >= n_frames:
            break
    return poses


def interest_points(placements) -> np.ndarray:
    """(K, 3) centres of the placed objects (scenes.synth.rooms.Placement) at half height."""
    pts = [p.position + np.array([0.0, 0.0, max(0.5 * p.model.height, 0.5)]) for p in placements]
    return np.array(pts) if pts else np.zeros((0, 3))


def densified(poses: list[np.ndarray], per_step: int) -> list[np.ndarray]:
    """The path through `poses` with per_step - 1 poses between each two (positions along the
    line, rotations along the shortest arc): a handheld walk sampled as a tracking client
    sends its frames."""
    from scipy.spatial.transform import Rotation, Slerp

    if per_step <= 1 or len(poses) < 2:
        return list(poses)
    out: list[np.ndarray] = []
    for a, b in zip(poses[:-1], poses[1:], strict=True):
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))
        for k in range(per_step):
            f = k / per_step
            pose = np.eye(4)
            pose[:3, :3] = slerp([f]).as_matrix()[0]
            pose[:3, 3] = (1 - f) * a[:3, 3] + f * b[:3, 3]
            out.append(pose)
    out.append(poses[-1])
    return out
