"""Gravity as the client's IMU measures it: which poses agree with it, and the nearest pose that does.

A phone, a headset or a robot knows the direction of gravity in its camera frame within a
degree or two. A pose world_from_camera (rotation R) agrees with it when R maps that direction
onto the scene's down (-up): two of the three rotational degrees of freedom are then known, and
a search need only find the heading and the position.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The answer's gravity may differ from the client's by at most this (degrees): the contract's
# promise; an IMU at rest is good to a degree or two.
TOLERANCE_DEG = 5.0


@dataclass(frozen=True)
class Gravity:
    """camera: (3,) unit direction of gravity in camera coordinates (OpenCV axes: x right,
    y down, z forward); up: (3,) unit up of the scene's world frame (against gravity)."""

    camera: np.ndarray
    up: np.ndarray

    @classmethod
    def of(cls, camera: np.ndarray | None, up: np.ndarray) -> Gravity | None:
        """The gravity of a frame in a scene, or None when the frame has none."""
        if camera is None:
            return None
        c = np.asarray(camera, np.float64)
        u = np.asarray(up, np.float64)
        return cls(c / np.linalg.norm(c), u / np.linalg.norm(u))

    def angle_deg(self, poses: np.ndarray) -> np.ndarray:
        """(K,) degrees between each pose's gravity (R @ camera) and the scene's down, for
        poses (K, 4, 4); a (4, 4) pose gives a 0-d array."""
        p = np.asarray(poses, np.float64)
        down = p[..., :3, :3] @ self.camera
        cos = np.clip(down @ -self.up, -1.0, 1.0)
        out: np.ndarray = np.degrees(np.arccos(cos))
        return out

    def align(self, poses: np.ndarray) -> np.ndarray:
        """Each pose (K, 4, 4) (or one (4, 4)) turned about its camera centre by the smallest
        world rotation that makes its gravity the scene's down: the nearest pose that agrees
        with the client (its heading, and its position, unchanged)."""
        p = np.array(poses, np.float64)
        one = p.ndim == 2
        p = p.reshape(-1, 4, 4)
        a = p[:, :3, :3] @ self.camera                      # where each pose puts gravity
        q = rotations_between(a, np.broadcast_to(-self.up, a.shape))
        p[:, :3, :3] = q @ p[:, :3, :3]
        return p[0] if one else p


def rotations_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 3, 3) the smallest rotations taking unit vectors a (K, 3) onto b (K, 3) (Rodrigues;
    half a turn about a perpendicular axis where they are opposite)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    c = np.einsum("kd,kd->k", a, b)
    opposite = (s < 1e-9) & (c < 0)
    if opposite.any():
        # any axis perpendicular to a: a x e for the coordinate axis e least aligned with a
        e = np.eye(3)[np.argmin(np.abs(a[opposite]), axis=1)]
        perp = np.cross(a[opposite], e)
        axis[opposite] = perp
        s[opposite] = np.linalg.norm(perp, axis=1)
    k = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], 0.0)
    angle = np.arctan2(np.where(opposite, 0.0, s), c)
    kx = np.zeros((len(a), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    out: np.ndarray = np.eye(3) + sin * kx + (1.0 - cos) * (kx @ kx)
    return out
