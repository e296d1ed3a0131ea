"""'paper': GATs-Loc as published, the generic networks end to end.

prepare embeds the mesh with the graph-attention mesh encoder (ONNX, float16 per vertex);
localize: preprocess -> encode (grid encoder) -> route (vertices down the 7-level grid of
image cells) -> correspond -> RANSAC-Kabsch -> ICP -> confidence.
"""
from __future__ import annotations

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
from methods.paper import confidence
from methods.paper.correspond import Correspondences, correspondences
from methods.paper.encoders import ModelBundle
from methods.paper.features import neighbour_lists, normalisation, vertex_features
from methods.paper.routing import RoutingConfig, route, split_levels
from methods.solved import refined_outcome


@dataclass
class PaperConfig:
    """confidence_threshold: below it an answer is 'limited'; min_valid_depth: fraction of
    pixels with depth below which no pose is tried; icp: refine the RANSAC pose or not."""

    confidence_threshold: float = DEFAULT_THRESHOLD
    min_valid_depth: float = 0.05
    icp: bool = True
    seed: int = 0
    routing: RoutingConfig = field(default_factory=RoutingConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    icp_config: IcpConfig = field(default_factory=IcpConfig)


@dataclass
class PaperState:
    """The scene's vertex embeddings cut into one contiguous array per routing level, the
    model that made them, and the static surfaces' ICP target."""

    bundle: ModelBundle
    levels: list[np.ndarray]
    target: IcpTarget


class Paper(Method[PaperConfig, PaperState]):
    name = "paper"
    Config = PaperConfig
    presets = {"default": {}, "no-icp": {"icp": False}}
    needs_models = True
    # the graph network over the whole mesh runs in the learn job, after the registration
    learns = True
    format = 1

    def bundle(self, model: str) -> ModelBundle:
        try:
            return self.resources.model(model)  # type: ignore[no-any-return]
        except KeyError:
            raise MethodUnavailable(f"model {model!r} is not installed in this worker") from None

    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        mesh = registration.mesh
        bundle = self.bundle(registration.model)
        center, scale = normalisation(mesh.vertices)
        neighbours = neighbour_lists(mesh.faces, len(mesh), bundle.neighbours)
        clock.lap("neighbours")
        registration.progress(0.2)
        features = vertex_features(mesh.vertices, mesh.normals, mesh.colors, mesh.semantic_colors, center, scale)
        embeddings = np.ascontiguousarray(bundle.embed_mesh(features, neighbours), dtype=np.float16)
        clock.lap("mesh_encoder")
        registration.progress(1.0)
        meta = {"model": bundle.name, "model_version": str(bundle.meta.get("version", "")),
                "neighbours": int(bundle.neighbours), "center": [float(x) for x in center], "scale": float(scale)}
        return Artifacts({"embeddings": embeddings}, meta, self.format)

    def load(self, scene: LoadedScene) -> PaperState:
        art, mesh = scene.artifacts[self.name], scene.mesh
        bundle = self.bundle(art.meta.get("model") or scene.model)
        levels = split_levels(art.arrays["embeddings"], bundle.level_dims)
        # the views method's target when it runs here (it stores the packed table); built from
        # the mesh otherwise
        target = scene.shared("icp:static", lambda: target_with_grid(
            mesh.vertices, mesh.faces, mesh.normals, mesh.colors, mesh.static, NO_GRID, None))
        return PaperState(bundle, levels, target)

    def hypothesis(self, frame: Frame, scene: LoadedScene,
                   clock: StageClock) -> tuple[PoseEstimate, Correspondences]:
        """The RANSAC pose of the frame's routed correspondences (no ICP)."""
        state: PaperState = scene.state(self.name)
        cfg = self.config
        netframe = state.bundle.prepare(frame.color, frame.depth, frame.intrinsics)
        clock.lap("preprocess")
        image_embedding = state.bundle.encode_image(netframe)
        clock.lap("encode")
        routed = route(state.bundle, state.levels, image_embedding, cfg.routing)
        clock.lap("route")
        corr = correspondences(routed, netframe, scene.mesh.vertices, scene.mesh.static)
        clock.lap("correspond")
        estimate = solve_pose(corr.camera_points, corr.world_points, corr.static, corr.weights, cfg.ransac,
                              np.random.default_rng(cfg.seed))
        clock.lap("solve_pose")
        return estimate, corr

    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        cfg = self.config
        estimate, corr = self.hypothesis(frame, scene, clock)
        state: PaperState = scene.state(self.name)
        return refined_outcome(frame, estimate, len(corr), state.target, cfg.icp, cfg.icp_config, cfg.seed,
                               cfg.confidence_threshold, clock, confidence.pose_confidence,
                               confidence.confidence_features, confidence.FEATURES)
