"""The synthetic generator: geometry consistency of every frame, real change between
configurations, determinism, realistic meshes, handheld cameras, resumable writing."""
from __future__ import annotations

import functools
import json
import os

import numpy as np
import open3d as o3d
import pytest

from core.geometry import backproject_depth, transform_points
from core.render import MeshRenderer
from scenes import open_dataset
from scenes.synth.configurations import assemble
from scenes.synth.renderer import SensorModel
from scenes.synth.rooms import generate_layout
from scenes.synth.writer import generate_scene, write_dataset
from scenes.synthetic import SyntheticDataset

SEED = 5  # the seed tests/scenes/conftest.py generates synth_root with


def _scene(mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


def test_layout_and_split(synth_root) -> None:
    ds = open_dataset(str(synth_root))
    assert isinstance(ds, SyntheticDataset)
    assert [s.sequence for s in ds.sequences("train")] == ["seq01_01", "seq02_01"]
    assert [s.sequence for s in ds.sequences("val")] == ["seq01_02", "seq02_02"]
    assert [s.sequence for s in ds.sequences("test", held_out=True)] == ["seq02_03"]
    assert all(not s.held_out for s in ds.sequences(held_out=False)) and ds.sequences(held_out=False)
    manifest = json.loads((synth_root / "manifest.json").read_text())
    assert manifest["held_out_scenes"] == ["seq02"] and manifest["train_scenes"] == ["seq01"]
    seq_dir = synth_root / "seq01" / "seq01_02"
    for suffix in ("color.png", "depth.png", "pose.txt"):
        assert (seq_dir / f"frame-000005.{suffix}").exists()
    for name in ("mesh.ply", "semantic.ply", "objects.json"):
        assert (synth_root / "models01" / "seq01_02" / name).exists()
    scene = json.loads((synth_root / "seq01" / "scene.json").read_text())
    assert scene["up"] == [0.0, 0.0, 1.0] and len(scene["dynamic_classes"]) >= 5


@pytest.mark.slow
def test_every_frame_backprojects_onto_its_configuration_mesh(synth_root) -> None:
    ds = SyntheticDataset(str(synth_root))
    for seq in ds.sequences():
        mesh = ds.sequence_mesh(seq)
        scene = _scene(mesh)
        sensor = SensorModel.from_json(ds.camera(seq)["sensor"])
        for frame in ds.frames(seq):
            pts, valid = backproject_depth(frame.depth, frame.intrinsics)
            assert valid.mean() > 0.6, f"{frame.name}: only {valid.mean():.0%} valid depth"
            world = transform_points(frame.world_from_camera, pts.astype(np.float64)).astype(np.float32)
            dist = scene.compute_distance(o3d.core.Tensor(world)).numpy()
            ok = dist <= 0.01 + sensor.tolerance(pts[:, 2])
            assert ok.mean() >= 0.95, f"{frame.name}: {ok.mean():.3f} of valid pixels on the mesh"


def test_frame_depth_and_pose_files_are_metric_and_opencv(synth_root) -> None:
    ds = SyntheticDataset(str(synth_root))
    seq = ds.sequences("train")[0]
    frame = ds.load_frame(seq, ds.frame_names(seq)[0])
    assert frame.depth.dtype == np.float32 and frame.color.dtype == np.uint8
    assert 0.4 <= frame.depth[frame.depth > 0].min() and frame.depth.max() <= 8.1
    pose = frame.world_from_camera
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
    # OpenCV axes: the image's down axis (camera +y) points roughly down in the z-up world
    assert pose[:3, 1] @ np.array([0.0, 0.0, -1.0]) > 0.5
    fx = frame.intrinsics.fx * 640 / frame.intrinsics.width
    assert 440 <= fx <= 660


def test_movable_objects_differ_between_configurations(synth_root) -> None:
    ds = SyntheticDataset(str(synth_root))
    seqs = {s.sequence: s for s in ds.sequences()}
    obj1 = {o["uid"]: o for o in ds.objects(seqs["seq01_01"])["objects"]}
    obj2 = {o["uid"]: o for o in ds.objects(seqs["seq01_02"])["objects"]}
    changed = [u for u, o in obj1.items() if o["movable"] and (u not in obj2 or o["position"] != obj2[u]["position"])]
    assert len(changed) >= 2
    static_moves = [u for u, o in obj1.items() if not o["movable"] and u in obj2
                    and np.linalg.norm(np.subtract(o["position"], obj2[u]["position"])) > 0.12]
    assert not static_moves  # static objects at most nudged
    changes = ds.changes(seqs["seq01_02"])
    assert len(changes["moved"]) + len(changes["removed"]) >= 2 and changes["lighting_changed"]
    ref = ds.reference_mesh("seq01")
    m2 = ds.sequence_mesh(seqs["seq01_02"])
    assert not np.array_equal(ref.vertices[ref.movable].mean(0), m2.vertices[m2.movable].mean(0))
    static_ref = ref.vertices[~ref.movable]
    assert len(static_ref) > 0.8 * len(ref.vertices)


def test_reference_mesh_disagrees_with_a_changed_frame_where_objects_moved(synth_root) -> None:
    ds = SyntheticDataset(str(synth_root))
    seqs = {s.sequence: s for s in ds.sequences()}
    ref = ds.reference_mesh("seq01")
    renderer = MeshRenderer(ref.vertices, ref.faces)
    m2 = ds.sequence_mesh(seqs["seq01_02"])
    renderer2 = MeshRenderer(m2.vertices, m2.faces)
    seq = seqs["seq01_02"]
    records = {f.name: f for f in ds.frames(seq)}
    frame = max(records.values(), key=lambda f: f.changes["changed_pixel_fraction"])
    assert frame.changes["changed_pixel_fraction"] > 0.01
    sensor = SensorModel.from_json(ds.camera(seq)["sensor"])
    r_ref = renderer.render(frame.world_from_camera, frame.intrinsics)
    r_now = renderer2.render(frame.world_from_camera, frame.intrinsics)
    valid = (frame.depth > 0) & r_ref.valid
    disagree = valid & (np.abs(r_ref.depth - frame.depth) > 0.05 + sensor.tolerance(frame.depth))
    assert disagree.sum() > 0.01 * valid.sum()
    # where they disagree, a movable object is involved: seen now, or seen in the reference
    movable_now = np.where(r_now.vertex >= 0, m2.movable[np.maximum(r_now.vertex, 0)], False)
    movable_ref = np.where(r_ref.vertex >= 0, ref.movable[np.maximum(r_ref.vertex, 0)], False)
    explained = (movable_now | movable_ref)[disagree].mean()
    assert explained > 0.8, f"only {explained:.2f} of disagreeing pixels are on movable objects"
    # and a frame of the reference configuration agrees with the reference mesh
    seq1 = seqs["seq01_01"]
    f1 = ds.load_frame(seq1, ds.frame_names(seq1)[0])
    r1 = renderer.render(f1.world_from_camera, f1.intrinsics)
    v1 = (f1.depth > 0) & r1.valid
    sensor1 = SensorModel.from_json(ds.camera(seq1)["sensor"])
    bad = v1 & (np.abs(r1.depth - f1.depth) > 0.05 + sensor1.tolerance(f1.depth))
    assert bad.sum() < 0.01 * v1.sum()


def test_generation_is_deterministic_by_seed() -> None:
    a = assemble(*(lambda s: (s.layout, s.configs[1]))(generate_scene(11, 1, 2)))
    b = assemble(*(lambda s: (s.layout, s.configs[1]))(generate_scene(11, 1, 2)))
    c = assemble(*(lambda s: (s.layout, s.configs[1]))(generate_scene(12, 1, 2)))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.albedo, b.albedo)
    np.testing.assert_array_equal(a.semantic, b.semantic)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_written_frames_are_reproducible(synth_root, tmp_path) -> None:
    write_dataset(str(tmp_path / "again"), 1, 2, 6, SEED, 320, 240, held_out=0, log=lambda _s: None)
    for name in ("frame-000003.depth.png", "frame-000003.color.png", "frame-000003.pose.txt"):
        a = (synth_root / "seq01" / "seq01_02" / name).read_bytes()
        b = (tmp_path / "again" / "seq01" / "seq01_02" / name).read_bytes()
        assert a == b, name


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_meshes_have_scan_density(seed: int) -> None:
    layout = generate_layout(np.random.default_rng([seed, 1]))
    spec_cls = {p.model.cls for p in layout.placements}
    from scenes.synth.configurations import reference_configuration

    arrays = assemble(layout, reference_configuration(np.random.default_rng(0), layout))
    assert 30_000 <= len(arrays.vertices) <= 150_000
    tri = arrays.vertices[arrays.faces]
    edges = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)
    assert 0.02 <= np.median(edges) <= 0.06
    assert arrays.movable.any() and (~arrays.movable).any()
    assert len(np.unique(arrays.albedo.round(2), axis=0)) > 200  # textured, not flat colours
    assert spec_cls & {"chair", "box", "bin", "bag", "lamp", "plant", "stool", "suitcase", "cushion"}


@pytest.mark.slow
def test_a_hall_is_an_open_plan_floor_of_150_square_metres_or_more(tmp_path) -> None:
    from scenes.synth.configurations import reference_configuration
    from scenes.synth.rooms import HALL_MIN_AREA

    layout = generate_layout(np.random.default_rng([7, 1]), kind="hall")
    room = layout.room
    assert room.width * room.depth >= HALL_MIN_AREA and 3.0 <= room.height <= 4.5
    arrays = assemble(layout, reference_configuration(np.random.default_rng(0), layout))
    assert 30_000 <= len(arrays.vertices) <= 150_000
    # furnished for its floor: more pieces than any room gets
    assert len(layout.placements) > 25
    with pytest.raises(ValueError, match="unknown layout kind"):
        generate_layout(np.random.default_rng(0), kind="cathedral")
    manifest = write_dataset(str(tmp_path / "halls"), 1, 2, 3, 21, 160, 120, held_out=0, log=lambda _s: None,
                             kind="hall")
    assert manifest["kind"] == "hall"
    ds = SyntheticDataset(str(tmp_path / "halls"))
    assert len(ds.frame_names(ds.sequences("val")[0])) == 3


def test_cameras_are_handheld(synth_root) -> None:
    ds = SyntheticDataset(str(synth_root))
    for seq in ds.sequences():
        heights = np.array([ds.load_frame(seq, n).world_from_camera[2, 3] for n in ds.frame_names(seq)])
        assert heights.min() >= 0.99 and heights.max() <= 1.81


def _room(seed: int):
    """A generated room's layout, renderer, a camera and a generator for drawing poses in it."""
    from scenes.synth.writer import random_intrinsics

    spec = generate_scene(3, 1, 1)
    arrays = assemble(spec.layout, spec.configs[0])
    rng = np.random.default_rng(seed)
    return spec.layout, MeshRenderer(arrays.vertices, arrays.faces), random_intrinsics(rng, 160, 120), rng


def test_trajectories_are_smooth_and_see_the_room() -> None:
    from scenes.synth.rooms import occupancy
    from scenes.synth.trajectories import handheld_trajectory

    layout, renderer, intr, rng = _room(0)
    room = layout.room
    poses = handheld_trajectory(rng, (room.width, room.depth), occupancy(layout), 40, renderer, intr)
    assert len(poses) == 40
    eyes = np.array([p[:3, 3] for p in poses])
    steps = np.linalg.norm(np.diff(eyes, axis=0), axis=1)
    assert np.median(steps) < 0.4
    forward = np.array([p[:3, 2] for p in poses])
    turn = np.degrees(np.arccos(np.clip((forward[1:] * forward[:-1]).sum(1), -1, 1)))
    assert np.median(turn) < 20
    pitch = np.degrees(np.arcsin(forward[:, 2]))
    assert pitch.std() > 1.0  # varied pitch
    roll = np.degrees(np.arcsin(np.clip(np.array([p[2, 0] for p in poses]), -1, 1)))
    assert np.abs(roll).max() > 0.5  # and some roll
    for pose in poses[::8]:
        r = renderer.render(pose, intr)
        assert r.valid.mean() > 0.6 and np.median(r.depth[r.valid]) > 0.8


def test_envelope_cameras_go_low_high_pitched_and_rolled() -> None:
    """--cameras envelope: independent poses anywhere in the room, each still seeing it."""
    from scenes.synth.rooms import occupancy
    from scenes.synth.trajectories import envelope_poses

    layout, renderer, intr, rng = _room(1)
    room = layout.room
    poses = envelope_poses(rng, room.height, occupancy(layout), 40, renderer, intr)
    assert len(poses) == 40
    heights = np.array([p[2, 3] for p in poses])
    assert heights.min() < 0.8 and heights.max() > 1.9 and heights.max() < room.height
    pitch = np.degrees(np.arcsin(np.array([p[2, 2] for p in poses])))
    roll = np.degrees(np.arcsin(np.clip(np.array([p[2, 0] for p in poses]), -1, 1)))
    assert np.abs(pitch).max() > 35 and np.abs(roll).max() > 30
    for pose in poses[::8]:
        assert renderer.render(pose, intr).valid.mean() > 0.6


def test_resume_skips_finished_sequences(synth_root) -> None:
    marker = synth_root / "seq01" / "seq01_01" / "frame-000000.color.png"
    before = os.stat(marker).st_mtime_ns
    redo = synth_root / "seq02" / "seq02_03"
    (redo / ".complete").unlink()
    (redo / "frame-000005.color.png").unlink()
    write_dataset(str(synth_root), 2, 3, 6, SEED, 320, 240, held_out=1, log=lambda _s: None)
    assert os.stat(marker).st_mtime_ns == before
    assert (redo / ".complete").exists() and (redo / "frame-000005.color.png").exists()


def test_densified_walks_between_key_poses():
    from core.geometry import rotation_error_deg
    from scenes.synth.trajectories import camera_pose, densified

    a = camera_pose(np.array([0.0, 0.0, 1.5]), 0.0, 0.0, 0.0)
    b = camera_pose(np.array([0.84, 0.0, 1.5]), np.radians(24), 0.0, 0.0)
    path = densified([a, b], 12)
    assert len(path) == 13
    np.testing.assert_allclose(path[0], a) and np.testing.assert_allclose(path[-1], b, atol=1e-9)
    steps = [np.linalg.norm(p[:3, 3] - q[:3, 3]) for p, q in zip(path, path[1:], strict=False)]
    turns = [rotation_error_deg(p[:3, :3], q[:3, :3]) for p, q in zip(path, path[1:], strict=False)]
    np.testing.assert_allclose(steps, 0.07, atol=1e-9)
    np.testing.assert_allclose(turns, 2.0, atol=1e-6)
    assert all(np.allclose(p[:3, :3] @ p[:3, :3].T, np.eye(3)) for p in path)


SUITE_SEEDS = (5, 6, 8)  # two to four rooms each


@functools.cache
def _suite(seed: int):
    """A suite's layout and its configurations 01 and 02 (shared by the tests below)."""
    from scenes.synth.configurations import changed_configuration, reference_configuration

    layout = generate_layout(np.random.default_rng([seed, 1]), kind="suite")
    ref = reference_configuration(np.random.default_rng([seed, 2]), layout)
    return layout, [ref, changed_configuration(np.random.default_rng([seed, 3]), layout, ref, 2, 2000)]


def _rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether convex quadrilaterals a, b (4, 2 corners in order) overlap (separating axes)."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() + 1e-9 or pb.max() <= pa.min() + 1e-9:
                return False
    return True


def _corners(center: np.ndarray, yaw: float, half: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    return local @ np.array([[c, s], [-s, c]]) + center


@pytest.mark.parametrize("seed", SUITE_SEEDS)
def test_a_suite_is_two_to_four_rooms_split_by_partitions(seed: int) -> None:
    from scenes.synth.rooms import MIN_ROOM_SIDE, PARTITION_THICKNESS, SUITE_AREA

    layout, configs = _suite(seed)
    room = layout.room
    assert SUITE_AREA[0] - 1e-6 <= room.width * room.depth <= SUITE_AREA[1] + 1e-6 and 2.4 <= room.height <= 3.0
    assert 1 <= len(room.partitions) <= 3 and len(room.zones) == len(room.partitions) + 1
    for zone in room.zones:
        assert np.all(zone.hi - zone.lo >= MIN_ROOM_SIDE - 1e-9)
        assert np.all(zone.lo >= 0) and zone.hi[0] <= room.width and zone.hi[1] <= room.depth
    # the rooms and the partitions' floor plans tile the rectangle
    plans = [p.footprint() for p in room.partitions]
    covered = sum(z.area for z in room.zones) + sum(float(np.prod(hi - lo)) for lo, hi in plans)
    assert covered == pytest.approx(room.width * room.depth, rel=1e-9)
    for p in room.partitions:
        lo, hi = p.footprint()
        assert min(hi - lo) == pytest.approx(PARTITION_THICKNESS)
        assert 0.8 <= p.door_hi - p.door_lo <= 1.0 and 2.0 <= p.door_height <= 2.1 < room.height
        assert p.lo + 0.3 <= p.door_lo and p.door_hi <= p.hi - 0.3
    assert 30_000 <= len(assemble(layout, configs[0]).vertices) <= 150_000


def _rays_across(scene: o3d.t.geometry.RaycastingScene, room, p, positions, heights, start: float) -> np.ndarray:
    """Hit distances of rays across partition p, from `start` metres before its centre line at
    along-positions x heights (leaving out rays that would start inside a wall at a T)."""
    n, along = p.axis, 1 - p.axis
    rays = []
    for a in positions:
        for z in heights:
            origin = np.zeros(3)
            origin[along], origin[n], origin[2] = a, p.at - start, z
            if not any(np.all((origin[:2] >= lo - 0.01) & (origin[:2] <= hi + 0.01))
                       for lo, hi in (q.footprint() for q in room.partitions)):
                rays.append(np.concatenate([origin, np.eye(3)[n]]))
    return scene.cast_rays(o3d.core.Tensor(np.array(rays, dtype=np.float32)))["t_hit"].numpy()


def test_suite_doorways_are_open_and_partitions_solid() -> None:
    for seed in SUITE_SEEDS:
        layout, configs = _suite(seed)
        room = layout.room
        for config in configs:
            arrays = assemble(layout, config)
            everything = o3d.t.geometry.RaycastingScene()
            everything.add_triangles(o3d.core.Tensor(arrays.vertices), o3d.core.Tensor(arrays.faces.astype(np.uint32)))
            shell_faces = arrays.faces[np.all(arrays.object_id[arrays.faces] < 0, axis=1)]
            shell = o3d.t.geometry.RaycastingScene()
            shell.add_triangles(o3d.core.Tensor(arrays.vertices), o3d.core.Tensor(shell_faces.astype(np.uint32)))
            for p in room.partitions:
                # through the doorway from 0.4 m before it to 0.4 m past it, nothing is in the way
                through = _rays_across(everything, room, p, np.linspace(p.door_lo + 0.02, p.door_hi - 0.02, 8),
                                       np.linspace(0.03, p.door_height - 0.03, 8), 0.4)
                assert through.min() > 0.8, f"seed {seed}: something in a doorway at {through.min():.2f} m"
                # beside it and over it, the wall's face (the shell's) is 0.3 - thickness / 2 m from the rays'
                # start, or a poster hanging 6 mm off it
                full = np.linspace(0.05, room.height - 0.05, 5)
                solid = np.concatenate([
                    _rays_across(shell, room, p, np.linspace(p.lo + 0.05, p.door_lo - 0.05, 4), full, 0.3),
                    _rays_across(shell, room, p, np.linspace(p.door_hi + 0.05, p.hi - 0.05, 4), full, 0.3),
                    _rays_across(shell, room, p, np.linspace(p.door_lo + 0.05, p.door_hi - 0.05, 4),
                                 np.linspace(p.door_height + 0.03, room.height - 0.03, 3), 0.3)])
                assert np.all((solid >= 0.243) & (solid <= 0.251)), f"seed {seed}: {solid.min()}..{solid.max()}"


def test_suite_furniture_stays_off_partitions_and_furnishes_every_room() -> None:
    for seed in SUITE_SEEDS:
        layout, configs = _suite(seed)
        room = layout.room
        for config in configs:
            floor = [p for p in config.placements if p.support is None]
            for pl in floor:
                corners = _corners(pl.position[:2], pl.yaw, pl.model.half_extent)
                assert np.all(corners >= -1e-9) and np.all(corners <= [room.width + 1e-9, room.depth + 1e-9])
                for part in room.partitions:
                    lo, hi = part.footprint()  # the doorway included: nothing stands in one
                    box = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
                    assert not _rects_overlap(corners, box), f"seed {seed}: a {pl.model.cls} in a partition"
                assert sum(z.contains(pl.position[None])[0] for z in room.zones) == 1
        for zone in room.zones:
            inside = [p for p in layout.placements if zone.contains(p.position[None])[0]]
            assert any(not p.model.movable for p in inside) and any(p.model.movable for p in inside)
            # furnished for its own floor, as a room of that size is
            assert len(inside) >= 5


def test_suite_rooms_have_their_own_floors_and_walls() -> None:
    for seed in SUITE_SEEDS:
        room = _suite(seed)[0].room
        looks = [(z.floor_texture, z.wall_texture) for z in room.zones]
        for i in range(len(looks)):
            for j in range(i):
                for a, b in zip(looks[i], looks[j], strict=True):
                    assert a is not None and b is not None
                    assert a.seed != b.seed or not np.array_equal(a.colors, b.colors)
        # each room's floor quad is drawn in its own texture
        floors = [part for cls, part in room.shell if cls == "floor"]
        for zone in room.zones:
            mine = [part for part in floors if np.allclose(part.vertices.min(0)[:2], zone.lo)
                    and np.allclose(part.vertices.max(0)[:2], zone.hi)]
            assert len(mine) == 1
            np.testing.assert_allclose(mine[0].albedo, zone.floor_texture(mine[0].uv), atol=1e-6)


def test_suite_walkable_floor_joins_every_room_through_its_doorways() -> None:
    from scenes.synth.rooms import CELL, occupancy
    from scenes.synth.trajectories import _walkable

    for seed in SUITE_SEEDS:
        layout, configs = _suite(seed)
        room = layout.room
        centres = (np.stack(np.meshgrid(np.arange(room.shape[0]), np.arange(room.shape[1]), indexing="ij"), -1)
                   + 0.5) * CELL
        for config in configs:
            occ = occupancy(layout, config.placements)
            for p in room.partitions:  # the walls are in the grid, their doorways are not
                for lo, hi in p.solids(room.height)[:2]:
                    under = np.all((centres >= lo[:2]) & (centres <= hi[:2]), axis=-1)
                    assert under.any() and occ[under].all()
                lo, hi = p.doorway()
                opening = np.all((centres > lo[:2]) & (centres < hi[:2]), axis=-1)
                assert opening.any() and not occ[opening].any()
            # the floor camera paths walk (`handheld_trajectory`) reaches every room
            region, _ = _walkable(occ)
            cells = (np.argwhere(region) + 0.5) * CELL
            for zone in room.zones:
                assert zone.contains(cells).sum() * CELL ** 2 >= 1.0, f"seed {seed}: a room the camera cannot reach"


def test_suite_camera_paths_go_through_doorways() -> None:
    from scenes.synth.rooms import occupancy
    from scenes.synth.trajectories import handheld_trajectory, interest_points
    from scenes.synth.writer import VIEW_CHECKS, random_intrinsics

    layout, configs = _suite(6)
    room = layout.room
    arrays = assemble(layout, configs[0])
    renderer = MeshRenderer(arrays.vertices, arrays.faces)
    rng = np.random.default_rng(0)
    intr = random_intrinsics(rng, 160, 120)
    poses = handheld_trajectory(rng, (room.width, room.depth), occupancy(layout), 40, renderer, intr,
                                VIEW_CHECKS["suite"], targets=interest_points(configs[0].placements))
    eyes = np.array([p[:3, 3] for p in poses])
    in_rooms = np.array([z.contains(eyes) for z in room.zones])  # (rooms, frames)
    assert in_rooms.any(axis=1).sum() >= 2
    for part in room.partitions:  # no eye inside a wall
        for lo, hi in part.solids(room.height):
            assert not np.any(np.all((eyes >= lo - 0.1) & (eyes <= hi + 0.1), axis=1))


@pytest.mark.slow
def test_reloc_synth_writes_suites(tmp_path) -> None:
    from service.cli import main

    root = tmp_path / "suites"
    assert main(["synth", "--out", str(root), "--kind", "suite", "--scenes", "1", "--configs", "2", "--frames", "12",
                 "--seed", "23", "--width", "160", "--height", "120", "--held-out", "0"]) == 0
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["kind"] == "suite"
    scene = json.loads((root / "seq01" / "scene.json").read_text())
    assert 2 <= scene["room"]["rooms"] <= 4
    room = generate_scene(23, 1, 2, "suite").layout.room
    ds = SyntheticDataset(str(root))
    eyes = np.array([ds.load_frame(seq, name).world_from_camera[:3, 3]
                     for seq in ds.sequences() for name in ds.frame_names(seq)])
    assert len(eyes) == 24
    assert sum(bool(z.contains(eyes).any()) for z in room.zones) >= 2
