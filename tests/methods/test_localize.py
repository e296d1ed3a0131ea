"""Registration and localisation through the methods on their own (no HTTP): each method's
artifacts, its loaded state and its answers, and the compositions of the registry."""
from __future__ import annotations

import numpy as np
import pytest

from core.mesh import SceneMesh
from methods import build
from methods.base import Frame, Resources
from methods.views import confidence as views_confidence
from service.decode import decode_frame
from service.scene.registration import load_record, prepare_record

STAGES = ["preprocess", "encode", "route", "correspond", "solve_pose"]
VIEW_STAGES = ["thumbnail", "retrieve", "verify", "refine", "confidence"]
VIEW_FEATURES = views_confidence.FEATURES
UP = np.array([0.0, 0.0, 1.0])


def scene_mesh(room) -> SceneMesh:
    return SceneMesh(room.vertices, room.faces, room.colors, room.semantic, room.movable, UP)


def decoded(frame) -> Frame:
    i = frame.intrinsics
    f = decode_frame(frame.color_png, frame.depth_png, i.fx, i.fy, i.cx, i.cy)
    return Frame(f.color, f.depth, f.intrinsics)


@pytest.fixture(scope="module")
def resources(bundles) -> Resources:
    name = next(iter(bundles))
    return Resources(bundles, name)


@pytest.fixture(scope="module")
def methods(resources):
    """The methods of the registry with their default configs (the learned ones with fewer
    views), one resources object."""
    return {name: build(name, {"gatsloc": "sparse", "hybrid": "sparse"}, resources)
            for name in ("views", "paper", "gatsloc", "hybrid")}


@pytest.fixture(scope="module")
def sparse_views():
    """The views method with a sparse view index (preset 'sparse'): quick to register."""
    return build("views", {"views": "sparse"})


@pytest.fixture(scope="module")
def prepared(methods, resources, room):
    """The room registered for every method, and loaded by a worker running all of them."""
    record = prepare_record(scene_mesh(room), list(methods.values()), "room", resources.default_model)
    record.version = 1
    return record, load_record(record, list(methods.values()))


@pytest.mark.slow
def test_prepare_record(prepared, methods, room):
    record, scene = prepared
    n = len(room.vertices)
    assert record.info()["methods"] == ["gatsloc", "hybrid", "paper", "views"] and scene.version == 1
    assert sorted(scene.states) == ["gatsloc", "hybrid", "paper", "views"]
    np.testing.assert_array_equal(record.mesh.static, ~room.movable)
    assert record.mesh.normals.shape == (n, 3)
    np.testing.assert_array_equal(record.mesh.semantic_colors, room.semantic)  # for the methods that learn later
    np.testing.assert_allclose(np.linalg.norm(record.mesh.normals, axis=1), 1.0, atol=1e-4)
    # the paper method's vertex embeddings, and the normalisation its features were made in
    paper = record.artifacts["paper"]
    bundle = methods["paper"].bundle(record.model)
    emb = paper.arrays["embeddings"]
    assert emb.shape == (n, sum(bundle.level_dims)) and emb.dtype == np.float16
    assert np.isfinite(emb.astype(np.float32)).all()
    center, scale = np.asarray(paper.meta["center"]), paper.meta["scale"]
    lo, hi = ((record.mesh.vertices - center) / scale).min(), ((record.mesh.vertices - center) / scale).max()
    assert lo >= -1.0 - 1e-5 and hi <= 1.0 + 1e-5 and max(-lo, hi) > 0.99
    assert paper.meta["model"] == record.model
    # the compositions store nothing of their own
    assert record.artifacts["hybrid"].arrays == {}
    # the ICP target: the static vertices, then points inside the room's large static faces (its 25 cm edges
    # are coarse for SURFACE_SPACING), none on the movable box's; the methods share one
    static = ~room.movable
    static_count = int(static.sum())
    target = scene.state("views").target
    assert scene.state("paper").target is target
    points = target.points
    np.testing.assert_array_equal(points[:static_count], room.vertices[static].astype(np.float64))
    samples = points[static_count:]
    assert len(samples) > 5 * static_count
    box = room.vertices[room.movable]
    # the box stands on the floor: on its sides or top is within its bounds and above the floor
    on_box = (samples >= box.min(axis=0) - 1e-6).all(axis=1) & (samples <= box.max(axis=0) + 1e-6).all(axis=1)
    assert not (on_box & (samples[:, 2] > box[:, 2].min() + 1e-6)).any()
    assert on_box.any()   # the floor under it is static
    # and the whole mesh's, movable box too
    assert len(scene.state("views").full_target) > len(target)


@pytest.mark.slow
def test_embeddings_deterministic(prepared, methods, resources, room):
    record, _ = prepared
    again = prepare_record(scene_mesh(room), [methods["paper"]], "room", resources.default_model)
    np.testing.assert_array_equal(again.artifacts["paper"].arrays["embeddings"],
                                  record.artifacts["paper"].arrays["embeddings"])


@pytest.mark.slow
def test_paper_outcome_and_stages(prepared, methods, frame):
    _, scene = prepared
    f = decoded(frame)
    out = methods["paper"].localize(f, scene)
    assert out.method == "paper"
    assert list(out.timing_ms)[: len(STAGES)] == STAGES
    assert out.status in ("ok", "limited", "failed")
    assert (out.world_from_camera is None) == (out.status == "failed")
    if out.world_from_camera is not None:
        assert out.world_from_camera.shape == (4, 4) and list(out.timing_ms)[-2:] == ["refine_icp", "confidence"]
    else:
        assert out.reason in ("too_few_correspondences", "no_hypothesis", "low_inliers")
    again = methods["paper"].localize(f, scene)
    assert again.status == out.status and again.inliers == out.inliers  # seeded: reproducible


@pytest.mark.slow
def test_views_outcome_is_reproducible(prepared, methods, frame):
    _, scene = prepared
    f = decoded(frame)
    out = methods["views"].localize(f, scene)
    assert out.method == "views"
    assert list(out.timing_ms) == VIEW_STAGES and out.world_from_camera is not None
    assert out.feature_names == VIEW_FEATURES and len(out.confidence_features) == len(VIEW_FEATURES)
    assert 0.0 <= out.confidence <= 1.0
    again = methods["views"].localize(f, scene)
    np.testing.assert_array_equal(again.world_from_camera, out.world_from_camera)


@pytest.mark.slow
def test_hybrid_verifies_the_learned_poses_among_the_views(prepared, methods, frame):
    """The composition runs the learned method's hypotheses (encode, route, RANSAC) and the
    views method's verification; its answer is described by the views method's features."""
    _, scene = prepared
    out = methods["hybrid"].localize(decoded(frame), scene)
    assert out.method == "hybrid" and out.world_from_camera is not None
    assert {"encode", "route", "solve_pose", "verify"} <= set(out.timing_ms)
    assert out.feature_names == VIEW_FEATURES and out.correspondences >= 0


@pytest.fixture(scope="module")
def lean(sparse_views, room):
    """The room registered for 'views' alone (sparse index), with the time of each step."""
    steps: dict[str, float] = {}
    record = prepare_record(scene_mesh(room), [sparse_views], "lean", timing_ms=steps)
    record.version = 1
    return record, steps


def test_missing_depth_is_failed(lean, sparse_views, methods, frame):
    record, _ = lean
    scene = load_record(record, [sparse_views])
    f = decoded(frame)
    for method in (sparse_views, methods["paper"], methods["hybrid"]):
        out = method.localize(Frame(f.color, np.zeros_like(f.depth), f.intrinsics), scene)
        assert out.status == "failed" and out.reason == "depth_mostly_missing" and out.world_from_camera is None
        assert out.method == method.name


def test_a_worker_loads_only_the_methods_a_record_has(lean, methods):
    """A record registered for 'views' alone: a worker that runs every method loads the views
    state and leaves out the learned methods (no artifacts) and the hybrid, which requires one."""
    record, steps = lean
    assert record.info()["methods"] == ["views"] and "mesh_encoder" not in steps
    assert {"normals", "views", "icp_grid"} <= set(steps)
    scene = load_record(record, list(methods.values()))
    assert list(scene.states) == ["views"] and scene.version == 1 and scene.scene_id == "lean"


def test_artifacts_of_another_format_are_not_loaded(lean, methods):
    """A record whose views artifacts another format wrote (older code): the worker leaves the
    method out rather than misreading the arrays; the scene must be registered again."""
    import dataclasses

    record, _ = lean
    old = dataclasses.replace(record, artifacts={
        "views": dataclasses.replace(record.artifacts["views"], format=methods["views"].format + 1)})
    assert load_record(old, list(methods.values())).states == {}
    assert list(load_record(record, list(methods.values())).states) == ["views"]


@pytest.mark.slow
def test_a_method_whose_model_is_not_installed_is_left_out(prepared, room):
    """A worker without the model the scene was registered with loads every other method."""
    record, _ = prepared
    bare = Resources({}, "")
    here = [build(name, resources=bare) for name in ("views", "paper", "gatsloc", "hybrid")]
    scene = load_record(record, here)
    assert list(scene.states) == ["views", "gatsloc", "hybrid"]
    from methods.base import MethodUnavailable

    with pytest.raises(MethodUnavailable):
        prepare_record(scene_mesh(room), [here[1]], "x", record.model)


@pytest.mark.slow
def test_oracle_routing_recovers_the_true_pose(prepared, methods, frame, monkeypatch):
    """With routing replaced by the ground truth (every visible static vertex sent to the pixel
    it projects to), the rest of the paper method (net-frame geometry, lifting, RANSAC, ICP)
    must give back the pose the frame was rendered from."""
    import methods.paper as paper_module
    from core.geometry import cell_of_pixel, in_image, invert_rigid, project, transform_points
    from methods.paper.routing import Routed

    record, scene = prepared
    vertices, static = record.mesh.vertices, record.mesh.static

    def oracle_route(bundle_, _embeddings, _image_embedding, _config=None):
        net = bundle_.input_size  # (height, width)
        cam = transform_points(invert_rigid(frame.world_from_camera), vertices.astype(np.float64))
        uv, z = project(cam, frame.intrinsics)
        ok = in_image(uv, frame.intrinsics.width, frame.intrinsics.height) & (z > 0) & static
        net_uv = uv * [net[1] / frame.intrinsics.width, net[0] / frame.intrinsics.height]
        idx = np.flatnonzero(ok)
        return Routed(idx.astype(np.int64), cell_of_pixel(net_uv[idx], 6), net_uv[idx].astype(np.float32),
                      np.ones(len(idx), np.float32), [len(idx)] * 7)

    monkeypatch.setattr(paper_module, "route", oracle_route)
    out = methods["paper"].localize(decoded(frame), scene)
    assert out.world_from_camera is not None, out
    assert out.status in ("ok", "limited") and out.inliers > 50
    err_t = np.linalg.norm(out.world_from_camera[:3, 3] - frame.world_from_camera[:3, 3])
    cos = (np.trace(out.world_from_camera[:3, :3].T @ frame.world_from_camera[:3, :3]) - 1) / 2
    assert err_t < 0.05 and np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.0
    assert "refine_icp" in out.timing_ms and "confidence" in out.timing_ms


TWIN = np.diag([-1.0, -1.0, 1.0])   # half a turn about the vertical


def _twin_room(room, keep_box: bool) -> SceneMesh:
    """The box room, chequered alike on opposite walls (a checker of |x|, |y| and z; the
    fixture's checker is not, and the colour check tells the two apart, as it should): without
    its movable box, the same room turned by half a turn (TWIN)."""
    keep = np.ones(len(room.vertices), bool) if keep_box else ~room.movable
    faces = room.faces[keep[room.faces].all(axis=1)]
    vertices = room.vertices[keep]
    faces = (np.cumsum(keep) - 1)[faces].astype(np.int32)
    a = np.abs(vertices[:, :2])
    checker = (np.floor(a[:, 0] * 2) + np.floor(a[:, 1] * 2) + np.floor(vertices[:, 2] * 2)) % 2
    colors = np.where(checker[:, None] > 0, [230, 220, 200], [40, 60, 90]).astype(np.uint8)
    movable = room.movable[keep]
    colors[movable] = room.colors[keep][movable]
    walls = vertices[~movable]
    np.testing.assert_allclose(np.sort(walls @ TWIN.T, axis=0), np.sort(walls, axis=0), atol=1e-5)
    return SceneMesh(vertices, faces, colors, room.semantic[keep], movable, UP)


def _localize_twin(room, keep_box: bool, overrides: list[dict]):
    """The twin room registered for 'views' and one frame of it answered by the views method
    under each of `overrides` (nested dicts over its config)."""
    from core.geometry import Intrinsics, look_at
    from core.render import MeshRenderer

    mesh = _twin_room(room, keep_box)
    configured = [build("views", overrides=o) for o in overrides]
    record = prepare_record(mesh, configured[:1], "twin")
    record.version = 1
    scene = load_record(record, configured[:1])
    intr = Intrinsics(260.0, 260.0, 160.0, 120.0, 320, 240)
    pose = look_at(np.array([-0.8, -0.5, 0.2]), np.array([2.0, 0.8, -0.5]), np.array([0.0, 0.0, 1.0]))
    render = MeshRenderer(mesh.vertices, mesh.faces, mesh.colors).render(pose, intr)
    if keep_box:  # the box is in view: the frame sees where it stands
        assert mesh.movable[render.vertex[render.vertex >= 0]].mean() > 0.05
    f = Frame(render.color, render.depth.astype(np.float32), intr)
    return pose, [m.localize(f, scene) for m in configured]


def test_a_room_that_fits_its_half_turned_twin_is_ambiguous(room):
    """The twin room without its box: a frame fits its true pose and the twin's equally, so
    the answer is 'limited' with reason 'ambiguous' and a confidence of at most 0.5, whatever the
    logistic model says. With the rule off (ambiguity_margin=0) only that model decides."""
    pose, (out, off) = _localize_twin(room, False, [{}, {"ambiguity_margin": 0.0}])
    margin = out.confidence_features[VIEW_FEATURES.index("margin")]
    assert out.world_from_camera is not None and margin < 0.01
    assert out.status == "limited" and out.reason == "ambiguous"
    assert out.confidence <= views_confidence.AMBIGUOUS_CONFIDENCE
    # the answer is one of the two poses (the other is its twin)
    t = out.world_from_camera[:3, 3]
    assert min(np.linalg.norm(t - pose[:3, 3]), np.linalg.norm(t - TWIN @ pose[:3, 3])) < 0.05
    assert off.reason != "ambiguous" and off.confidence >= out.confidence


def test_a_movable_object_that_has_not_moved_tells_the_room_from_its_twin_when_weighed(room):
    """The same twin room with its box, a movable object that stands where it was scanned. The
    static surfaces alone fit the frame at the true pose and the twin's alike, so by default
    (candidates compared on the static surfaces) the answer is ambiguous, as above; with the
    whole mesh's fit weighed in (movable_weight), only the true pose fits."""
    pose, (default, out) = _localize_twin(room, True, [{}, {"retrieve": {"movable_weight": 0.5}}])
    assert default.reason == "ambiguous" and default.status == "limited"
    assert out.status == "ok" and out.reason is None
    assert np.linalg.norm(out.world_from_camera[:3, 3] - pose[:3, 3]) < 0.05
    margin = VIEW_FEATURES.index("margin")
    assert default.confidence_features[margin] < views_confidence.AMBIGUITY_MARGIN < out.confidence_features[margin]
