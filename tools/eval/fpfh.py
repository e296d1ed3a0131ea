"""Baseline: open3d FPFH features + RANSAC global registration + point-to-plane ICP.

What a user would pick today without a learned model: describe the frame's point cloud and
the mesh's static vertices by FPFH (fast point feature histograms), match them, fit a rigid
transform by RANSAC over feature matches, refine with the same ICP as our pipeline.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from core.geometry import Intrinsics, backproject_depth
from core.icp import COARSE_ICP, IcpTarget, icp_source_points, refine_icp

reg = o3d.pipelines.registration
# open3d warns on every frame whose mutual filter leaves few matches; that is the baseline's
# normal failure mode, reported in the table, not news.
o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


@dataclass
class FpfhConfig:
    voxel: float = 0.05
    normal_radius: float = 0.12
    feature_radius: float = 0.25
    ransac_iterations: int = 30_000
    ransac_confidence: float = 0.999
    max_source_points: int = 6000


def _features(pcd: o3d.geometry.PointCloud, cfg: FpfhConfig) -> reg.Feature:
    return reg.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.feature_radius, max_nn=100))


class FpfhBaseline:
    """Per scene: the static mesh vertices down-sampled, with normals and FPFH; per frame:
    the same for the back-projected depth, global registration, ICP."""

    name = "fpfh"

    def __init__(self, config: FpfhConfig | None = None) -> None:
        self.cfg = config or FpfhConfig()
        self.target_pcd: o3d.geometry.PointCloud | None = None
        self.target_features: reg.Feature | None = None
        self.icp_target: IcpTarget | None = None

    def prepare(self, icp_target: IcpTarget) -> None:
        """icp_target: the scene's static vertices with normals (also the ICP target)."""
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(icp_target.points))
        pcd.normals = o3d.utility.Vector3dVector(icp_target.normals)
        pcd = pcd.voxel_down_sample(self.cfg.voxel)
        self.target_pcd = pcd
        self.target_features = _features(pcd, self.cfg)
        self.icp_target = icp_target

    def localize(self, _color: np.ndarray, depth: np.ndarray, intr: Intrinsics, rng: np.random.Generator) -> dict:
        """Depth only (colour is unused; the argument keeps the baselines' common signature).
        Returns {'world_from_camera' (4, 4) | None, 'confidence', 'reason', 'inliers', 'timing_ms'}."""
        times: dict[str, float] = {}
        t = time.perf_counter()
        pts, _ = backproject_depth(depth, intr)
        if len(pts) < 100:
            return {"world_from_camera": None, "confidence": 0.0, "reason": "depth_mostly_missing", "inliers": 0,
                    "timing_ms": times}
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        src = src.voxel_down_sample(self.cfg.voxel)
        if len(src.points) > self.cfg.max_source_points:
            keep = np.sort(rng.choice(len(src.points), self.cfg.max_source_points, replace=False))
            src = src.select_by_index(keep.tolist())
        src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.cfg.normal_radius, max_nn=30))
        # Camera looks along +z: orient normals towards it so they match the mesh's outward side.
        src.orient_normals_towards_camera_location(np.zeros(3))
        feats = _features(src, self.cfg)
        times["features"] = (time.perf_counter() - t) * 1000.0
        t = time.perf_counter()
        o3d.utility.random.seed(int(rng.integers(1 << 31)))
        result = reg.registration_ransac_based_on_feature_matching(
            src, self.target_pcd, feats, self.target_features, True, 1.5 * self.cfg.voxel,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             reg.CorrespondenceCheckerBasedOnDistance(1.5 * self.cfg.voxel)],
            reg.RANSACConvergenceCriteria(self.cfg.ransac_iterations, self.cfg.ransac_confidence))
        times["global_registration"] = (time.perf_counter() - t) * 1000.0
        if result.fitness <= 0 or len(result.correspondence_set) < 3:
            return {"world_from_camera": None, "confidence": 0.0, "reason": "no_hypothesis", "inliers": 0,
                    "timing_ms": times}
        t = time.perf_counter()
        source = icp_source_points(depth, intr, COARSE_ICP, rng)
        refined = refine_icp(np.asarray(result.transformation), source, self.icp_target, COARSE_ICP)
        times["refine_icp"] = (time.perf_counter() - t) * 1000.0
        return {"world_from_camera": refined.world_from_camera, "confidence": float(refined.fitness), "reason": None,
                "inliers": int(len(result.correspondence_set)), "timing_ms": times,
                "icp_fitness": float(refined.fitness), "icp_rmse": float(refined.rmse)}
