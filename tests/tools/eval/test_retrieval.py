from __future__ import annotations

import os

import numpy as np
import pytest
from eval_fixtures import INTR, room

from core.geometry import look_at
from core.icp import IcpTarget
from core.render import MeshRenderer
from tools.eval.metrics import pose_errors
from tools.eval.retrieval import RetrievalBaseline, RetrievalConfig, thumbnails

SMALL = RetrievalConfig(positions=25, yaws=8, pitches_deg=(-20.0, 0.0))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    mesh = room()
    target = IcpTarget.from_mesh(mesh.vertices, mesh.faces, ~mesh.movable)
    cache = str(tmp_path_factory.mktemp("cache"))
    base = RetrievalBaseline(SMALL, cache_dir=cache)
    base.prepare(mesh.vertices, mesh.faces, mesh.colors, mesh.up, INTR, target)
    return mesh, target, cache, base


def test_database_views_stand_in_the_room_at_head_height(built):
    mesh, _, _, base = built
    assert 50 <= len(base.poses) <= 25 * 8 * 2
    eyes = base.poses[:, :3, 3]
    assert np.all((eyes[:, :2] > 0.0) & (eyes[:, :2] < [5.0, 4.0]))
    floor = np.percentile(mesh.vertices[:, 2], 1)
    assert np.all((eyes[:, 2] >= floor + 0.8 - 1e-6) & (eyes[:, 2] <= floor + 1.8 + 1e-6))
    assert base.colors.shape == (len(base.poses), 24 * 32 * 3) and base.depths.shape == (len(base.poses), 24 * 32)


def test_cache_is_reused(built, monkeypatch):
    mesh, target, cache, base = built
    assert len([f for f in os.listdir(cache) if f.startswith("retrieval-")]) == 1
    again = RetrievalBaseline(SMALL, cache_dir=cache)
    monkeypatch.setattr("tools.eval.retrieval.virtual_poses", lambda *_a, **_k: pytest.fail("re-rendered"))
    again.prepare(mesh.vertices, mesh.faces, mesh.colors, mesh.up, INTR, target)
    np.testing.assert_array_equal(again.poses, base.poses)


def test_a_database_view_retrieves_itself_and_localises(built):
    mesh, _, _, base = built
    renderer = MeshRenderer(mesh.vertices, mesh.faces, mesh.colors)
    i = len(base.poses) // 3
    view = renderer.render(base.poses[i], INTR)
    assert base.nearest(view.color, view.depth, 3)[0] == i

def test_localises_a_view_between_database_poses(built):
    mesh, _, _, base = built
    renderer = MeshRenderer(mesh.vertices, mesh.faces, mesh.colors)
    # Towards the room's corner with the cabinet: enough structure for depth-only ICP (a view
    # of a bare wall slides along it, whatever the initial pose).
    query_pose = look_at(np.array([2.6, 1.9, 1.45]), np.array([4.6, 3.6, 0.6]), np.array([0.0, 0.0, 1.0]))
    q = renderer.render(query_pose, INTR)
    out = base.localize(q.color, q.depth, INTR, np.random.default_rng(0))
    t, r = pose_errors(out["world_from_camera"], query_pose)
    assert t < 0.02 and r < 1.0 and out["confidence"] > 0.8


def test_thumbnails_shapes_and_invalid_depth():
    color = np.full((48, 64, 3), 100, np.uint8)
    depth = np.zeros((48, 64), np.float32)
    depth[:, :32] = 2.0
    c, d = thumbnails(color, depth, 32, 24)
    assert c.shape == (24, 32, 3) and d.shape == (24, 32)
    assert np.allclose(d[:, :16], 2.0) and np.all(d[:, 16:] == 0.0)
