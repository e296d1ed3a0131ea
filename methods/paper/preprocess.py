"""RGB-D frame -> the network input (1, 4, 288, 512), used by training and runtime alike.

Any image is resized to NET_WIDTH x NET_HEIGHT (intrinsics scaled); a portrait image is first
rotated 90 degrees clockwise to landscape, and `camera_from_net` maps points of the rotated
camera back into the camera the client gave us.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image

from core.geometry import NET_HEIGHT, NET_WIDTH, ROTATED_FROM_PORTRAIT, Intrinsics, invert_rigid, resize_nearest


@dataclass(frozen=True)
class Normalisation:
    """Per-channel (x - mean) / std of the network input; colour in [0, 1], depth in metres.

    Written into the ONNX metadata at export and read back by ModelBundle, so a model is
    always fed the way it was trained.
    """

    rgb_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    rgb_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    depth_mean: float = 2.0
    depth_std: float = 1.5
    max_depth: float = 10.0

    def to_dict(self) -> dict[str, Any]:
        return {"rgb_mean": list(self.rgb_mean), "rgb_std": list(self.rgb_std),
                "depth_mean": self.depth_mean, "depth_std": self.depth_std, "max_depth": self.max_depth}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation:
        return cls(tuple(d["rgb_mean"]), tuple(d["rgb_std"]), float(d["depth_mean"]),
                   float(d["depth_std"]), float(d.get("max_depth", 10.0)))


DEFAULT_NORMALISATION = Normalisation()


@dataclass
class NetFrame:
    """One frame as the networks see it.

    rgbd: (1, 4, 288, 512) float32 normalised RGB + depth (invalid depth is 0 m before
    normalisation); color: (288, 512, 3) uint8; depth: (288, 512) float32 metres, 0 = invalid;
    intrinsics: of the net image; camera_from_net: (4, 4) float64, net-camera points -> the
    original camera (identity for landscape input); rotated: True when the input was portrait.
    """

    rgbd: np.ndarray
    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    camera_from_net: np.ndarray
    rotated: bool


def resize_color(color: np.ndarray, width: int = NET_WIDTH, height: int = NET_HEIGHT) -> np.ndarray:
    """(H, W, 3) uint8 -> (height, width, 3) uint8, bilinear."""
    if color.shape[:2] == (height, width):
        return color
    return np.asarray(Image.fromarray(color).resize((width, height), Image.Resampling.BILINEAR))


def resize_depth(depth: np.ndarray, width: int = NET_WIDTH, height: int = NET_HEIGHT) -> np.ndarray:
    """(H, W) float32 metres -> (height, width), nearest neighbour so that object edges do not
    blend foreground and background into depths that exist nowhere."""
    out: np.ndarray = resize_nearest(depth, width, height).astype(np.float32, copy=False)
    return out


def normalise_rgbd(color: np.ndarray, depth: np.ndarray,
                   norm: Normalisation = DEFAULT_NORMALISATION) -> np.ndarray:
    """(H, W, 3) uint8 + (H, W) metres -> (4, H, W) float32 network channels.

    Each colour channel is read through a table of its 256 normalised values, computed with the
    same float32 operations as the whole image would be ((v / 255 - mean) / std): the same
    bits at a fraction of the cost of converting every pixel."""
    out = np.empty((4,) + depth.shape, dtype=np.float32)
    levels = np.arange(256, dtype=np.uint8).astype(np.float32) / 255.0
    for c in range(3):
        np.take((levels - norm.rgb_mean[c]) / norm.rgb_std[c], color[..., c], out=out[c])
    out[3] = (depth - norm.depth_mean) / norm.depth_std
    return out


def prepare_frame(color: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                  norm: Normalisation = DEFAULT_NORMALISATION) -> NetFrame:
    """Resize (and, for portrait input, rotate) one RGB-D frame for the networks.

    color: (H, W, 3) uint8; depth: (H, W) float32 metric z-depth, 0 = no measurement (values
    beyond norm.max_depth or non-finite count as none); intr: intrinsics of `color`. Colour and
    depth must have the same size.
    """
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"color must be (H, W, 3) uint8, got {color.shape} {color.dtype}")
    if depth.shape != color.shape[:2]:
        raise ValueError(f"depth {depth.shape} must match color {color.shape[:2]}")
    if (intr.width, intr.height) != (color.shape[1], color.shape[0]):
        raise ValueError("intrinsics width/height must match the image")
    intr.validate()
    camera_from_net = np.eye(4)
    rotated = color.shape[0] > color.shape[1]
    if rotated:
        color = np.ascontiguousarray(np.rot90(color, k=-1))
        depth = np.ascontiguousarray(np.rot90(depth, k=-1))
        intr = intr.rotated_to_landscape()
        camera_from_net = invert_rigid(ROTATED_FROM_PORTRAIT)
    net_color = resize_color(color)
    net_depth = resize_depth(depth.astype(np.float32, copy=False))
    # nearest-neighbour resizing only picks pixels: testing the resized map tests the pixels it kept
    net_depth = np.where(np.isfinite(net_depth) & (net_depth > 0) & (net_depth <= norm.max_depth), net_depth, 0.0)
    net_intr = intr.scaled(NET_WIDTH, NET_HEIGHT)
    rgbd = normalise_rgbd(net_color, net_depth, norm)[None]
    return NetFrame(rgbd, net_color, net_depth, net_intr, camera_from_net, rotated)
