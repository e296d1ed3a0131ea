"""Baseline: render-and-retrieve.

Render the registered mesh from a few thousand virtual poses (positions in the room's free
space at 1.0-1.8 m above the floor along the scene's up direction, many yaws, a few pitches),
keep small colour + depth thumbnails, find the renders nearest to the query's thumbnails, refine
the best few with coarse-to-fine point-to-plane ICP and keep the one that fits the depth best.
The database is cached per scene, intrinsics and configuration under data/cache.

The up direction matters: with a wrong one the virtual cameras look at walls sideways and
nothing is retrieved (the issue measured 0 in that case).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np
from PIL import Image
from scipy.spatial import cKDTree

from service.geometry import Intrinsics, look_along
from service.render import MeshRenderer
from service.pipeline.icp import COARSE_ICP, IcpTarget, icp_source_points, refine_icp
from service.progress import Progress


@dataclass
class RetrievalConfig:
    thumb_width: int = 32
    thumb_height: int = 24
    render_scale: int = 2                 # render at 2x the thumbnail, box-filter down
    positions: int = 400
    yaws: int = 16
    pitches_deg: tuple[float, ...] = (-30.0, -15.0, 0.0, 12.0)
    height_range: tuple[float, float] = (0.8, 1.8)  # metres above the floor
    margin: float = 1.0                   # metres beyond the mesh's horizontal extent (open scans)
    min_clearance: float = 0.3            # metres from any vertex
    min_valid: float = 0.6                # fraction of thumbnail pixels that must hit the mesh
    depth_sigma: float = 0.3              # metres; weight of depth against normalised colour
    refine: int = 10                      # nearest renders refined by ICP
    coarse_factor: int = 4                # first pass on thumbnails shrunk this much ...
    shortlist: int = 300                  # ... keeping this many for the full comparison
    seed: int = 0


DATABASE_FIELDS = ("thumb_width", "thumb_height", "render_scale", "positions", "yaws", "pitches_deg", "height_range",
                   "margin", "min_clearance", "min_valid", "seed")


def thumbnails(color: np.ndarray | None, depth: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Box-filtered thumbnails: colour (height, width, 3) float32 normalised per channel (zero
    mean, unit std over the valid pixels, so a global light change matters less) and depth
    (height, width) float32 metres, 0 where fewer than half of the pixels had depth."""
    valid = (depth > 0).astype(np.float32)
    dsum = np.asarray(Image.fromarray((depth * valid).astype(np.float32), mode="F").resize((width, height), Image.BOX))
    vsum = np.asarray(Image.fromarray(valid, mode="F").resize((width, height), Image.BOX))
    d = np.where(vsum >= 0.5, dsum / np.maximum(vsum, 1e-6), 0.0).astype(np.float32)
    if color is None:
        return np.zeros((height, width, 3), np.float32), d
    c = np.asarray(Image.fromarray(np.asarray(color, np.uint8)).resize((width, height), Image.BOX), dtype=np.float32)
    m = d > 0
    if m.sum() >= 4:
        mean, std = c[m].mean(axis=0), c[m].std(axis=0) + 1.0
    else:
        mean, std = c.reshape(-1, 3).mean(axis=0), c.reshape(-1, 3).std(axis=0) + 1.0
    return ((c - mean) / std).astype(np.float32), d


def _basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1), u


def virtual_poses(vertices: np.ndarray, up: np.ndarray, cfg: RetrievalConfig, renderer) -> np.ndarray:
    """(P, 4, 4) world_from_camera of the database views.

    Positions: uniform in the horizontal extent of the mesh plus a margin, height above the
    floor (1st percentile along up) in cfg.height_range, at least min_clearance from every
    vertex. A closed room (most positions inside its extent see the mesh in all 8 horizontal
    directions) keeps only enclosed positions; an open scan, seen from outside like 7-Scenes,
    keeps those that see it in at least 3 directions."""
    rng = np.random.default_rng(cfg.seed)
    e1, e2, u = _basis(up)
    v = np.asarray(vertices, np.float64)
    h = v @ u
    floor, ceiling = np.percentile(h, 1), np.percentile(h, 99)
    a, b = v @ e1, v @ e2
    inner_lo = np.array([np.percentile(a, 2), np.percentile(b, 2)])
    inner_hi = np.array([np.percentile(a, 98), np.percentile(b, 98)])
    tree = cKDTree(v)
    dirs = np.stack([np.cos(t) * e1 + np.sin(t) * e2 for t in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    probe = rng.uniform(inner_lo, inner_hi, (200, 2))
    probe = probe[:, :1] * e1 + probe[:, 1:] * e2 + (floor + np.mean(cfg.height_range)) * u
    closed = renderer.ray_hits(probe, dirs).all(axis=1).mean() >= 0.5
    need_hits = 8 if closed else 3
    lo, hi = (inner_lo, inner_hi) if closed else (inner_lo - cfg.margin, inner_hi + cfg.margin)
    eyes: list[np.ndarray] = []
    for _ in range(50):
        n = 4 * cfg.positions
        ab = rng.uniform(lo, hi, (n, 2))
        hh = floor + rng.uniform(*cfg.height_range, n)
        hh = np.minimum(hh, ceiling - 0.2)
        cand = ab[:, :1] * e1 + ab[:, 1:] * e2 + hh[:, None] * u
        dist, _ = tree.query(cand, k=1)
        cand = cand[dist >= cfg.min_clearance]
        if len(cand):
            hits = renderer.ray_hits(cand, dirs)
            cand = cand[hits.sum(axis=1) >= need_hits]
        eyes.extend(cand)
        if len(eyes) >= cfg.positions:
            break
    eyes_arr = np.asarray(eyes[: cfg.positions]).reshape(-1, 3)
    yaw = np.linspace(0, 2 * np.pi, cfg.yaws, endpoint=False)
    pitch = np.radians(np.asarray(cfg.pitches_deg, np.float64))
    horiz = np.cos(yaw)[:, None] * e1 + np.sin(yaw)[:, None] * e2                      # (Y, 3)
    fwd = np.cos(pitch)[None, :, None] * horiz[:, None] + np.sin(pitch)[None, :, None] * u  # (Y, P, 3)
    n_dir = len(yaw) * len(pitch)
    # eye-major, then yaw, then pitch: the order of the nested loops this replaced
    return look_along(np.repeat(eyes_arr, n_dir, axis=0), np.tile(fwd.reshape(-1, 3), (len(eyes_arr), 1)), u)


def _mesh_key(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray, intr: Intrinsics, cfg: RetrievalConfig) -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    h.update(np.asarray(up, np.float64).tobytes())
    # Only what the stored database depends on; search settings may change freely.
    db_fields = {k: v for k, v in asdict(cfg).items() if k in DATABASE_FIELDS}
    h.update(json.dumps([intr.fx / intr.width, intr.fy / intr.height, intr.cx / intr.width, intr.cy / intr.height,
                         db_fields], default=str).encode())
    return h.hexdigest()[:16]


class RetrievalBaseline:
    name = "retrieval"

    def __init__(self, config: RetrievalConfig | None = None, cache_dir: str | None = "data/cache") -> None:
        self.cfg = config or RetrievalConfig()
        self.cache_dir = cache_dir
        self.poses: np.ndarray | None = None
        self.colors: np.ndarray | None = None   # (P, h*w*3) float32
        self.depths: np.ndarray | None = None   # (P, h*w) float32
        self.icp_target: IcpTarget | None = None
        self.build_seconds = 0.0

    def prepare(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, up: np.ndarray,
                intr: Intrinsics, icp_target: IcpTarget, label: str = "") -> None:
        """Build (or load from the cache) the database for a mesh seen with intrinsics `intr`."""
        cfg = self.cfg
        self.icp_target = icp_target
        key = _mesh_key(vertices, faces, up, intr, cfg)
        path = os.path.join(self.cache_dir, f"retrieval-{key}.npz") if self.cache_dir else None
        if path and os.path.exists(path):
            data = np.load(path)
            self.poses, self.colors, self.depths = data["poses"], data["colors"], data["depths"]
            self._index()
            return
        t0 = time.perf_counter()
        renderer = MeshRenderer(vertices, faces, colors)
        poses = virtual_poses(vertices, up, cfg, renderer)
        rw, rh = cfg.thumb_width * cfg.render_scale, cfg.thumb_height * cfg.render_scale
        rintr = intr.scaled(rw, rh)
        keep, cthumbs, dthumbs = [], [], []
        progress = Progress(len(poses), f"retrieval database {label}".strip(), every=10.0)
        for i, pose in enumerate(poses):
            r = renderer.render(pose, rintr)
            progress.update()
            if r.valid.mean() < cfg.min_valid:
                continue
            c, d = thumbnails(r.color if colors is not None else None, r.depth, cfg.thumb_width, cfg.thumb_height)
            keep.append(i)
            cthumbs.append(c.reshape(-1))
            dthumbs.append(d.reshape(-1))
        self.poses = poses[keep]
        self.colors = np.asarray(cthumbs, np.float32).reshape(len(keep), -1)
        self.depths = np.asarray(dthumbs, np.float32).reshape(len(keep), -1)
        self.build_seconds = time.perf_counter() - t0
        self._index()
        if path:
            os.makedirs(self.cache_dir, exist_ok=True)
            tmp = path + ".tmp.npz"
            np.savez(tmp, poses=self.poses, colors=self.colors, depths=self.depths)
            os.replace(tmp, path)

    def _index(self) -> None:
        """Coarse copies of the thumbnails for the first pass of `nearest`."""
        self.coarse_colors, self.coarse_depths = self._coarse(
            self.colors.reshape(len(self.colors), -1, 3), self.depths)

    def _coarse(self, colors: np.ndarray, depths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(D, P, 3) colours and (D, P) depths of h x w thumbnails -> the same averaged over
        f x f blocks (depth over its valid pixels, 0 where fewer than half are valid)."""
        cfg = self.cfg
        f = cfg.coarse_factor
        h, w = cfg.thumb_height, cfg.thumb_width
        d = len(depths)
        valid = (depths > 0).astype(np.float32).reshape(d, h // f, f, w // f, f)
        dsum = (depths.reshape(d, h // f, f, w // f, f) * valid).sum(axis=(2, 4))
        vsum = valid.sum(axis=(2, 4))
        cd = np.where(vsum >= 0.5 * f * f, dsum / np.maximum(vsum, 1e-6), 0.0).astype(np.float32)
        cc = colors.reshape(d, h // f, f, w // f, f, 3).mean(axis=(2, 4)).astype(np.float32)
        return cc.reshape(d, -1), cd.reshape(d, -1)

    def _cost(self, colors: np.ndarray, depths: np.ndarray, qc: np.ndarray, qd: np.ndarray,
              use_color: bool) -> np.ndarray:
        """Distance of the query (qc (P*3,), qd (P,)) to views (colors (D, P*3), depths (D, P)):
        clipped squared depth error over pixels valid in both, plus a penalty for pixels seen
        by only one of the two, plus the normalised colour error."""
        cfg = self.cfg
        mq = qd > 0
        mdb = depths > 0
        both = mdb & mq[None]
        n_both = np.maximum(both.sum(axis=1), 1)
        ddiff = np.minimum(np.abs(depths - qd[None]), 1.0) * both
        cost = (ddiff ** 2).sum(axis=1) / n_both / cfg.depth_sigma ** 2
        # A pixel seen by only one of the two views costs as much as a 1 m depth error.
        cost += (mdb ^ mq[None]).sum(axis=1) / mq.size / cfg.depth_sigma ** 2
        if use_color:
            cdiff = (colors - qc[None]).reshape(len(colors), -1, 3)
            cost += ((cdiff ** 2).sum(axis=2) * both).sum(axis=1) / n_both / 3.0
        return cost

    def nearest(self, color: np.ndarray | None, depth: np.ndarray, k: int) -> np.ndarray:
        """Indices of the k database views nearest to the query (best first): a first pass on
        coarse thumbnails over the whole database, the full comparison on a shortlist."""
        cfg = self.cfg
        c, d = thumbnails(color, depth, cfg.thumb_width, cfg.thumb_height)
        qc, qd = c.reshape(-1), d.reshape(-1)
        use_color = color is not None
        coarse_c, coarse_d = self._coarse(c.reshape(1, -1, 3), d.reshape(1, -1))
        cost = self._cost(self.coarse_colors, self.coarse_depths, coarse_c[0], coarse_d[0], use_color)
        n_short = min(max(cfg.shortlist, k), len(cost))
        short = np.argpartition(cost, n_short - 1)[:n_short]
        fine = self._cost(self.colors[short], self.depths[short], qc, qd, use_color)
        k = min(k, len(short))
        best = np.argpartition(fine, k - 1)[:k]
        return short[best[np.argsort(fine[best])]]

    def localize(self, color: np.ndarray | None, depth: np.ndarray, intr: Intrinsics, rng: np.random.Generator) -> dict:
        times: dict[str, float] = {}
        if self.poses is None or len(self.poses) == 0:
            return {"world_from_camera": None, "confidence": 0.0, "reason": "no_hypothesis", "inliers": 0,
                    "timing_ms": times}
        t = time.perf_counter()
        cand = self.nearest(color, depth, self.cfg.refine)
        times["retrieve"] = (time.perf_counter() - t) * 1000.0
        t = time.perf_counter()
        source = icp_source_points(depth, intr, COARSE_ICP, rng)
        if len(source) < COARSE_ICP.min_points:
            return {"world_from_camera": None, "confidence": 0.0, "reason": "depth_mostly_missing", "inliers": 0,
                    "timing_ms": times}
        best = None
        for i in cand:
            res = refine_icp(self.poses[i], source, self.icp_target, COARSE_ICP)
            if best is None or res.fitness > best.fitness:
                best = res
        times["refine_icp"] = (time.perf_counter() - t) * 1000.0
        return {"world_from_camera": best.world_from_camera, "confidence": float(best.fitness), "reason": None,
                "inliers": int(round(best.fitness * len(source))), "timing_ms": times,
                "icp_fitness": float(best.fitness), "icp_rmse": float(best.rmse)}
