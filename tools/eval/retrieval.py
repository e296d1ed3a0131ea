"""Baseline: render-and-retrieve.

Render the registered mesh from a few thousand virtual poses (positions in the room's free
space at 1.0-1.8 m above the floor along the scene's up direction, many yaws, a few pitches),
keep small colour + depth thumbnails, find the renders nearest to the query's thumbnails, refine
the best few with coarse-to-fine point-to-plane ICP and keep the one that fits the depth best.
The database is cached per scene, intrinsics and configuration under data/cache.

The up direction matters: with a wrong one the virtual cameras look at walls sideways and
nothing is retrieved.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np
from PIL import Image

from core.geometry import Intrinsics
from core.icp import COARSE_ICP, IcpTarget, icp_source_points, refine_icp
from core.progress import Progress
from core.render import MeshRenderer
from methods.views.index import COLOR_SCALE, virtual_poses
from methods.views.retrieve import RetrieveConfig, view_cost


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
        self.view_cost_cfg = RetrieveConfig(depth_sigma=self.cfg.depth_sigma)   # what `_cost` weighs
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
        poses = virtual_poses(vertices, up, renderer, cfg.positions, cfg.yaws, cfg.pitches_deg, cfg.height_range,
                              cfg.margin, cfg.min_clearance, cfg.seed)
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
        the views method's `view_cost` over every pixel (this baseline's thumbnails are in the
        query's own camera, so all of them are known), its colours on that method's scale and,
        as there, 0 where a view sees no surface."""
        known = np.ones(len(qd), bool)
        db_color = colors.reshape(len(colors), -1, 3) * ((depths > 0) * COLOR_SCALE)[..., None] if use_color else None
        q_color = qc.reshape(-1, 3) * COLOR_SCALE if use_color else None
        return view_cost(depths, db_color, qd, q_color, known, self.view_cost_cfg)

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
