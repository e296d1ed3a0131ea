"""'gatsloc': GATs-Loc as a service. A generic grid encoder (trained once, frozen), per-scene vertex
embeddings learned from renders of the registered mesh, vertices routed down the grid of the
frame's cells, RANSAC-Kabsch on the routed correspondences, ICP.

prepare (the learn job): render the mesh over the whole pose envelope, scatter the encoder's
cell embeddings onto the vertices each view sees (`table`). localize: encode -> route
(`match`) -> RANSAC-Kabsch -> ICP -> confidence. The pose comes from the frame's own
correspondences only; `hypotheses` gives the best few RANSAC poses to compositions.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field

import numpy as np

from core.icp import NO_GRID, IcpConfig, IcpTarget, target_with_grid
from core.ransac import PoseEstimate, RansacConfig, solve_pose
from core.timing import StageClock
from methods.base import (
    DEFAULT_THRESHOLD,
    Artifacts,
    Frame,
    LoadedScene,
    Method,
    MethodUnavailable,
    Outcome,
    Registration,
)
from methods.gatsloc import confidence
from methods.gatsloc.encoder import GridEncoder, grid_input
from methods.gatsloc.match import MatchConfig, Matches, TableMatrices, route
from methods.gatsloc.table import LearnConfig, VertexTable, learn_table
from methods.solved import refined_outcome

DEFAULT_ENCODER = "gatsloc-grid"
MODELS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "models")

_encoders: dict[str, GridEncoder] = {}
_encoders_lock = threading.Lock()


def grid_encoder(models_dir: str, name: str) -> GridEncoder:
    """The installed grid encoder `name`, loaded once per process."""
    folder = os.path.join(models_dir or MODELS_DIR, name)
    with _encoders_lock:
        if folder not in _encoders:
            if not GridEncoder.present(folder):
                raise MethodUnavailable(f"grid encoder {name!r} is not installed under {models_dir or MODELS_DIR}")
            _encoders[folder] = GridEncoder(folder)
        return _encoders[folder]


@dataclass
class GatsLocConfig:
    """encoder: the installed grid encoder (a folder under the models directory);
    confidence_threshold: below it an answer is 'limited'; min_valid_depth: fraction of pixels
    with depth below which no pose is tried; icp: refine the RANSAC pose; hypotheses: RANSAC
    poses handed to a composition's verification."""

    encoder: str = DEFAULT_ENCODER
    confidence_threshold: float = DEFAULT_THRESHOLD
    min_valid_depth: float = 0.05
    icp: bool = True
    hypotheses: int = 4
    seed: int = 0
    learn: LearnConfig = field(default_factory=LearnConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    # a row's point is the mean of a 6 cm voxel's surface and a cell's the surface under its
    # centre: a right correspondence is a few centimetres off, which the solver's thresholds
    # and ICP's anchor check must allow
    ransac: RansacConfig = field(default_factory=lambda: RansacConfig(
        inlier_threshold=0.08, min_inliers=8, rigid_tolerance=0.06))
    icp_config: IcpConfig = field(default_factory=lambda: IcpConfig(anchor_threshold=0.10, anchor_keep=0.8))


@dataclass
class GatsLocState:
    table: VertexTable
    matrices: TableMatrices
    target: IcpTarget
    encoder: GridEncoder


class GatsLoc(Method[GatsLocConfig, GatsLocState]):
    name = "gatsloc"
    Config = GatsLocConfig
    presets = {
        "default": {},
        "no-icp": {"icp": False},
        # fewer views learned: registration in a fraction of the time (tests, demos)
        "sparse": {"learn": {"views": 96}},
    }
    learns = True
    format = 1

    def encoder(self) -> GridEncoder:
        return grid_encoder(self.resources.models_dir, self.config.encoder)

    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        mesh = registration.mesh
        enc = self.encoder()
        table = learn_table(mesh.vertices, mesh.faces, mesh.colors, mesh.static, mesh.up, enc, self.config.learn,
                            extra_views=registration.keyframes, progress=registration.progress)
        clock.lap("learn_table")
        meta = {"encoder": enc.name, "encoder_version": str(enc.meta.get("version", "")), "rows": len(table)}
        return Artifacts(table.arrays(), meta, self.format)

    def load(self, scene: LoadedScene) -> GatsLocState:
        art, mesh = scene.artifacts[self.name], scene.mesh
        table = VertexTable.from_arrays(art.arrays)
        target = scene.shared("icp:static", lambda: target_with_grid(
            mesh.vertices, mesh.faces, mesh.normals, mesh.colors, mesh.static, NO_GRID, None))
        return GatsLocState(table, TableMatrices.of(table), target, self.encoder())

    def matches(self, frame: Frame, state: GatsLocState, clock: StageClock) -> Matches:
        gi = grid_input(frame.color, frame.depth, frame.intrinsics)
        clock.lap("preprocess")
        fine, coarse = state.encoder.encode(gi.x)
        clock.lap("encode")
        m = route(gi, fine, coarse, state.table, state.matrices, self.config.match)
        clock.lap("route")
        return m

    def hypothesis(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> tuple[PoseEstimate, Matches]:
        """The RANSAC-Kabsch pose of the frame's routed correspondences (no ICP)."""
        state: GatsLocState = scene.state(self.name)
        m = self.matches(frame, state, clock)
        estimate = self._solve(m, np.arange(len(m)), np.random.default_rng(self.config.seed))
        clock.lap("solve_pose")
        return estimate, m

    def _solve(self, m: Matches, rows: np.ndarray, rng: np.random.Generator) -> PoseEstimate:
        """RANSAC-Kabsch on the listed matches, each drawn by its similarity to the fourth power."""
        return solve_pose(m.camera[rows], m.world[rows], np.ones(len(rows), bool),
                          np.clip(m.score[rows], 1e-3, None) ** 4, self.config.ransac, rng)

    def hypotheses(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> tuple[np.ndarray, int]:
        """(H, 4, 4) up to `hypotheses` RANSAC poses of distinct inlier sets, best first, and the
        number of correspondences they came from."""
        estimate, m = self.hypothesis(frame, scene, clock)
        poses: list[np.ndarray] = []
        remaining = np.ones(len(m), bool)
        current = estimate
        rng = np.random.default_rng(self.config.seed + 1)
        while current.world_from_camera is not None and len(poses) < self.config.hypotheses:
            poses.append(current.world_from_camera)
            if current.inlier_mask is None:
                break
            idx = np.flatnonzero(remaining)
            remaining[idx[current.inlier_mask]] = False
            idx = np.flatnonzero(remaining)
            if len(idx) < self.config.ransac.min_inliers:
                break
            current = self._solve(m, idx, rng)
        clock.lap("hypotheses")
        return (np.stack(poses) if poses else np.zeros((0, 4, 4))), len(m)

    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        cfg = self.config
        estimate, m = self.hypothesis(frame, scene, clock)
        state: GatsLocState = scene.state(self.name)
        mask = estimate.inlier_mask if estimate.inlier_mask is not None else np.zeros(len(m), bool)
        return refined_outcome(frame, estimate, len(m), state.target, cfg.icp, cfg.icp_config, cfg.seed,
                               cfg.confidence_threshold, clock, confidence.pose_confidence,
                               confidence.confidence_features, confidence.FEATURES, (m.camera[mask], m.world[mask]))
