"""Camera pose from 3D-3D correspondences: the custom RANSAC of GATs-Loc (paper, Algorithm 1).

1. Draw triplets of static correspondences (weighted by routing confidence) until `attempts`
   pass the checks below or `max_draws` were drawn (the paper stops at 1024 draws).
2. Keep a triplet only when it is farEnough (every pair at least `min_sample_distance` apart in
   both frames, and not collinear) and rigid (pairwise distances agree between camera and
   world frame within a tolerance): a rigid motion preserves distances, so a triplet whose
   distances disagree cannot contain only correct matches.
3. Kabsch for all surviving triplets at once (batched SVD).
   Drawing stops early once an all-inlier triplet has been drawn with probability
   `confidence` (adaptive RANSAC bound); `confidence=1.0` always draws the full budget.
4. Score every hypothesis on static correspondences only. The paper scores by inverse mean
   squared error, which the outliers' large residuals dominate, so that under many outliers
   it rarely picks a right hypothesis; `score='msac'` (the default) truncates each squared
   residual at the inlier threshold so outliers cannot dominate, and `'inliers'` counts the
   inliers. At the highest outlier ratios few triplets pass the checks of step 2, which is
   why `max_draws` lets drawing go far past the paper's 1024.
   Hypotheses are first scored on a random subset of points, the best few on all of them.
5. Refit the best hypothesis on its inliers (Kabsch on all inliers) until the inlier set stops
   growing.
6. No pose (a `reason`) when fewer than 3 usable static correspondences, no valid hypothesis,
   or too few inliers. Degenerate input never raises.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.kabsch import kabsch, kabsch_batched

SCORES = ("msac", "inliers", "inverse_mse")
_MAX_BLOCK_CHUNKS = 16  # chunks drawn and checked in one go at most (more are no faster)


@dataclass
class RansacConfig:
    """Thresholds in metres."""

    attempts: int = 1024                # hypotheses kept at most (the paper's 1024)
    max_draws: int = 16384              # triplets drawn at most to find them (paper: = attempts)
    min_sample_distance: float = 0.10   # farEnough: every pair of a triplet at least this far apart
    min_triangle_height: float = 0.03   # farEnough: reject (near-)collinear triplets
    rigid_tolerance: float = 0.04       # rigidTransformation: |d_camera - d_world| at most this ...
    rigid_relative: float = 0.05        # ... plus this fraction of the distance
    inlier_threshold: float = 0.05      # residual |world - world_from_camera @ camera| of an inlier
    score: str = "msac"                 # 'msac' | 'inliers' | 'inverse_mse' (the paper's)
    weighted_sampling: bool = True      # sample proportionally to routing confidence when given
    preemptive_points: int = 512        # score all hypotheses on this many points first ...
    preemptive_keep: int = 16           # ... and only the best this many on all points
    confidence: float = 0.999           # stop drawing early at this confidence (1.0: never, as the paper)
    chunk: int = 256                    # triplets drawn per round
    refine_iterations: int = 4          # Kabsch on the inliers, repeated while they grow
    min_inliers: int = 6                # fewer: no pose ('low_inliers')

    @classmethod
    def paper(cls) -> RansacConfig:
        """Algorithm 1 as published: 1024 draws, uniform sampling, inverse-MSE score, no refit."""
        return cls(max_draws=1024, score="inverse_mse", weighted_sampling=False, confidence=1.0, refine_iterations=0)


@dataclass
class PoseEstimate:
    """Result of `solve_pose`.

    world_from_camera: (4, 4) float64, or None when no pose (then `reason` says why:
    'too_few_correspondences' | 'no_hypothesis' | 'low_inliers').
    inliers: number of static inliers; inlier_rmse: metres over them; score: the winning
    hypothesis' score before refinement (scale depends on `RansacConfig.score`);
    inlier_mask: (N,) bool over the input correspondences, None when no pose.
    hypotheses: how many triplets passed farEnough and rigidTransformation.
    """

    world_from_camera: np.ndarray | None
    inliers: int
    inlier_rmse: float
    score: float
    reason: str | None
    inlier_mask: np.ndarray | None
    static_count: int = 0
    hypotheses: int = 0


def _failed(reason: str, static_count: int = 0, hypotheses: int = 0, inliers: int = 0) -> PoseEstimate:
    return PoseEstimate(None, inliers, float("nan"), float("nan"), reason, None, static_count, hypotheses)


class TripletSampler:
    """Draws triplets of point indices into n points, uniformly or proportionally to weights.

    Drawing k and then l triplets consumes the generator exactly as drawing k + l at once and
    gives the same triplets (Generator.random and .integers fill arrays value by value from
    the bit stream), so rounds of drawing can be merged into one call.
    """

    def __init__(self, n: int, p: np.ndarray | None) -> None:
        """p: (n,) positive sampling weights (any scale), or None for uniform sampling."""
        self.n = n
        self.cdf: np.ndarray | None = None
        self.guide: np.ndarray | None = None
        if p is None:
            return
        self.cdf = np.cumsum(p)
        self.cdf /= self.cdf[-1]
        if self.cdf[-1] == 1.0:  # else the weights' sum overflowed: plain searchsorted copes
            # Guide table for the inverse CDF: guide[j] = #(cdf <= j / buckets) =
            # #(ceil(cdf * buckets) <= j), exactly, since scaling by a power of two is exact.
            self.buckets = 1 << (2 * n - 1).bit_length()
            self.guide = np.cumsum(np.bincount(np.ceil(self.cdf * self.buckets).astype(np.intp),
                                               minlength=self.buckets + 1))

    def draw(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 3) int64 indices."""
        if self.cdf is None:
            return rng.integers(0, self.n, size=(count, 3))
        # Inverse-CDF sampling: much cheaper than rng.choice with p.
        tri: np.ndarray = np.minimum(self._search(self.cdf, rng.random((count, 3))), self.n - 1)
        return tri

    def _search(self, cdf: np.ndarray, u: np.ndarray) -> np.ndarray:
        """np.searchsorted(cdf, u, side='right') for u in [0, 1), through the guide table.

        b = floor(u * buckets) is exact, so the answer lies in [guide[b], guide[b + 1]]: one
        comparison settles it when that range holds one cdf step (most do, with at least two
        buckets per point), and a binary search only where it holds more.
        """
        if self.guide is None:
            return np.searchsorted(cdf, u, side="right")
        flat = u.ravel()
        bucket = (flat * self.buckets).astype(np.intp)
        idx, hi = self.guide[bucket], self.guide[bucket + 1]
        width = hi - idx
        one = np.flatnonzero(width == 1)
        idx[one] += cdf[idx[one]] <= flat[one]
        many = np.flatnonzero(width > 1)
        idx[many] = np.searchsorted(cdf, flat[many], side="right")
        return np.asarray(idx.reshape(u.shape))


_FIRST, _SECOND = [0, 0, 1], [1, 2, 2]  # the three point pairs of a triplet


def valid_triplets(cam: np.ndarray, world: np.ndarray, cfg: RansacConfig) -> np.ndarray:
    """farEnough and rigidTransformation for triplets.

    cam, world: (H, 3, 3) float64, the camera and world points of H triplets.
    Returns (H,) bool.
    """
    return _valid_edges(cam[:, _SECOND] - cam[:, _FIRST], world[:, _SECOND] - world[:, _FIRST], cfg)


def _valid_edges(e_cam: np.ndarray, e_world: np.ndarray, cfg: RansacConfig) -> np.ndarray:
    """`valid_triplets` from the triplets' edges (H, 3 pairs, 3) in both frames.

    Each triplet's answer is computed on its own, whatever else is checked with it, so many
    rounds of triplets can be checked in one call.
    """
    d_cam = np.sqrt(np.einsum("hpd,hpd->hp", e_cam, e_cam))
    d_world = np.sqrt(np.einsum("hpd,hpd->hp", e_world, e_world))
    # Per pair, then over the three pairs (cheaper than reducing along an axis of length 3).
    pair_ok = (d_cam >= cfg.min_sample_distance) & (d_world >= cfg.min_sample_distance)
    pair_ok &= np.abs(d_cam - d_world) <= cfg.rigid_tolerance + cfg.rigid_relative * d_world
    ok: np.ndarray = pair_ok[:, 0] & pair_ok[:, 1] & pair_ok[:, 2]
    # Height of the triangle over its longest side: small means the points are nearly on a
    # line, and Kabsch cannot fix the rotation about that line. Only for the triplets that
    # passed so far (few under outliers).
    sel = np.flatnonzero(ok)
    e, d = e_cam[sel], d_cam[sel]
    longest = np.maximum(np.maximum(np.maximum(d[:, 0], d[:, 1]), d[:, 2]), 1e-12)
    area2 = np.linalg.norm(np.cross(e[:, 0], e[:, 1]), axis=1)
    ok[sel] = area2 / longest >= cfg.min_triangle_height
    return ok


def _valid_indices(cam: np.ndarray, world: np.ndarray, tri: np.ndarray, cfg: RansacConfig) -> np.ndarray:
    """`valid_triplets` for index triplets tri (K, 3) into the points cam, world (n, 3).

    Under outliers most triplets already fail farEnough or rigidity on their first pair, so
    that pair is screened first, with a margin far above rounding error (the screen computes
    the distances its own way): a triplet that passes `valid_triplets` always passes the
    screen, and `valid_triplets`' own computation decides for those that do.
    """
    a, b = tri[:, 0], tri[:, 1]
    e_cam = np.take(cam, b, axis=0) - np.take(cam, a, axis=0)
    e_world = np.take(world, b, axis=0) - np.take(world, a, axis=0)
    d_cam = np.sqrt(np.einsum("hd,hd->h", e_cam, e_cam))
    d_world = np.sqrt(np.einsum("hd,hd->h", e_world, e_world))
    slack = 1e-9 * (1.0 + d_cam + d_world)
    screen = ((np.minimum(d_cam, d_world) >= cfg.min_sample_distance - slack)
              & (np.abs(d_cam - d_world) <= cfg.rigid_tolerance + cfg.rigid_relative * d_world + slack))
    ok = np.zeros(len(tri), dtype=bool)
    sel = np.flatnonzero(screen)
    ends, starts = tri[sel][:, _SECOND], tri[sel][:, _FIRST]
    ok[sel] = _valid_edges(np.take(cam, ends, axis=0) - np.take(cam, starts, axis=0),
                           np.take(world, ends, axis=0) - np.take(world, starts, axis=0), cfg)
    return ok


class PointPairs:
    """Paired points (M, 3) with the per-point terms of the expanded squared residual, built
    once and reused by every scoring round."""

    def __init__(self, cam: np.ndarray, world: np.ndarray) -> None:
        self.cam, self.world = cam, world
        m = len(cam)
        a = np.empty((m, 16))
        a[:, :9] = (world[:, :, None] * cam[:, None, :]).reshape(m, 9)
        a[:, 9:12] = world
        a[:, 12:15] = cam
        a[:, 15] = 1.0
        self.design = a
        self.norms = np.einsum("mi,mi->m", cam, cam) + np.einsum("mi,mi->m", world, world)

    def squared_residuals(self, world_from_camera: np.ndarray) -> np.ndarray:
        """(H, 4, 4) hypotheses -> (H, M) squared distances |world - R cam - t|^2.

        For many hypotheses, one (M, 16) x (16, H) product, since |R c| = |c|:
        r^2 = |c|^2 + |w|^2 + |t|^2 - 2 w.t + 2 c.(R^T t) - 2 vec(w c^T).vec(R).
        """
        rot = world_from_camera[:, :3, :3]
        t = world_from_camera[:, :3, 3]
        if len(t) <= 4:  # direct is cheaper for a handful of poses
            diff = np.matmul(self.cam[None], np.transpose(rot, (0, 2, 1))) + t[:, None, :] - self.world[None]
            direct: np.ndarray = np.einsum("hmd,hmd->hm", diff, diff)
            return direct
        b = np.empty((16, len(t)))
        b[:9] = -2.0 * rot.reshape(-1, 9).T
        b[9:12] = -2.0 * t.T
        b[12:15] = 2.0 * np.einsum("hji,hj->ih", rot, t)
        b[15] = np.einsum("hi,hi->h", t, t)
        r2 = self.design @ b
        r2 += self.norms[:, None]
        return np.maximum(r2, 0.0).T


def score_hypotheses(r2: np.ndarray, cfg: RansacConfig) -> np.ndarray:
    """(H, M) squared residuals -> (H,) scores, higher is better."""
    tau2 = cfg.inlier_threshold ** 2
    scores: np.ndarray
    if cfg.score == "inverse_mse":
        scores = 1.0 / np.maximum(r2.mean(axis=1), 1e-18)
    elif cfg.score == "inliers":
        # Ties broken by the truncated error so that a tighter fit wins among equal counts.
        scores = (r2 < tau2).sum(axis=1) - 1e-3 * np.minimum(r2, tau2).mean(axis=1) / tau2
    elif cfg.score == "msac":
        # In units of inliers: an exact inlier counts 1, anything past the threshold 0.
        scores = (1.0 - np.minimum(r2, tau2) / tau2).sum(axis=1)
    else:
        raise ValueError(f"unknown RANSAC score {cfg.score!r}; expected one of {SCORES}")
    return np.asarray(scores)


def refine_on_inliers(world_from_camera: np.ndarray, pairs: PointPairs,
                      cfg: RansacConfig) -> tuple[np.ndarray, np.ndarray]:
    """Refit on inliers until their number stops growing.

    Returns (world_from_camera (4, 4), inlier mask (M,) over the pairs).
    """
    tau2 = cfg.inlier_threshold ** 2
    cam, world = pairs.cam, pairs.world
    best = world_from_camera
    mask = pairs.squared_residuals(best[None])[0] < tau2
    for _ in range(cfg.refine_iterations):
        if mask.sum() < 3:
            break
        cand = kabsch(cam[mask], world[mask])
        cand_mask = pairs.squared_residuals(cand[None])[0] < tau2
        if cand_mask.sum() < mask.sum():
            break
        grew = cand_mask.sum() > mask.sum()
        best, mask = cand, cand_mask
        if not grew:
            break
    return best, mask


def _draw_hypotheses(cam: np.ndarray, world: np.ndarray, p: np.ndarray | None, cfg: RansacConfig,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Hypotheses (H, 4, 4) and their scores (H,) on a random subset of the points.

    Triplets are drawn in chunks. The checks are far cheaper than scoring, so drawing goes on
    past `attempts` draws when many triplets fail them (high outlier ratios), up to
    `max_draws`, keeping at most `attempts` hypotheses. With `confidence` < 1 it stops as soon
    as the classic RANSAC bound says that, at the best inlier ratio seen so far, an all-inlier
    triplet was drawn with that probability (without the rigidity check's help, so the bound
    is conservative).

    Per-chunk numpy calls cost more than their work, so sampling, the checks and Kabsch run on
    blocks of chunks (1, 2, 4, ... up to `_MAX_BLOCK_CHUNKS`, never past the draws the bound
    still allows), and the chunk loop then walks the block: it stops at the same chunk and
    keeps the same hypotheses, and scores each chunk's hypotheses in a call of their own (the
    residual product can differ in the last bit with how many hypotheses share it). When it
    stops inside a block, `rng` is rewound to where chunk-by-chunk drawing leaves it, since
    callers go on drawing from it. The result is that of drawing chunk by chunk, bit for bit.
    """
    m = len(cam)
    sub = rng.choice(m, size=cfg.preemptive_points, replace=False) if m > cfg.preemptive_points else np.arange(m)
    subset = PointPairs(cam[sub], world[sub])
    sampler = TripletSampler(m, p)
    tau2 = cfg.inlier_threshold ** 2
    max_draws = max(cfg.max_draws, cfg.attempts)
    needed = max_draws
    drawn = kept = 0
    best_ratio = 0.0
    block = 1
    hyp_chunks, score_chunks = [], []
    while drawn < min(needed, max_draws) and kept < cfg.attempts:
        chunks = min(block, -(-(min(needed, max_draws) - drawn) // cfg.chunk))
        block = min(2 * block, _MAX_BLOCK_CHUNKS)
        block_start = drawn
        state = rng.bit_generator.state
        tri = sampler.draw(min(chunks * cfg.chunk, max_draws - drawn), rng)
        pos = np.flatnonzero(_valid_indices(cam, world, tri, cfg))[: cfg.attempts - kept]
        hyps = kabsch_batched(np.take(cam, tri[pos], axis=0), np.take(world, tri[pos], axis=0))
        # Hypotheses of chunk j of the block: hyps[bounds[j - 1]:bounds[j]].
        bounds = np.searchsorted(pos, np.arange(1, chunks + 1) * cfg.chunk)
        start = 0
        for end in bounds.tolist():
            if not (drawn < min(needed, max_draws) and kept < cfg.attempts):
                rng.bit_generator.state = state  # redraw only what the chunks drew
                sampler.draw(drawn - block_start, rng)
                break
            drawn = min(drawn + cfg.chunk, max_draws)
            if end == start:
                continue
            h = hyps[start:end]
            start = end
            r2 = subset.squared_residuals(h)
            hyp_chunks.append(h)
            score_chunks.append(score_hypotheses(r2, cfg))
            kept += len(h)
            best_ratio = max(best_ratio, float((r2 < tau2).sum(axis=1).max()) / len(sub))
            if cfg.confidence < 1.0 and best_ratio > 0:
                all_inlier = best_ratio ** 3
                needed = drawn if all_inlier >= 1.0 else int(np.ceil(np.log(1.0 - cfg.confidence)
                                                                      / np.log(1.0 - all_inlier)))
    if not hyp_chunks:
        return np.zeros((0, 4, 4)), np.zeros(0)
    return np.concatenate(hyp_chunks), np.concatenate(score_chunks)


def solve_pose(camera_points: np.ndarray, world_points: np.ndarray, static: np.ndarray,
               weights: np.ndarray | None = None, config: RansacConfig | None = None,
               rng: np.random.Generator | None = None) -> PoseEstimate:
    """Camera pose from 3D-3D correspondences (`solve_poses`' best)."""
    return solve_poses(camera_points, world_points, static, weights, config, rng)[0]


def solve_poses(camera_points: np.ndarray, world_points: np.ndarray, static: np.ndarray,
                weights: np.ndarray | None = None, config: RansacConfig | None = None,
                rng: np.random.Generator | None = None, count: int = 1,
                separation: tuple[float, float] = (0.3, 15.0)) -> list[PoseEstimate]:
    """Camera poses from 3D-3D correspondences: the best hypothesis of one RANSAC refined on its
    inliers, then up to `count` - 1 more of the next best that are other places (further apart
    than `separation`, metres and degrees, from every better one), as drawn; best first. One
    failed estimate when there is no pose.

    camera_points: (N, 3) metres, camera frame (back-projected depth);
    world_points: (N, 3) metres, world frame (matched mesh vertices);
    static: (N,) bool, True where the vertex belongs to a static class (only these vote);
    weights: (N,) non-negative routing confidence or None; rng: seeded generator (default seed 0
    so that a frame always gives the same answer).
    """
    cfg = config or RansacConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    cam_all = np.asarray(camera_points, dtype=np.float64).reshape(-1, 3)
    world_all = np.asarray(world_points, dtype=np.float64).reshape(-1, 3)
    static_all = np.asarray(static, dtype=bool).reshape(-1)
    n = len(cam_all)
    if len(world_all) != n or len(static_all) != n:
        raise ValueError(f"camera_points, world_points and static must have the same length, "
                         f"got {n}, {len(world_all)}, {len(static_all)}")
    usable = static_all & np.isfinite(cam_all).all(axis=1) & np.isfinite(world_all).all(axis=1)
    w_all = None
    if weights is not None:
        w_all = np.asarray(weights, dtype=np.float64).reshape(-1)
        usable &= np.isfinite(w_all) & (w_all >= 0)
    idx = np.flatnonzero(usable)
    m = len(idx)
    if m < 3:
        return [_failed("too_few_correspondences", m)]
    cam, world = cam_all[idx], world_all[idx]

    p = None
    if cfg.weighted_sampling and w_all is not None:
        w = w_all[idx]
        if w.sum() > 0:
            # A floor keeps every point reachable when the confidences are overconfident.
            p = w + 0.05 * w.mean()
    hyps, pre = _draw_hypotheses(cam, world, p, cfg, rng)
    if len(hyps) == 0:
        return [_failed("no_hypothesis", m)]
    # the best by the subset's score go on to be scored on all points: preemptive_keep of them
    # for the best pose, as many per pose asked for beyond it
    n_cand = min(len(hyps), cfg.preemptive_keep * count)
    keep = np.argpartition(-pre, n_cand - 1)[:n_cand] if len(hyps) > n_cand else np.arange(len(hyps))
    cand = hyps[keep]
    pairs = PointPairs(cam, world)
    r2_cand = pairs.squared_residuals(cand)
    scores = score_hypotheses(r2_cand, cfg)
    tau2 = cfg.inlier_threshold ** 2
    best = int(np.argmax(scores))
    pose, mask = refine_on_inliers(cand[best], pairs, cfg)
    inliers = int(mask.sum())
    if inliers < max(cfg.min_inliers, 3):
        return [_failed("low_inliers", m, len(hyps), inliers)]
    out = [_estimate(pose, mask, pairs, idx, n, float(scores[best]), m, len(hyps))]
    # past the best, as they are (whoever takes several poses refines them): of all drawn
    # hypotheses, best first by the subset's score, those that are other places, with more
    # than a third of the best one's inliers
    if count > 1:
        order_all = np.argsort(-pre, kind="stable")
        others = order_all[~_near(hyps[order_all], pose, separation)][: cfg.preemptive_keep * count]
        r2_others = pairs.squared_residuals(hyps[others]) if len(others) else np.zeros((0, len(cam)))
        support = (r2_others < tau2).sum(axis=1)
        score_others = score_hypotheses(r2_others, cfg)
        poses = [pose]
        for j in np.argsort(-score_others, kind="stable"):
            if len(out) >= count:
                break
            if support[j] <= max(cfg.min_inliers, inliers / 3) or _near(hyps[others[j]][None], np.stack(poses),
                                                                          separation)[0]:
                continue
            out.append(_estimate(hyps[others[j]], r2_others[j] < tau2, pairs, idx, n, float(score_others[j]), m,
                                 len(hyps)))
            poses.append(hyps[others[j]])
    return out


def _estimate(pose: np.ndarray, mask: np.ndarray, pairs: PointPairs, idx: np.ndarray, n: int, score: float,
              static_count: int, hypotheses: int) -> PoseEstimate:
    """The PoseEstimate of `pose` with inliers `mask` over the usable pairs (their indices idx
    into the n input correspondences)."""
    r2 = pairs.squared_residuals(pose[None])[0][mask]
    full_mask = np.zeros(n, dtype=bool)
    full_mask[idx[mask]] = True
    return PoseEstimate(pose, int(mask.sum()), float(np.sqrt(r2.mean())), score, None, full_mask, static_count,
                        hypotheses)


def _near(poses: np.ndarray, other: np.ndarray, separation: tuple[float, float]) -> np.ndarray:
    """(K,) whether each of poses (K, 4, 4) is within `separation` (metres and degrees) of
    other (4, 4), or of any of other (L, 4, 4)."""
    others = other.reshape(-1, 4, 4)
    near = np.linalg.norm(poses[:, None, :3, 3] - others[None, :, :3, 3], axis=2) <= separation[0]
    cos = (np.einsum("kij,lij->kl", poses[:, :3, :3], others[:, :3, :3]) - 1.0) / 2.0
    out: np.ndarray = (near & (cos >= np.cos(np.radians(separation[1])))).any(axis=1)
    return out
