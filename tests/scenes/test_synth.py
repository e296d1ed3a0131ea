"""The synthetic generator: geometry consistency of every frame, real change between
configurations, determinism, realistic meshes, handheld cameras, resumable writing."""
from __future__ import annotations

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
