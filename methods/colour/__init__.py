"""'colour': frames without depth, from the learned grid matcher of 'gatsloc' (MeshLoc's route
with the project's own cell matcher).

A composition: it reads the state of 'gatsloc' (the frozen grid encoder and the scene's vertex
table) and stores its own retrieval views, learned in the same job.
1. The frame is encoded with its depth channels empty (the encoder is trained with depth
   dropped from a share of its camera frames). Without depth a cell has no distance, so it is
   routed against the table with each row's distance bins merged into one embedding.
2. Pose hypotheses: LO-RANSAC with P3P (poselib) on the cells' centres and the rows' points,
   then again on what the pose before left unexplained, a few times. With gravity, a pose far
   from it is dropped; so is one with far fewer inliers than the best.
3. Each hypothesis is refined by matching the frame's cells with the cells of a render of the
   mesh at it (colour and rendered depth through the same encoder: the pairs it is trained
   on), lifted to 3D by the rendered depth, and P3P again. When no hypothesis explains much of
   the frame in that first round (the table's routing found too little), the poses of a few
   distinct views of the scene that look most like the frame go through it too
   (`methods.colour.retrieval`: descriptors of renders kept at registration; render matching
   converges from a metre or more away), and the best few of all repeat that round from where
   it left them. The best after the first round goes on through more rounds, each with a
   tighter threshold (a closer render matches finer).
4. The refined hypothesis with the most inliers is aligned photometrically with renders at it
   (`methods.colour.photometric`): the frame's own pixels place it finer than its cells do.
5. Its confidence is a logistic model of its inliers, their share, how close the best other
   place comes and the alignment's residual (`methods.colour.confidence`).
With a prior, the prior alone is refined first (no encoder routing, no RANSAC over the table).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import poselib
from typing_extensions import override

from core.geometry import Intrinsics, backproject_pixels, invert_rigid, rotation_error_deg
from core.render import MeshRenderer
from core.timing import StageClock
from methods.base import (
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
from methods.colour import confidence
from methods.colour.photometric import PhotometricConfig, align
from methods.colour.retrieval import RetrievalConfig, ViewDescriptors, build_descriptors
from methods.gatsloc import GatsLoc, GatsLocConfig, GatsLocState, grid_encoder
from methods.gatsloc.encoder import FINE_STRIDE, GridEncoder, GridInput, cell_centres, grid_input
from methods.gatsloc.match import TableMatrices, route
from methods.gatsloc.table import SCALE, VertexTable


@dataclass
class ColourConfig:
    """hypotheses: RANSAC poses over the table's matches that are refined; reprojection_px:
    RANSAC's inlier threshold in the encoder's input pixels (a cell is FINE_STRIDE of them, a
    row's point the mean of a few centimetres of surface); ransac_iterations: the most RANSAC
    draws for the first hypothesis, later_iterations for each after it (what the first left
    unexplained seldom holds the answer, and a full search there costs as much as the first);
    refine_px: one render-match round per entry, each with its threshold; retrieval: the views
    that start render matching when the table's hypotheses find too little
    (`methods.colour.retrieval`); photometric: the
    alignment that places the answer last (`methods.colour.photometric`; no widths: none);
    continue_best: hypotheses that go on past the first round (the most inliers first; 0: all);
    render_step: the renders are ray cast on every k-th pixel of each axis (1: every pixel);
    min_inliers: fewer and a pose is no hypothesis; refine_share: a hypothesis with fewer RANSAC
    inliers than this share of the most any has is not refined (the rare answer it would give is
    seldom right, and each round costs a render and an encoding); gravity_slack_deg: with the
    client's gravity, a RANSAC pose further from it is dropped; distinct_m, distinct_deg: a
    runner-up is another place when this far from the answer."""

    gatsloc: GatsLocConfig = field(default_factory=GatsLocConfig)
    # higher than the RGB-D methods': the answers it cannot place within 5 cm are mostly a few
    # centimetres out, close in their statistics to right ones. `reloc eval --rgb-only
    # --calibrate` prints what each threshold flags out of fold on the fitting frames; this is the
    # lowest that leaves at most half the tolerated share of wrong answers 'ok' there, a margin
    # for rooms and cameras unlike them
    confidence_threshold: float = 0.95
    hypotheses: int = 3
    max_matches: int = 1500
    reprojection_px: float = 16.0
    ransac_iterations: int = 3000
    later_iterations: int = 1000
    refine_px: tuple[float, ...] = (8.0, 6.0, 4.0)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    continue_best: int = 1
    render_step: int = 2
    min_similarity: float = 0.3
    min_inliers: int = 12
    refine_share: float = 0.6
    gravity_slack_deg: float = 25.0
    distinct_m: float = 0.25
    distinct_deg: float = 10.0
    seed: int = 0


@dataclass
class ColourState:
    table: VertexTable
    matrices: TableMatrices
    encoder: GridEncoder
    renderer: MeshRenderer
    views: ViewDescriptors


@dataclass
class Refined:
    world_from_camera: np.ndarray
    inliers: int
    matches: int
    residual: float = confidence.UNALIGNED   # the photometric alignment's, once aligned


def merged_bins(table: VertexTable) -> VertexTable:
    """The table with each row's distance bins merged (the normalised sum of their unit
    embeddings; a bin no cell reached is zero and adds nothing): one bin, no edges."""
    def merge(q: np.ndarray) -> np.ndarray:
        s = q.astype(np.float32).sum(axis=1)
        s /= np.maximum(np.linalg.norm(s, axis=-1, keepdims=True), 1e-6)
        out: np.ndarray = np.round(s * SCALE).astype(np.int8)[:, None]
        return out
    return VertexTable(merge(table.fine), merge(table.coarse), table.points, table.hits, np.zeros(0, np.float32))


def _camera(intr: Intrinsics) -> dict[str, object]:
    return {"model": "PINHOLE", "width": intr.width, "height": intr.height,
            "params": [intr.fx, intr.fy, intr.cx, intr.cy]}


def _p3p(uv: np.ndarray, world: np.ndarray, intr: Intrinsics, threshold: float, iterations: int,
         seed: int) -> tuple[np.ndarray, np.ndarray]:
    """LO-RANSAC P3P with a final refinement on the inliers: world_from_camera (4, 4) and the
    (N,) inlier mask."""
    pose, info = poselib.estimate_absolute_pose(
        np.ascontiguousarray(uv, np.float64), np.ascontiguousarray(world, np.float64), _camera(intr),
        {"max_reproj_error": threshold, "max_iterations": iterations, "min_iterations": min(100, iterations),
         "seed": seed}, {})
    camera_from_world = np.eye(4)
    camera_from_world[:3, :3], camera_from_world[:3, 3] = pose.R, pose.t
    inliers: np.ndarray = np.asarray(info["inliers"], bool)
    return invert_rigid(camera_from_world), inliers


def render_cells(gi: GridInput, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid's cell centres (N, 2) in the encoder's input pixels, the indices of the cells of
    the frame (not of its padding) and each cell's rendered depth at its centre (N,; 0: no
    surface or padding), from a render `depth` in the grid's intrinsics."""
    hf, wf = gi.grid_shape
    uv = cell_centres(hf, wf, FINE_STRIDE)
    iu, iv = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    real = np.flatnonzero(iv < gi.depth.shape[0])
    z = np.zeros(len(uv), np.float32)
    z[real] = depth[iv[real], iu[real]]
    return uv, real, z


def mutual_pairs(fine: np.ndarray, rendered: np.ndarray, real: np.ndarray, z: np.ndarray,
                  min_similarity: float) -> tuple[np.ndarray, np.ndarray]:
    """(frame cells, render cells) that are each other's most similar of all, with at least
    min_similarity; render cells only where the render has a surface (z > 0)."""
    seen = np.flatnonzero(z > 0)
    sim = fine[real] @ rendered[seen].T
    best = sim.argmax(axis=1)
    keep = (sim.argmax(axis=0)[best] == np.arange(len(real))) & (sim[np.arange(len(real)), best] >= min_similarity)
    return real[keep], seen[best[keep]]


def subcell(fine: np.ndarray, rendered: np.ndarray, q: np.ndarray, c: np.ndarray, uv: np.ndarray, z: np.ndarray,
             hf: int, wf: int) -> np.ndarray:
    """(N, 2) where in the render the centre of frame cell q lies, to a fraction of a cell: a
    parabola through the similarities of the matched render cell c and its neighbours along
    each axis (those with a surface), its peak at most half a cell away."""
    at = uv[c].copy()
    s0 = np.einsum("nd,nd->n", fine[q], rendered[c])
    for axis, step, size in ((0, 1, wf), (1, wf, hf)):
        pos = c % wf if axis == 0 else c // wf
        i = np.flatnonzero((pos > 0) & (pos < size - 1))
        surface = (z[c[i] - step] > 0) & (z[c[i] + step] > 0)
        i = i[surface]
        lo, hi = c[i] - step, c[i] + step
        sa = np.einsum("nd,nd->n", fine[q[i]], rendered[lo])
        sb = np.einsum("nd,nd->n", fine[q[i]], rendered[hi])
        curve = sa - 2 * s0[i] + sb
        bent = curve < -1e-6
        shift = np.where(bent, 0.5 * (sa - sb) / np.where(bent, curve, -1.0), 0.0)
        at[i, axis] += np.clip(shift, -0.5, 0.5) * FINE_STRIDE
    out: np.ndarray = at
    return out


class Colour(Method[ColourConfig, ColourState]):
    name = "colour"
    Config = ColourConfig
    presets = {"default": {}, "sparse": {"gatsloc": {"learn": {"views": 96}}, "refine_px": [8.0, 4.0, 2.0],
                                         "retrieval": {"views": 96}}}
    requires = ("gatsloc",)
    answers_without_depth = True
    format = 2

    @override
    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        mesh = registration.mesh
        encoder = grid_encoder(self.resources.models_dir, self.config.gatsloc.encoder)
        views = build_descriptors(mesh.vertices, mesh.up, MeshRenderer(mesh.vertices, mesh.faces, mesh.colors),
                                  encoder, self.config.gatsloc.learn, self.config.retrieval, registration.progress)
        clock.lap("retrieval_views")
        return Artifacts(views.arrays(), {"views": len(views)}, self.format)

    @override
    def load(self, scene: LoadedScene) -> ColourState:
        learned: GatsLocState = scene.state(GatsLoc.name)
        table = merged_bins(learned.table)
        mesh = scene.mesh
        renderer = scene.shared("renderer", lambda: MeshRenderer(mesh.vertices, mesh.faces, mesh.colors))
        match = self.config.gatsloc.match
        return ColourState(table, TableMatrices.of(table, match.gate_spacing, match.group_rows), learned.encoder,
                           renderer, ViewDescriptors.from_arrays(scene.artifacts[self.name].arrays))

    def _encoded(self, frame: Frame, state: ColourState, clock: StageClock) -> tuple[GridInput, np.ndarray, np.ndarray]:
        gi = grid_input(frame.color, None, frame.intrinsics)
        clock.lap("preprocess")
        fine, coarse = state.encoder.encode(gi.x)
        clock.lap("encode")
        return gi, fine, coarse

    def _hypotheses(self, gi: GridInput, fine: np.ndarray, coarse: np.ndarray, state: ColourState,
                    frame: Frame) -> tuple[list[np.ndarray], int]:
        """Up to `hypotheses` P3P poses over the table's matches, each on what the ones before
        left unexplained, and the number of matches; those with fewer inliers than
        `refine_share` of the most any has are left out. With gravity, a pose more than
        `gravity_slack_deg` from it is no hypothesis (the search goes on, up to twice as many
        draws; a pose over the table's cells can be in the right place and tilted by more than
        ten degrees). No start is turned to agree with it: render matching converges from a
        start some degrees off, and a turned start changes the place it converges to more often
        for the worse than for the better."""
        cfg = self.config
        # every cell enters the routing, at the one distance bin of the merged table
        m = route(replace(gi, depth=np.ones_like(gi.depth)), fine, coarse, state.table, state.matrices,
                  replace(cfg.gatsloc.match, max_matches=cfg.max_matches, min_similarity=cfg.min_similarity))
        hf, wf = gi.grid_shape
        uv, world = cell_centres(hf, wf, FINE_STRIDE)[m.cell], m.world
        poses: list[np.ndarray] = []
        counts: list[int] = []
        left = np.arange(len(m))
        gravity = frame.gravity
        for h in range(cfg.hypotheses if gravity is None else 2 * cfg.hypotheses):
            if len(left) < cfg.min_inliers or len(poses) == cfg.hypotheses:
                break
            pose, inl = _p3p(uv[left], world[left], gi.intrinsics, cfg.reprojection_px,
                             cfg.ransac_iterations if h == 0 else cfg.later_iterations, cfg.seed + h)
            if inl.sum() < cfg.min_inliers:
                break
            if gravity is None or float(gravity.angle_deg(pose)) <= cfg.gravity_slack_deg:
                poses.append(pose)
                counts.append(int(inl.sum()))
            left = left[~inl]
        kept = [p for p, n in zip(poses, counts, strict=True) if n >= cfg.refine_share * max(counts, default=0)]
        return kept, len(m)

    def _render(self, state: ColourState, pose: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Colour (H, W, 3) and depth (H, W) of the mesh at `pose` in `intr`: ray cast on every
        `render_step`-th pixel of each axis and repeated to the full size (a cell is
        FINE_STRIDE pixels across: the encoder sees the same surfaces)."""
        step = self.config.render_step
        if step <= 1:
            r = state.renderer.render(pose, intr, with_vertex=False)
            return r.color, r.depth
        h, w = intr.height, intr.width
        small = Intrinsics(intr.fx / step, intr.fy / step, (intr.cx + 0.5) / step - 0.5, (intr.cy + 0.5) / step - 0.5,
                           -(-w // step), -(-h // step))
        r = state.renderer.render(pose, small, with_vertex=False)
        color = np.repeat(np.repeat(r.color, step, axis=0), step, axis=1)[:h, :w]
        depth = np.repeat(np.repeat(r.depth, step, axis=0), step, axis=1)[:h, :w]
        return np.ascontiguousarray(color), np.ascontiguousarray(depth)

    def _render_match(self, pose: np.ndarray, gi: GridInput, fine: np.ndarray, state: ColourState,
                      threshold: float, seed: int) -> Refined | None:
        """One round: the frame's cells matched with those of a render at `pose` (mutual best,
        at least min_similarity), lifted by the rendered depth, and P3P on them."""
        intr = gi.intrinsics
        color, depth = self._render(state, pose, intr)
        rendered, _ = state.encoder.encode(grid_input(color, depth, intr).x)
        hf, wf = gi.grid_shape
        uv, real, z = render_cells(gi, depth)
        if np.count_nonzero(z) < self.config.min_inliers:
            return None
        q, c = mutual_pairs(fine, rendered, real, z, self.config.min_similarity)
        if len(q) < self.config.min_inliers:
            return None
        at = subcell(fine, rendered, q, c, uv, z, hf, wf)
        ju = np.clip(np.round(at[:, 0]).astype(np.int64), 0, intr.width - 1)
        jv = np.clip(np.round(at[:, 1]).astype(np.int64), 0, depth.shape[0] - 1)
        zs = depth[jv, ju]
        at = np.where((zs > 0)[:, None], at, uv[c])
        zs = np.where(zs > 0, zs, z[c])
        world = backproject_pixels(at, zs.astype(np.float64), intr) @ pose[:3, :3].T + pose[:3, 3]
        refined, inl = _p3p(uv[q], world, intr, threshold, self.config.ransac_iterations // 4, seed)
        if inl.sum() < self.config.min_inliers:
            return None
        return Refined(refined, int(inl.sum()), len(q))

    def _refine(self, poses: list[np.ndarray], gi: GridInput, fine: np.ndarray, state: ColourState,
                more: Callable[[], list[np.ndarray]] | None = None) -> tuple[Refined | None, float]:
        """Every pose through the first render-match round, and those of `more` too when none
        of them reaches `retrieval.below_inliers` (then the best few of all through up to
        `retrieval.settle` more first rounds until one reaches it); the `continue_best` with
        the most inliers through the other rounds, and the one with the most at the end
        answers. runner_up: the first-round inliers of the best hypothesis that is another place
        than the answer, over the answer's own first-round inliers (0 when there is none)."""
        cfg = self.config

        def first_match(pose: np.ndarray) -> Refined | None:
            return self._render_match(pose, gi, fine, state, cfg.refine_px[0], cfg.seed)

        def first_round(starts: list[np.ndarray]) -> list[Refined]:
            return [r for r in (first_match(p) for p in starts) if r is not None]

        first = first_round(poses)
        if more is not None and max((r.inliers for r in first), default=0) < cfg.retrieval.below_inliers:
            first += first_round(more())
            for _ in range(cfg.retrieval.settle):
                if max((r.inliers for r in first), default=0) >= cfg.retrieval.below_inliers:
                    break   # a start good enough for the later rounds
                first.sort(key=lambda r: -r.inliers)
                for i, r in enumerate(first[: cfg.retrieval.candidates]):
                    again = first_match(r.world_from_camera)
                    # a round that finds fewer inliers than the one before it keeps the one before
                    if again is not None and again.inliers > r.inliers:
                        first[i] = again
        if not first:
            return None, 0.0
        first.sort(key=lambda r: -r.inliers)
        finals: list[tuple[Refined, Refined]] = []
        for start in first[: cfg.continue_best or len(first)]:
            out = start
            for i, threshold in enumerate(cfg.refine_px[1:], 1):
                step = self._render_match(out.world_from_camera, gi, fine, state, threshold, cfg.seed + i)
                if step is None:
                    break
                out = step
            finals.append((out, start))
        best, best_first = max(finals, key=lambda f: f[0].inliers)
        others = [r.inliers for r in first if not self._same_place(r.world_from_camera, best.world_from_camera)]
        return best, max(others, default=0) / max(best_first.inliers, 1)

    def _aligned(self, best: Refined | None, frame: Frame, state: ColourState, clock: StageClock) -> Refined | None:
        """The answer aligned photometrically; as it was where the alignment takes nothing (no
        levels configured, too little texture, or it slides too far)."""
        if best is None:
            return best
        aligned = align(frame.color, frame.intrinsics, best.world_from_camera, state.renderer, self.config.photometric)
        clock.lap("align")
        if aligned is None:
            return best
        return replace(best, world_from_camera=aligned.world_from_camera, residual=aligned.residual)

    def _outcome(self, best: Refined | None, runner_up: float, clock: StageClock, correspondences: int) -> Outcome:
        cfg = self.config
        if best is None:
            return failed("no_hypothesis", clock, 0, correspondences)
        features = confidence.confidence_features(best.inliers, best.matches, runner_up, best.residual)
        conf = clipped(float(confidence.stored().predict(np.asarray(features))))
        clock.lap("confidence")
        status, reason = status_of(conf, cfg.confidence_threshold)
        return Outcome(best.world_from_camera, conf, status, reason, best.inliers, clock.times, correspondences,
                       None, features, confidence.FEATURES)

    def _same_place(self, a: np.ndarray, b: np.ndarray) -> bool:
        return bool(np.linalg.norm(a[:3, 3] - b[:3, 3]) < self.config.distinct_m
                    and rotation_error_deg(a[:3, :3], b[:3, :3]) < self.config.distinct_deg)

    def _retrieved(self, coarse: np.ndarray, state: ColourState) -> list[np.ndarray]:
        """The poses of the `retrieval.candidates` distinct views most like the frame."""
        chosen: list[np.ndarray] = []
        if len(state.views) == 0 or self.config.retrieval.candidates <= 0:
            return chosen
        for i in state.views.ranked(coarse):
            pose = state.views.poses[i].astype(np.float64)
            if all(not self._same_place(pose, c) for c in chosen):
                chosen.append(pose)
                if len(chosen) == self.config.retrieval.candidates:
                    break
        return chosen

    def track(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome | None:
        """The prior refined by render matching: no routing over the table, no RANSAC over it."""
        assert frame.prior is not None
        state: ColourState = scene.state(self.name)
        gi, fine, _ = self._encoded(frame, state, clock)
        prior = frame.prior.world_from_camera
        if frame.gravity is not None:
            prior = frame.gravity.align(prior)
        best, runner_up = self._refine([prior], gi, fine, state)
        clock.lap("refine")
        best = self._aligned(best, frame, state, clock)
        return self._outcome(best, runner_up, clock, 0)

    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        state: ColourState = scene.state(self.name)
        gi, fine, coarse = self._encoded(frame, state, clock)
        poses, correspondences = self._hypotheses(gi, fine, coarse, state, frame)
        clock.lap("solve_pose")
        best, runner_up = self._refine(poses, gi, fine, state, lambda: self._retrieved(coarse, state))
        clock.lap("refine")
        best = self._aligned(best, frame, state, clock)
        return self._outcome(best, runner_up, clock, correspondences)
