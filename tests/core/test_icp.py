from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from core.geometry import Intrinsics, look_at, rotation_error_deg
from core.icp import IcpConfig, IcpTarget, fit_cost, icp_source_points, refine_icp, voxel_downsample
from core.render import MeshRenderer

INTR = Intrinsics(160.0, 160.0, 80.0, 60.0, 160, 120)


def room_mesh(subdivisions: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A 5 x 4 x 3 m room with two boxes in it, densely tessellated (6 midpoint subdivisions:
    vertices at most 8 cm apart; 0: 12 triangles a box, vertices only at its corners)."""
    parts = []
    for size, origin in (((5.0, 4.0, 3.0), (0.0, 0.0, 0.0)), ((1.0, 0.6, 0.8), (1.0, 1.0, 0.0)),
                         ((0.5, 1.2, 1.5), (3.5, 2.2, 0.0))):
        box = o3d.geometry.TriangleMesh.create_box(*size)
        box.translate(origin)
        if subdivisions:
            box = box.subdivide_midpoint(subdivisions)
        parts.append(box)
    mesh = parts[0] + parts[1] + parts[2]
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


@pytest.fixture(scope="module")
def scene():
    vertices, faces = room_mesh()
    target = IcpTarget.from_mesh(vertices, faces)
    renderer = MeshRenderer(vertices, faces)
    gt = look_at(np.array([4.2, 0.6, 1.5]), np.array([1.5, 1.8, 0.7]), np.array([0.0, 0.0, 1.0]))
    depth = renderer.render(gt, INTR).depth
    src = icp_source_points(depth, INTR, IcpConfig(max_points=1500))
    return target, gt, src


def errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), rotation_error_deg(a[:3, :3], b[:3, :3])


def perturb(pose: np.ndarray, rng: np.random.Generator, t: float, deg: float) -> np.ndarray:
    out = pose.copy()
    axis = rng.normal(size=3)
    out[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix() @ pose[:3, :3]
    direction = rng.normal(size=3)
    out[:3, 3] += t * direction / np.linalg.norm(direction)
    return out


def test_source_points_shape_and_voxel(scene):
    _, _, src = scene
    assert src.ndim == 2 and src.shape[1] == 3 and 100 < len(src) <= 1500
    assert np.all(src[:, 2] > 0)


def test_voxel_downsample_keeps_one_per_voxel():
    pts = np.array([[0.0, 0, 0], [0.01, 0.01, 0.01], [0.5, 0, 0]])
    out = voxel_downsample(pts, 0.1, 10, np.random.default_rng(0))
    np.testing.assert_array_equal(out, [0, 2])


def test_perturbed_good_pose_gets_better(scene):
    target, gt, src = scene
    rng = np.random.default_rng(0)
    for _ in range(5):
        start = perturb(gt, rng, 0.04, 2.0)
        res = refine_icp(start, src, target)
        t0, r0 = errors(start, gt)
        t1, r1 = errors(res.world_from_camera, gt)
        assert res.improved and res.cost_after < res.cost_before
        assert t1 < 0.01 and r1 < 0.5 and t1 < t0 and r1 < r0
        assert 0.9 < res.fitness <= 1.0


def test_good_pose_does_not_get_worse(scene):
    target, gt, src = scene
    res = refine_icp(gt, src, target)
    t1, r1 = errors(res.world_from_camera, gt)
    assert t1 < 0.005 and r1 < 0.2
    assert res.fitness > 0.95 and res.rmse < 0.01


def test_icp_is_rejected_when_it_fits_worse(scene):
    target, gt, src = scene
    # A fit that ends after one huge-distance step cannot be trusted; the acceptance test
    # compares the truncated costs and keeps the input pose when ICP did not lower it.
    far = perturb(gt, np.random.default_rng(1), 1.5, 40.0)
    res = refine_icp(far, src, target)
    if not res.improved:
        np.testing.assert_array_equal(res.world_from_camera, far)
    assert res.cost_after <= res.cost_before or not res.improved
    cost_far, _, _ = fit_cost(far, src, target, IcpConfig().fit_threshold)
    cost_gt, _, _ = fit_cost(gt, src, target, IcpConfig().fit_threshold)
    assert cost_gt < cost_far


def test_coarse_mesh_is_matched_by_its_surface_not_its_corners(scene):
    """The same room as 36 triangles, vertices only at the box corners (a decimated model): the
    target's points inside the faces let ICP converge as on the dense mesh; the corners alone
    leave nothing within reach of most depth points."""
    _, gt, src = scene
    vertices, faces = room_mesh(subdivisions=0)
    assert len(vertices) == 24
    sampled = IcpTarget.from_mesh(vertices, faces)
    corners = IcpTarget.from_mesh(vertices, faces, spacing=None)
    assert len(corners) == 24 and len(sampled) > 10_000
    rng = np.random.default_rng(0)
    converged = 0
    for _ in range(6):
        start = perturb(gt, rng, 0.04, 2.0)
        res = refine_icp(start, src, sampled)
        t1, r1 = errors(res.world_from_camera, gt)
        converged += bool(res.improved and t1 < 0.01 and r1 < 0.5 and res.fitness > 0.9)
        assert refine_icp(start, src, corners).fitness < 0.1
    # one start of the six slides a few centimetres (so does the dense mesh against the service's
    # 3 cm nearest-point grid)
    assert converged >= 5


def test_empty_source_keeps_pose(scene):
    target, gt, _ = scene
    res = refine_icp(gt, np.zeros((0, 3)), target)
    assert not res.improved
    np.testing.assert_array_equal(res.world_from_camera, gt)


def test_empty_target_keeps_pose(scene):
    _, gt, src = scene
    res = refine_icp(gt, src, IcpTarget.from_arrays(np.zeros((0, 3)), np.zeros((0, 3))))
    assert not res.improved and res.fitness == 0.0


def test_anchor_correspondences_veto_a_refinement_that_contradicts_them(scene):
    target, gt, src = scene
    rng = np.random.default_rng(3)
    start = perturb(gt, rng, 0.07, 1.0)
    anchor_cam = rng.uniform([-1, -1, 1], [1, 1, 3], (200, 3))
    # Correspondences that agree with the start pose: ICP would move 7 cm away from all of them.
    agree_start = anchor_cam @ start[:3, :3].T + start[:3, 3]
    vetoed = refine_icp(start, src, target, anchor_camera=anchor_cam, anchor_world=agree_start)
    assert not vetoed.improved
    np.testing.assert_array_equal(vetoed.world_from_camera, start)
    # Correspondences that agree with the truth: the same refinement is kept.
    agree_gt = anchor_cam @ gt[:3, :3].T + gt[:3, 3]
    kept = refine_icp(start, src, target, anchor_camera=anchor_cam, anchor_world=agree_gt)
    assert kept.improved and errors(kept.world_from_camera, gt)[0] < 0.01


@pytest.mark.parametrize("grid", [0.03, None])
def test_match_is_nearest_with_its_point_and_normal(grid):
    """IcpTarget.match gives what `nearest` and indexing give, from one gather: the residual
    vector to the nearest point, its normal and whether it lies within the radius; points
    outside the grid (or far from any point) are not found."""
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 2, (4000, 3))
    nrm = rng.normal(size=(4000, 3))
    target = IcpTarget.from_arrays(pts, nrm, grid_voxel=grid)
    q = np.concatenate([rng.uniform(-0.3, 2.3, (3000, 3)), [[40.0, 0, 0], [-40.0, 1, 1], [1, 1, 1e6]]])
    safe, dist = target.nearest(q, 0.1)
    m_safe, diff, normal, found = target.match(q, 0.1)
    assert np.array_equal(m_safe, safe) and np.array_equal(found, np.isfinite(dist))
    assert np.array_equal(diff, q - target.points[safe]) and np.array_equal(normal, target.normals[safe])
    assert not found[-3:].any() and 0.2 < found.mean() < 1.0
    np.testing.assert_allclose(np.linalg.norm(diff[found], axis=1), dist[found])
    # exact: the k-d tree's answer whatever the grid
    e_safe, _, _, e_found = target.match(q, 0.1, exact=True)
    t_safe, t_dist = target.nearest(q, 0.1, exact=True)
    assert np.array_equal(e_safe, t_safe) and np.array_equal(e_found, np.isfinite(t_dist))
    # the same points as columns (K, 3, M), the batched ICP's layout, grid or tree alike
    cols = q[:3000].reshape(6, 500, 3).transpose(0, 2, 1)
    for exact in (False, True):
        r_safe, r_diff, r_nrm, r_found = target.match(q[:3000], 0.1, exact)
        c_safe, c_diff, c_nrm, c_found = target.match(cols, 0.1, exact, axis=-2)
        assert c_diff.shape == c_nrm.shape == (6, 3, 500) and c_found.shape == (6, 500)
        assert np.array_equal(c_safe.reshape(-1), r_safe) and np.array_equal(c_found.reshape(-1), r_found)
        assert np.array_equal(c_diff.transpose(0, 2, 1).reshape(-1, 3), r_diff)
        assert np.array_equal(c_nrm.transpose(0, 2, 1).reshape(-1, 3), r_nrm)
    # a radius beyond the grid's margin: points outside the grid are looked up as such
    far_safe, far_dist = target.nearest(q, 0.9)
    t_safe, t_dist = target.nearest(q, 0.9, exact=True)
    assert np.array_equal(np.isfinite(far_dist), np.isfinite(t_dist)) if grid is None else \
        (np.isfinite(far_dist) <= np.isfinite(t_dist)).all()


def test_target_builds_its_kdtree_once_on_first_use():
    """The k-d tree is built when an exact query first needs it (a scene-cache miss does not
    pay for the tree of a target only the grid answers for), once even when threads ask at
    the same time, and it answers as scipy's own tree does."""
    from concurrent.futures import ThreadPoolExecutor

    from scipy.spatial import cKDTree

    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 2, (3000, 3))
    target = IcpTarget.from_arrays(pts, rng.normal(size=(3000, 3)), grid_voxel=0.04)
    q = rng.uniform(-0.2, 2.2, (500, 3))
    target.nearest(q, 0.3)                                   # the grid answers
    fit_cost(np.eye(4), q, target, 0.05, 0.3)
    assert target._tree is None and not target.empty
    with ThreadPoolExecutor(8) as pool:
        trees = list(pool.map(lambda _: target.tree, range(8)))
    assert trees[0] is not None and all(t is trees[0] for t in trees)
    idx, dist = target.nearest(q, 0.3, exact=True)
    true_d, true_i = cKDTree(pts).query(q, distance_upper_bound=0.3)
    np.testing.assert_array_equal(dist, true_d)
    np.testing.assert_array_equal(idx[np.isfinite(dist)], true_i[np.isfinite(true_d)])
    empty = IcpTarget.from_arrays(np.zeros((0, 3)), np.zeros((0, 3)), grid_voxel=0.04)
    assert empty.empty and empty.tree is None
