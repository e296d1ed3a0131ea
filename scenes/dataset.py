"""The interface every data source presents: synthetic sets, real RIO10, 7-Scenes.

Training, evaluation and benchmarks only talk to `Dataset`; readers for each on-disk layout
implement it. Frames are decoded lazily, one at a time.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from core.geometry import Intrinsics
from core.mesh import SceneMesh


@dataclass
class Frame:
    """One RGB-D frame.

    name: 'seqXX_YY/frame-NNNNNN'; color: (H, W, 3) uint8; depth: (H, W) float32 metric
    z-depth, 0 = no measurement; world_from_camera: (4, 4) float64 or None when unknown.
    """

    name: str
    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    world_from_camera: np.ndarray | None
    changes: dict | None = None
    # the colour camera's, where it is not the depth camera's (`intrinsics`): what a client
    # without depth sends with the colour image
    color_intrinsics: Intrinsics | None = None
    # (4, 4) the colour camera's pose in the depth camera's frame, where they differ: the
    # colour camera is at world_from_camera @ depth_from_color
    depth_from_color: np.ndarray | None = None


@dataclass(frozen=True)
class SequenceRef:
    """One configuration of one scene: scene 'seq01', sequence 'seq01_02'."""

    scene: str
    sequence: str
    split: str  # 'train' | 'val' | 'test'
    held_out: bool = False  # True when the scene is never used for training


class Dataset(Protocol):
    root: str

    def sequences(self, split: str | None = None, held_out: bool | None = None) -> list[SequenceRef]:
        """Sequences of the split ('train', 'val', 'test' or None for all), optionally only
        those of held-out (or only of training) scenes."""

    def reference_mesh(self, scene: str) -> SceneMesh:
        """The registered mesh of the scene (configuration 01)."""

    def sequence_mesh(self, seq: SequenceRef) -> SceneMesh | None:
        """The mesh of this configuration when known (synthetic data), else None."""

    def frames(self, seq: SequenceRef, stride: int = 1) -> Iterator[Frame]:
        """Frames of the sequence in order."""

    def frame_names(self, seq: SequenceRef) -> list[str]:
        """Frame names of the sequence in order, without decoding."""

    def load_frame(self, seq: SequenceRef, name: str) -> Frame:
        """One frame by name."""

    def dynamic_colors(self, scene: str) -> np.ndarray:
        """(K, 3) uint8 semantic colours of movable classes."""
