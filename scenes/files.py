"""Reading frame files shared by the dataset readers: colour, 16-bit depth, 4x4 poses."""
from __future__ import annotations

import numpy as np
from PIL import Image

from core.geometry import orthonormalize, resize_nearest


def read_color(path: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def read_depth(path: str, scale: float = 1000.0, invalid: tuple[int, ...] = (0, 65535)) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit PNG of depth * scale; `invalid` raw values -> 0."""
    with Image.open(path) as im:
        raw = np.asarray(im).astype(np.int64)
    if raw.ndim == 3:
        raw = raw[..., 0]
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        depth[raw == v] = 0.0
    return depth


def read_pose(path: str) -> np.ndarray | None:
    """(4, 4) float64 world_from_camera with an orthonormal rotation, or None when the file
    holds no finite pose (some benchmarks write inf/nan for unknown poses)."""
    values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    if values.size < 12 or not np.all(np.isfinite(values[:12])):
        return None
    pose = np.eye(4)
    pose[:3, :] = values[:12].reshape(3, 4) if values.size < 16 else values[:16].reshape(4, 4)[:3, :]
    pose[:3, :3] = orthonormalize(pose[:3, :3])
    return pose


def resize_depth_nearest(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize of a (h, w) depth map to (height, width) (no mixing of depths)."""
    return resize_nearest(depth, width, height)
