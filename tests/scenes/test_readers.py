"""Readers: a fake RIO10 folder in the benchmark's layout, the 7-Scenes folder, PLY I/O and
auto-detection."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from scenes import open_dataset
from scenes.plyio import read_ply, write_ply
from scenes.rio10 import RIO10Dataset
from scenes.sevenscenes import SevenScenesDataset

SEVEN = "/work/shared/data/7scenes-redkitchen"


def _grid(n: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.linspace(0.0, 1.0, n + 1)
    xx, yy = np.meshgrid(s, s, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    uv = v[:, :2].copy()
    return v, f, uv


def _write_models(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    folder.mkdir(parents=True)
    v, f, uv = _grid()
    tex = np.zeros((16, 16, 3), np.uint8)
    tex[:, :8] = (220, 20, 20)   # u < 0.5: red
    tex[:, 8:] = (20, 20, 220)   # u >= 0.5: blue
    Image.fromarray(tex).save(folder / "mesh.png")
    (folder / "mesh.mtl").write_text("newmtl material_0\nKd 1 1 1\nmap_Kd mesh.png\n")
    lines = ["mtllib mesh.mtl", "usemtl material_0"]
    lines += [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in v]
    lines += [f"vt {a:.4f} {b:.4f}" for a, b in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    (folder / "mesh.obj").write_text("\n".join(lines) + "\n")
    movable = v[:, 1] > 0.5  # NYU40 5 = chair on one half
    nyu = np.where(movable, 5, 1)
    colors = np.where(movable[:, None], [10, 200, 10], [90, 90, 90])
    header = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
              "property float z", "property uchar red", "property uchar green", "property uchar blue",
              "property ushort objectId", "property ushort NYU40", f"element face {len(f)}",
              "property list uchar int vertex_indices", "end_header"]
    body = [f"{x} {y} {z} {c[0]} {c[1]} {c[2]} {7 if m else 1} {k}"
            for (x, y, z), c, m, k in zip(v, colors, movable, nyu, strict=True)]
    body += [f"3 {a} {b} {c}" for a, b, c in f]
    (folder / "labels.ply").write_text("\n".join(header + body) + "\n")
    return v, movable


def _write_sequence(folder: Path, n: int, with_pose: bool, camera: str = "yaml", depth_size=(540, 960)) -> None:
    folder.mkdir(parents=True)
    if camera == "yaml":
        (folder / "camera.yaml").write_text(
            "camera_intrinsics:\n  height: 960\n  width: 540\n  model: [756.0, 757.0, 270.5, 479.0]\n")
    else:
        (folder / "intrinsics.txt").write_text("756.0 0 270.5\n0 757.0 479.0\n0 0 1\n")
    rng = np.random.default_rng(0)
    for k in range(n):
        stem = folder / f"frame-{k:06d}"
        Image.fromarray(rng.integers(0, 255, (960, 540, 3), dtype=np.uint8)).save(f"{stem}.color.jpg")
        depth = np.full((depth_size[1], depth_size[0]), 1500 + k, np.uint16)
        depth[:10] = 0
        Image.fromarray(depth).save(f"{stem}.rendered.depth.png")
        if with_pose:
            pose = np.eye(4)
            pose[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera y (down) = world -z: z-up world
            pose[:3, 3] = [0.1 * k, 0.2, 1.4]
            np.savetxt(f"{stem}.pose.txt", pose)


@pytest.fixture
def rio_root(tmp_path) -> Path:
    root = tmp_path / "RIO10"
    _write_models(root / "scene01" / "models01" / "seq01_01")
    _write_sequence(root / "scene01" / "seq01" / "seq01_01", 3, True)
    _write_sequence(root / "scene01" / "seq01" / "seq01_02", 2, True, depth_size=(180, 320))
    _write_sequence(root / "scene01" / "seq01" / "seq01_03", 2, False)
    return root


def test_rio10_fake_folder_loads(rio_root) -> None:
    ds = open_dataset(str(rio_root))
    assert isinstance(ds, RIO10Dataset)
    assert [(s.sequence, s.split) for s in ds.sequences()] == [("seq01_01", "train"), ("seq01_02", "val"),
                                                               ("seq01_03", "test")]
    seq = ds.sequences("train")[0]
    names = ds.frame_names(seq)
    assert names == [f"seq01_01/frame-{k:06d}" for k in range(3)]
    frame = ds.load_frame(seq, names[2])
    assert frame.color.shape == (960, 540, 3)  # portrait kept
    assert frame.depth.shape == (960, 540) and frame.depth.dtype == np.float32
    assert frame.depth[0, 0] == 0 and frame.depth[500, 200] == pytest.approx(1.502)
    assert (frame.intrinsics.fx, frame.intrinsics.cy, frame.intrinsics.width) == (756.0, 479.0, 540)
    np.testing.assert_allclose(frame.world_from_camera[:3, 3], [0.2, 0.2, 1.4])
    val = ds.sequences("val")[0]
    f_val = next(ds.frames(val))
    assert f_val.depth.shape == (960, 540) and f_val.depth[500, 200] == pytest.approx(1.5)  # resized
    hidden = ds.sequences("test")[0]
    assert next(ds.frames(hidden)).world_from_camera is None


def test_rio10_mesh_semantics_texture_and_up(rio_root) -> None:
    ds = RIO10Dataset(str(rio_root))
    v = _grid()[0]
    mesh = ds.reference_mesh("seq01")
    assert mesh.vertices.shape == v.shape and len(mesh.faces) == 72
    expect_movable = mesh.vertices[:, 1] > 0.5
    np.testing.assert_array_equal(mesh.movable, expect_movable)
    np.testing.assert_array_equal(ds.dynamic_colors("seq01"), [[10, 200, 10]])
    left = mesh.vertices[:, 0] < 0.4
    right = mesh.vertices[:, 0] > 0.6
    assert (mesh.colors[left, 0] > 150).all() and (mesh.colors[right, 2] > 150).all()  # texture sampled
    np.testing.assert_allclose(mesh.up, [0, 0, 1])
    assert ds.sequence_mesh(ds.sequences("val")[0]) is None  # no model folder for 02


def test_rio10_flat_layout_with_intrinsics_txt(tmp_path) -> None:
    root = tmp_path / "flat"
    _write_models(root / "seq04" / "models" / "seq04_01")
    _write_sequence(root / "seq04" / "seq04_01", 2, True, camera="txt")
    ds = open_dataset(str(root))
    seq = ds.sequences()[0]
    assert seq.scene == "seq04"
    frame = ds.load_frame(seq, ds.frame_names(seq)[0])
    assert (frame.intrinsics.fx, frame.intrinsics.width, frame.intrinsics.height) == (756.0, 540, 960)
    assert len(ds.reference_mesh("seq04").vertices) == 49


@pytest.mark.skipif(not os.path.isdir(SEVEN), reason="7-Scenes folder not present")
def test_sevenscenes_reader() -> None:
    ds = open_dataset(SEVEN)
    assert isinstance(ds, SevenScenesDataset)
    splits = {s.split: s for s in ds.sequences()}
    assert set(splits) == {"train", "val", "test"}
    assert len(ds.frame_names(splits["train"])) == 300 and len(ds.frame_names(splits["test"])) == 300
    assert len(ds.frame_names(splits["val"])) == 30
    frame = ds.load_frame(splits["test"], ds.frame_names(splits["test"])[0])
    assert frame.name == "redkitchen_test/frame-000300"
    assert frame.color.shape == (480, 640, 3) and frame.intrinsics.fx == 585.0
    # the colour camera is another camera: what a client without depth sends with the colour image
    c = frame.color_intrinsics
    assert c is not None and (c.fx, c.fy, c.cx, c.cy, c.width) == (546.0, 546.0, 317.0, 236.0, 640)
    d = frame.depth_from_color
    assert d is not None and np.allclose(d[:3, :3] @ d[:3, :3].T, np.eye(3)) and 0.01 < np.linalg.norm(d[:3, 3]) < 0.06
    r = frame.world_from_camera[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert 0.5 < (frame.depth > 0).mean() and frame.depth.max() < 10
    mesh = ds.reference_mesh("redkitchen")
    assert len(mesh.vertices) == 94_873 and not mesh.movable.any()
    np.testing.assert_allclose(mesh.up, [0, -1, 0])
    assert ds.dynamic_colors("redkitchen").shape == (0, 3)


def test_ply_round_trip(tmp_path) -> None:
    v, f, _ = _grid(3)
    colors = np.arange(len(v) * 3).reshape(-1, 3).astype(np.uint8)
    normals = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    write_ply(str(tmp_path / "m.ply"), v, f, colors, normals)
    m = read_ply(str(tmp_path / "m.ply"))
    np.testing.assert_allclose(m.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.colors, colors)
    np.testing.assert_allclose(m.normals, normals)
    import trimesh  # the file is standard PLY

    t = trimesh.load(str(tmp_path / "m.ply"), process=False)
    assert len(t.vertices) == len(v) and len(t.faces) == len(f)


def test_open_dataset_rejects_unknown_folders(tmp_path) -> None:
    with pytest.raises(ValueError):
        open_dataset(str(tmp_path))
    with pytest.raises(ValueError):
        open_dataset(str(tmp_path / "missing"))
    with pytest.raises(ValueError):
        read_ply(__file__)
