"""The synthetic frame renderer: shading, shadows, sensor model."""
from __future__ import annotations

import numpy as np
import pytest

from core.geometry import Intrinsics, backproject_depth, look_at, transform_points
from core.render import MeshRenderer
from scenes.synth.configurations import Light, Lighting, SceneArrays
from scenes.synth.primitives import box, merge, quad, vertex_normals
from scenes.synth.renderer import FrameRenderer, SensorModel


def _floor_with_block() -> SceneArrays:
    floor = quad(np.array([-3.0, -3.0, 0.0]), np.array([6.0, 0, 0]), np.array([0, 6.0, 0]), 0.1).tinted([0.6, 0.6, 0.6])
    block = [p.tinted([0.6, 0.6, 0.6]) for p in box(np.array([-0.3, -0.3, 0.6]), np.array([0.3, 0.3, 0.7]), 0.1)]
    part = merge([floor] + block)
    n = len(part.vertices)
    v = part.vertices.astype(np.float32)
    return SceneArrays(v, part.faces.astype(np.int32), part.albedo, np.zeros((n, 3), np.uint8), np.zeros(n, bool),
                       np.full(n, -1, np.int32), vertex_normals(part.vertices, part.faces))


INTR = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
QUIET = SensorModel(sigma0=0.0, sigma2=0.0, disparity_step=1e-5, edge_dropout=0.0, grazing_dropout=0.0,
                    max_holes=0, speckle=0.0, color_noise=0.0, vignetting=0.0)


@pytest.mark.parametrize("light", [Light("point", np.array([0.0, 0.0, 2.5]), np.ones(3), 1.0),
                                   Light("directional", np.array([0.0, 0.0, -1.0]), np.ones(3), 1.0)],
                         ids=["point", "directional"])
def test_cast_shadow_darkens_the_floor_under_an_object(light: Light) -> None:
    arrays = _floor_with_block()
    light = Lighting(np.array([0.2, 0.2, 0.2]), [light])
    pose = look_at(np.array([2.5, 0.0, 2.5]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    out = FrameRenderer(arrays, light).render(pose, INTR, QUIET, np.random.default_rng(0))
    lum = out.color.astype(float).mean(-1)
    # floor pixels split by whether they lie under the block
    p, valid = backproject_depth(out.clean.depth, INTR)
    world = transform_points(pose, p.astype(np.float64))
    on_floor = np.abs(world[:, 2]) < 0.01
    under = on_floor & (np.abs(world[:, 0]) < 0.2) & (np.abs(world[:, 1]) < 0.2)
    open_floor = on_floor & (np.hypot(world[:, 0], world[:, 1]) > 0.6) & (np.hypot(world[:, 0], world[:, 1]) < 1.0)
    lum_valid = lum[valid]
    assert under.sum() > 50 and open_floor.sum() > 50
    assert lum_valid[under].mean() < 0.6 * lum_valid[open_floor].mean()


def test_sensor_depth_invalid_out_of_range_and_quantised() -> None:
    arrays = _floor_with_block()
    light = Lighting(np.array([0.5, 0.5, 0.5]), [])
    pose = look_at(np.array([0.0, -6.5, 1.0]), np.array([0.0, 3.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    sensor = SensorModel(disparity_step=0.0028, max_range=4.0, min_range=0.5, max_holes=0, speckle=0.0)
    out = FrameRenderer(arrays, light).render(pose, INTR, sensor, np.random.default_rng(0))
    d, z = out.depth, out.clean.depth
    assert (d[z > 4.0 + 0.2] == 0).all() and (d[(z > 0) & (z < 0.45)] == 0).all()
    levels = 1.0 / (d[d > 0] * 0.0028)
    np.testing.assert_allclose(levels, np.round(levels), atol=1e-3)  # disparity steps
    err = np.abs(d - z)[d > 0]
    assert np.median(err) < 0.02 and (err < sensor.tolerance(z[d > 0])).mean() > 0.99


def _floor_brightness(lighting: Lighting) -> tuple[np.ndarray, np.ndarray]:
    """Mean colour of the open floor at x < -0.6 and at x > 0.6, seen from above."""
    pose = look_at(np.array([0.0, -2.0, 3.0]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    out = FrameRenderer(_floor_with_block(), lighting).render(pose, INTR, QUIET, np.random.default_rng(0))
    p, valid = backproject_depth(out.clean.depth, INTR)
    world = transform_points(pose, p.astype(np.float64))
    rgb = out.color[valid].astype(float)
    floor = np.abs(world[:, 2]) < 0.01
    left, right = floor & (world[:, 0] < -0.6), floor & (world[:, 0] > 0.6)
    assert left.sum() > 100 and right.sum() > 100
    return rgb[left].mean(0), rgb[right].mean(0)


def test_shading_follows_light_position_colour_and_intensity() -> None:
    ambient = np.array([0.2, 0.2, 0.2])
    on_left = _floor_brightness(Lighting(ambient, [Light("point", np.array([-2.0, 0.0, 1.0]), np.ones(3), 1.0)]))
    on_right = _floor_brightness(Lighting(ambient, [Light("point", np.array([2.0, 0.0, 1.0]), np.ones(3), 1.0)]))
    assert on_left[0].mean() > 1.3 * on_left[1].mean() and on_right[1].mean() > 1.3 * on_right[0].mean()
    reddish = np.array([1.0, 0.4, 0.4])
    red = _floor_brightness(Lighting(ambient, [Light("point", np.array([2.0, 0.0, 1.0]), reddish, 1.0)]))
    assert red[1][0] > 1.5 * red[1][1] and abs(on_right[1][0] - on_right[1][1]) < 3
    # auto-exposure keeps the mean; a stronger light over the same ambient raises the contrast
    strong = _floor_brightness(Lighting(ambient, [Light("point", np.array([2.0, 0.0, 1.0]), np.ones(3), 3.0)]))
    assert strong[1].mean() / strong[0].mean() > 1.15 * on_right[1].mean() / on_right[0].mean()


def test_clean_render_is_the_mesh_render() -> None:
    arrays = _floor_with_block()
    albedo8 = (np.clip(arrays.albedo, 0, 1) * 255 + 0.5).astype(np.uint8)
    pose = look_at(np.array([0.0, -2.5, 0.8]), np.array([0.0, 3.0, 0.6]), np.array([0.0, 0.0, 1.0]))  # sees the sky
    lighting = Lighting(np.array([0.5, 0.5, 0.5]), [])
    clean = FrameRenderer(arrays, lighting).render(pose, INTR, QUIET, np.random.default_rng(0)).clean
    ref = MeshRenderer(arrays.vertices, arrays.faces, albedo8).render(pose, INTR, with_vertex=False)
    assert 0.05 < (~ref.valid).mean() < 0.95
    for name in ("depth", "triangle", "normal", "vertex", "barycentric"):
        np.testing.assert_array_equal(getattr(clean, name), getattr(ref, name), err_msg=name)
    assert np.abs(clean.color.astype(int) - ref.color).max() <= 1


def test_frames_are_deterministic_for_a_given_rng() -> None:
    arrays = _floor_with_block()
    lighting = Lighting(np.array([0.3, 0.3, 0.3]), [Light("point", np.array([0.5, 0.5, 2.0]), np.ones(3), 0.8)])
    pose = look_at(np.array([2.0, -1.5, 1.8]), np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, 1.0]))
    sensor = SensorModel.random(np.random.default_rng(4))
    sensor.blur_sigma, sensor.shadow_baseline = 0.8, 0.06
    a, b = (FrameRenderer(arrays, lighting).render(pose, INTR, sensor, np.random.default_rng(9)) for _ in range(2))
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_array_equal(a.depth, b.depth)
    c = FrameRenderer(arrays, lighting).render(pose, INTR, sensor, np.random.default_rng(10))
    assert not np.array_equal(a.color, c.color) and not np.array_equal(a.depth, c.depth)
