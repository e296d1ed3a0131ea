"""reloc eval --gravity-noise: each frame's gravity reading is its true gravity turned by the
noise, the same in every run."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.gravity import Gravity
from tools.eval.methods import gravity_reading


def test_a_reading_is_the_true_gravity_turned_by_the_noise():
    up = np.array([0.0, -1.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [20, -35, 10], degrees=True).as_matrix()
    true = Gravity.of(gravity_reading(pose, up, 0.0, 1), up)
    assert float(true.angle_deg(pose)) < 1e-6
    readings = [gravity_reading(pose, up, 2.0, seed) for seed in range(20)]
    for r in readings:
        assert np.isclose(np.linalg.norm(r), 1.0)
        assert np.isclose(float(Gravity.of(r, up).angle_deg(pose)), 2.0, atol=1e-6)
    # the direction of the error is drawn per seed, and the same seed draws the same
    assert len({tuple(np.round(r, 6)) for r in readings}) == 20
    np.testing.assert_array_equal(gravity_reading(pose, up, 2.0, 7), readings[7])
