"""RIO10 metrics, as the benchmark's own evaluator (WaldJohannaU/RIO10, src/eval/main.cpp and
src/plot.py) computes them, and its submission format.

- DCRE of a frame: every valid depth pixel is back-projected with the ground-truth pose, moved
  by camera_pred_from_world @ world_from_camera_gt, re-projected with the same intrinsics; the
  mean 2D displacement divided by the image diagonal, each displacement capped at 1 (one
  diagonal). A point that lands behind the predicted camera counts as capped (the C++ code
  projects it through the mirror; capping is the conservative reading).
- Over a split: DCRE(0.05) = #(DCRE < 0.05) / #frames, DCRE(0.15) likewise, Outlier(0.5) =
  #(DCRE >= 0.5) / #frames, NaN = #(no pose) / #frames, Pose(0.05 m, 5 deg) = #(t < 0.05 and
  r < 5) / #frames, Score = 1 + DCRE(0.05) - Outlier(0.5). Every fraction is over all frames,
  so a frame without a pose is neither a success nor an outlier: answering NaN beats a wrong
  pose. Median translation / rotation errors are over the frames with a pose.
- Translation error: distance between the camera centres; rotation error: angle of
  R_gt^T R_pred (= 2 acos |q_gt . q_pred|).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry import Intrinsics, backproject_depth, invert_rigid, project, rotation_error_deg, transform_points

METRIC_KEYS = ("frames", "pose_5cm_5deg", "dcre_05", "dcre_15", "outlier_05", "nan", "score",
               "median_translation_m", "median_rotation_deg")


def dcre(world_from_camera_pred: np.ndarray | None, world_from_camera_gt: np.ndarray,
         depth: np.ndarray, intr: Intrinsics) -> float:
    """Dense correspondence re-projection error of one frame, in [0, 1].

    depth: (H, W) metric z-depth, 0 = invalid; poses (4, 4) camera-to-world.
    Returns nan when there is no predicted pose or no valid depth pixel.
    """
    if world_from_camera_pred is None or not np.all(np.isfinite(world_from_camera_pred)):
        return float("nan")
    pts, valid = backproject_depth(depth, intr)
    if len(pts) == 0:
        return float("nan")
    pred_from_gt = invert_rigid(np.asarray(world_from_camera_pred, dtype=np.float64)) @ np.asarray(
        world_from_camera_gt, dtype=np.float64)
    pts = pts.astype(np.float64)
    uv_gt, _ = project(pts, intr)
    uv_pred, z_pred = project(transform_points(pred_from_gt, pts), intr)
    disp = np.linalg.norm(uv_pred - uv_gt, axis=1) / intr.diagonal
    disp = np.where(z_pred > 1e-9, np.minimum(disp, 1.0), 1.0)
    disp = np.where(np.isfinite(disp), disp, 1.0)
    return float(disp.mean())


def pose_errors(world_from_camera_pred: np.ndarray | None, world_from_camera_gt: np.ndarray) -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees); (nan, nan) without a pose."""
    if world_from_camera_pred is None or not np.all(np.isfinite(world_from_camera_pred)):
        return float("nan"), float("nan")
    pred = np.asarray(world_from_camera_pred, dtype=np.float64)
    gt = np.asarray(world_from_camera_gt, dtype=np.float64)
    return float(np.linalg.norm(pred[:3, 3] - gt[:3, 3])), rotation_error_deg(gt[:3, :3], pred[:3, :3])


def _fraction(mask: np.ndarray, total: int) -> float:
    return float(mask.sum()) / total if total else float("nan")


def _median(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else float("nan")


def summarize(records: Sequence[dict]) -> dict:
    """RIO10 table of per-frame records.

    Each record has 'translation_error_m', 'rotation_error_deg', 'dcre' (nan when no pose) and
    'nan' (bool, True when no pose). Returns the METRIC_KEYS plus 'pose_10cm_10deg',
    'pose_outlier' (t >= 0.5 m or r >= 25 deg, RIO10's pose outlier) and 'frames_with_pose'.
    """
    total = len(records)
    t = np.array([r.get("translation_error_m", math.nan) for r in records], dtype=np.float64)
    rot = np.array([r.get("rotation_error_deg", math.nan) for r in records], dtype=np.float64)
    d = np.array([r.get("dcre", math.nan) for r in records], dtype=np.float64)
    no_pose = np.array([bool(r.get("nan", False)) for r in records], dtype=bool)
    with np.errstate(invalid="ignore"):
        dcre_05 = _fraction(d < 0.05, total)
        outlier = _fraction(d >= 0.5, total)
        out = {
            "frames": total,
            "pose_5cm_5deg": _fraction((t < 0.05) & (rot < 5.0), total),
            "pose_10cm_10deg": _fraction((t < 0.10) & (rot < 10.0), total),
            "dcre_05": dcre_05,
            "dcre_15": _fraction(d < 0.15, total),
            "outlier_05": outlier,
            "nan": _fraction(no_pose, total),
            "score": 1.0 + dcre_05 - outlier if total else float("nan"),
            "median_translation_m": _median(t[~no_pose]),
            "median_rotation_deg": _median(rot[~no_pose]),
            "pose_outlier": _fraction((t >= 0.5) | (rot >= 25.0), total),
            "frames_with_pose": int((~no_pose).sum()),
        }
    return out


def median_timings(records: Iterable[dict]) -> dict[str, float]:
    """Median of each 'timing_ms' stage over the records that have it."""
    stages: dict[str, list[float]] = {}
    for r in records:
        for k, v in (r.get("timing_ms") or {}).items():
            stages.setdefault(k, []).append(float(v))
    return {k: float(np.median(v)) for k, v in stages.items()}


# ---------------------------------------------------------------- submission format


def submission_line(name: str, world_from_camera: np.ndarray | None) -> str:
    """`seqXX_YY/frame-NNNNNN qw qx qy qz tx ty tz` (camera-to-world); NaN values without a pose."""
    if world_from_camera is None or not np.all(np.isfinite(world_from_camera)):
        return f"{name} " + " ".join(["nan"] * 7)
    pose = np.asarray(world_from_camera, dtype=np.float64)
    qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
    if qw < 0:  # one sign for the same rotation, so files diff cleanly
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    tx, ty, tz = pose[:3, 3]
    return f"{name} " + " ".join(f"{x:.9g}" for x in (qw, qx, qy, qz, tx, ty, tz))


def parse_submission_line(line: str) -> tuple[str, np.ndarray | None]:
    """Inverse of `submission_line`: (name, (4, 4) world_from_camera or None for NaN)."""
    parts = line.split()
    if len(parts) != 8:
        raise ValueError(f"expected 'name qw qx qy qz tx ty tz', got {line!r}")
    vals = np.array([float(x) for x in parts[1:]])
    if not np.all(np.isfinite(vals)):
        return parts[0], None
    qw, qx, qy, qz, tx, ty, tz = vals
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
    pose[:3, 3] = [tx, ty, tz]
    return parts[0], pose


def write_submission(path: str, rows: Iterable[tuple[str, np.ndarray | None]]) -> int:
    """Write (name, world_from_camera | None) rows in RIO10's format; returns the line count."""
    lines = [submission_line(name, pose) for name, pose in rows]
    with open(path, "w") as f:
        f.write("\n".join(lines) + ("\n" if lines else ""))
    return len(lines)
