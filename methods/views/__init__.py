"""'views': the pose from the scene's rendered views and verified ICP, no network.

prepare renders the view index (`index`) and packs the nearest-point tables of the two ICP
targets (the static surfaces; the whole mesh, movable objects too). localize: thumbnail ->
retrieve -> verify -> refine (`retrieve`) -> confidence (`confidence`). It needs no training
and transfers to any mesh.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from core.icp import NO_GRID, IcpTarget, packed_grid, target_with_grid
from core.mesh import MeshArrays
from core.render import MeshRenderer
from core.timing import StageClock
from methods.base import (
    DEFAULT_THRESHOLD,
    Artifacts,
    Frame,
    LoadedScene,
    Method,
    Outcome,
    Registration,
    clipped,
    failed,
    status_of,
)
from methods.views import confidence
from methods.views.index import ViewIndex, ViewIndexConfig, build_view_index, concatenate, keyframe_index
from methods.views.retrieve import (
    PreparedViews,
    RetrieveConfig,
    RetrieveOutcome,
    coarse_thumbnails,
    distinct,
    localize_by_views,
    near_config,
    rolled_candidates,
    verify_poses,
)
from methods.views.twins import Twins, measure_rooms


@dataclass
class ViewsConfig:
    """confidence_threshold: below it an answer is 'limited'; min_valid_depth: fraction of
    pixels with depth below which no pose is tried; ambiguity_margin: see
    `confidence.AMBIGUITY_MARGIN` (0 turns it off); index: how registration renders the view
    index; retrieve: how a frame is matched and verified."""

    confidence_threshold: float = DEFAULT_THRESHOLD
    min_valid_depth: float = 0.05
    ambiguity_margin: float = confidence.AMBIGUITY_MARGIN
    seed: int = 0
    index: ViewIndexConfig = field(default_factory=ViewIndexConfig)
    retrieve: RetrieveConfig = field(default_factory=RetrieveConfig)
    track: RetrieveConfig = field(default_factory=near_config)


@dataclass
class ViewsState:
    """What a worker holds of a scene for this method: the view index ready for comparison,
    the static surfaces' ICP target, the whole mesh's (None when no vertex is movable:
    `target` is then the whole mesh), and the static surfaces' ray caster (`DepthCheck`; None
    without the check): candidates are compared on what has not moved since the scan."""

    views: PreparedViews
    target: IcpTarget
    full_target: IcpTarget | None
    renderer: MeshRenderer | None = None
    twins: Twins | None = None   # the static surfaces' `twins.Twins`


class Views(Method[ViewsConfig, ViewsState]):
    name = "views"
    Config = ViewsConfig
    presets = {
        "default": {},
        # ICP fits the static surfaces only, for scenes whose movable objects have all moved
        "static-surfaces": {"retrieve": {"movable_icp": False}},
        # a denser view index: more positions, for large or cluttered rooms
        "dense": {"index": {"positions": 320}},
        # a sparse view index: registration in a fraction of the time, for small rooms and
        # for services that register many scenes quickly (tests, demos)
        "sparse": {"index": {"positions": 24}},
        # views from near the floor to near the ceiling, pitched from steeply down to up: for
        # cameras anywhere (robots, ceiling mounts, drones); about 2.5 times the memory and the
        # retrieval time of the default index
        "envelope": {"index": {"positions": 240, "height_range": [0.3, 2.4], "pitches_deg": [-60, -40, -20, 0, 20]}},
        # eyes by floor area, four per square metre of free floor (at least 160, at most 800):
        # for large spaces, at the cost of registration time and memory in proportion
        "by-area": {"index": {"positions_per_m2": 4.0, "max_positions": 800}},
    }
    format = 1

    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        mesh = registration.mesh
        # rendering the views is most of the work; the nearest-point tables the rest
        index = build_view_index(mesh.vertices, mesh.faces, mesh.colors, mesh.up, self.config.index,
                                 progress=lambda f: registration.progress(0.8 * f),
                                 scan_poses=registration.scan_poses)
        if registration.keyframes:
            index = concatenate(index, keyframe_index(registration.keyframes))
        coarse_depth, coarse_color = coarse_thumbnails(index)
        clock.lap("views")
        grid, grid_meta = packed_grid(mesh.vertices, mesh.faces, mesh.normals, mesh.static)
        all_grid, all_meta = (NO_GRID, None) if mesh.static.all() else \
            packed_grid(mesh.vertices, mesh.faces, mesh.normals, None)
        clock.lap("icp_grid")
        registration.progress(1.0)
        # the box-like rooms of the static surfaces, for the answers' twins (`twins.Twins`)
        rooms = measure_rooms(mesh.vertices[mesh.static], mesh.up, static_renderer(mesh)) \
            if self.config.retrieve.twins and mesh.static.sum() >= 4 else np.zeros((0, 4))
        clock.lap("rooms")
        arrays = {**index.arrays(), "coarse_depth": coarse_depth, "coarse_color": coarse_color,
                  "icp_grid": grid, "icp_grid_all": all_grid, "twin_rooms": rooms}
        return Artifacts(arrays, {"icp_grid": grid_meta, "icp_grid_all": all_meta, "views": len(index)}, self.format)

    def load(self, scene: LoadedScene) -> ViewsState:
        art, mesh = scene.artifacts[self.name], scene.mesh

        def target(static: np.ndarray | None, key: str) -> IcpTarget:
            return target_with_grid(mesh.vertices, mesh.faces, mesh.normals, mesh.colors, static, art.arrays[key],
                                    art.meta.get(key))

        # the two targets on two threads: inflating the tables and most of numpy let go of the GIL
        with ThreadPoolExecutor(1, thread_name_prefix="scene-target") as pool:
            pending = None if mesh.static.all() else pool.submit(target, None, "icp_grid_all")
            static = scene.shared("icp:static", lambda: target(mesh.static, "icp_grid"))
            # build the static target's k-d tree now (the property builds it on first access): every
            # localisation's final fit reads it; the whole mesh's builds on first use
            _ = static.tree
            full = None if pending is None else scene.shared("icp:all", pending.result)
        a = art.arrays
        index = ViewIndex(a["view_poses"], a["view_depth"], a["view_color"])
        views = PreparedViews.from_index(index, (a["coarse_depth"], a["coarse_color"]))
        renderer = None
        if self.config.retrieve.projective > 0:
            renderer = scene.shared("renderer", lambda: MeshRenderer(mesh.vertices, mesh.faces, mesh.colors)) \
                if mesh.static.all() else scene.shared("renderer:static", lambda: static_renderer(mesh))
        # a registration made before rooms were measured has none: its twins are the footprint's
        rooms = a.get("twin_rooms")
        twins = scene.shared("twins", lambda: Twins.of_scene(mesh.vertices[mesh.static], mesh.up, rooms)) \
            if self.config.retrieve.twins and mesh.static.sum() >= 4 else None
        return ViewsState(views, static, full, renderer, twins)

    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        return self.verify(frame, scene.state(self.name), clock)

    def track(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome | None:
        """The verification of the prior and a few poses around it, no retrieval."""
        state: ViewsState = scene.state(self.name)
        return verify_near_prior(frame, state.target, state.full_target, self.config.track, self.config.seed,
                                 clock, self.config.confidence_threshold, self.config.ambiguity_margin)

    def verify(self, frame: Frame, state: ViewsState, clock: StageClock, extra_poses: np.ndarray | None = None,
               correspondences: int = 0) -> Outcome:
        """Retrieval + verified ICP + confidence; extra_poses (E, 4, 4) join the retrieved views
        as candidates (a composition's own hypotheses)."""
        cfg = self.config
        out = localize_by_views(state.views, state.target, frame.color, frame.depth, frame.intrinsics,
                                np.random.default_rng(cfg.seed), cfg.retrieve, extra_poses, state.full_target,
                                frame.gravity, state.renderer, state.twins)
        first = verified_outcome(out, frame, clock, correspondences, cfg.confidence_threshold, cfg.ambiguity_margin)
        if first.status == "ok" or frame.gravity is not None:
            return first
        # no answer that is ok and no gravity: the frame may be rolled, which the index's views
        # are not (an ambiguous answer may be the twin of a pose the index holds no view near,
        # which a rolled view may be), or the view nearest its pose may rank past the first
        # search's candidates, whose best then slid somewhere along a plane like the frame's (an
        # underconstrained answer, whose frame a roll would only fit on more places of its
        # planes). The further candidates are verified with the answer and the first search's
        # best views, so that a place the first search found about as good still counts against
        # the new answer
        rolled = bool(cfg.retrieve.rolls_deg) and first.reason != "underconstrained"
        deeper = searches_deeper(frame, cfg.retrieve)
        if not rolled and not deeper:
            return first
        rolls = StageClock()
        further = [state.views.poses[out.views]]
        if rolled:
            further.append(rolled_candidates(state.views, frame.depth, frame.color, frame.intrinsics, cfg.retrieve))
        if deeper:
            further.append(state.views.poses[deeper_views(state.views, out.retrieved, cfg.retrieve)])
        poses = np.concatenate(further)
        if first.world_from_camera is not None:
            poses = np.concatenate([first.world_from_camera[None], poses])
        second = verified_answer(poses, frame, state.target, state.full_target, cfg.retrieve, cfg.seed, rolls,
                                 correspondences, cfg.confidence_threshold, cfg.ambiguity_margin,
                                 renderer=state.renderer, twins=state.twins)
        best = second if second.confidence > first.confidence else first
        best.timing_ms = {**first.timing_ms, "rolls": round(sum(rolls.times.values()), 3)}
        return best


def searches_deeper(frame: Frame, cfg: RetrieveConfig) -> bool:
    """Whether a frame not answered `ok` is searched again with cfg.deeper further views: when
    its depth covers at least cfg.deeper_min_coverage of it."""
    return cfg.deeper > 0 and frame.depth_coverage >= cfg.deeper_min_coverage


def deeper_views(views: PreparedViews, retrieved: np.ndarray, cfg: RetrieveConfig) -> np.ndarray:
    """The indices of the cfg.deeper distinct views of a frame's retrieval (`retrieved`,
    `RetrieveOutcome.retrieved`) that rank after the cfg.candidates the first search verified
    (`distinct`)."""
    return distinct(views, retrieved, cfg.candidates + cfg.deeper, cfg.separation)[cfg.candidates:]


def static_renderer(mesh: MeshArrays) -> MeshRenderer:
    """The ray caster of the mesh's faces whose corners are all static."""
    keep = mesh.static[mesh.faces].all(axis=1)
    return MeshRenderer(mesh.vertices, mesh.faces[keep], mesh.colors)


def verified_outcome(out: RetrieveOutcome, frame: Frame, clock: StageClock, correspondences: int,
                     threshold: float, ambiguity_margin: float, local: bool = False) -> Outcome:
    """The answer of a verified pose: the confidence model of its fit, capped when the fit
    explains too little of the frame (`confidence.MIN_OK_FITNESS`), its surfaces leave it free
    to slide or turn (`confidence.MIN_OK_CONSTRAINT`) or another place fits about as well
    (`confidence.AMBIGUITY_MARGIN`), and the status."""
    clock.merge(out.timing_ms)
    if out.world_from_camera is None:
        return failed("no_hypothesis", clock, 0, correspondences)
    # a local search (`local`: the poses near a prior) has no candidates from the rest of the
    # scene: where none of its own ended up elsewhere, its margin over other places is unknown,
    # not large, and counts as none
    unmeasured = local and out.margin >= 1.0
    margin = 0.0 if unmeasured else out.margin
    feats = confidence.view_confidence_features(out.fitness, out.rmse, out.photometric, margin,
                                                frame.depth_coverage, out.source_points, out.constraint)
    conf = clipped(float(confidence.stored().predict(feats)))
    low_reason = "low_confidence"
    if out.fitness < confidence.MIN_OK_FITNESS:
        conf, low_reason = min(conf, confidence.POOR_FIT_CONFIDENCE), "poor_fit"
    elif not local and out.constraint < confidence.MIN_OK_CONSTRAINT:
        conf, low_reason = min(conf, confidence.UNDERCONSTRAINED_CONFIDENCE), "underconstrained"
    elif not unmeasured and margin < ambiguity_margin:
        conf, low_reason = min(conf, confidence.AMBIGUOUS_CONFIDENCE), "ambiguous"
    clock.lap("confidence")
    status, reason = status_of(conf, threshold, low_reason)
    return Outcome(out.world_from_camera, conf, status, reason, out.inliers, clock.times, correspondences,
                   out.fitness, feats.tolist(), confidence.FEATURES)


def verified_answer(poses: np.ndarray, frame: Frame, target: IcpTarget, full_target: IcpTarget | None,
                    cfg: RetrieveConfig, seed: int, clock: StageClock, correspondences: int, threshold: float,
                    ambiguity_margin: float, local: bool = False, renderer: MeshRenderer | None = None,
                    twins: Twins | None = None) -> Outcome:
    """The answer of candidate poses (K, 4, 4) for the frame: the best after verification
    (`verify_poses`, along the frame's rays too with the scene's `renderer`, its margin over the
    scene's `twins` of it too), with its confidence and status (`verified_outcome`)."""
    out = verify_poses(poses, target, frame.color, frame.depth, frame.intrinsics, np.random.default_rng(seed), cfg,
                       full_target, clock, frame.gravity, renderer, twins)
    return verified_outcome(out, frame, clock, correspondences, threshold, ambiguity_margin, local)


def verify_near_prior(frame: Frame, target: IcpTarget, full_target: IcpTarget | None, cfg: RetrieveConfig, seed: int,
                      clock: StageClock, threshold: float, ambiguity_margin: float) -> Outcome:
    """The answer of the frame's prior and the poses around it (`Prior.candidates`), verified
    as any candidates are."""
    assert frame.prior is not None, "verify_near_prior needs a frame with a prior"
    return verified_answer(frame.prior.candidates(), frame, target, full_target, cfg, seed, clock, 0, threshold,
                           ambiguity_margin, local=True)
