from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry import Intrinsics
from tools.eval.metrics import dcre, parse_submission_line, pose_errors, submission_line, summarize, write_submission

# 4 x 3 image, diagonal 5 pixels; fx = 2 so a 0.5 m sideways shift at 1 m moves a pixel by 1.
INTR = Intrinsics(2.0, 2.0, 2.0, 1.5, 4, 3)


def shifted(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = [x, y, z]
    return pose


def test_dcre_zero_for_the_true_pose():
    depth = np.full((3, 4), 1.0, np.float32)
    assert dcre(shifted(), shifted(), depth, INTR) == pytest.approx(0.0, abs=1e-12)


def test_dcre_of_a_sideways_shift_is_hand_computed():
    # Every pixel moves by fx * 0.5 / 1 = 1 pixel: 1 / 5 of the diagonal.
    depth = np.full((3, 4), 1.0, np.float32)
    assert dcre(shifted(x=0.5), shifted(), depth, INTR) == pytest.approx(0.2)
    # The same shift of both poses changes nothing: only the relative motion counts.
    assert dcre(shifted(x=1.5, y=2.0), shifted(x=1.0, y=2.0), depth, INTR) == pytest.approx(0.2)


def test_dcre_mixed_depths_and_invalid_pixels():
    depth = np.zeros((3, 4), np.float32)
    depth[:, 0] = 1.0   # 3 pixels moving 1 px (0.2)
    depth[:, 1] = 2.0   # 3 pixels moving 0.5 px (0.1); the other 6 pixels have no depth
    assert dcre(shifted(x=0.5), shifted(), depth, INTR) == pytest.approx(0.15)


def test_dcre_caps_each_displacement_at_the_diagonal():
    depth = np.full((3, 4), 1.0, np.float32)
    depth[0, 0] = 100.0  # far point: moves 2 * 10 / 100 = 0.2 px -> 0.04; the 11 others are capped at 1
    assert dcre(shifted(x=10.0), shifted(), depth, INTR) == pytest.approx((11 * 1.0 + 0.04) / 12)


def test_dcre_points_behind_the_camera_are_capped():
    depth = np.full((3, 4), 1.0, np.float32)
    # The predicted camera stands 2 m further forward: every point is behind it.
    assert dcre(shifted(z=2.0), shifted(), depth, INTR) == pytest.approx(1.0)


def test_dcre_nan_without_pose_or_depth():
    depth = np.full((3, 4), 1.0, np.float32)
    assert math.isnan(dcre(None, shifted(), depth, INTR))
    assert math.isnan(dcre(shifted(), shifted(), np.zeros((3, 4), np.float32), INTR))
    assert math.isnan(dcre(np.full((4, 4), np.nan), shifted(), depth, INTR))


def test_pose_errors_hand_computed():
    gt = shifted(1.0, 2.0, 3.0)
    pred = shifted(1.03, 2.04, 3.0)
    pred[:3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    t, r = pose_errors(pred, gt)
    assert t == pytest.approx(0.05)
    assert r == pytest.approx(10.0)
    assert all(math.isnan(x) for x in pose_errors(None, gt))


def rec(t: float, r: float, d: float) -> dict:
    return {"translation_error_m": t, "rotation_error_deg": r, "dcre": d, "nan": False}


def test_summarize_hand_computed_with_nan_frame_and_strict_thresholds():
    records = [
        rec(0.01, 1.0, 0.01),   # correct
        rec(0.04, 6.0, 0.10),   # rotation too large
        rec(1.00, 30.0, 0.70),  # outlier
        {"translation_error_m": math.nan, "rotation_error_deg": math.nan, "dcre": math.nan, "nan": True},
        rec(0.05, 1.0, 0.05),   # exactly on the thresholds: not within (RIO10 uses <)
    ]
    s = summarize(records)
    assert s["frames"] == 5 and s["frames_with_pose"] == 4
    assert s["pose_5cm_5deg"] == pytest.approx(0.2)
    assert s["pose_10cm_10deg"] == pytest.approx(0.6)      # the rotation of 6 deg and the one on 5 cm pass
    assert s["dcre_05"] == pytest.approx(0.2)
    assert s["dcre_15"] == pytest.approx(0.6)
    assert s["outlier_05"] == pytest.approx(0.2)
    assert s["nan"] == pytest.approx(0.2)
    assert s["score"] == pytest.approx(1.0)
    assert s["median_translation_m"] == pytest.approx(0.045)
    assert s["median_rotation_deg"] == pytest.approx(3.5)
    assert s["pose_outlier"] == pytest.approx(0.2)


def test_summarize_all_nan():
    s = summarize([{"nan": True}, {"nan": True}])
    assert s["nan"] == 1.0 and s["pose_5cm_5deg"] == 0.0 and s["score"] == 1.0
    assert math.isnan(s["median_translation_m"])


def test_submission_lines_and_round_trip(tmp_path):
    pose = shifted(1.0, -2.0, 0.5)
    pose[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    line = submission_line("seq01_02/frame-000010", pose)
    name, *vals = line.split()
    assert name == "seq01_02/frame-000010"
    np.testing.assert_allclose([float(v) for v in vals], [math.sqrt(0.5), 0, 0, math.sqrt(0.5), 1.0, -2.0, 0.5],
                               atol=1e-8)
    name2, back = parse_submission_line(line)
    np.testing.assert_allclose(back, pose, atol=1e-8)
    assert submission_line("seq01_02/frame-000011", None) == "seq01_02/frame-000011 nan nan nan nan nan nan nan"
    assert parse_submission_line("seq01_02/frame-000011 nan nan nan nan nan nan nan")[1] is None
    path = tmp_path / "sub.txt"
    assert write_submission(str(path), [("a/frame-000000", np.eye(4)), ("a/frame-000001", None)]) == 2
    assert path.read_text().splitlines() == ["a/frame-000000 1 0 0 0 0 0 0",
                                             "a/frame-000001 nan nan nan nan nan nan nan"]


def test_submission_bad_line():
    with pytest.raises(ValueError):
        parse_submission_line("only three fields")
