"""'colour': frames without depth. The merged table, the P3P solver, and answers on the committed
sample scene with the depth left out (a changed configuration the encoder never saw)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.geometry import Intrinsics, invert_rigid, look_at, rotation_error_deg, transform_points
from core.gravity import Gravity
from core.timing import StageClock
from methods import build
from methods.base import Frame, Prior
from methods.colour import _p3p, confidence, merged_bins
from methods.gatsloc.encoder import grid_input
from methods.gatsloc.table import VertexTable
from scenes import open_dataset
from service.scene.registration import load_record, prepare_record

SAMPLE = "scenes/sample"


def test_merged_bins_are_unit_and_keep_the_rows():
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(5, 3, 8)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=-1, keepdims=True)
    emb[0, 1:] = 0                                  # a row seen at one distance only
    q = np.round(emb * 127).astype(np.int8)
    table = VertexTable(q, q, rng.normal(size=(5, 3)).astype(np.float32), np.arange(5, dtype=np.int32) + 2,
                        np.array([1.5, 3.0], np.float32))
    merged = merged_bins(table)
    assert merged.fine.shape == (5, 1, 8) and len(merged.depth_bins) == 0
    assert np.allclose(np.linalg.norm(merged.fine.astype(np.float32) / 127, axis=-1), 1.0, atol=0.02)
    assert np.allclose(merged.fine[0, 0].astype(np.float32) / 127, emb[0, 0], atol=0.02)
    assert np.array_equal(merged.points, table.points) and np.array_equal(merged.hits, table.hits)


def test_p3p_recovers_a_pose_among_outliers():
    rng = np.random.default_rng(1)
    intr = Intrinsics(250.0, 250.0, 159.5, 119.5, 320, 240)
    pose = look_at(np.array([0.5, -0.3, 1.4]), np.array([0.0, 2.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    cam = np.column_stack([rng.uniform(-1.5, 1.5, 300), rng.uniform(-1, 1, 300), rng.uniform(1.5, 4, 300)])
    world = transform_points(pose, cam)
    uv = np.column_stack([intr.fx * cam[:, 0] / cam[:, 2] + intr.cx, intr.fy * cam[:, 1] / cam[:, 2] + intr.cy])
    uv += rng.normal(scale=1.0, size=uv.shape)
    wrong = rng.random(300) < 0.6
    uv[wrong] = rng.uniform([0, 0], [320, 240], size=(int(wrong.sum()), 2))
    found, inliers = _p3p(uv, world, intr, 4.0, 5000, 0)
    assert np.linalg.norm(found[:3, 3] - pose[:3, 3]) < 0.03
    assert rotation_error_deg(found[:3, :3], pose[:3, :3]) < 1.0
    assert inliers[~wrong].mean() > 0.9 and inliers[wrong].mean() < 0.1
    assert np.allclose(invert_rigid(invert_rigid(found)), found)


@pytest.fixture(scope="module")
def colour_scene():
    """The sample scene registered for 'colour' (its 'gatsloc' learned from 400 views, and as many
    retrieval views)."""
    ds = open_dataset(SAMPLE)
    mesh = ds.reference_mesh("sample")
    frames = list(ds.frames(ds.sequences()[0]))
    gatsloc = build("gatsloc", overrides={"learn": {"views": 400}})
    colour = build("colour", overrides={"gatsloc": {"learn": {"views": 400}}, "retrieval": {"views": 400}})
    record = prepare_record(mesh, [gatsloc, colour], "sample")
    record.version = 1
    return colour, load_record(record, [gatsloc, colour]), frames


def _error(pose: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(pose[:3, 3] - truth[:3, 3])), rotation_error_deg(pose[:3, :3], truth[:3, :3])


@pytest.mark.slow
def test_colour_localises_frames_without_depth_and_flags_what_it_cannot_trust(colour_scene):
    method, scene, frames = colour_scene
    right = wrong_ok = answered = 0
    for f in frames:
        out = method.localize(Frame(f.color, np.zeros_like(f.depth), f.intrinsics), scene)
        assert out.method == "colour" and set(out.timing_ms) >= {"encode", "solve_pose", "refine", "align"}
        if out.world_from_camera is None:
            assert out.status == "failed"
            continue
        answered += 1
        t, r = _error(out.world_from_camera, f.world_from_camera)
        right += t < 0.10 and r < 10
        wrong_ok += out.status == "ok" and not (t < 0.25 and r < 10)
        assert len(out.confidence_features or []) == len(confidence.FEATURES) and 0.0 <= out.confidence <= 1.0
    assert answered >= len(frames) // 2
    assert right >= 2, f"{right} of {len(frames)} frames within 10 cm, 10 deg"
    assert wrong_ok == 0


@pytest.mark.slow
def test_colour_refines_a_prior_without_searching_the_scene(colour_scene):
    method, scene, frames = colour_scene
    f = frames[0]
    off = f.world_from_camera.copy()
    off[:3, 3] += np.array([0.08, -0.05, 0.03])
    near = method.track(Frame(f.color, np.zeros_like(f.depth), f.intrinsics, Prior(off, 0.5, 30.0)), scene,
                        StageClock())
    assert near is not None and near.world_from_camera is not None
    assert "solve_pose" not in near.timing_ms and "refine" in near.timing_ms
    t, r = _error(near.world_from_camera, f.world_from_camera)
    assert t < _error(off, f.world_from_camera)[0] and r < 5
    out = method.localize(Frame(f.color, np.zeros_like(f.depth), f.intrinsics, Prior(off, 0.5, 30.0)), scene)
    assert "track" in out.timing_ms and out.world_from_camera is not None


@pytest.mark.slow
def test_gravity_keeps_only_hypotheses_that_agree_with_it(colour_scene):
    """A client's gravity drops the RANSAC poses that disagree with it by more than the slack;
    a gravity that no pose can agree with (the camera upside down) leaves no hypothesis."""
    method, scene, frames = colour_scene
    state = scene.state("colour")
    f = frames[0]
    up = scene.mesh.up
    true = f.world_from_camera[:3, :3].T @ -up
    for camera, expect_some in ((true, True), (-true, False)):
        frame = Frame(f.color, np.zeros_like(f.depth), f.intrinsics, gravity=Gravity.of(camera, up))
        gi, fine, coarse = method._encoded(frame, state, StageClock())
        poses, _ = method._hypotheses(gi, fine, coarse, state, frame)
        assert bool(poses) == expect_some
        assert all(frame.gravity.angle_deg(p) <= method.config.gravity_slack_deg for p in poses)


@pytest.mark.slow
def test_hypotheses_far_below_the_best_are_not_refined(colour_scene):
    """refine_share 1 keeps only the hypothesis with the most RANSAC inliers, one of those that
    share 0 keeps; the default keeps no more than share 0 and at least that one."""
    method, scene, frames = colour_scene
    state = scene.state("colour")
    f = frames[0]
    frame = Frame(f.color, np.zeros_like(f.depth), f.intrinsics)
    gi, fine, coarse = method._encoded(frame, state, StageClock())
    config = method.config
    kept = {}
    try:
        for share in (0.0, config.refine_share, 1.0):
            method.config = replace(config, refine_share=share)
            kept[share], _ = method._hypotheses(gi, fine, coarse, state, frame)
    finally:
        method.config = config
    assert len(kept[1.0]) == 1 and len(kept[0.0]) >= len(kept[config.refine_share]) >= 1
    assert any(np.allclose(kept[1.0][0], p) for p in kept[0.0])


@pytest.mark.slow
def test_a_render_retrieves_the_view_it_was_rendered_from(colour_scene):
    """The stored descriptors are those of colour-only encodings: a view rendered again at its
    pose and in its camera ranks first among them."""
    method, scene, _ = colour_scene
    state = scene.state("colour")
    assert len(state.views) == 400 and state.views.descriptors.shape == (400, state.encoder.dim)
    intr = Intrinsics(230.0, 230.0, 159.5, 119.5, 320, 240)
    firsts = 0
    for i in (0, 57, 211):
        r = state.renderer.render(state.views.poses[i].astype(np.float64), intr, with_vertex=False)
        gi = grid_input(r.color, None, intr)
        _, coarse = state.encoder.encode(gi.x)
        firsts += int(state.views.ranked(coarse)[0] == i)
    assert firsts >= 2


@pytest.mark.slow
def test_retrieved_views_localise_where_the_table_gives_no_hypothesis(colour_scene):
    """With no RANSAC hypothesis over the table, the answers come from the retrieved views
    alone; without those views too there is none."""
    method, scene, frames = colour_scene
    config = method.config
    right = 0
    try:
        method.config = replace(config, hypotheses=0)
        for f in frames[::2]:
            out = method.localize(Frame(f.color, np.zeros_like(f.depth), f.intrinsics), scene)
            if out.world_from_camera is not None:
                t, r = _error(out.world_from_camera, f.world_from_camera)
                right += t < 0.10 and r < 10
        method.config = replace(config, hypotheses=0, retrieval=replace(config.retrieval, candidates=0))
        f = frames[0]
        none = method.localize(Frame(f.color, np.zeros_like(f.depth), f.intrinsics), scene)
    finally:
        method.config = config
    assert right >= 2, f"{right} of {len(frames[::2])} frames within 10 cm, 10 deg from retrieved views"
    assert none.world_from_camera is None and none.status == "failed"


@pytest.mark.slow
def test_settling_rounds_bring_a_far_retrieved_view_closer(colour_scene):
    """A view half a metre and more from the frame comes closer in one round and closer still in
    the rounds after it (here all of them: no start is taken as good enough)."""
    method, scene, frames = colour_scene
    state = scene.state("colour")
    config = method.config
    rng = np.random.default_rng(3)
    errors: dict[int, list[float]] = {0: [], 2: []}
    try:
        for f in frames[:6]:
            start = f.world_from_camera.copy()
            step = rng.normal(size=3)
            start[:3, 3] += 0.6 * step / np.linalg.norm(step)
            gi, fine, _ = method._encoded(Frame(f.color, np.zeros_like(f.depth), f.intrinsics), state, StageClock())
            for settle in errors:
                method.config = replace(config, refine_px=config.refine_px[:1],
                                        retrieval=replace(config.retrieval, settle=settle, below_inliers=10**6))
                best, _ = method._refine([], gi, fine, state, lambda s=start: [s])
                t = np.inf if best is None else _error(best.world_from_camera, f.world_from_camera)[0]
                errors[settle].append(t)
    finally:
        method.config = config
    e0, e2 = np.array(errors[0]), np.array(errors[2])
    assert np.sum(e2 < e0) >= 5 and np.median(e2) < 0.75 * np.median(e0), errors
