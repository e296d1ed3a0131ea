from __future__ import annotations

import numpy as np
from tiny_scene import INTR, TinyDataset

from core.geometry import NET_HEIGHT, NET_WIDTH, Intrinsics, look_at, pixel_of_cell
from methods.paper.preprocess import prepare_frame
from models.train.labels import frame_labels
from scenes.dataset import SequenceRef


def _frame(ds, seq, pose):
    mesh = ds.sequence_mesh(seq)
    from core.render import MeshRenderer
    r = MeshRenderer(mesh.vertices, mesh.faces, mesh.colors).render(pose, INTR)
    return prepare_frame(r.color, r.depth.astype(np.float32), INTR)


def test_moved_object_vertices_become_negatives():
    ds = TinyDataset(1)
    ref = ds.reference_mesh("tiny")
    pose = look_at(np.array([0.8, 0.5, 1.2]), np.array([-1.0, -0.5, 0.3]), np.array([0.0, 0.0, 1.0]))
    same = frame_labels(ref.vertices, pose, _frame(ds, SequenceRef("tiny", "tiny_01", "train"), pose))
    moved = frame_labels(ref.vertices, pose, _frame(ds, SequenceRef("tiny", "tiny_02", "val"), pose))
    assert ref.movable[same.vertex].sum() > 10          # the box is seen where it was
    # once it moved, none of its vertices off the floor pass (its base lies on the floor,
    # where the frame's depth legitimately agrees)
    lifted = ref.movable & (ref.vertices[:, 2] > 0.05)
    assert lifted[same.vertex].sum() > 10
    assert lifted[moved.vertex].sum() == 0
    static_same = set(same.vertex[~ref.movable[same.vertex]])
    static_moved = set(moved.vertex[~ref.movable[moved.vertex]])
    assert len(static_moved & static_same) > 0.5 * len(static_same)


def test_labels_agree_with_geometry():
    # One vertex straight ahead on a wall at 2 m, a flat depth map: it projects to the centre.
    intr = Intrinsics(400.0, 400.0, 320.0, 240.0, 640, 480)
    verts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0], [10.0, 0.0, 2.0], [0.0, 0.0, -2.0]])
    depth = np.full((480, 640), 2.0, np.float32)
    nf = prepare_frame(np.zeros((480, 640, 3), np.uint8), depth, intr)
    lab = frame_labels(verts, np.eye(4), nf)
    assert lab.vertex.tolist() == [0]                   # 1: fails the depth test; 2: outside; 3: behind
    np.testing.assert_allclose(lab.uv[0], [NET_WIDTH / 2, NET_HEIGHT / 2], atol=1e-3)
    assert lab.cells[0, 0] == 0 and lab.cells[0, 1] == 1  # right half (u = 256 is the right cell)
    uv = pixel_of_cell(lab.cells[:, 6], lab.offset.astype(np.float64))
    np.testing.assert_allclose(uv, lab.uv, atol=1e-3)


def test_portrait_frame_labels_match_rotation():
    intr = Intrinsics(400.0, 400.0, 240.0, 320.0, 480, 640)   # portrait
    verts = np.array([[0.3, -0.2, 2.0]])
    nf = prepare_frame(np.zeros((640, 480, 3), np.uint8), np.full((640, 480), 2.0, np.float32), intr)
    lab = frame_labels(verts, np.eye(4), nf)
    assert nf.rotated and lab.vertex.tolist() == [0]
    # portrait pixel (u, v) -> rotated (H - v, u), then scaled into the net image
    u, v = 400 * 0.3 / 2 + 240, 400 * -0.2 / 2 + 320
    expect = np.array([(640 - v) * NET_WIDTH / 640, u * NET_HEIGHT / 480])
    np.testing.assert_allclose(lab.uv[0], expect, atol=1e-3)
