"""'colour''s photometric alignment: on the sample scene's mesh, a frame rendered at a known
pose (and then shaded, as a changed light would) is aligned back to it from a few centimetres
off; where the render has no texture, or the alignment slides too far, nothing is taken."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry import Intrinsics, rotation_error_deg
from core.render import MeshRenderer
from methods.colour.photometric import PhotometricConfig, align, box_down, level_intrinsics, normalised
from scenes import open_dataset

SAMPLE = "scenes/sample"


@pytest.fixture(scope="module")
def sample():
    ds = open_dataset(SAMPLE)
    mesh = ds.reference_mesh("sample")
    frames = list(ds.frames(ds.sequences()[0]))
    return mesh, MeshRenderer(mesh.vertices, mesh.faces, mesh.colors), frames


def _moved(pose: np.ndarray, metres: float, degrees: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = np.eye(4)
    t, w = rng.normal(size=3), rng.normal(size=3)
    d[:3, 3] = t / np.linalg.norm(t) * metres
    d[:3, :3] = Rotation.from_rotvec(w / np.linalg.norm(w) * np.radians(degrees)).as_matrix()
    out: np.ndarray = pose @ d
    return out


def _shaded(color: np.ndarray) -> np.ndarray:
    """Brighter to the right and darker overall: a light the scan did not see."""
    h, w = color.shape[:2]
    gain = np.linspace(0.6, 1.1, w, dtype=np.float32)[None, :, None]
    out: np.ndarray = np.clip(color.astype(np.float32) * gain + 10, 0, 255).astype(np.uint8)
    return out


def test_a_rendered_frame_is_aligned_back_to_its_pose(sample):
    _, renderer, frames = sample
    cfg = PhotometricConfig()
    errors = []
    for i, f in enumerate(frames[:6]):
        intr = f.intrinsics
        image = _shaded(renderer.render(f.world_from_camera, intr, with_vertex=False).color)
        start = _moved(f.world_from_camera, 0.03, 1.0, i)
        out = align(image, intr, start, renderer, cfg)
        assert out is not None
        errors.append((np.linalg.norm(out.world_from_camera[:3, 3] - f.world_from_camera[:3, 3]),
                       rotation_error_deg(out.world_from_camera[:3, :3], f.world_from_camera[:3, :3])))
        assert 0.01 < out.moved_m < cfg.max_move_m and out.points > 100
    e = np.array(errors)
    # from 3 cm and 1 degree off to a few millimetres
    assert np.median(e[:, 0]) < 0.006 and np.median(e[:, 1]) < 0.3
    assert e[:, 0].max() < 0.015


def test_the_true_pose_stays_where_it_is(sample):
    _, renderer, frames = sample
    f = frames[0]
    image = renderer.render(f.world_from_camera, f.intrinsics, with_vertex=False).color
    out = align(image, f.intrinsics, f.world_from_camera, renderer, PhotometricConfig())
    assert out is not None and out.moved_m < 0.008 and out.moved_deg < 0.3


def test_no_texture_and_sliding_too_far_give_nothing(sample):
    mesh, renderer, frames = sample
    f = frames[0]
    grey = MeshRenderer(mesh.vertices, mesh.faces, np.full_like(mesh.colors, 128))
    image = renderer.render(f.world_from_camera, f.intrinsics, with_vertex=False).color
    assert align(image, f.intrinsics, f.world_from_camera, grey, PhotometricConfig()) is None
    # the frame's texture is 3 cm from the start, further than this alignment may move
    start = _moved(f.world_from_camera, 0.03, 1.0, 0)
    assert align(image, f.intrinsics, start, renderer, PhotometricConfig(max_move_m=0.01)) is None
    assert align(image, f.intrinsics, start, renderer, PhotometricConfig(widths=())) is None
    # a pose that is not one renders nothing
    assert align(image, f.intrinsics, np.full((4, 4), np.nan), renderer, PhotometricConfig()) is None


def test_levels_keep_the_camera_and_the_normalisation_cancels_gain_and_offset():
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    small = level_intrinsics(intr, 4)
    assert (small.width, small.height, small.fx, small.cx) == (160, 120, 125.0, 80.0)
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 255, size=(48, 64)).astype(np.float32)
    assert box_down(image, 4).shape == (12, 16)
    assert np.isclose(box_down(image, 4)[0, 0], image[:4, :4].mean())
    a, b = normalised(image, None, 3.0), normalised(1.5 * image + 20, None, 3.0)
    # the same up to the small constant in the denominator
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.999
    valid = np.ones_like(image, bool)
    valid[:, :10] = False
    c = normalised(image, valid, 3.0)
    assert np.all(c[:, :10] == 0)


def test_the_wider_start_reaches_a_pose_left_short_along_the_optical_axis(sample):
    """Render matching leaves answers 10-40 cm behind the camera along its axis; from 25 cm
    there, the default alignment (with its second start at 40 pixels wide) comes back within 2
    cm on most frames, and the 80-pixel start alone on fewer."""
    _, renderer, frames = sample
    reached = {}
    for wider in ((40,), ()):
        cfg = PhotometricConfig(wider=wider)
        near = 0
        for f in frames[:6]:
            image = _shaded(renderer.render(f.world_from_camera, f.intrinsics, with_vertex=False).color)
            start = f.world_from_camera.copy()
            start[:3, 3] -= 0.25 * start[:3, 2]
            out = align(image, f.intrinsics, start, renderer, cfg)
            near += out is not None and np.linalg.norm(out.world_from_camera[:3, 3] - f.world_from_camera[:3, 3]) < 0.02
        reached[wider] = near
    assert reached[(40,)] >= 4 and reached[(40,)] > reached[()], reached
