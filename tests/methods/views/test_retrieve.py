"""The view index (methods/views/index.py) and localisation from it (methods/views/retrieve.py)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from core.geometry import Intrinsics, look_at, rotation_error_deg
from core.gravity import Gravity
from core.icp import IcpTarget, NearestGrid, batch_score, icp_source_points
from core.render import MeshRenderer
from methods.views.index import (
    THUMB_HEIGHT,
    THUMB_WIDTH,
    VIEW_INTRINSICS,
    ViewIndexConfig,
    build_view_index,
    scan_eyes,
    virtual_poses,
)
from methods.views.retrieve import (
    DepthCheck,
    PreparedViews,
    RetrieveConfig,
    batch_icp,
    distinct,
    localize_by_views,
    nearest_views,
    query_thumbnail,
    turned_query,
    verify_poses,
    view_cost,
)

UP = np.array([0.0, 0.0, 1.0])
SAMPLE = Path(__file__).resolve().parents[3] / "scenes" / "sample"


def painted_room():
    """A 5 x 4 x 2.6 m box room whose geometry is symmetric under a half turn about the
    vertical axis, but whose colours are not (one red wall, a dark floor stripe): only
    appearance tells the true pose from its half-turned twin. Plus a static table."""
    import trimesh

    walls = trimesh.creation.box(extents=(5.0, 4.0, 2.6))
    walls.invert()
    table = trimesh.creation.box(extents=(1.2, 0.8, 0.75))
    table.apply_translation((0.0, 0.0, -1.3 + 0.375))
    table2 = trimesh.creation.box(extents=(1.2, 0.8, 0.75))
    table2.apply_translation((0.0, 0.0, -1.3 + 0.375))
    parts = [trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.1) for m in (walls, table)]
    v = np.concatenate([parts[0][0], parts[1][0]]).astype(np.float32)
    f = np.concatenate([parts[0][1], parts[1][1] + len(parts[0][0])]).astype(np.int32)
    c = np.full((len(v), 3), 180, np.uint8)
    c[v[:, 0] > 2.49] = (200, 40, 40)                                    # the red wall
    c[(v[:, 2] < -1.29) & (np.abs(v[:, 1]) < 0.5) & (v[:, 0] > 0.5)] = (30, 30, 30)
    c[np.sin(v[:, 0] * 9) * np.sin(v[:, 1] * 7 + v[:, 2] * 5) > 0.6] += np.uint8(40)  # texture
    return v, f, c


@pytest.fixture(scope="module")
def room():
    v, f, c = painted_room()
    renderer = MeshRenderer(v, f, c)
    index = build_view_index(v, f, c, UP, ViewIndexConfig(positions=60), renderer)
    target = IcpTarget.from_arrays(v, _normals(v, f), grid_voxel=0.03, colors=c)
    return v, f, c, renderer, index, PreparedViews.from_index(index), target


def _normals(v, f):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v.astype(np.float64)), o3d.utility.Vector3iVector(f))
    m.compute_vertex_normals()
    return np.asarray(m.vertex_normals)


def test_scan_eyes_keep_one_camera_per_cube_and_at_most_the_cap():
    # a walk of 81 cameras 2.5 cm apart along x: 2 m, so 9 cubes of 0.25 m
    poses = np.tile(np.eye(4), (81, 1, 1))
    poses[:, 0, 3] = np.linspace(-1.0, 1.0, 81)
    poses[:, 2, 3] = 1.2
    eyes = scan_eyes(poses, 0.25, 100)
    assert 8 <= len(eyes) <= 9
    assert np.isin(eyes[:, 0], poses[:, 0, 3]).all()
    assert len(np.unique(np.floor(eyes[:, 0] / 0.25))) == len(eyes)
    assert len(scan_eyes(poses, 0.25, 4)) == 4
    poses[3, :3, 3] = np.nan
    assert np.isfinite(scan_eyes(poses, 0.05, 100)).all()
    assert scan_eyes(None, 0.25, 10).shape == (0, 3) and scan_eyes(poses, 0.0, 10).shape == (0, 3)


def test_eyes_per_square_metre_scale_with_the_free_floor(room):
    v, f, c, renderer = room[:4]

    def eyes(**kw) -> int:
        poses = virtual_poses(v, UP, renderer, 10, 4, (0.0,), (0.8, 1.8), **kw)
        return len(poses) // 4

    assert eyes() == 10
    # a 5 x 4 m room less a 0.3 m clearance from the walls and the table: about 13 m^2
    assert 35 <= eyes(per_m2=4.0) <= 65
    assert eyes(per_m2=4.0, max_positions=20) == 20
    assert eyes(per_m2=0.1) == 10   # never fewer than `positions`


def test_the_cameras_of_a_scan_are_eyes_of_the_index(room):
    v, f, c, renderer = room[:4]
    # two cameras where a sparse index of random eyes has none: near the red wall, low down
    scan = np.stack([look_at(np.array([1.9, 1.4, -0.9]), np.array([0.0, 0.0, -0.9]), UP),
                     look_at(np.array([-1.9, -1.4, 0.8]), np.array([0.0, 0.0, 0.0]), UP)])
    cfg = ViewIndexConfig(positions=4)
    plain = build_view_index(v, f, c, UP, cfg, renderer)
    index = build_view_index(v, f, c, UP, cfg, renderer, scan_poses=scan)
    for eye in scan[:, :3, 3]:
        assert np.linalg.norm(plain.world_from_camera[:, :3, 3] - eye, axis=1).min() > 0.3
        at_eye = np.linalg.norm(index.world_from_camera[:, :3, 3] - eye, axis=1) < 1e-4
        # every heading of the index at the camera (those that see enough of the room)
        assert at_eye.sum() >= cfg.yaws
    assert len(index) >= len(plain) + 2 * cfg.yaws


def test_view_index_matches_single_renders(room):
    v, f, c, renderer, index, views, _ = room
    assert len(index) > 1000 and index.depth.shape == (len(index), THUMB_WIDTH * THUMB_HEIGHT)
    assert ((index.depth > 0).mean(axis=1) >= 0.6).all()
    for i in (0, len(index) // 2, len(index) - 1):
        r = renderer.render(index.world_from_camera[i].astype(np.float64), VIEW_INTRINSICS)
        np.testing.assert_allclose(index.depth[i].astype(np.float32), r.depth.reshape(-1), atol=3e-3 * 6)


def test_query_thumbnail_resamples_any_intrinsics(room):
    """A 640x480 frame with its own focal length, resampled into the canonical camera, sees
    the same depths as the view rendered from the same pose, where it covers the view."""
    v, f, c, renderer, index, views, _ = room
    pose = index.world_from_camera[len(index) // 3].astype(np.float64)
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)   # 65 x 51 degrees, narrower than the view
    r = renderer.render(pose, intr)
    q = query_thumbnail(r.depth, r.color, intr)
    assert 0.5 < q.known.mean() < 1.0                          # the canonical camera is wider
    view_depth = index.depth[len(index) // 3].astype(np.float32)
    both = q.known & (q.depth > 0) & (view_depth > 0)
    assert both.sum() > 300
    assert np.median(np.abs(q.depth[both] - view_depth[both])) < 0.02


def _rolled(pose: np.ndarray, roll_deg: float) -> np.ndarray:
    """pose turned about its own optical axis by roll_deg."""
    a = np.radians(roll_deg)
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return out


def _gravity_of(pose: np.ndarray) -> Gravity:
    g = Gravity.of(pose[:3, :3].T @ -UP, UP)
    assert g is not None
    return g


def test_a_turned_query_sees_what_the_level_view_sees(room):
    """A frame rolled 40 degrees and pitched between the index's pitches, turned to the
    gravity of the nearest index views: its thumbnail has the depths of the canonical render
    from the frame's centre with that gravity (the pose the rotation gives), and the views it
    is compared with all have that gravity."""
    v, f, c, renderer, index, views, _ = room
    level = look_at(np.array([0.8, -0.6, 0.3]), np.array([-2.4, 1.0, -0.1]), UP)
    pose = _rolled(level, 40.0)
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    r = renderer.render(pose, intr)
    gravity = _gravity_of(pose)
    turned, rotation, subset = turned_query(views, gravity, r.depth, r.color, intr)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    view_gravity = views.gravity_in_camera(UP)[subset]
    np.testing.assert_allclose(view_gravity, np.broadcast_to(rotation @ gravity.camera, view_gravity.shape), atol=0.04)
    assert np.abs(view_gravity[:, 0]).max() < 1e-6                # the index's views have no roll
    virtual = pose.copy()
    virtual[:3, :3] = pose[:3, :3] @ rotation.T                  # world_from_view = world_from_query R^T
    expected = renderer.render(virtual, VIEW_INTRINSICS).depth.reshape(-1)
    both = turned.known & (turned.depth > 0) & (expected > 0)
    assert both.sum() > 250
    assert np.median(np.abs(turned.depth[both] - expected[both])) < 0.02
    # the same frame not turned is far from that render: the comparison would not match
    plain = query_thumbnail(r.depth, r.color, intr)
    both_plain = plain.known & (plain.depth > 0) & (expected > 0)
    assert np.median(np.abs(plain.depth[both_plain] - expected[both_plain])) > 0.05


def test_query_thumbnail_without_a_turn_is_the_plain_one(room):
    v, f, c, renderer, index, views, _ = room
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    r = renderer.render(index.world_from_camera[7].astype(np.float64), intr)
    a, b = query_thumbnail(r.depth, r.color, intr), query_thumbnail(r.depth, r.color, intr, np.eye(3))
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.known, b.known)
    np.testing.assert_allclose(a.color, b.color, atol=1e-4)


def test_a_deeper_search_takes_the_next_distinct_views(room):
    from methods.base import Frame
    from methods.views import deeper_views, searches_deeper

    v, f, c, renderer, index, views, _ = room
    intr = Intrinsics(160.0, 160.0, 79.5, 59.5, 160, 120)
    r = renderer.render(look_at(np.array([0.6, 0.9, 0.2]), np.array([2.5, -1.0, -0.5]), UP), intr)
    frame = Frame(r.color, r.depth, intr)
    cfg = RetrieveConfig(candidates=12, deeper=20)
    order = nearest_views(views, query_thumbnail(r.depth, r.color, intr), cfg)
    first = distinct(views, order, cfg.candidates, cfg.separation)
    more = deeper_views(views, order, cfg)
    assert len(more) == cfg.deeper and not set(more) & set(first)
    np.testing.assert_array_equal(np.concatenate([first, more]), distinct(views, order, 32, cfg.separation))
    assert searches_deeper(frame, cfg)
    far = r.depth.copy()
    far[:, : far.shape[1] // 2] = 0.0   # half the frame beyond the sensor's range
    assert not searches_deeper(Frame(r.color, far, intr), cfg)
    assert not searches_deeper(frame, RetrieveConfig(deeper=0))


def test_gravity_finds_rolled_cameras(room):
    """Cameras rolled 50-60 degrees, which the index (no roll) does not hold: with their
    gravity the turned retrieval localises them, without it fewer are found."""
    v, f, c, renderer, index, views, target = room
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    rng = np.random.default_rng(5)
    found = {True: 0, False: 0}
    poses = [_rolled(look_at(np.array([x, y, 0.2]), np.array([tx, ty, -0.6]), UP), roll)
             for x, y, tx, ty, roll in rng.uniform([-1.8, -1.4, -2.4, -1.9, 50], [1.8, 1.4, 2.4, 1.9, 60], (8, 5))]
    for pose in poses:
        r = renderer.render(pose, intr)
        for with_gravity in (True, False):
            out = localize_by_views(views, target, r.color, r.depth, intr, np.random.default_rng(0), None, None, None,
                                    _gravity_of(pose) if with_gravity else None)
            p = out.world_from_camera
            found[with_gravity] += p is not None and (np.linalg.norm(p[:3, 3] - pose[:3, 3]) < 0.05
                                                      and rotation_error_deg(p[:3, :3], pose[:3, :3]) < 5)
    assert found[True] >= 6 and found[True] >= found[False] + 2


def test_a_rendered_view_retrieves_itself(room):
    v, f, c, renderer, index, views, _ = room
    cfg = RetrieveConfig()
    for i in (5, len(index) // 2):
        pose = index.world_from_camera[i].astype(np.float64)
        r = renderer.render(pose, VIEW_INTRINSICS.scaled(320, 240))
        order = nearest_views(views, query_thumbnail(r.depth, r.color, VIEW_INTRINSICS.scaled(320, 240)), cfg)
        assert i in order[:3]


def test_view_cost_counts_only_known_pixels():
    db = np.array([[1.0, 2.0, 0.0, 3.0]], np.float32)
    q = np.array([1.0, 2.5, 2.0, 9.0], np.float32)
    known = np.array([True, True, True, False])
    cfg = RetrieveConfig(depth_sigma=1.0)
    # both seen: pixels 0, 1 -> mean clipped squared error 0.125; seen by one only: pixel 2 -> 1/3
    np.testing.assert_allclose(view_cost(db, None, q, None, known, cfg), [0.125 + 1 / 3], rtol=1e-5)


def test_nearest_grid_agrees_with_kdtree():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 2, (5000, 3))
    grid = NearestGrid(pts, voxel=0.03)
    q = rng.uniform(-0.2, 2.2, (2000, 3))
    got = grid.lookup(q)
    true_d, _ = cKDTree(pts).query(q)
    grid_d = np.linalg.norm(q - pts[got], axis=1)
    assert (got >= 0).all()
    assert (grid_d <= true_d + 0.03 * np.sqrt(3) + 1e-9).all()
    assert np.mean(grid_d - true_d < 1e-9) > 0.5
    assert (grid.lookup(np.array([[50.0, 0, 0]])) == -1).all()


def test_nearest_grid_cells_is_lookup_inside_and_the_border_outside():
    """`cells` (the flat arithmetic the ICP uses) reads the same table as `lookup` inside the
    grid; a point outside gets a vertex at least the margin away, so no radius below the
    margin finds it."""
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 2, (3000, 3))
    grid = NearestGrid(pts, voxel=0.03)
    for n in (10, 5000, 20000, 7):
        q = rng.uniform(-1.5, 3.5, (n, 3))
        inside = grid.lookup(q)
        got = grid.cells(q[:, 0], q[:, 1], q[:, 2])
        assert got.dtype == np.int64 and ((got >= 0) & (got < len(pts))).all()
        assert np.array_equal(got[inside >= 0], inside[inside >= 0])
        far = np.linalg.norm(q[inside < 0] - pts[got[inside < 0]], axis=1)
        assert (inside < 0).any() and (far >= grid.margin).all()
    # any shape of coordinate arrays, e.g. the batched ICP's (K, M) planes
    q = rng.uniform(-1.5, 3.5, (4, 3, 50))
    assert np.array_equal(grid.cells(q[:, 0], q[:, 1], q[:, 2]).reshape(-1),
                          grid.cells(*np.moveaxis(q, 1, 0).reshape(3, -1)))


@pytest.mark.parametrize("grid", [True, False])
def test_batch_icp_recovers_perturbed_poses(room, grid):
    v, f, c, renderer, index, views, target = room
    if not grid:
        target = IcpTarget.from_arrays(target.points, target.normals)
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    pose = look_at(np.array([-1.2, -0.8, 0.3]), np.array([1.5, 0.7, -0.6]), UP)
    r = renderer.render(pose, intr)
    src = icp_source_points(r.depth, intr, rng=np.random.default_rng(0))
    rng = np.random.default_rng(1)
    src = src[rng.choice(len(src), 300, replace=False)]
    starts = []
    for _ in range(6):
        p = pose.copy()
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(3, 8))
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        p[:3, :3] = (np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k) @ p[:3, :3]
        p[:3, 3] += rng.uniform(-0.12, 0.12, 3)
        starts.append(p)
    out = batch_icp(np.asarray(starts), src, target, (0.5, 0.35, 0.25, 0.18, 0.12, 0.08, 0.06, 0.04, 0.03, 0.02))
    for p in out:
        assert np.linalg.norm(p[:3, 3] - pose[:3, 3]) < 0.03
        assert rotation_error_deg(p[:3, :3], pose[:3, :3]) < 1.5


def test_photometric_score_tells_the_half_turned_twin(room):
    v, f, c, renderer, index, views, target = room
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    pose = look_at(np.array([-1.5, -0.3, 0.4]), np.array([2.5, 0.5, -0.4]), UP)   # facing the red wall
    half_turn = np.diag([-1.0, -1.0, 1.0, 1.0])
    twin = half_turn @ pose
    r = renderer.render(pose, intr)
    src, rgb = icp_source_points(r.depth, intr, rng=np.random.default_rng(0), color=r.color)
    luma = rgb @ np.array([0.299, 0.587, 0.114], np.float32)
    geometric = batch_score(np.stack([pose, twin]), src, None, target, 0.03, 0.12, 0.0)
    assert abs(geometric[0] - geometric[1]) < 0.05                  # depth alone cannot tell them apart
    scored = batch_score(np.stack([pose, twin]), src, luma, target, 0.03, 0.12, 0.5)
    assert scored[0] + 0.1 < scored[1]


def test_localize_by_views_in_the_symmetric_room(room):
    v, f, c, renderer, index, views, target = room
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    rng = np.random.default_rng(3)
    hits = 0
    poses = [look_at(np.array([x, y, 0.35]), np.array([tx, ty, -0.5]), UP)
             for x, y, tx, ty in rng.uniform([-1.8, -1.4, -2.4, -1.9], [1.8, 1.4, 2.4, 1.9], (8, 4))]
    for pose in poses:
        r = renderer.render(pose, intr)
        out = localize_by_views(views, target, r.color, r.depth, intr, np.random.default_rng(0))
        assert out.world_from_camera is not None and len(out.views) > 0
        hits += (np.linalg.norm(out.world_from_camera[:3, 3] - pose[:3, 3]) < 0.05
                 and rotation_error_deg(out.world_from_camera[:3, :3], pose[:3, :3]) < 5)
    assert hits >= 7


def test_localize_by_views_without_depth_gives_no_pose(room):
    _, _, _, _, _, views, target = room
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    out = localize_by_views(views, target, None, np.zeros((240, 320), np.float32), intr, np.random.default_rng(0))
    assert out.world_from_camera is None


@pytest.mark.slow   # the sample's full view index, 20 frames
def test_sample_scene_frames_localise():
    """The committed sample: the reference mesh of a generated room, queried with frames of a
    changed configuration (moved objects, new lighting), through registration's defaults."""
    from core.icp import GRID_VOXEL
    from scenes import open_dataset

    ds = open_dataset(str(SAMPLE))
    mesh = ds.reference_mesh("sample")
    static = ~np.asarray(mesh.movable, bool)
    views = PreparedViews.from_index(build_view_index(mesh.vertices, mesh.faces, mesh.colors, mesh.up))
    target = IcpTarget.from_mesh(mesh.vertices, mesh.faces, static, GRID_VOXEL, mesh.colors)
    # with the whole mesh too (registration's default): the objects that moved must not drag the pose
    full = IcpTarget.from_mesh(mesh.vertices, mesh.faces, None, GRID_VOXEL, mesh.colors)
    good, n = {"static": 0, "whole mesh": 0}, 0
    for fr in ds.frames(ds.sequences()[0]):
        n += 1
        for name, whole in (("static", None), ("whole mesh", full)):
            out = localize_by_views(views, target, fr.color, fr.depth, fr.intrinsics, np.random.default_rng(0),
                                    full_target=whole)
            good[name] += out.world_from_camera is not None and \
                np.linalg.norm(out.world_from_camera[:3, 3] - fr.world_from_camera[:3, 3]) < 0.05 and \
                rotation_error_deg(out.world_from_camera[:3, :3], fr.world_from_camera[:3, :3]) < 5
    assert n >= 10 and min(good.values()) >= n - 2, f"frames within 5 cm, 5 degrees of {n}: {good}"


def test_nearest_grid_pack_unpack_is_the_same_table():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 2, (4000, 3))
    grid = NearestGrid(pts, voxel=0.04)
    blob, meta = grid.pack()
    assert blob.dtype == np.uint8 and blob.nbytes < grid.table.nbytes / 4   # it compresses
    back = NearestGrid.unpack(blob, meta, pts, voxel=0.04)
    assert back is not None and back.shape == grid.shape
    np.testing.assert_array_equal(back.table, grid.table)
    q = rng.uniform(-0.5, 2.5, (3000, 3))
    np.testing.assert_array_equal(back.lookup(q), grid.lookup(q))


def test_nearest_grid_unpack_refuses_what_is_not_its_own():
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 2, (3000, 3))
    blob, meta = NearestGrid(pts, voxel=0.04).pack()
    moved = pts + np.array([0.05, 0.0, 0.0])
    assert NearestGrid.unpack(blob, meta, moved) is None                      # another point set
    assert NearestGrid.unpack(blob, meta, pts[:-1]) is None                   # another count
    assert NearestGrid.unpack(blob, meta, pts, voxel=0.03) is None            # another voxel size
    assert NearestGrid.unpack(blob[:-10], meta, pts) is None                  # truncated blob
    assert NearestGrid.unpack(np.zeros(50, np.uint8), meta, pts) is None      # not zlib at all
    assert NearestGrid.unpack(blob, {**meta, "format": "other"}, pts) is None
    assert NearestGrid.unpack(blob, None, pts) is None
    import zlib
    table = NearestGrid(pts, voxel=0.04).table
    longer = np.frombuffer(zlib.compress(table.tobytes() + bytes(4096), 1), np.uint8)   # inflates past the table
    assert NearestGrid.unpack(longer, meta, pts) is None
    other = rng.uniform(0, 2, (6000, 3))                                      # indices past the end
    big_blob, big_meta = NearestGrid(other, voxel=0.04).pack()
    forged = {**big_meta, "points": 3000}
    assert NearestGrid.unpack(big_blob, forged, pts) is None


@pytest.mark.parametrize("factor,height,width", [(4, 6, 8), (1, 24, 32), (2, 3, 5)])
def test_box_down_is_the_block_mean_of_valid_pixels(factor, height, width):
    from methods.views.index import box_down

    rng = np.random.default_rng(factor)
    b, hh, ww = 7, height * factor, width * factor
    depth = rng.uniform(0.5, 4.0, (b, hh, ww)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.4] = 0.0
    color = rng.uniform(-3, 3, (b, hh, ww, 3)).astype(np.float32)
    got_d, got_c = box_down(depth, color, factor, height, width)
    for i in range(b):
        for r in range(height):
            for c in range(width):
                blk = depth[i, r * factor:(r + 1) * factor, c * factor:(c + 1) * factor]
                cb = color[i, r * factor:(r + 1) * factor, c * factor:(c + 1) * factor]
                ok = blk > 0
                want = blk[ok].mean() if ok.sum() >= 0.5 * factor * factor else 0.0
                assert got_d[i, r * width + c] == pytest.approx(want, rel=1e-5, abs=1e-6)
                want_c = cb[ok].mean(axis=0) if ok.any() else np.zeros(3)
                np.testing.assert_allclose(got_c[i, r * width + c], want_c, rtol=1e-5, atol=1e-5)


def test_constraint_tells_a_plane_from_a_corner(room):
    """The normal-scatter eigenvalue ratio is ~0 for a view of one wall (it can slide along
    it) and clearly positive for a view of a corner with the floor."""
    from methods.views.retrieve import constraint

    v, f, c, renderer, index, views, target = room
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    wall = look_at(np.array([0.0, 0.0, 0.3]), np.array([2.5, 0.0, 0.3]), UP)          # straight at the red wall
    corner = look_at(np.array([-0.5, -0.5, 0.5]), np.array([2.5, 2.0, -1.3]), UP)      # two walls and the floor
    got = {}
    for name, pose in (("wall", wall), ("corner", corner)):
        r = renderer.render(pose, intr)
        src = icp_source_points(r.depth, intr, rng=np.random.default_rng(0))
        got[name] = constraint(pose, src, target, 0.03)
    assert got["wall"] < 0.02 < 0.15 < got["corner"]
    assert constraint(wall, np.zeros((5, 3)), target, 0.03) == 0.0                     # too few points



@pytest.mark.parametrize("fitness, status, reason", [(0.15, "limited", "poor_fit"), (0.9, "ok", None)])
def test_a_fit_of_a_small_share_of_the_frame_is_never_ok(fitness, status, reason):
    """A pose that colour and a well-constrained view would call 'ok' is 'limited', reason
    'poor_fit', when under MIN_OK_FITNESS of the frame's points fit the mesh."""
    from core.timing import StageClock
    from methods.base import Frame
    from methods.views import verified_outcome
    from methods.views.confidence import MIN_OK_FITNESS
    from methods.views.retrieve import RetrieveOutcome

    assert MIN_OK_FITNESS > 0.15
    out = RetrieveOutcome(np.eye(4), fitness, 0.012, 0.1, int(1200 * fitness), np.zeros(1, np.int64), 1200,
                          photometric=0.8, margin=1.0, constraint=0.9)
    frame = Frame(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), Intrinsics(50, 50, 32, 24, 64, 48))
    answer = verified_outcome(out, frame, StageClock(), 0, 0.8, 0.01)
    assert (answer.status, answer.reason) == (status, reason)
    assert (answer.confidence <= 0.5) == (reason == "poor_fit")


@pytest.mark.parametrize("constraint, local, status, reason", [(0.005, False, "limited", "underconstrained"),
                                                              (0.3, False, "ok", None), (0.005, True, "ok", None)])
def test_a_view_of_a_plane_is_never_ok_from_a_global_search(constraint, local, status, reason):
    """A pose that fits the whole frame well is 'limited', reason 'underconstrained', when the
    normals it matches leave it free to slide (MIN_OK_CONSTRAINT), unless it comes from the
    local search near a prior, whose radius bounds the slide."""
    from core.timing import StageClock
    from methods.base import Frame
    from methods.views import verified_outcome
    from methods.views.confidence import MIN_OK_CONSTRAINT
    from methods.views.retrieve import RetrieveOutcome

    assert 0.005 < MIN_OK_CONSTRAINT < 0.3
    out = RetrieveOutcome(np.eye(4), 0.95, 0.008, 0.05, 1140, np.zeros(1, np.int64), 1200, photometric=0.9,
                          margin=0.5, constraint=constraint)
    frame = Frame(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), Intrinsics(50, 50, 32, 24, 64, 48))
    answer = verified_outcome(out, frame, StageClock(), 0, 0.8, 0.01, local)
    assert (answer.status, answer.reason) == (status, reason)


def test_a_local_search_claims_no_margin_it_did_not_measure():
    """Near a prior, no candidate comes from elsewhere in the scene: a margin of 1 there (every
    candidate agrees) is unknown, not large, so the answer gets the confidence of none; a
    far candidate that fits as well still makes it 'ambiguous'."""
    from core.timing import StageClock
    from methods.base import Frame
    from methods.views import verified_outcome
    from methods.views.retrieve import RetrieveOutcome

    frame = Frame(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), Intrinsics(50, 50, 32, 24, 64, 48))

    def answer(margin: float, local: bool):
        out = RetrieveOutcome(np.eye(4), 0.8, 0.008, 0.1, 960, np.zeros(1, np.int64), 1200, photometric=0.7,
                              margin=margin, constraint=0.03)
        return verified_outcome(out, frame, StageClock(), 0, 0.8, 0.01, local=local)

    global_, local = answer(1.0, False), answer(1.0, True)
    assert global_.status == "ok" and local.confidence < global_.confidence
    assert local.confidence_features[3] == 0.0 and local.reason != "ambiguous"
    assert answer(0.5, True).confidence == answer(0.5, False).confidence
    assert answer(0.005, True).reason == "ambiguous"


def _mirrored_hall_with_a_box():
    """A 6 x 4 x 2.6 m box room, mirror-symmetric about x = 0 but for a crate in front of the
    +x wall; camera A faces the bare -x wall, camera B (A mirrored) the crate."""
    import trimesh

    walls = trimesh.creation.box(extents=(6.0, 4.0, 2.6))
    walls.invert()
    crate = trimesh.creation.box(extents=(0.8, 1.6, 1.2))
    crate.apply_translation((2.2, 0.0, -1.3 + 0.6))
    parts = [trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.1) for m in (walls, crate)]
    v = np.concatenate([parts[0][0], parts[1][0]]).astype(np.float32)
    f = np.concatenate([parts[0][1], parts[1][1] + len(parts[0][0])]).astype(np.int32)
    a = look_at(np.array([-1.0, 0.0, 0.0]), np.array([-3.0, 0.0, -0.4]), UP)
    b = look_at(np.array([1.0, 0.0, 0.0]), np.array([3.0, 0.0, -0.4]), UP)
    return v, f, a, b


def test_the_depth_along_the_rays_tells_a_bare_wall_from_its_twin_with_a_crate():
    v, f, a, b = _mirrored_hall_with_a_box()
    renderer = MeshRenderer(v, f)
    intr = Intrinsics(160.0, 160.0, 79.5, 59.5, 160, 120)
    depth = renderer.render(a, intr).depth
    target = IcpTarget.from_arrays(v, _normals(v, f), grid_voxel=0.03)
    source = icp_source_points(depth, intr)
    # the frame's points fit the twin's wall and floor as well as the true ones
    assert batch_score(np.stack([a, b]), source, None, target, 0.03, 0.12, 0.0) == pytest.approx([0.0, 0.0], abs=0.02)
    check = DepthCheck.of(renderer, depth, intr, 40)
    agree = check.agreement(np.stack([a, b]))
    assert agree[0] > 0.97 and agree[1] < agree[0] - 0.1
    cfg = RetrieveConfig(photometric=0.0, slide_steps=())
    found = verify_poses(np.stack([b, a]), target, None, depth, intr, np.random.default_rng(0), cfg, renderer=renderer)
    # at A's place (a view of one wall leaves it free to slide a little along it)
    assert np.linalg.norm(found.world_from_camera[:3, 3] - a[:3, 3]) < 0.15
    assert found.margin > 0.05   # the twin is a different place that scores clearly worse


def _box_room(crate: bool):
    """A 6 x 4 x 2.6 m box room centred on the origin (z up), with or without a crate in its
    (-x, -y) corner; camera A looks into that corner from the room's middle."""
    import trimesh

    walls = trimesh.creation.box(extents=(6.0, 4.0, 2.6))
    walls.invert()
    meshes = [walls]
    if crate:
        box = trimesh.creation.box(extents=(0.8, 0.8, 1.0))
        box.apply_translation((-2.5, -1.5, -1.3 + 0.5))
        meshes.append(box)
    parts = [trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.1) for m in meshes]
    v = np.concatenate([p[0] for p in parts]).astype(np.float32)
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    f = np.concatenate([p[1] + o for p, o in zip(parts, offsets, strict=True)]).astype(np.int32)
    a = look_at(np.array([-1.2, -0.4, 0.0]), np.array([-3.0, -2.0, -0.8]), UP)
    return v, f, a


def test_twin_turns_take_a_corner_of_a_box_room_to_the_others():
    from methods.views.twins import twin_turns

    v, _, a = _box_room(False)
    turns = twin_turns(v, UP)
    assert len(turns) == 9   # half a turn about the centre, a quarter turn either way for each wall
    corner = np.array([-3.0, -2.0, 0.0])
    images = {tuple(np.round(t[:3, :3] @ corner + t[:3, 3], 6)) for t in turns}
    assert {(3.0, 2.0, 0.0), (3.0, -2.0, 0.0), (-3.0, 2.0, 0.0)} <= images   # every other corner
    assert len(twin_turns(v * [1.0, 0.05, 1.0], UP)) == 0                     # a footprint 0.2 m wide
    square = twin_turns(v * [4.0 / 6.0, 1.0, 1.0], UP)                        # 4 x 4: the turns coincide
    assert 0 < len(square) < len(turns)


def _two_rooms(ceiling: bool = True):
    """An 8 x 4 x 2.6 m box (z up, centred on the origin) split at x = 1 by a 0.1 m wall with a
    1 m wide, 2 m high doorway in its middle: rooms of 4.95 x 4 and 2.95 x 4 m; without its
    ceiling when asked."""
    import trimesh

    shell = trimesh.creation.box(extents=(8.0, 4.0, 2.6))
    shell.invert()
    if not ceiling:
        shell.update_faces(~(shell.vertices[shell.faces][:, :, 2] > 1.29).all(axis=1))
    pieces = [shell]
    for lo, hi in (((0.95, -2.0, -1.3), (1.05, -0.5, 1.3)), ((0.95, 0.5, -1.3), (1.05, 2.0, 1.3)),
                   ((0.95, -0.5, 0.7), (1.05, 0.5, 1.3))):   # beside the doorway, and over it
        box = trimesh.creation.box(bounds=(lo, hi))
        pieces.append(box)
    parts = [trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.2) for m in pieces]
    v = np.concatenate([p[0] for p in parts]).astype(np.float32)
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    f = np.concatenate([p[1] + o for p, o in zip(parts, offsets, strict=True)]).astype(np.int32)
    return v, f


def test_the_room_around_a_camera_is_measured_under_the_ceiling():
    from methods.views.twins import Twins, footprint_rectangle, measure_rooms, room_rectangle

    v, f = _two_rooms()
    renderer = MeshRenderer(v, f)
    _, u, w, length, width = footprint_rectangle(v, UP)
    assert length * width == pytest.approx(32.0, rel=1e-3)
    for eye, centre, area in (((-2.0, 1.0, 0.2), (-1.525, 0.0), 4.95 * 4.0),   # the larger room
                              ((2.5, -1.0, -0.4), (2.525, 0.0), 2.95 * 4.0)):  # the smaller
        corner, ru, rv, rl, rw = room_rectangle(renderer, np.array(eye), UP, u, w)
        mid = corner + rl / 2 * ru + rw / 2 * rv
        np.testing.assert_allclose(mid[:2], centre, atol=0.02)
        assert rl * rw == pytest.approx(area, rel=0.01)
    open_top = _two_rooms(ceiling=False)
    assert room_rectangle(MeshRenderer(*open_top), np.array([-2.0, 1.0, 0.2]), UP, u, w) is None

    twins = Twins.of_scene(v, UP, measure_rooms(v, UP, renderer))
    assert len(twins.rooms) == 2
    assert sorted(round(float(np.prod(hi - lo)), 1) for lo, hi in twins.rooms) == [11.8, 19.8]
    pose = look_at(np.array([-2.0, 1.0, 0.2]), np.array([-4.0, 2.0, -1.0]), UP)   # into a corner
    turns = twins.of(pose)
    np.testing.assert_allclose(turns[: len(twins.turns)], twins.turns)
    corner = np.array([-4.0, 2.0, -1.3])
    images = {tuple(np.round(t[:3, :3] @ corner + t[:3, 3], 2)) for t in turns}
    # every corner of both rooms, the other room's taken with its walls onto this corner's walls
    assert {(0.95, 2.0, -1.3), (0.95, -2.0, -1.3), (-4.0, -2.0, -1.3), (1.05, 2.0, -1.3), (4.0, -2.0, -1.3),
            (1.05, -2.0, -1.3), (4.0, 2.0, -1.3)} <= images
    slid = sorted(np.round(t[:3, 3], 2).tolist() for t in turns if np.allclose(t[:3, :3], np.eye(3), atol=1e-6))
    assert slid == [[3.05, 0.0, 0.0], [5.05, 0.0, 0.0]]   # the same corners one room on: no turn
    assert len(Twins.of_scene(v, UP).of(pose)) == len(twins.turns)   # no rooms: the footprint's alone
    assert len(measure_rooms(*open_top[:1], UP, MeshRenderer(*open_top))) == 0


def _verified_in_box_room(crate: bool, start: np.ndarray):
    """verify_poses of camera A's frame of `_box_room(crate)` from the one candidate start,
    as a function of the twins it is given."""
    v, f, a = _box_room(crate)
    renderer = MeshRenderer(v, f)
    intr = Intrinsics(160.0, 160.0, 79.5, 59.5, 160, 120)
    depth = renderer.render(a, intr).depth
    target = IcpTarget.from_arrays(v, _normals(v, f), grid_voxel=0.03)
    cfg = RetrieveConfig(photometric=0.0, slide_steps=())

    def verified(twins):
        return verify_poses(start[None], target, None, depth, intr, np.random.default_rng(0), cfg, renderer=renderer,
                            twins=twins)

    return verified


@pytest.mark.parametrize("crate", [False, True])
def test_the_margin_counts_the_twins_of_a_corner_of_a_box_room(crate):
    from methods.views.twins import Twins, twin_turns

    v, _, a = _box_room(crate)
    verified = _verified_in_box_room(crate, a)
    alone = verified(None)
    assert alone.margin == 1.0   # one candidate: nothing else was verified
    with_twins = verified(Twins(twin_turns(v, UP)))
    np.testing.assert_allclose(with_twins.world_from_camera, alone.world_from_camera, atol=1e-9)
    if crate:   # the crate tells the corner from the others
        assert with_twins.margin > 0.05
    else:       # a bare corner looks like every other corner
        assert with_twins.margin < 0.01


def test_a_twin_that_fits_better_is_the_answer():
    """Retrieval found only the half-turned twin of the true pose; the crate in one corner tells
    them apart, and the answer is the true pose."""
    from methods.views.twins import Twins, twin_turns

    v, _, a = _box_room(True)
    twin = np.diag([-1.0, -1.0, 1.0, 1.0]) @ a   # half a turn about the room's centre
    verified = _verified_in_box_room(True, twin)
    alone = verified(None)
    assert np.linalg.norm(alone.world_from_camera[:3, 3] - a[:3, 3]) > 2.0   # no other place was tried
    found = verified(Twins(twin_turns(v, UP)))
    assert np.linalg.norm(found.world_from_camera[:3, 3] - a[:3, 3]) < 0.02
    assert rotation_error_deg(found.world_from_camera[:3, :3], a[:3, :3]) < 1.0
    assert found.margin > 0.05   # the twin it started from counts against it, and scores clearly worse


def test_a_forked_child_gets_its_own_exact_fit_threads():
    """A job's work horse is forked from a worker that may have localised already: the exact
    fits must run there too, not wait on threads that stayed in the parent."""
    import os
    import select

    from methods.views import retrieve

    assert retrieve._exact_fit_pool().submit(lambda: 1).result(timeout=10) == 1   # the parent's threads exist
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:   # the child: answer through the pipe, or say nothing within the parent's wait
        try:
            os.write(write, str(retrieve._exact_fit_pool().submit(lambda: 2).result(timeout=5)).encode())
        finally:
            os._exit(0)
    os.close(write)
    ready, _, _ = select.select([read], [], [], 10)
    got = os.read(read, 8) if ready else b""
    os.close(read)
    os.waitpid(pid, 0)
    assert got == b"2"
