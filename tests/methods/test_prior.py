"""Tracking with a prior: the answer near the prior, without a search of the whole scene, when
it verifies there; the global answer when it does not; 'not_near_prior' when asked for
nothing else. On the committed sample scene with the views method."""
from __future__ import annotations

import numpy as np
import pytest

from core.geometry import rotation_error_deg
from methods import build
from methods.base import Frame, Prior
from scenes import open_dataset
from service.scene.registration import load_record, prepare_record


@pytest.fixture(scope="module")
def tracked():
    ds = open_dataset("scenes/sample")
    mesh = ds.reference_mesh("sample")
    frames = list(ds.frames(ds.sequences()[0]))
    method = build("views")
    record = prepare_record(mesh, [method], "sample")
    record.version = 1
    return method, load_record(record, [method]), frames


def moved(pose: np.ndarray, metres: float, degrees: float) -> np.ndarray:
    """pose moved `metres` along its camera x axis and turned `degrees` about its y axis."""
    out = pose.copy()
    a = np.radians(degrees)
    r = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    out[:3, :3] = pose[:3, :3] @ r
    out[:3, 3] += metres * pose[:3, 0]
    return out


def right(pose, gt) -> bool:
    return pose is not None and np.linalg.norm(pose[:3, 3] - gt[:3, 3]) <= 0.05 and \
        rotation_error_deg(pose[:3, :3], gt[:3, :3]) <= 5.0


def test_prior_candidates_start_at_the_prior_and_stay_near():
    pose = moved(np.eye(4), 0.0, 0.0)
    prior = Prior(pose, 0.6, 30.0)
    c = prior.candidates()
    np.testing.assert_array_equal(c[0], pose)
    assert len(c) == 13 and all(prior.holds(p) for p in c)
    assert all(np.allclose(p[:3, :3].T @ p[:3, :3], np.eye(3)) for p in c)
    assert not prior.holds(moved(pose, 0.7, 0.0)) and not prior.holds(moved(pose, 0.0, 31.0))
    assert not prior.holds(None)


@pytest.mark.slow
def test_a_near_prior_is_tracked(tracked):
    method, scene, frames = tracked
    for f in frames[:4]:
        gt = f.world_from_camera
        out = method.localize(Frame(f.color, f.depth, f.intrinsics, Prior(moved(gt, 0.1, 5.0))), scene)
        assert out.from_prior and out.status == "ok" and right(out.world_from_camera, gt)
        assert "track" in out.timing_ms and "retrieve" not in out.timing_ms


@pytest.mark.slow
def test_a_wrong_prior_changes_no_answer(tracked):
    method, scene, frames = tracked
    for f in frames[:4]:
        gt = f.world_from_camera
        plain = method.localize(Frame(f.color, f.depth, f.intrinsics), scene)
        wrong = method.localize(Frame(f.color, f.depth, f.intrinsics, Prior(moved(gt, 1.0, 45.0))), scene)
        assert not wrong.from_prior and "track" in wrong.timing_ms and "retrieve" in wrong.timing_ms
        np.testing.assert_allclose(wrong.world_from_camera, plain.world_from_camera)
        assert wrong.status == plain.status


@pytest.mark.slow
def test_prior_only_answers_near_it_or_not_at_all(tracked):
    method, scene, frames = tracked
    f = frames[0]
    gt = f.world_from_camera
    far = method.localize(Frame(f.color, f.depth, f.intrinsics, Prior(moved(gt, 1.0, 45.0), only=True)), scene)
    assert far.status == "failed" and far.reason == "not_near_prior" and far.world_from_camera is None
    near = method.localize(Frame(f.color, f.depth, f.intrinsics, Prior(moved(gt, 0.1, 5.0), only=True)), scene)
    assert near.from_prior and right(near.world_from_camera, gt)
