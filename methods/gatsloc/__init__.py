"""'gatsloc': GATs-Loc as a service. A generic grid encoder (trained once, frozen), per-scene vertex
embeddings learned from renders of the registered mesh, vertices routed down the grid of the
frame's cells, RANSAC-Kabsch on the routed correspondences, ICP.

prepare (the learn job): render the mesh over the whole pose envelope, scatter the encoder's
cell embeddings onto the vertices each view sees (`table`). localize: encode -> route
(`match`) -> RANSAC-Kabsch, keeping its best few hypotheses that are different places ->
ICP of each against the mesh, the best fit the answer (the views method's verification and its
confidence model of the fit). The pose comes from the frame's own correspondences only;
`hypotheses` gives the same few RANSAC poses to compositions.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field

import numpy as np

from core.icp import NO_GRID, IcpConfig, IcpTarget, target_with_grid
from core.ransac import PoseEstimate, RansacConfig, solve_poses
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
    failed,
)
from methods.gatsloc import confidence
from methods.gatsloc.encoder import GridEncoder, grid_input
from methods.gatsloc.match import MatchConfig, Matches, TableMatrices, route
from methods.gatsloc.table import LearnConfig, VertexTable, learn_table
from methods.solved import refined_outcome
from methods.views import verified_answer, verify_near_prior
from methods.views.confidence import AMBIGUITY_MARGIN
from methods.views.retrieve import RetrieveConfig, near_config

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
    with depth below which no pose is tried; hypotheses: RANSAC poses that are different places,
    verified against the mesh (`verify`) and handed to a composition's verification; verify:
    the answer is the hypothesis whose ICP fits the frame's depth best (`verification`, the
    views method's check, with its confidence model of the fit), else the best RANSAC pose
    refined by ICP (`icp`) with the RANSAC statistics' confidence; track: how the poses near
    a frame's prior are verified."""

    encoder: str = DEFAULT_ENCODER
    confidence_threshold: float = DEFAULT_THRESHOLD
    min_valid_depth: float = 0.05
    icp: bool = True
    hypotheses: int = 4
    verify: bool = True
    ambiguity_margin: float = AMBIGUITY_MARGIN
    seed: int = 0
    learn: LearnConfig = field(default_factory=LearnConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    # a row's point is the mean of a 6 cm voxel's surface and a cell's the surface under its
    # centre: a right correspondence is a few centimetres off, which the solver's thresholds
    # and ICP's anchor check must allow; the verification of several hypotheses lets RANSAC
    # stop drawing sooner
    ransac: RansacConfig = field(default_factory=lambda: RansacConfig(
        inlier_threshold=0.08, min_inliers=8, rigid_tolerance=0.06, max_draws=4096))
    icp_config: IcpConfig = field(default_factory=lambda: IcpConfig(anchor_threshold=0.10, anchor_keep=0.8))
    # a few hypotheses to verify, not a room's worth of views: one full ICP, for the best
    verification: RetrieveConfig = field(default_factory=lambda: RetrieveConfig(refine=1))
    track: RetrieveConfig = field(default_factory=near_config)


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
        "no-icp": {"icp": False, "verify": False},
        # the best RANSAC pose refined by ICP, no verification of the others
        "single": {"verify": False},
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
        match = self.config.match
        return GatsLocState(table, TableMatrices.of(table, match.gate_spacing, match.group_rows), target,
                            self.encoder())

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
        estimates, m = self._estimates(frame, scene, clock, 1)
        return estimates[0], m

    def _estimates(self, frame: Frame, scene: LoadedScene, clock: StageClock,
                   count: int) -> tuple[list[PoseEstimate], Matches]:
        """Up to `count` RANSAC-Kabsch poses of one RANSAC on the frame's routed correspondences,
        each drawn by its similarity to the fourth power, that are different places, best first."""
        state: GatsLocState = scene.state(self.name)
        m = self.matches(frame, state, clock)
        estimates = solve_poses(m.camera, m.world, np.ones(len(m), bool), np.clip(m.score, 1e-3, None) ** 4,
                                self.config.ransac, np.random.default_rng(self.config.seed), count=count)
        clock.lap("solve_pose")
        return estimates, m

    def hypotheses(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> tuple[np.ndarray, int]:
        """(H, 4, 4) up to `hypotheses` RANSAC poses that are different places, best first, and
        the number of correspondences they came from."""
        estimates, m = self._estimates(frame, scene, clock, self.config.hypotheses)
        poses = [e.world_from_camera for e in estimates if e.world_from_camera is not None]
        return (np.stack(poses) if poses else np.zeros((0, 4, 4))), len(m)

    def track(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome | None:
        """The verification of the prior and a few poses around it: no encoder, no routing."""
        cfg = self.config
        state: GatsLocState = scene.state(self.name)
        return verify_near_prior(frame, state.target, None, cfg.track, cfg.seed, clock,
                                 cfg.confidence_threshold, cfg.ambiguity_margin)

    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        cfg = self.config
        state: GatsLocState = scene.state(self.name)
        if cfg.verify:
            poses, correspondences = self.hypotheses(frame, scene, clock)
            if not len(poses):
                return failed("no_hypothesis", clock, 0, correspondences)
            return verified_answer(poses, frame, state.target, None, cfg.verification, cfg.seed, clock,
                                   correspondences, cfg.confidence_threshold, cfg.ambiguity_margin)
        estimate, m = self.hypothesis(frame, scene, clock)
        mask = estimate.inlier_mask if estimate.inlier_mask is not None else np.zeros(len(m), bool)
        return refined_outcome(frame, estimate, len(m), state.target, cfg.icp, cfg.icp_config, cfg.seed,
                               cfg.confidence_threshold, clock, confidence.pose_confidence,
                               confidence.confidence_features, confidence.FEATURES, (m.camera[mask], m.world[mask]))
