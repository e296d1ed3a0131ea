from __future__ import annotations

import numpy as np
import pytest

from core.geometry import Intrinsics, backproject_pixels, project, transform_points
from methods.paper.preprocess import DEFAULT_NORMALISATION, prepare_frame


def test_landscape_resize_and_intrinsics():
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    color = np.zeros((480, 640, 3), np.uint8)
    color[:, 320:] = 255
    depth = np.full((480, 640), 2.0, np.float32)
    depth[0, 0] = np.nan
    nf = prepare_frame(color, depth, intr)
    assert nf.rgbd.shape == (1, 4, 288, 512) and nf.rgbd.dtype == np.float32
    assert nf.depth.shape == (288, 512) and not nf.rotated
    np.testing.assert_allclose(nf.camera_from_net, np.eye(4))
    assert nf.intrinsics.width == 512 and np.isclose(nf.intrinsics.fx, 400.0) and np.isclose(nf.intrinsics.fy, 300.0)
    assert nf.depth[0, 0] == 0.0 and np.all(np.isfinite(nf.rgbd))
    d = nf.rgbd[0, 3, 100, 100] * DEFAULT_NORMALISATION.depth_std + DEFAULT_NORMALISATION.depth_mean
    assert np.isclose(d, 2.0, atol=1e-5)


def test_portrait_is_rotated_and_mapped_back():
    intr = Intrinsics(450.0, 460.0, 230.0, 330.0, 480, 640)
    color = np.zeros((640, 480, 3), np.uint8)
    nf = prepare_frame(color, np.full((640, 480), 1.5, np.float32), intr)
    assert nf.rotated and nf.rgbd.shape == (1, 4, 288, 512)
    # A net-image pixel lifted with its depth and mapped by camera_from_net projects, in the
    # original camera, to the same scene point.
    uv_net = np.array([[100.0, 50.0]])
    p_net = backproject_pixels(uv_net, np.array([1.5]), nf.intrinsics)
    p_cam = transform_points(nf.camera_from_net, p_net)
    uv, z = project(p_cam, intr)
    assert np.isclose(z[0], 1.5)
    # portrait (u, v) went to (H - v, u) before scaling by 512/640, 288/480
    np.testing.assert_allclose([(640 - uv[0, 1]) * 512 / 640, uv[0, 0] * 288 / 480], uv_net[0], atol=1e-6)


def test_bad_inputs_raise():
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    with pytest.raises(ValueError):
        prepare_frame(np.zeros((480, 640, 3), np.uint8), np.zeros((240, 320), np.float32), intr)
    with pytest.raises(ValueError):
        prepare_frame(np.zeros((480, 640), np.uint8), np.zeros((480, 640), np.float32), intr)
    with pytest.raises(ValueError):
        prepare_frame(np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32),
                      Intrinsics(-1.0, 500.0, 320.0, 240.0, 640, 480))


def test_network_input_is_the_per_pixel_formula():
    """The colour tables and the depth test after resizing give exactly what converting every
    pixel would: (v / 255 - mean) / std in float32, invalid depth (NaN, inf, <= 0, beyond
    max_depth) as 0 m."""
    from PIL import Image

    rng = np.random.default_rng(3)
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    depth = rng.uniform(-1.0, 12.0, (480, 640)).astype(np.float32)
    depth[rng.random((480, 640)) < 0.05] = np.nan
    depth[rng.random((480, 640)) < 0.05] = np.inf
    norm = DEFAULT_NORMALISATION
    nf = prepare_frame(color, depth, intr, norm)

    small = np.asarray(Image.fromarray(color).resize((512, 288), Image.BILINEAR)).astype(np.float32) / 255.0
    rows = np.minimum(((np.arange(288) + 0.5) * 480 / 288).astype(np.int64), 479)
    cols = np.minimum(((np.arange(512) + 0.5) * 640 / 512).astype(np.int64), 639)
    d = depth[rows[:, None], cols[None, :]]
    d = np.where(np.isfinite(d) & (d > 0) & (d <= norm.max_depth), d, 0.0).astype(np.float32)
    expected = np.stack([(small[..., c] - norm.rgb_mean[c]) / norm.rgb_std[c] for c in range(3)]
                        + [(d - norm.depth_mean) / norm.depth_std])
    assert np.array_equal(nf.rgbd[0].view(np.uint32), expected.astype(np.float32).view(np.uint32))
    assert np.array_equal(nf.depth, d) and nf.depth.min() == 0.0 and nf.depth.max() <= norm.max_depth
