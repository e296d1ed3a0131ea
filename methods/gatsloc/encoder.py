"""The generic grid encoder as the runtime and the learn job see it: frame -> network input, and
the ONNX session that turns it into two L2-normalised grids of cell embeddings.

The encoder is fully convolutional. A frame is resized to GRID_WIDTH pixels across (its aspect
kept, intrinsics scaled) and padded at the bottom to a multiple of the coarsest stride, so any
camera is fed at about the same angular resolution it was trained at. Training
(`models/train/grid.py`) builds its input with `grid_input` too.
"""
from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image

from core.geometry import Intrinsics
from methods.paper.preprocess import resize_color, resize_depth

GRID_WIDTH = 320
# the deepest feature map is 1/32 of the input; the grids are 1/8 (fine) and 1/16 (coarse)
PAD_TO = 32
FINE_STRIDE = 8
COARSE_STRIDE = 16
CHANNELS = 5
MAX_DEPTH = 10.0
DEPTH_MEAN, DEPTH_STD = 2.0, 1.5


@dataclass
class GridInput:
    """x: (1, 5, H, W) float32 network input (standardised RGB, depth, depth mask), H a multiple
    of PAD_TO; depth: (h, W) float32 metres of the resized frame (h <= H rows are real);
    intrinsics: of the resized frame."""

    x: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics

    @property
    def grid_shape(self) -> tuple[int, int]:
        return self.x.shape[2] // FINE_STRIDE, self.x.shape[3] // FINE_STRIDE


def net_size(width: int, height: int) -> tuple[int, int]:
    """(w, h) of the resized frame before padding."""
    return GRID_WIDTH, max(PAD_TO, int(round(height * GRID_WIDTH / width)))


def standardised_rgb(color: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, H, W) float32, each channel to zero mean and unit spread over the
    image: a change of exposure or white balance moves no value."""
    out = np.empty((3, *color.shape[:2]), np.float32)
    levels = np.arange(256, dtype=np.float64)
    for ch in range(3):
        # mean and spread from the channel's histogram, the values through a 256-entry table
        plane = np.ascontiguousarray(color[..., ch])
        hist = np.bincount(plane.ravel(), minlength=256).astype(np.float64)
        n = max(hist.sum(), 1.0)
        mean = float(hist @ levels) / n
        std = float(np.sqrt(max(float(hist @ (levels - mean) ** 2) / n, 0.0))) + 8.0
        np.take(((levels - mean) / std).astype(np.float32), plane, out=out[ch])
    return out


def grid_input(color: np.ndarray, depth: np.ndarray | None, intr: Intrinsics) -> GridInput:
    """One frame (color (H, W, 3) uint8, depth (H, W) metres or None, intrinsics of color) as
    the encoder's input. Without depth the depth channels are zero, as in training's dropout."""
    h0, w0 = color.shape[:2]
    w, h = net_size(w0, h0)
    hp = -(-h // PAD_TO) * PAD_TO
    x = np.zeros((1, CHANNELS, hp, w), np.float32)
    if (w0, h0) == (2 * w, 2 * h):
        # the common halving (640 x 480 -> 320 x 240): PIL's 2 x 2 box (the rounded mean of
        # each 2 x 2 block), several times faster than a resampling resize
        rgb = np.asarray(Image.fromarray(np.ascontiguousarray(color)).reduce(2))
    else:
        rgb = resize_color(color, w, h)
    x[0, :3, :h] = standardised_rgb(rgb)
    d = np.zeros((h, w), np.float32)
    if depth is not None:
        # nearest neighbour first: the non-finite values of a quarter of the pixels to clean
        d = np.nan_to_num(resize_depth(depth.astype(np.float32, copy=False), w, h), nan=0.0, posinf=0.0)
        d = np.where((d > 0) & (d <= MAX_DEPTH), d, 0.0).astype(np.float32)
        valid = d > 0
        x[0, 3, :h] = np.where(valid, (d - DEPTH_MEAN) / DEPTH_STD, 0.0)
        x[0, 4, :h] = valid
    return GridInput(x, d, intr.scaled(w, h))


@functools.lru_cache(maxsize=16)
def cell_centres(rows: int, cols: int, stride: int) -> np.ndarray:
    """(rows * cols, 2) float64 pixel (u, v) of each cell's centre, row-major; read-only (one
    array per grid shape, shared by every frame of that shape)."""
    v, u = np.mgrid[0:rows, 0:cols]
    out = np.stack([(u.ravel() + 0.5) * stride - 0.5, (v.ravel() + 0.5) * stride - 0.5], axis=1)
    out.flags.writeable = False
    return out


class GridEncoder:
    """The ONNX grid encoder of one model folder: `encode(x)` -> fine (Hf*Wf, D) and coarse
    (Hc*Wc, D) float32 unit rows, row-major over the cells."""

    FILE = "grid_encoder.onnx"

    def __init__(self, folder: str, threads: int = 0) -> None:
        import onnxruntime as ort

        path = os.path.join(folder, self.FILE)
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        # idle pool threads that spin burn the core that routing, RANSAC and the decoder of
        # the same localisation need next
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
        self.session = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.meta: dict[str, Any] = json.loads(meta.get("reloc", "{}"))
        self.name = os.path.basename(os.path.normpath(folder))
        self.dim = int(self.meta.get("dim", 0))

    @staticmethod
    def present(folder: str) -> bool:
        return os.path.exists(os.path.join(folder, GridEncoder.FILE))

    def encode(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fine, coarse = self.session.run(None, {"x": x})
        return _rows(fine), _rows(coarse)


def _rows(grid: np.ndarray) -> np.ndarray:
    """(1, D, H, W) -> (H * W, D) contiguous float32."""
    d = grid.shape[1]
    return np.ascontiguousarray(grid[0].reshape(d, -1).T, dtype=np.float32)
