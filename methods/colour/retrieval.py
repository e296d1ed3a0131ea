"""Views of the scene retrieved by the look of the frame: where 'colour' starts render matching
when the table's hypotheses explain too little of the frame.

Registration renders views over the same pose envelope the vertex table learns from and encodes
each as a frame without depth is encoded (colour alone); a view's descriptor is the normalised
mean of its coarse cell embeddings. A query's descriptor is the same mean of its own coarse cells,
and the views are ranked by cosine. The ranking is coarse (a mean forgets where in the image each
thing is), but render matching converges from views a metre or more away, so a few distinct
views near the top are enough to start from where the table's routing found nothing.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from core.render import MeshRenderer
from methods.gatsloc.encoder import GridEncoder, grid_input
from methods.gatsloc.table import LearnConfig, envelope_poses, view_intrinsics


@dataclass
class RetrievalConfig:
    """views: renders over the pose envelope that form the index (0: no index, no fallback);
    candidates: distinct views of the top of the ranking that are render-matched;
    below_inliers: the fallback runs when no first render-match round of the table's hypotheses
    has this many inliers (right answers mostly have several hundred); settle: the most further
    first rounds, at the first round's threshold, for the best `candidates` of what the
    fallback gives, until one reaches below_inliers (a view a metre or two away comes within
    some tens of centimetres in one round, from where the next converges); seed: of the views'
    poses and fields of view."""

    views: int = 1200
    candidates: int = 3
    below_inliers: int = 150
    settle: int = 2
    seed: int = 5


@dataclass
class ViewDescriptors:
    """poses (V, 4, 4) float32 world_from_camera; descriptors (V, D) float16 unit vectors."""

    poses: np.ndarray
    descriptors: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return {"view_poses": self.poses, "view_descriptors": self.descriptors}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ViewDescriptors:
        """The stored index; artifacts without one (a state built for render matching alone, as
        `tools.eval.colour_camera` builds it) give an index of no views, which retrieves none."""
        if "view_poses" not in arrays:
            return cls(np.zeros((0, 4, 4), np.float32), np.zeros((0, 0), np.float16))
        return cls(np.asarray(arrays["view_poses"], np.float32), np.asarray(arrays["view_descriptors"], np.float16))

    def __len__(self) -> int:
        return len(self.poses)

    def ranked(self, coarse: np.ndarray) -> np.ndarray:
        """View indices, most alike first, for a frame's (N, D) coarse cell embeddings."""
        q = pooled(coarse)
        order: np.ndarray = np.argsort(-(self.descriptors.astype(np.float32) @ q), kind="stable")
        return order


def pooled(coarse: np.ndarray) -> np.ndarray:
    """(D,) the normalised mean of (N, D) cell embeddings."""
    d = np.asarray(coarse, np.float32).mean(axis=0)
    out: np.ndarray = d / max(float(np.linalg.norm(d)), 1e-6)
    return out


def build_descriptors(vertices: np.ndarray, up: np.ndarray, renderer: MeshRenderer, encoder: GridEncoder,
                      learn: LearnConfig, cfg: RetrievalConfig,
                      progress: Callable[[float], None] | None = None) -> ViewDescriptors:
    """`cfg.views` renders over the envelope of `learn` (its limits and render size, not its
    count or seed), each encoded without depth."""
    envelope = replace(learn, views=cfg.views, seed=cfg.seed)
    poses = envelope_poses(vertices, up, renderer, envelope) if cfg.views > 0 else np.zeros((0, 4, 4))
    rng = np.random.default_rng(cfg.seed + 1)
    out = np.zeros((len(poses), encoder.dim), np.float16)
    for i, pose in enumerate(poses):
        intr = view_intrinsics(rng, envelope)
        r = renderer.render(pose, intr, with_vertex=False)
        _, coarse = encoder.encode(grid_input(r.color, None, intr).x)
        out[i] = pooled(coarse)
        if progress is not None and i % 16 == 0:
            progress(i / len(poses))
    if progress is not None:
        progress(1.0)
    return ViewDescriptors(np.asarray(poses, np.float32).reshape(-1, 4, 4), out)
