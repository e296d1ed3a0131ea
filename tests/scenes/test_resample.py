"""scenes.resample: a SceneMesh at another vertex count, attributes from the nearest source
vertex, cached on disk by its source's name."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from core.mesh import SceneMesh
from scenes import resample
from scenes.resample import resample_mesh


def _two_boxes() -> SceneMesh:
    """A red static box at the origin and a blue movable one 3 m away, 1,538 vertices each."""
    parts = []
    for x in (0.0, 3.0):
        box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
        box.translate((x, 0.0, 0.0))
        parts.append(box.subdivide_midpoint(4))
    mesh = parts[0] + parts[1]
    v = np.asarray(mesh.vertices, np.float32)
    right = v[:, 0] > 2.0
    colors = np.where(right[:, None], [0, 0, 255], [255, 0, 0]).astype(np.uint8)
    return SceneMesh(v, np.asarray(mesh.triangles, np.int32), colors, colors.copy(), right, np.array([0.0, 0.0, 1.0]))


def test_decimation_keeps_the_count_and_the_attributes_of_each_part(tmp_path, monkeypatch):
    monkeypatch.setattr(resample, "cache_dir", lambda: tmp_path)
    mesh = _two_boxes()
    out = resample_mesh(mesh, 600)
    assert abs(len(out.vertices) - 600) <= 0.05 * 600 and len(out.vertices) < len(mesh.vertices)
    assert out.faces.max() < len(out.vertices)
    right = out.vertices[:, 0] > 2.0
    assert right.any() and (~right).any()
    assert np.array_equal(out.movable, right)                       # the flag follows the part
    assert (out.colors[right] == [0, 0, 255]).all() and (out.colors[~right] == [255, 0, 0]).all()
    # still the same two boxes: every vertex lies on a source box's surface
    lo, hi = np.where(right[:, None], [3.0, 0, 0], 0.0), np.where(right[:, None], [4.0, 1, 1], 1.0)
    assert (out.vertices >= lo - 1e-3).all() and (out.vertices <= hi + 1e-3).all()
    assert not list(tmp_path.iterdir())                             # no cache_key: nothing written


def test_upsampling_subdivides_first(tmp_path, monkeypatch):
    monkeypatch.setattr(resample, "cache_dir", lambda: tmp_path)
    mesh = _two_boxes()
    out = resample_mesh(mesh, 8000)
    assert abs(len(out.vertices) - 8000) <= 0.05 * 8000


def test_cached_by_source_name_and_size(tmp_path, monkeypatch):
    monkeypatch.setattr(resample, "cache_dir", lambda: tmp_path)
    mesh = _two_boxes()
    first = resample_mesh(mesh, 600, cache_key="boxes")
    files = sorted(tmp_path.glob("mesh-*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp*"))
    # the cached file is what a second call returns: poison it and see it come back
    with np.load(files[0]) as z:
        arrays = dict(z)
    arrays["colors"] = np.zeros_like(arrays["colors"])
    np.savez(files[0], **arrays)
    again = resample_mesh(mesh, 600, cache_key="boxes")
    assert np.array_equal(again.vertices, first.vertices) and not again.colors.any()
    resample_mesh(mesh, 700, cache_key="boxes")                      # another size: another entry
    resample_mesh(mesh, 600, cache_key="other")                      # another source: another entry
    assert len(list(tmp_path.glob("mesh-*.npz"))) == 3
