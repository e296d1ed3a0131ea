"""The shared geometry: projection round trips, intrinsics transforms, the 7-level grid, points
on a mesh's surface."""
from __future__ import annotations

import numpy as np
import pytest

from core import geometry as g
from core.mesh import vertex_normals


def _intr() -> g.Intrinsics:
    return g.Intrinsics(fx=585.0, fy=580.0, cx=320.0, cy=240.0, width=640, height=480)


def test_project_backproject_round_trip() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1, -1, 0.5], [1, 1, 5], size=(100, 3))
    uv, z = g.project(pts, _intr())
    back = g.backproject_pixels(uv, z, _intr())
    np.testing.assert_allclose(back, pts, atol=1e-9)


def test_backproject_depth_uses_pixel_centres_and_skips_invalid() -> None:
    intr = _intr()
    depth = np.zeros((480, 640), np.float32)
    depth[240, 320] = 2.0
    pts, valid = g.backproject_depth(depth, intr)
    assert valid.sum() == 1 and pts.shape == (1, 3)
    np.testing.assert_allclose(pts[0], [0.5 / 585 * 2, 0.5 / 580 * 2, 2.0], rtol=1e-5)


def test_scaled_intrinsics_keep_projection_consistent() -> None:
    pts = np.array([[0.3, -0.2, 2.0]])
    uv, _ = g.project(pts, _intr())
    uv2, _ = g.project(pts, _intr().scaled(g.NET_WIDTH, g.NET_HEIGHT))
    np.testing.assert_allclose(uv2[0], uv[0] * [512 / 640, 288 / 480])


def test_rotated_to_landscape_matches_rot90() -> None:
    portrait = g.Intrinsics(fx=760.0, fy=750.0, cx=270.0, cy=480.0, width=540, height=960)
    img = np.zeros((960, 540), np.int32)
    pts = np.array([[0.1, -0.3, 2.0]])
    uv, _ = g.project(pts, portrait)
    img[int(uv[0, 1]), int(uv[0, 0])] = 1
    rot = np.rot90(img, k=-1)
    land = portrait.rotated_to_landscape()
    pts_rot = g.transform_points(g.ROTATED_FROM_PORTRAIT, pts)
    uv_r, _ = g.project(pts_rot, land)
    assert rot.shape == (land.height, land.width)
    r, c = np.argwhere(rot == 1)[0]
    assert (int(uv_r[0, 1]), int(uv_r[0, 0])) == (r, c)


@pytest.mark.parametrize("bad", [dict(fx=0.0), dict(fy=-1.0), dict(cx=float("nan")), dict(cx=700.0)])
def test_validate_rejects_bad_intrinsics(bad: dict) -> None:
    kw = dict(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480) | bad
    with pytest.raises(ValueError):
        g.Intrinsics(**kw).validate()


def test_grid_levels_and_parents() -> None:
    assert g.DESCRIPTOR_DIM == 768 and g.LEVEL_SHAPES[-1] == (32, 64)
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [g.NET_WIDTH, g.NET_HEIGHT], size=(500, 2))
    for level in range(1, g.NUM_LEVELS):
        child = g.cell_of_pixel(uv, level)
        np.testing.assert_array_equal(g.parent_cell(child, level), g.cell_of_pixel(uv, level - 1))
        table = g.children_table(level - 1)
        parent = g.cell_of_pixel(uv, level - 1)
        assert np.all((table[parent] == child[:, None]).any(axis=1))


def test_children_tables_partition_each_level() -> None:
    for level in range(g.NUM_LEVELS - 1):
        kids = g.children_table(level).ravel()
        rows, cols = g.LEVEL_SHAPES[level + 1]
        assert sorted(kids.tolist()) == list(range(rows * cols))


def test_cell_and_offset_invert() -> None:
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [g.NET_WIDTH, g.NET_HEIGHT], size=(200, 2))
    cell = g.cell_of_pixel(uv, g.NUM_LEVELS - 1)
    off = g.cell_offset(uv)
    np.testing.assert_allclose(g.pixel_of_cell(cell, off), uv, atol=1e-3)
    assert off.min() >= 0 and off.max() < 1


def test_look_at_is_rigid_and_looks_at_target() -> None:
    pose = g.look_at(np.array([1.0, 2.0, 1.5]), np.array([3.0, 2.5, 1.0]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    cam = g.transform_points(g.invert_rigid(pose), np.array([[3.0, 2.5, 1.0]]))
    assert cam[0, 0] == pytest.approx(0, abs=1e-9) and cam[0, 1] == pytest.approx(0, abs=1e-9) and cam[0, 2] > 0
    # image up (-y) points to world up
    assert -pose[2, 1] > 0


def _triangle_mesh():
    """Two triangles: a 2 m x 1 m one in the z=0 plane (area 1 m^2) and a 2 cm one."""
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [5, 5, 5], [5.02, 5, 5], [5, 5.02, 5]], np.float32)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    c = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9], [9, 9, 9], [9, 9, 9]], np.uint8)
    return v, f, c


def test_surface_samples_fill_large_faces_only():
    v, f, c = _triangle_mesh()
    pts, nrm, col = g.surface_samples(v, f, c, spacing=0.05)
    assert len(pts) == 400                      # floor(1 m^2 / 0.05^2); the small face gets none
    bary_u, bary_w = pts[:, 0] / 2.0, pts[:, 1] / 1.0   # this face: a + u (b - a) + w (c - a)
    assert (bary_u >= 0).all() and (bary_w >= 0).all() and (bary_u + bary_w <= 1 + 1e-12).all()
    np.testing.assert_array_equal(pts[:, 2], 0.0)
    np.testing.assert_allclose(nrm, np.tile(vertex_normals(v, f)[0], (400, 1)), atol=1e-6)  # same side
    # colours are the barycentric mix of the three vertices'
    np.testing.assert_allclose(col, 255.0 * np.c_[1 - bary_u - bary_w, bary_u, bary_w], atol=1e-3)
    # spread over the face: every 10 cm cell of it holds a sample
    cells = {(int(x / 0.1), int(y / 0.1)) for x, y in pts[:, :2]}
    expect = {(i, j) for i in range(20) for j in range(10) if (i + 1) * 0.1 / 2 + (j + 1) * 0.1 <= 1}
    assert expect <= cells
    again = g.surface_samples(v, f, c, spacing=0.05)
    np.testing.assert_array_equal(again[0], pts)           # no random state
    assert len(g.surface_samples(v, f, c, spacing=1.5)[0]) == 0   # every face smaller than 1.5^2
    assert g.surface_samples(v, f, None, spacing=0.05)[2] is None


def test_surface_samples_cap_widens_the_spacing():
    v, f, c = _triangle_mesh()
    pts, _, _ = g.surface_samples(v, f, c, spacing=0.01, max_points=1000)   # 10,000 wanted
    assert 900 <= len(pts) <= 1000
