"""Pose from the view index: nearest rendered views of the query, then ICP from their poses.

1. The query's depth and colour are resampled into the canonical view camera
   (`methods.views.index.VIEW_INTRINSICS`): every query pixel falls into one thumbnail pixel
   (same camera centre and axes, only the intrinsics differ), thumbnail pixels the query's
   field of view does not cover are not `known` and are left out of the comparison.
2. Distance to every view: clipped squared depth error where both see a surface, a penalty
   for pixels that only one of them sees, and the normalised colour error. A first pass on
   8 x 6 thumbnails over the whole index, the full 32 x 24 comparison on a shortlist.
3. The nearest views, thinned so that no two are almost the same pose, are verified by a few
   coarse ICP iterations run for all of them at once (one nearest-vertex query per iteration); the
   best ones get the full ICP, and the pose that fits the static mesh best is the answer. From
   the narrow stage on, the fit also counts how well the static surfaces rendered from each
   candidate agree with the frame's depth along its rays (`DepthCheck`): a frame of a floor
   and a wall fits every corner of a box-like room, its render only the true one. The
   answer's margin is its score against the best verified candidate elsewhere, its twins
   among them (`methods.views.twins`: where a box-like room's shell looks the same).
4. Movable objects: most of them have not moved since the scan, and their surfaces pin the
   pose down where the static ones alone let it drift or slide. So when the scene has movable
   vertices, ICP fits the whole mesh (`full_target`, `RetrieveConfig.movable_icp`), while
   candidates are compared on the static surfaces (`RetrieveConfig.movable_weight` mixes in
   the whole mesh's score): a pose that lays a moved object onto where it used to stand fits
   the whole mesh, not the static surfaces. The answer's fit, colour agreement and
   constraint (the confidence features) are those of the static surfaces.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from core.geometry import (
    Intrinsics,
    axis_rotation,
    pixel_rays,
    resize_nearest,
    rotation_error_deg,
    transform_points,
)
from core.gravity import TOLERANCE_DEG, Gravity, rotations_between
from core.icp import (
    IcpConfig,
    IcpResult,
    IcpTarget,
    apply_steps,
    as_columns,
    batch_score,
    coordinate_dot,
    fit_cost,
    gauss_newton_steps,
    huber_weights,
    icp_source_points,
    luminance,
    matched_photometric,
    refine_icp,
    surface_matches,
    transform_columns,
)
from core.render import MeshRenderer
from core.timing import StageClock
from methods.views.index import (
    COARSE_FACTOR,
    COLOR_SCALE,
    THUMB_HEIGHT,
    THUMB_WIDTH,
    QueryThumbnail,
    ViewIndex,
    box_down,
    query_thumbnail,
)
from methods.views.twins import Twins

# From a retrieved view (within ~0.3 m and ~15 degrees): a wide capture range for every
# candidate, then a narrower one for the better half. Two steps at each of the wide gates: with
# one each, a candidate a few decimetres from the true pose stops short of it, and the frame is
# answered elsewhere.
VERIFY_SCHEDULE = (0.5, 0.5, 0.35, 0.35, 0.25)
NARROW_SCHEDULE = (0.18, 0.12, 0.08, 0.06)
COARSE_PIXELS = (THUMB_HEIGHT // COARSE_FACTOR) * (THUMB_WIDTH // COARSE_FACTOR)
REFINE_ICP = IcpConfig(max_distances=(0.08, 0.06, 0.05, 0.04, 0.03, 0.03, 0.02, 0.02, 0.02), max_points=1200)
# From poses known to be near the answer (a tracker's prior lags the camera by one frame's
# motion, a few centimetres to a few decimetres): narrower gates from the start, fewer steps,
# one full ICP from the best.
NEAR_SCHEDULE = (0.3, 0.2, 0.12)
NEAR_NARROW_SCHEDULE = (0.08, 0.05)
NEAR_ICP = IcpConfig(max_distances=(0.05, 0.03, 0.02, 0.02), max_points=1200)


@dataclass
class RetrieveConfig:
    """depth_sigma (m): weight of depth against colour; shortlist: views compared in full after
    the coarse pass; candidates: distinct poses verified; separation: two views closer than
    this (m, degrees) count as one; refine: verified poses given the full ICP;
    verify_points: source points of the verification ICP."""

    depth_sigma: float = 0.3
    color_weight: float = 1.0
    shortlist: int = 300
    # more candidates put one near the true pose more often; the batched verification ICP keeps
    # each one cheap
    candidates: int = 48
    separation: tuple[float, float] = (0.3, 20.0)
    refine: int = 2
    photometric: float = 0.5   # weight of (1 - luminance correlation) / 2 beside the fit cost
    # weight of (1 - projective agreement) beside the fit cost of the candidates that reach the
    # narrow stage (`DepthCheck`), and the width of the grid it compares (pixels)
    projective: float = 1.0
    projective_width: int = 40
    verify_points: int = 300
    verify_schedule: tuple[float, ...] = VERIFY_SCHEDULE
    # metres, see slide_search; the long steps catch answers that slid far along a plane
    slide_steps: tuple[float, ...] = (0.04, 0.08, 0.12, 0.18, 0.25, 0.35, 0.45)
    slide_ratio: float = 0.25
    slide_sample: bool = False   # score the shifts on the verification's points, not all
    # the answer's fit (the confidence features) from the k-d tree's nearest vertices rather
    # than the grid's
    exact_fit: bool = True
    # the answer's twins (`twins.Twins` of the scene) verified as well, for the margin
    twins: bool = True
    narrow_keep: int = 10
    narrow_schedule: tuple[float, ...] = NARROW_SCHEDULE
    icp: IcpConfig = field(default_factory=lambda: REFINE_ICP)
    # whether ICP fits the whole mesh, movable objects too, and the weight of the whole mesh's
    # score against the static surfaces' when candidates are compared; no effect on a scene
    # without movable vertices (module docstring, step 4). Fitting the whole mesh places more
    # frames right than the static surfaces alone; a weight above 0 changes few answers and
    # costs a second score of every candidate
    movable_icp: bool = True
    movable_weight: float = 0.0
    # candidates verified with the client's gravity, each turned to agree with it, so that two of
    # its three rotational degrees of freedom start right: the views nearest the frame turned to
    # the index's nearest gravity (`turned_query`), and a few nearest the frame as it is, from a
    # shorter shortlist of all the views
    gravity_candidates: int = 32
    gravity_shortlist: int = 150
    gravity_plain_candidates: int = 8
    gravity_plain_shortlist: int = 100
    # without gravity, a frame whose answer is not 'ok' is retrieved again turned about its
    # optical axis by each of these (degrees): the index holds no rolled views
    rolls_deg: tuple[float, ...] = (-40.0, 40.0)
    roll_candidates: int = 32
    # and the next distinct views of its retrieval, past the `candidates` verified first: a
    # camera between the index's views may rank the one near it further down
    deeper: int = 48
    # ... when the frame's depth covers at least this share of it: where it does not (a hall's
    # far walls beyond the sensor's range) what it measures is mostly floor, which the further
    # views do not place, and the search only doubles the time of the answer
    deeper_min_coverage: float = 0.85


def near_config() -> RetrieveConfig:
    """The verification of poses near the answer (NEAR_SCHEDULE): a tracker's prior. No
    projective term and no twins: its candidates are all near one place, where the fit tells
    them apart, and its margin is not measured against other places. The slides are scored on
    the verification's points and the answer's fit read from the grid: a tracker asks ten
    times a second, and on its frames neither changes which answers are 'ok' (`reloc bench
    track`)."""
    return RetrieveConfig(verify_schedule=NEAR_SCHEDULE, narrow_keep=3, narrow_schedule=NEAR_NARROW_SCHEDULE,
                          refine=1, icp=NEAR_ICP, projective=0.0, slide_sample=True, exact_fit=False, twins=False)


@dataclass
class RetrieveOutcome:
    """world_from_camera None when nothing could be verified; fitness / rmse of the chosen
    pose against the static mesh (refine config's threshold); views: indices of the verified
    views, best first; timing_ms per step."""

    world_from_camera: np.ndarray | None
    fitness: float
    rmse: float
    cost: float
    inliers: int
    views: np.ndarray
    source_points: int = 0
    photometric: float = 0.0   # luminance correlation of the frame with the mesh under the answer
    margin: float = 1.0        # score of the best verified candidate far from the answer minus the answer's
    constraint: float = 1.0    # smallest / largest eigenvalue of the matched normals' scatter (0: a plane)
    timing_ms: dict[str, float] = field(default_factory=dict)
    # the views nearest the frame as it is, nearest first (`nearest_views`; empty with gravity)
    retrieved: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class CoarseTerms:
    """Per-view sums that turn the coarse comparison into matrix-vector products: with query
    weights w (P,), sum_p w * mask * (a - b)^2 = (mask * a^2) @ w - 2 a @ (w * b) + mask @ (w * b^2).
    mask: (V, P) 1 where the view sees a surface; depth, depth2: (V, P) z and z^2 (0 where
    none); color: (V, 3P) normalised colour (0 where none); color2: (V, P) its squared norm."""

    mask: np.ndarray
    depth: np.ndarray
    depth2: np.ndarray
    color: np.ndarray
    color2: np.ndarray

    @classmethod
    def of(cls, depth: np.ndarray, color: np.ndarray) -> CoarseTerms:
        mask = (depth > 0).astype(np.float32)
        return cls(mask, depth, depth * depth, np.ascontiguousarray(color.reshape(len(color), 3 * color.shape[1])),
                   (color * color).sum(axis=2))

    def rows(self, idx: np.ndarray) -> CoarseTerms:
        """The terms of the views idx (K,) only."""
        return CoarseTerms(self.mask[idx], self.depth[idx], self.depth2[idx], self.color[idx], self.color2[idx])


@dataclass
class PreparedViews:
    """A ViewIndex with what the comparison needs, made once per scene per worker."""

    index: ViewIndex
    poses: np.ndarray          # (V, 4, 4) float64
    depth: np.ndarray          # (V, P) float16, as stored (the shortlist is converted per query)
    color: np.ndarray          # (V, P, 3) int8, as stored
    coarse: CoarseTerms        # of the 8 x 6 thumbnails, float32
    centers: np.ndarray        # (V, 3) camera centres
    forward: np.ndarray        # (V, 3) viewing directions
    # (the up it was computed for, (V, 3) gravity in each view's camera), made on first use
    _gravity: tuple[tuple[float, ...], np.ndarray] | None = field(default=None, repr=False)
    # the coarse terms of the subsets retrieval was restricted to (a few: one per pitch), by subset
    _subsets: dict[bytes, CoarseTerms] = field(default_factory=dict, repr=False)

    @classmethod
    def from_index(cls, index: ViewIndex, coarse: tuple[np.ndarray, np.ndarray] | None = None) -> PreparedViews:
        """coarse: the index's `coarse_thumbnails`, when stored with it (a scene record keeps
        them); computed here when absent or not what `coarse_thumbnails` gives (`coarse_fits`)."""
        if coarse is None or not coarse_fits(index, *coarse):
            coarse = coarse_thumbnails(index)
        cd, cc = coarse
        poses = index.world_from_camera.astype(np.float64)
        return cls(index, poses, index.depth, index.color, CoarseTerms.of(cd, cc), poses[:, :3, 3].copy(),
                   poses[:, :3, 2].copy())

    def __len__(self) -> int:
        return len(self.poses)

    def gravity_in_camera(self, up: np.ndarray) -> np.ndarray:
        """(V, 3) unit direction of gravity (-up) in each view's camera coordinates."""
        key = tuple(np.round(np.asarray(up, np.float64), 9))
        if self._gravity is None or self._gravity[0] != key:
            down = -np.asarray(up, np.float64) / np.linalg.norm(up)
            self._gravity = (key, np.einsum("vji,j->vi", self.poses[:, :3, :3], down))
        return self._gravity[1]

    def subset_terms(self, idx: np.ndarray) -> CoarseTerms:
        """The coarse terms of the views idx (K,), kept for the next query of the same subset."""
        key = np.ascontiguousarray(idx, np.int64).tobytes()
        terms = self._subsets.get(key)
        if terms is None:
            if len(self._subsets) >= 16:
                self._subsets.clear()
            terms = self._subsets[key] = self.coarse.rows(idx)
        return terms

    @property
    def nbytes(self) -> int:
        c = self.coarse
        return int(self.index.nbytes + self.poses.nbytes + sum(x.nbytes for x in (c.mask, c.depth, c.depth2, c.color,
                                                                                  c.color2)))


def coarse_thumbnails(index: ViewIndex, block: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """(V, COARSE_PIXELS) float32 depth and (V, COARSE_PIXELS, 3) float32 colour: the 8 x 6
    thumbnails of the first retrieval pass. Registration stores them with the index, so that a
    worker does not pool every view of a scene it has not cached. In blocks of views, converted
    as they go: converting the whole index to float32 at once, into that much fresh memory,
    takes longer than the pooling."""
    parts = [_coarse(index.depth[s:s + block].astype(np.float32),
                     index.color[s:s + block].astype(np.float32) * (1.0 / COLOR_SCALE))
             for s in range(0, len(index.depth), block)]
    if not parts:
        return np.zeros((0, COARSE_PIXELS), np.float32), np.zeros((0, COARSE_PIXELS, 3), np.float32)
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def coarse_fits(index: ViewIndex, depth: np.ndarray, color: np.ndarray) -> bool:
    """Whether stored coarse thumbnails have the shapes and type `coarse_thumbnails` gives `index`."""
    v = len(index)
    return (depth.shape == (v, COARSE_PIXELS) and color.shape == (v, COARSE_PIXELS, 3)
            and depth.dtype == np.float32 and color.dtype == np.float32)


def coarse_cost(terms: CoarseTerms, q_depth: np.ndarray, q_color: np.ndarray | None, known: np.ndarray,
                cfg: RetrieveConfig) -> np.ndarray:
    """(V,) distance of a coarse query thumbnail to all views, as `view_cost` but with an
    unclipped depth error (the clipped one needs the elementwise pass), by matrix products."""
    kn = known.astype(np.float32)
    if kn.sum() == 0:
        return np.full(len(terms.mask), np.inf)
    w = kn * (q_depth > 0)
    qd = q_depth.astype(np.float32)
    n_both = np.maximum(terms.mask @ w, 1.0)
    dsq = terms.depth2 @ w - 2.0 * (terms.depth @ (w * qd)) + terms.mask @ (w * qd * qd)
    mismatch = terms.mask @ kn + w.sum() - 2.0 * (terms.mask @ w)
    inv_s2 = 1.0 / cfg.depth_sigma ** 2
    cost: np.ndarray = np.maximum(dsq, 0.0) / n_both * inv_s2 + mismatch / kn.sum() * inv_s2
    if q_color is not None and cfg.color_weight > 0:
        qc = q_color.astype(np.float32) / COLOR_SCALE
        csq = terms.color2 @ w - 2.0 * (terms.color @ (w[:, None] * qc).reshape(-1)) + \
            terms.mask @ (w * (qc * qc).sum(axis=1))
        cost += (cfg.color_weight / 3.0) * np.maximum(csq, 0.0) / n_both
    return cost


def _coarse(depth: np.ndarray, color: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    f = COARSE_FACTOR
    d = depth.reshape(len(depth), THUMB_HEIGHT, THUMB_WIDTH)
    c = None if color is None else color.reshape(len(color), THUMB_HEIGHT, THUMB_WIDTH, 3)
    return box_down(d, c, f, THUMB_HEIGHT // f, THUMB_WIDTH // f)


def _coarse_known(known: np.ndarray) -> np.ndarray:
    f = COARSE_FACTOR
    k = known.reshape(THUMB_HEIGHT // f, f, THUMB_WIDTH // f, f).astype(np.float32)
    coarse: np.ndarray = k.mean(axis=(1, 3)).reshape(-1) >= 0.5
    return coarse


def view_cost(db_depth: np.ndarray, db_color: np.ndarray | None, q_depth: np.ndarray, q_color: np.ndarray | None,
              known: np.ndarray, cfg: RetrieveConfig) -> np.ndarray:
    """(V,) distance of a query thumbnail to views (db_depth (V, P) float32 metres, db_color
    (V, P, 3) int8 as stored), over the `known` pixels only: the clipped squared depth error
    where both see a surface, the share of pixels only one of them sees, and the normalised
    colour error where both see a surface."""
    kn = known.astype(np.float32)
    n_known = kn.sum()
    if n_known == 0:
        return np.full(len(db_depth), np.inf)
    qd = q_depth.astype(np.float32)
    mdb = db_depth > 0
    w = kn * (qd > 0)                                   # query weights: known and seen
    mask = mdb.astype(np.float32)
    n_both = np.maximum(mask @ w, 1.0)
    diff = db_depth - qd[None]
    np.abs(diff, out=diff)
    np.minimum(diff, 1.0, out=diff)
    diff *= diff
    diff *= mask
    inv_s2 = 1.0 / cfg.depth_sigma ** 2
    cost: np.ndarray = (diff @ w) / n_both * inv_s2
    cost += (mask @ kn + w.sum() - 2.0 * (mask @ w)) / n_known * inv_s2
    if db_color is not None and q_color is not None and cfg.color_weight > 0:
        a = db_color.astype(np.float32).reshape(len(db_color), -1)
        sq = a * a   # squared norms per pixel from strided sums: faster than einsum("vpc,vpc->vp"),
        a2 = sq[:, 0::3] + sq[:, 1::3] + sq[:, 2::3]   # and exact either way (sums of int8 squares)
        qc = q_color.astype(np.float32)
        csq = a2 @ w - 2.0 * (a @ (w[:, None] * qc).reshape(-1)) + mask @ (w * (qc * qc).sum(axis=1))
        cost += (cfg.color_weight / (3.0 * COLOR_SCALE ** 2)) * np.maximum(csq, 0.0) / n_both
    return cost


def nearest_views(views: PreparedViews, query: QueryThumbnail, cfg: RetrieveConfig,
                  subset: np.ndarray | None = None) -> np.ndarray:
    """Indices of the shortlisted views (of `subset`, indices into views, when given) ordered
    by full distance, nearest first."""
    if len(views) == 0 or (subset is not None and len(subset) == 0):
        return np.zeros(0, np.int64)
    qcd, qcc = _coarse(query.depth[None], None if query.color is None else query.color[None])
    terms = views.coarse if subset is None else views.subset_terms(subset)
    coarse = coarse_cost(terms, qcd[0], None if qcc is None else qcc[0], _coarse_known(query.known), cfg)
    n = min(cfg.shortlist, len(coarse))
    short = np.argpartition(coarse, n - 1)[:n]
    if subset is not None:
        short = subset[short]
    fine = view_cost(views.depth[short].astype(np.float32), views.color[short] if query.color is not None else None,
                     query.depth, query.color, query.known, cfg)
    return short[np.argsort(fine, kind="stable")]


def turned_query(views: PreparedViews, gravity: Gravity, depth: np.ndarray, color: np.ndarray | None,
                 intr: Intrinsics, tolerance_deg: float = 2.0) -> tuple[QueryThumbnail, np.ndarray, np.ndarray]:
    """The query as the index's views of the nearest gravity see the scene: the index renders
    a few pitches and no roll, so a frame rolled or pitched between them is turned about its
    centre (`query_thumbnail`'s rotation) until its gravity is that of the index views whose
    gravity is nearest the frame's with its roll taken out. Returns the turned thumbnail, the
    (3, 3) view-from-query rotation R (a view's pose times R is a pose of the query) and the
    indices of the views of that gravity (within tolerance_deg)."""
    g = gravity.camera
    # the frame's gravity without its roll: the same pitch, the camera's x axis level
    pitch_sin = float(np.clip(-g[2], -1.0, 1.0))
    level = np.array([0.0, np.sqrt(max(1.0 - pitch_sin ** 2, 0.0)), -pitch_sin])
    view_g = views.gravity_in_camera(gravity.up)
    nearest = view_g[int(np.argmax(view_g @ level))]
    subset = np.flatnonzero(view_g @ nearest >= np.cos(np.radians(tolerance_deg)))
    rotation = rotations_between(g[None], nearest[None])[0]
    return query_thumbnail(depth, color, intr, rotation), rotation, subset


def rolled_candidates(views: PreparedViews, depth: np.ndarray, color: np.ndarray | None, intr: Intrinsics,
                      cfg: RetrieveConfig) -> np.ndarray:
    """(K, 4, 4) candidate poses of a frame that may be rolled: for each of cfg.rolls_deg, the
    views nearest the frame turned about its optical axis by it, each turned back (a view's
    pose times the turn is a pose of the frame)."""
    per = max(1, cfg.roll_candidates // max(len(cfg.rolls_deg), 1))
    out = []
    for roll in cfg.rolls_deg:
        turn = np.eye(4)
        turn[:3, :3] = axis_rotation(2, np.radians(roll))
        query = query_thumbnail(depth, color, intr, turn[:3, :3])
        out.append(views.poses[distinct(views, nearest_views(views, query, cfg), per, cfg.separation)] @ turn)
    return np.concatenate(out) if out else np.zeros((0, 4, 4))


def distinct(views: PreparedViews, order: np.ndarray, k: int, separation: tuple[float, float]) -> np.ndarray:
    """The first k of `order` such that no two are within `separation` (metres, degrees) in
    both camera centre and viewing direction. Greedy in `order`: each view chosen marks the
    later ones near it (cheaper than measuring every view against all those chosen)."""
    max_d, max_deg = separation
    cos_max = np.cos(np.radians(max_deg))
    order = np.asarray(order, np.int64)
    centers, forward = views.centers[order], views.forward[order]
    blocked = np.zeros(len(order), bool)
    chosen: list[int] = []
    for i in range(len(order)):
        if len(chosen) == k:
            break
        if blocked[i]:
            continue
        chosen.append(i)
        blocked |= (np.linalg.norm(centers - centers[i], axis=1) < max_d) & (forward @ forward[i] > cos_max)
    return order[np.asarray(chosen, np.int64)]


def batch_icp(poses: np.ndarray, source: np.ndarray, target: IcpTarget, schedule: tuple[float, ...],
              huber: float = 0.01, min_points: int = 30, damping: float = 1e-6) -> np.ndarray:
    """Point-to-plane ICP of one source cloud (M, 3) from K initial poses (K, 4, 4) at once;
    one Gauss-Newton step per entry of `schedule` (the residual gate, metres). A pose whose
    matches fall below min_points keeps its last value. Returns (K, 4, 4). The damping is
    stronger than refinement's: candidates start up to half a metre off, where a step along a
    direction the matched planes barely constrain would throw the pose away."""
    pose = np.array(poses, dtype=np.float64)
    kk, m = len(pose), len(source)
    if kk == 0 or m < min_points or target.empty:
        return pose
    columns = as_columns(source)
    for max_d in schedule:
        world = transform_columns(pose, columns)
        _, diff, nrm, ok = target.match(world, max_d, axis=-2)
        res = coordinate_dot(diff, nrm, axis=-2)
        ares = np.abs(res)
        ok &= ares < max_d
        w = np.where(ok, huber_weights(ares, max_d, huber), 0.0)
        step = gauss_newton_steps(world, nrm, res, w, damping)
        step[ok.sum(axis=1) < min_points] = 0.0
        pose = apply_steps(pose, step)
    return pose


# the answers' exact fits, beside the slide search (`verify_poses`); a worker's localisation
# threads share it. Made on first use in each process: a forked child (a job's work horse)
# inherits no threads, and an executor whose threads stayed in the parent would run nothing
_EXACT_FIT: ThreadPoolExecutor | None = None
_EXACT_FIT_LOCK = threading.Lock()


def _exact_fit_pool() -> ThreadPoolExecutor:
    global _EXACT_FIT
    with _EXACT_FIT_LOCK:
        if _EXACT_FIT is None:
            _EXACT_FIT = ThreadPoolExecutor(2, thread_name_prefix="exact-fit")
        return _EXACT_FIT


def _forget_exact_fit_pool() -> None:
    global _EXACT_FIT, _EXACT_FIT_LOCK
    _EXACT_FIT, _EXACT_FIT_LOCK = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_exact_fit_pool)

# A rendered depth agrees with the frame's where it lies within max(metres, share * depth)
PROJECTIVE_TOLERANCE = (0.05, 0.03)


@dataclass
class DepthCheck:
    """The frame's depth on a coarse pixel grid, against the mesh (the views method gives its
    static surfaces) rendered along the same rays from candidate poses. The fit cost asks
    whether each point of the frame lies near some surface, which a view of a floor and a wall
    passes at every corner of a box-like room; along the rays, the render also shows what the
    mesh puts in front of or beyond the frame's points (furniture here but not there, a wall
    nearer or further), and the wrong corner's render disagrees with the frame where the true
    pose's does not.
    rays: (P, 3) camera rays with z = 1; depth: (P,) the frame's z-depth there, 0 = none."""

    renderer: MeshRenderer
    rays: np.ndarray
    depth: np.ndarray
    _known: dict[bytes, float] = field(default_factory=dict, repr=False)   # agreement by pose

    @classmethod
    def of(cls, renderer: MeshRenderer, depth: np.ndarray, intr: Intrinsics, width: int) -> DepthCheck:
        h, w = depth.shape
        height = max(2, int(round(width * h / w)))
        grid = intr.scaled(width, height)
        sampled = resize_nearest(np.asarray(depth, np.float32), width, height).reshape(-1)
        return cls(renderer, pixel_rays(grid).reshape(-1, 3), np.where(np.isfinite(sampled), sampled, 0.0))

    def agreement(self, poses: np.ndarray) -> np.ndarray:
        """(K,) share of the frame's measured grid pixels where the mesh rendered from each of
        poses (K, 4, 4) lies within PROJECTIVE_TOLERANCE of the measurement; 0 when the frame
        measured none."""
        poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        seen = self.depth > 0
        if not seen.any() or len(poses) == 0:
            return np.zeros(len(poses))
        keys = [p.tobytes() for p in poses]
        new = [k for k, key in enumerate(keys) if key not in self._known]
        if new:   # the answer's own score (the margin) renders a pose the refinement did
            d = self.depth[seen]
            rendered = self.renderer.depths(poses[new], self.rays[seen])
            tol = np.maximum(PROJECTIVE_TOLERANCE[0], PROJECTIVE_TOLERANCE[1] * d)
            close = ((rendered > 0) & (np.abs(rendered - d) < tol)).mean(axis=1)
            self._known.update((keys[k], float(c)) for k, c in zip(new, close, strict=True))
        return np.array([self._known[key] for key in keys])


class Scorer:
    """Scores of candidate poses, lower is better (`batch_score` of the static surfaces,
    weighed with the whole mesh's by cfg.movable_weight when there is a whole mesh), the
    target ICP fits (`fit`), and the projective term of the candidates that reach the narrow
    stage (`projective`, with a DepthCheck)."""

    def __init__(self, static: IcpTarget, full: IcpTarget | None, cfg: RetrieveConfig,
                 check: DepthCheck | None = None) -> None:
        self.static, self.cfg = static, cfg
        self.full = full if full is not None and cfg.movable_weight > 0 else None
        self.fit = full if full is not None and cfg.movable_icp else static
        self.check = check

    def projective(self, poses: np.ndarray) -> np.ndarray:
        """(K,) cfg.projective * (1 - DepthCheck.agreement) of poses (K, 4, 4); 0 without a check."""
        if self.check is None:
            return np.zeros(len(poses))
        out: np.ndarray = self.cfg.projective * (1.0 - self.check.agreement(poses))
        return out

    def static_fit(self, poses: np.ndarray, source: np.ndarray, threshold: float) -> np.ndarray:
        """(K,) the truncated point-to-plane cost of poses against the static surfaces alone."""
        return batch_score(poses, source, None, self.static, threshold, self.cfg.icp.search_radius, 0.0)

    def __call__(self, poses: np.ndarray, source: np.ndarray, luma: np.ndarray | None, threshold: float) -> np.ndarray:
        cfg = self.cfg
        static = batch_score(poses, source, luma, self.static, threshold, cfg.icp.search_radius, cfg.photometric)
        if self.full is None:
            return static
        whole = batch_score(poses, source, luma, self.full, threshold, cfg.icp.search_radius, cfg.photometric)
        return np.asarray((1.0 - cfg.movable_weight) * static + cfg.movable_weight * whole)

    def refined(self, res: IcpResult, source: np.ndarray, luma: np.ndarray | None, answer: AnswerFit) -> float:
        """The score of the pose refine_icp gave (against `fit`, cfg.icp). When that is the one
        target scored, its own costs are the fit part: no second nearest-point query, and the
        photometric part is `answer`'s (the full cloud's matches under the pose)."""
        cfg = self.cfg
        if self.full is not None or self.fit is not self.static:
            return float(self(res.world_from_camera[None], source, luma, cfg.icp.fit_threshold)[0])
        value = min(res.cost_before, res.cost_after)
        if luma is not None and cfg.photometric > 0:
            value += cfg.photometric * (1.0 - answer.photometric(res.world_from_camera)) / 2.0
        return value


class AnswerFit:
    """The static surfaces' nearest points to the frame's full source cloud under a pose (within
    twice the fit threshold), found once per pose: the refined candidates' photometric scores,
    the slide directions of the best, and the answer's photometric agreement and constraint all
    read the matches of the same few poses."""

    def __init__(self, source: np.ndarray, luma: np.ndarray | None, target: IcpTarget, threshold: float) -> None:
        self.source, self.luma, self.target, self.threshold = source, luma, target, threshold
        self._known: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def matches(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M,) index, (M,) point-to-plane residual (inf where none), (M, 3) normal."""
        key = np.asarray(pose, np.float64).tobytes()
        if key not in self._known:
            world = transform_points(pose, self.source)
            self._known[key] = surface_matches(self.target, world, 2 * self.threshold)
        return self._known[key]

    def photometric(self, pose: np.ndarray) -> float:
        """`core.icp.photometric_agreement` of the pose; 0 without the frame's colours."""
        if self.luma is None or len(self.source) == 0:
            return 0.0
        idx, res, _ = self.matches(pose)
        return matched_photometric(idx, res, self.luma, self.target, self.threshold)

    def scatter(self, pose: np.ndarray) -> np.ndarray | None:
        """(3, 3) mean n n^T of the mesh normals the points land on under the pose; None when
        fewer than 20 do."""
        if len(self.source) == 0:
            return None
        _, res, nrm = self.matches(pose)
        nrm = nrm[np.isfinite(res)]
        return nrm.T @ nrm / len(nrm) if len(nrm) >= 20 else None


def slide_directions(scatter: np.ndarray | None, ratio: float) -> np.ndarray:
    """(D, 3) world-frame unit translations along which the depth barely constrains a pose
    whose points' normal scatter sum(n n^T) is `scatter` (`AnswerFit.scatter`): its
    eigenvectors whose eigenvalue is below `ratio` times the largest (a camera facing one wall
    may slide along it, and along a floor-wall edge)."""
    if scatter is None:
        return np.zeros((0, 3))
    vals, vecs = np.linalg.eigh(scatter)
    return vecs[:, vals < ratio * vals[-1]].T


def slide_search(pose: np.ndarray, source: np.ndarray, luma: np.ndarray, score: Scorer,
                 cfg: RetrieveConfig, answer: AnswerFit,
                 scored: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Depth alone cannot place a view of one or two planes along them, so ICP stops wherever
    it arrived; the mesh's colours can. Shift the pose along its weakly constrained directions
    (those of the static surfaces) by +-cfg.slide_steps, score every shift (fit + photometric,
    as the candidates; on the points and luminances `scored`, default the source's), and when
    one beats the pose, refine it again with ICP. Returns `pose` itself when no shift wins."""
    dirs = slide_directions(answer.scatter(pose), cfg.slide_ratio)
    if len(dirs) == 0:
        return pose
    points, lumas = scored if scored is not None else (source, luma)
    steps = np.asarray(cfg.slide_steps)
    shifts = (np.concatenate([steps, -steps])[None, :, None] * dirs[:, None, :]).reshape(-1, 3)
    shifted = np.repeat(pose[None], len(shifts) + 1, axis=0)
    shifted[1:, :3, 3] += shifts
    scores = score(shifted, points, lumas, cfg.icp.fit_threshold)
    j, own = int(np.argmin(scores)), float(scores[0])
    if j == 0:
        return pose
    res = refine_icp(shifted[j], source, score.fit, cfg.icp)
    again = score(res.world_from_camera[None], points, lumas, cfg.icp.fit_threshold)[0]
    return res.world_from_camera if again < own else pose


# a twin of the answer whose fit cost (`batch_score` at twice the fit threshold, before any
# ICP) exceeds the answer's by more than this shows the frame a different room: it is not
# refined. The twins that refine to within reach of the answer's score start well inside it.
TWIN_ROUGH_MARGIN = 0.15
# a twin that scores better than the answer by more than this, before and after its full ICP, is
# the answer: less is within what the ICP's stopping point moves a score of one place
TWIN_SWITCH = 0.05


def _twin_probes(pose: np.ndarray, twins: Twins | None, small: np.ndarray, luma: np.ndarray | None,
                 score: Scorer, cfg: RetrieveConfig, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """(T, 4, 4) the answer's twins (`Twins.of` it, times it) that fit the
    frame's points about as the room's shell would, refined by ICP, and (T,)
    their scores as the narrow stage's candidates are scored: the poses where the room looks
    the same, for the margin. The projective term is added to the twins whose score without it
    is below `bound` (the best score elsewhere so far): it only raises a score, so the others
    cannot be the margin's. A scene that is no box, or a frame that shows what tells the
    corners apart, has twins that fit worse from the start, and costs one score of them."""
    turns = np.zeros((0, 4, 4)) if twins is None else twins.of(pose)
    if len(turns) == 0:
        return np.zeros((0, 4, 4)), np.zeros(0)
    probes = turns @ pose
    rough = score.static_fit(np.concatenate([pose[None], probes]), small, 2.0 * cfg.icp.fit_threshold)
    probes = probes[rough[1:] < rough[0] + TWIN_ROUGH_MARGIN]
    if len(probes) == 0:
        return probes, np.zeros(0)
    # the last two of the narrow stage's steps: a twin starts where a box's symmetry puts it, a
    # real room's walls a few centimetres from there
    probes = batch_icp(probes, small, score.fit, cfg.narrow_schedule[-2:])
    costs = score(probes, small, luma, cfg.icp.fit_threshold)
    near = costs < bound
    if near.any():
        costs[near] += score.projective(probes[near])
    return probes, costs


def _far(pose: np.ndarray, candidates: np.ndarray, cfg: RetrieveConfig) -> list[int]:
    """The indices of the candidates further than cfg.separation (metres or degrees) from pose."""
    return [i for i, c in enumerate(candidates)
            if np.linalg.norm(c[:3, 3] - pose[:3, 3]) > cfg.separation[0]
            or rotation_error_deg(c[:3, :3], pose[:3, :3]) > cfg.separation[1]]


def _margin(pose: np.ndarray, candidates: np.ndarray, scores: np.ndarray, source: np.ndarray,
            luma: np.ndarray | None, cfg: RetrieveConfig, score: Scorer, twins: Twins | None = None
            ) -> tuple[float, np.ndarray | None]:
    """How much better the answer scores than the best verified candidate that is a different
    place (further than cfg.separation), the answer's twins among them (`_twin_probes` of the
    scene's `twins`): 1 when every candidate agrees with the answer. And the twin that scores
    better than the answer by more than TWIN_SWITCH, if one does, else None: the place
    retrieval should have found."""
    far = _far(pose, candidates, cfg)
    best = float(np.min(scores[far])) if far else float("inf")
    own = score(pose[None], source, luma, cfg.icp.fit_threshold)[0] + score.projective(pose[None])[0]
    # the projective term counts for the twins that may score under the best elsewhere or under
    # the answer by TWIN_SWITCH, the only ones that can change the margin or the answer
    probes, probe_costs = _twin_probes(pose, twins, source, luma, score, cfg, max(best, own - TWIN_SWITCH))
    far_probes = _far(pose, probes, cfg)
    better = None
    if far_probes:
        k = far_probes[int(np.argmin(probe_costs[far_probes]))]
        best = min(best, float(probe_costs[k]))
        if probe_costs[k] < own - TWIN_SWITCH:
            better = probes[k]
    if not np.isfinite(best):
        return 1.0, better
    return float(np.clip(best - own, 0.0, 1.0)), better


def localize_by_views(views: PreparedViews, target: IcpTarget, color: np.ndarray | None, depth: np.ndarray,
                      intr: Intrinsics, rng: np.random.Generator, config: RetrieveConfig | None = None,
                      extra_poses: np.ndarray | None = None, full_target: IcpTarget | None = None,
                      gravity: Gravity | None = None, renderer: MeshRenderer | None = None,
                      twins: Twins | None = None) -> RetrieveOutcome:
    """The pose of one RGB-D frame from the scene's views (and any extra candidate poses,
    (E, 4, 4), e.g. from correspondences), verified against the static mesh `target` and,
    when given, the whole mesh `full_target` (module docstring, step 4). With the client's
    gravity, the views are retrieved for the frame turned to the index's nearest pitch and no
    roll as well as for the frame as it is (`turned_query`), and fewer candidates are
    verified, each turned to agree with it (`verify_poses`)."""
    cfg = config or RetrieveConfig()
    clock = StageClock()
    if gravity is None:
        query = query_thumbnail(depth, color, intr)
        clock.lap("thumbnail")
        retrieved = nearest_views(views, query, cfg)
        chosen = distinct(views, retrieved, cfg.candidates, cfg.separation)
        init = views.poses[chosen]
    else:
        # the views of the index's gravity nearest the frame's against the frame turned to it,
        # and a few of all the views against the frame as it is (the views of the next pitch,
        # and a registration's real frames, of any roll)
        turned, rotation, subset = turned_query(views, gravity, depth, color, intr)
        query = query_thumbnail(depth, color, intr)
        clock.lap("thumbnail")
        near = nearest_views(views, turned, replace(cfg, shortlist=cfg.gravity_shortlist), subset)
        chosen = distinct(views, near, cfg.gravity_candidates, cfg.separation)
        turn = np.eye(4)
        turn[:3, :3] = rotation
        plain = distinct(views, nearest_views(views, query, replace(cfg, shortlist=cfg.gravity_plain_shortlist)),
                         cfg.gravity_plain_candidates, cfg.separation)
        init = np.concatenate([views.poses[chosen] @ turn, views.poses[plain]])
        chosen = np.concatenate([chosen, plain])
    clock.lap("retrieve")
    if extra_poses is not None and len(extra_poses):
        init = np.concatenate([init, np.asarray(extra_poses, np.float64).reshape(-1, 4, 4)])
    out = verify_poses(init, target, color, depth, intr, rng, cfg, full_target, clock, gravity, renderer, twins)
    ranked = out.views
    out.views = chosen if out.world_from_camera is None else chosen[ranked[ranked < len(chosen)]]
    if gravity is None:
        out.retrieved = retrieved
    return out


def verify_poses(init: np.ndarray, target: IcpTarget, color: np.ndarray | None, depth: np.ndarray,
                 intr: Intrinsics, rng: np.random.Generator, cfg: RetrieveConfig,
                 full_target: IcpTarget | None = None, clock: StageClock | None = None,
                 gravity: Gravity | None = None, renderer: MeshRenderer | None = None,
                 twins: Twins | None = None) -> RetrieveOutcome:
    """The best of candidate poses init (K, 4, 4) for one RGB-D frame: each refined by a batched
    ICP on a few hundred of its points and scored, the best `narrow_keep` refined further, the
    best `refine` given the full ICP, the lowest score the answer (module docstring, step 4).
    The outcome's `views` are indices into init, best first. With the client's gravity, the
    candidates start turned to agree with it, and an answer that ICP turned further than
    `core.gravity.TOLERANCE_DEG` from it is turned back. ICP is left free in between: turning
    the candidates back after each batched ICP as well pins them to the client's error (a
    degree or two) and loses right answers. With the scene's `renderer`, the candidates of the
    narrow stage on are scored along the frame's rays as well (`DepthCheck`). With the scene's
    `twins` (`twins.Twins`) and cfg.twins, the answer's twins are refined and scored as the
    narrow stage's candidates are and count in its margin, and a twin that fits better than the
    answer is refined and, if it still does, is the answer."""
    check = None if renderer is None or cfg.projective <= 0 else \
        DepthCheck.of(renderer, depth, intr, cfg.projective_width)
    score = Scorer(target, full_target, cfg, check)
    fit = score.fit
    clock = clock or StageClock()
    lap, times = clock.lap, clock.times
    if color is not None:
        source, source_rgb = icp_source_points(depth, intr, cfg.icp, rng, color)
        source_luma = luminance(source_rgb)
    else:
        source, source_luma = icp_source_points(depth, intr, cfg.icp, rng), None
    if len(init) == 0 or len(source) < cfg.icp.min_points:
        return RetrieveOutcome(None, 0.0, float("nan"), 1.0, 0, np.zeros(0, np.int64), len(source),
                               timing_ms=times)
    pick = np.arange(len(source)) if len(source) <= cfg.verify_points else \
        np.sort(rng.choice(len(source), cfg.verify_points, replace=False))
    small, small_luma = source[pick], None if source_luma is None else source_luma[pick]
    start = init if gravity is None else gravity.align(init)
    verified = batch_icp(start, small, fit, cfg.verify_schedule)
    costs = score(verified, small, small_luma, 2.0 * cfg.icp.fit_threshold)
    keep = np.argsort(costs, kind="stable")[: cfg.narrow_keep]
    verified = batch_icp(verified[keep], small, fit, cfg.narrow_schedule)
    costs = score(verified, small, small_luma, cfg.icp.fit_threshold) + score.projective(verified)
    lap("verify")
    chosen = np.argsort(costs, kind="stable")[: cfg.refine]
    assert len(chosen), "RetrieveConfig.refine must be at least 1"
    refined = [refine_icp(verified[i], source, fit, cfg.icp) for i in chosen]
    answer = AnswerFit(source, source_luma, target, cfg.icp.fit_threshold)
    values = np.array([score.refined(res, source, source_luma, answer) for res in refined]) \
        + score.projective(np.stack([res.world_from_camera for res in refined]))
    res = refined[int(np.argmin(values))]   # the first of equal values, as candidates are ranked
    pose = refined_pose = res.world_from_camera
    # the refined pose's exact fit (the k-d tree's, which lets go of the GIL) on a thread of its
    # own while the slide search runs: most slides leave the pose where it is
    exact = _exact_fit_pool().submit(fit_cost, pose, source, target, cfg.icp.fit_threshold,
                                     cfg.icp.search_radius, True) if cfg.exact_fit else None

    def slid(p: np.ndarray) -> np.ndarray:
        if source_luma is None or cfg.photometric <= 0 or not cfg.slide_steps:
            return p
        return slide_search(p, source, source_luma, score, cfg, answer,
                            (small, small_luma) if cfg.slide_sample and small_luma is not None else None)

    pose = slid(pose)
    lap("refine")
    scene_twins = twins if cfg.twins else None
    margin, better = _margin(pose, verified, costs, small, small_luma, cfg, score, scene_twins)
    if better is not None:
        # a twin of the answer fits better: retrieval found the wrong one of two places that
        # look alike, and the twin, refined, is the answer if it still fits better; the first
        # answer then counts against it in the margin. The twin starts where the room's
        # symmetry puts it, as far from the true pose as the first answer was from the first
        # answer's twin: the candidates' wide gates first, then the answer's refinement
        wide = batch_icp(better[None], small, fit, cfg.verify_schedule + cfg.narrow_schedule)[0]
        turned = slid(refine_icp(wide, source, fit, cfg.icp).world_from_camera)
        pair = np.stack([pose, turned])
        own = score(pair, small, small_luma, cfg.icp.fit_threshold) + score.projective(pair)
        if own[1] < own[0] - TWIN_SWITCH:
            margin = _margin(turned, np.concatenate([verified, pose[None]]), np.append(costs, own[0]),
                             small, small_luma, cfg, score, scene_twins)[0]
            pose = turned
    if gravity is not None and float(gravity.angle_deg(pose)) > TOLERANCE_DEG:
        pose = gravity.align(pose)
    cost, fitness, rmse = exact.result() if exact is not None and pose is refined_pose else \
        fit_cost(pose, source, target, cfg.icp.fit_threshold, cfg.icp.search_radius, exact=cfg.exact_fit)
    agree = answer.photometric(pose)
    bound = scatter_constraint(answer.scatter(pose))
    lap("confidence")   # the confidence model's features of the answer
    return RetrieveOutcome(pose, fitness, rmse, cost, int(round(fitness * len(source))),
                           keep[np.argsort(costs, kind="stable")], len(source), agree, margin, bound, times)


def constraint(pose: np.ndarray, source: np.ndarray, target: IcpTarget, threshold: float) -> float:
    """Smallest over largest eigenvalue of sum(n n^T) over the mesh normals the frame's points
    land on under `pose`: near 0 when the view shows one plane (free to slide along it), up to
    1/1 for normals in every direction; 0 when fewer than 20 points fit."""
    return scatter_constraint(AnswerFit(source, None, target, threshold).scatter(pose))


def scatter_constraint(scatter: np.ndarray | None) -> float:
    """`constraint` of a normal scatter (`AnswerFit.scatter`); 0 for None."""
    if scatter is None:
        return 0.0
    vals = np.linalg.eigvalsh(scatter)
    return float(max(vals[0], 0.0) / max(vals[-1], 1e-12))

