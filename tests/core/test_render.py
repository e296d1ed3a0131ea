"""core.render.MeshRenderer: z-depth (not ray length), barycentric colours, ids, normals."""
from __future__ import annotations

import numpy as np
import pytest

from core.geometry import Intrinsics, backproject_depth, look_at, transform_points
from core.render import MeshRenderer


def _wall(z: float = 2.0, half: float = 3.0, n: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """A square grid in the plane z = const facing -z, (n+1)^2 vertices."""
    s = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(s, s, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a, b, c, d = (i * (n + 1) + j), ((i + 1) * (n + 1) + j), ((i + 1) * (n + 1) + j + 1), (i * (n + 1) + j + 1)
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return v, f


INTR = Intrinsics(300.0, 310.0, 161.0, 118.0, 320, 240)


def test_depth_is_z_not_ray_length() -> None:
    v, f = _wall(2.0)
    out = MeshRenderer(v, f).render(np.eye(4), INTR)
    assert out.depth.shape == (240, 320) and out.depth.dtype == np.float32
    assert out.valid.all()
    np.testing.assert_allclose(out.depth, 2.0, atol=1e-5)  # corners too: ray length would be ~2.4 there


def test_backprojected_points_lie_on_the_mesh_for_a_tilted_camera() -> None:
    v, f = _wall(3.0, half=8.0)
    pose = look_at(np.array([0.3, -0.2, 0.0]), np.array([1.0, 0.5, 3.0]), np.array([0.0, -1.0, 0.0]))
    out = MeshRenderer(v, f).render(pose, INTR)
    pts, valid = backproject_depth(out.depth, INTR)
    world = transform_points(pose, pts.astype(np.float64))
    assert valid.mean() > 0.99
    np.testing.assert_allclose(world[:, 2], 3.0, atol=1e-4)


def test_colors_interpolate_and_ids_point_at_hit_geometry() -> None:
    v, f = _wall(2.0)
    colors = np.zeros((len(v), 3), np.uint8)
    colors[:, 0] = np.clip((v[:, 0] + 3.0) / 6.0 * 255, 0, 255)  # red ramps along x
    r = MeshRenderer(v, f, colors).render(np.eye(4), INTR)
    pts, _ = backproject_depth(r.depth, INTR)
    expected = np.clip((pts[:, 0] + 3.0) / 6.0 * 255, 0, 255).reshape(240, 320)
    assert np.abs(r.color[..., 0].astype(float) - expected).max() <= 1.5  # barycentric, not nearest-vertex
    assert (r.triangle >= 0).all() and (r.triangle < len(f)).all()
    corner = f[r.triangle]  # (H, W, 3) vertex ids of each hit triangle
    assert (corner == r.vertex[..., None]).any(-1).all()
    np.testing.assert_allclose(np.abs(r.normal[..., 2]), 1.0, atol=1e-5)
    np.testing.assert_allclose(r.barycentric.sum(-1), 1.0, atol=1e-5)


def test_misses_are_marked() -> None:
    v, f = _wall(2.0, half=0.3)
    r = MeshRenderer(v, f, np.full((len(v), 3), 200, np.uint8)).render(np.eye(4), INTR)
    miss = ~r.valid
    assert 0.3 < miss.mean() < 0.95
    assert (r.depth[miss] == 0).all() and (r.vertex[miss] == -1).all() and (r.triangle[miss] == -1).all()
    assert (r.color[miss] == 0).all() and (r.normal[miss] == 0).all()


def test_bad_input_is_rejected() -> None:
    v, f = _wall()
    with pytest.raises(ValueError):
        MeshRenderer(v[:, :2], f)
    with pytest.raises(ValueError):
        MeshRenderer(v, f + len(v))
    with pytest.raises(ValueError):
        MeshRenderer(v, f, np.zeros((3, 3), np.uint8))
