from __future__ import annotations

import numpy as np
from eval_fixtures import TinyDataset

from core.geometry import transform_points
from tools.eval.oracle import OracleConfig, oracle_correspondences


def frame_and_mesh():
    ds = TinyDataset(n_frames=3)
    seq = ds.sequences("test")[0]
    return ds.load_frame(seq, ds.frame_names(seq)[0]), ds.reference_mesh("seq01")


def test_noiseless_oracle_matches_the_true_pose():
    frame, mesh = frame_and_mesh()
    corr = oracle_correspondences(mesh.vertices, ~mesh.movable, frame.depth, frame.intrinsics,
                                  frame.world_from_camera, OracleConfig(max_correspondences=500))
    assert 100 <= len(corr.camera_points) <= 500 and corr.visible >= len(corr.camera_points)
    assert corr.camera_points.shape == corr.world_points.shape == (len(corr.static), 3)
    res = np.linalg.norm(transform_points(frame.world_from_camera, corr.camera_points) - corr.world_points, axis=1)
    # Depth is read at the vertex's pixel, so the camera point is off by at most a pixel's footprint.
    assert np.median(res) < 0.01 and np.percentile(res, 95) < 0.03 and res.max() < 0.15


def test_noise_and_outlier_ratio():
    frame, mesh = frame_and_mesh()
    cfg = OracleConfig(noise=0.01, outliers=0.5, max_correspondences=400)
    corr = oracle_correspondences(mesh.vertices, ~mesh.movable, frame.depth, frame.intrinsics,
                                  frame.world_from_camera, cfg, np.random.default_rng(0))
    res = np.linalg.norm(transform_points(frame.world_from_camera, corr.camera_points) - corr.world_points, axis=1)
    wrong = res > 0.1
    assert 0.4 < wrong.mean() < 0.55
    assert 0.01 < np.median(res[~wrong]) < 0.04


def test_moved_objects_fail_the_depth_test():
    frame, mesh = frame_and_mesh()
    corr = oracle_correspondences(mesh.vertices, ~mesh.movable, frame.depth, frame.intrinsics,
                                  frame.world_from_camera, OracleConfig(max_correspondences=100000))
    # The movable box was moved 1 m in the test configuration: its old surface is not where
    # the frame sees depth, so (almost) none of its vertices survive.
    assert (~corr.static).sum() <= 0.05 * len(corr.static)
