"""core.gravity: the angle between a pose's gravity and the scene's down, and the nearest pose
that agrees."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry import rotation_error_deg
from core.gravity import Gravity


def random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    return poses


def test_align_is_the_smallest_turn_that_agrees():
    up = np.array([0.0, -1.0, 0.0])  # a y-down scan's up
    g = Gravity.of(np.array([0.2, 3.0, -0.4]), up)
    assert np.isclose(np.linalg.norm(g.camera), 1.0)
    poses = random_poses(100, 4)
    aligned = g.align(poses)
    assert np.all(g.angle_deg(aligned) < 1e-4)
    np.testing.assert_allclose(aligned[:, :3, 3], poses[:, :3, 3])
    np.testing.assert_allclose(np.linalg.det(aligned[:, :3, :3]), 1.0)
    # the turn is exactly as large as the disagreement: no heading is given up
    turns = [rotation_error_deg(p[:3, :3], a[:3, :3]) for p, a in zip(poses, aligned, strict=True)]
    np.testing.assert_allclose(turns, g.angle_deg(poses), atol=1e-5)
    one = g.align(poses[0])
    assert one.shape == (4, 4) and float(g.angle_deg(one)) < 1e-4


def test_angle_of_a_level_camera_and_of_an_upside_down_one():
    up = np.array([0.0, 0.0, 1.0])
    # camera looking along world x, level: its y axis (down in the image) is world -z
    level = np.eye(4)
    level[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    g = Gravity.of(np.array([0.0, 1.0, 0.0]), up)
    assert float(g.angle_deg(level)) < 1e-9
    flipped = level.copy()
    flipped[:3, :3] = level[:3, :3] @ np.diag([-1.0, -1.0, 1.0])  # rolled half a turn
    assert np.isclose(float(g.angle_deg(flipped)), 180.0)
    assert float(g.angle_deg(g.align(flipped))) < 1e-6
    assert Gravity.of(None, up) is None
