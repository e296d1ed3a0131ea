"""Registration and the localisation pipeline on their own (no HTTP)."""
from __future__ import annotations

import numpy as np
import pytest

from core.confidence import VIEW_FEATURES
from service.decode import decode_frame
from service.pipeline.localize import LocalizeConfig, localize
from service.scene.registration import PreparedScene, prepare_scene

STAGES = ["preprocess", "encode", "route", "correspond", "solve_pose"]
VIEW_STAGES = ["thumbnail", "retrieve", "verify", "refine", "confidence"]
PAPER = LocalizeConfig(method="paper")


@pytest.fixture(scope="module")
def prepared(bundles, room):
    bundle = next(iter(bundles.values()))
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="room")
    record.version = 1
    return bundle, record, PreparedScene.from_record(record)


def test_prepare_scene_record(prepared, room):
    bundle, record, scene = prepared
    n = len(room.vertices)
    assert record.embeddings.shape == (n, sum(bundle.level_dims)) and record.embeddings.dtype == np.float16
    assert np.isfinite(record.embeddings.astype(np.float32)).all()
    np.testing.assert_array_equal(record.static, ~room.movable)
    assert record.normals.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(record.normals, axis=1), 1.0, atol=1e-4)
    lo, hi = ((record.vertices - record.center) / record.scale).min(), ((record.vertices - record.center) / record.scale).max()
    assert lo >= -1.0 - 1e-5 and hi <= 1.0 + 1e-5 and max(-lo, hi) > 0.99
    # the ICP target: the static vertices, then points inside the room's large static faces (its 25 cm edges
    # are coarse for SURFACE_SPACING), none on the movable box's
    static = ~room.movable
    assert scene.static_count == int(static.sum())
    points = scene.icp_target.points
    np.testing.assert_array_equal(points[: scene.static_count], room.vertices[static].astype(np.float64))
    samples = points[scene.static_count:]
    assert len(samples) > 5 * scene.static_count
    box = room.vertices[room.movable]
    # the box stands on the floor: on its sides or top is within its bounds and above the floor
    on_box = (samples >= box.min(axis=0) - 1e-6).all(axis=1) & (samples <= box.max(axis=0) + 1e-6).all(axis=1)
    assert not (on_box & (samples[:, 2] > box[:, 2].min() + 1e-6)).any()
    assert on_box.any()   # the floor under it is static


def test_embeddings_deterministic(prepared, room):
    bundle, record, _ = prepared
    again = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                          np.array([0.0, 0.0, 1.0]), bundle)
    np.testing.assert_array_equal(again.embeddings, record.embeddings)


def test_localize_outcome_and_stages(prepared, frame):
    bundle, _, scene = prepared
    f = decode_frame(frame.color_png, frame.depth_png, *(frame.intrinsics.fx, frame.intrinsics.fy,
                                                          frame.intrinsics.cx, frame.intrinsics.cy))
    out = localize(bundle, scene, f.color, f.depth, f.intrinsics, PAPER)
    assert list(out.timing_ms)[: len(STAGES)] == STAGES
    assert out.status in ("ok", "limited", "failed")
    assert (out.world_from_camera is None) == (out.status == "failed")
    if out.world_from_camera is not None:
        assert out.world_from_camera.shape == (4, 4) and list(out.timing_ms)[-2:] == ["refine_icp", "confidence"]
    else:
        assert out.reason in ("too_few_correspondences", "no_hypothesis", "low_inliers")
    again = localize(bundle, scene, f.color, f.depth, f.intrinsics, PAPER)
    assert again.status == out.status and again.inliers == out.inliers  # seeded: reproducible


def test_default_method_is_views_and_reproducible(prepared, frame):
    bundle, _, scene = prepared
    f = decode_frame(frame.color_png, frame.depth_png, frame.intrinsics.fx, frame.intrinsics.fy,
                     frame.intrinsics.cx, frame.intrinsics.cy)
    out = localize(bundle, scene, f.color, f.depth, f.intrinsics)
    assert list(out.timing_ms) == VIEW_STAGES and out.world_from_camera is not None
    assert out.feature_names == VIEW_FEATURES and len(out.confidence_features) == len(VIEW_FEATURES)
    assert 0.0 <= out.confidence <= 1.0
    again = localize(bundle, scene, f.color, f.depth, f.intrinsics)
    np.testing.assert_array_equal(again.world_from_camera, out.world_from_camera)


def test_scene_without_view_index_uses_the_paper_method(bundles, room, frame):
    bundle = next(iter(bundles.values()))
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="room", views=None)
    record.version = 1
    scene = PreparedScene.from_record(record, keep_embeddings=False)   # as a views worker holds it
    assert scene.views is None and len(record.view_poses) == 0
    assert scene.record.embeddings.shape == record.embeddings.shape
    f = decode_frame(frame.color_png, frame.depth_png, frame.intrinsics.fx, frame.intrinsics.fy,
                     frame.intrinsics.cx, frame.intrinsics.cy)
    out = localize(bundle, scene, f.color, f.depth, f.intrinsics)
    assert list(out.timing_ms)[: len(STAGES)] == STAGES


def test_localize_missing_depth(prepared, frame):
    bundle, _, scene = prepared
    f = decode_frame(frame.color_png, frame.depth_png, 260, 260, 160, 120)
    out = localize(bundle, scene, f.color, np.zeros_like(f.depth), f.intrinsics, LocalizeConfig())
    assert out.status == "failed" and out.reason == "depth_mostly_missing" and out.world_from_camera is None


def test_prepared_from_scene_mesh(bundles, room):
    from core.mesh import SceneMesh

    bundle = next(iter(bundles.values()))
    mesh = SceneMesh(room.vertices, room.faces, room.colors, room.semantic, room.movable)
    scene = PreparedScene.from_mesh(mesh, bundle, "room")
    assert scene.version == 1 and scene.static_count == int((~room.movable).sum())


def test_oracle_routing_recovers_the_true_pose(prepared, frame, monkeypatch):
    """With routing replaced by the ground truth (every visible static vertex sent to the pixel
    it projects to), the rest of the pipeline (net-frame geometry, lifting, RANSAC, ICP) must
    give back the pose the frame was rendered from."""
    import service.pipeline.localize as localize_module
    from core.geometry import cell_of_pixel, in_image, invert_rigid, project, transform_points
    from methods.paper.routing import Routed

    bundle, record, scene = prepared

    def oracle_route(bundle_, embeddings, image_embedding, config=None):
        net = bundle_.input_size  # (height, width)
        cam = transform_points(invert_rigid(frame.world_from_camera), record.vertices.astype(np.float64))
        uv, z = project(cam, frame.intrinsics)
        ok = in_image(uv, frame.intrinsics.width, frame.intrinsics.height) & (z > 0) & record.static
        net_uv = uv * [net[1] / frame.intrinsics.width, net[0] / frame.intrinsics.height]
        idx = np.flatnonzero(ok)
        return Routed(idx.astype(np.int64), cell_of_pixel(net_uv[idx], 6), net_uv[idx].astype(np.float32),
                      np.ones(len(idx), np.float32), [len(idx)] * 7)

    monkeypatch.setattr(localize_module, "route", oracle_route)
    f = decode_frame(frame.color_png, frame.depth_png, frame.intrinsics.fx, frame.intrinsics.fy,
                     frame.intrinsics.cx, frame.intrinsics.cy)
    out = localize(bundle, scene, f.color, f.depth, f.intrinsics, PAPER)
    assert out.world_from_camera is not None, out
    assert out.status in ("ok", "limited") and out.inliers > 50
    err_t = np.linalg.norm(out.world_from_camera[:3, 3] - frame.world_from_camera[:3, 3])
    cos = (np.trace(out.world_from_camera[:3, :3].T @ frame.world_from_camera[:3, :3]) - 1) / 2
    assert err_t < 0.05 and np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.0
    assert "refine_icp" in out.timing_ms and "confidence" in out.timing_ms


def test_a_views_worker_holds_no_embeddings(prepared, frame):
    bundle, record, _ = prepared
    scene = PreparedScene.from_record(record, keep_embeddings=False)
    assert scene.record.embeddings.shape == (len(record.vertices), 0)
    assert record.embeddings.shape[1] == sum(bundle.level_dims)   # the stored record keeps them
    f = decode_frame(frame.color_png, frame.depth_png, frame.intrinsics.fx, frame.intrinsics.fy,
                     frame.intrinsics.cx, frame.intrinsics.cy)
    out = localize(bundle, scene, f.color, f.depth, f.intrinsics)
    assert out.world_from_camera is not None


def test_a_scene_registered_without_embeddings_is_localised_by_views(prepared, bundles, room, frame):
    """embed=False (the service's default for its default method) skips the mesh encoder; a
    worker configured for the paper method localises such a scene by its views instead of
    failing on the missing embeddings."""
    bundle, with_embeddings, _ = prepared
    steps: dict[str, float] = {}
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="lean", timing_ms=steps, embed=False)
    assert record.embeddings.shape == (len(room.vertices), 0) and "mesh_encoder" not in steps
    record.check()
    np.testing.assert_array_equal(record.view_depth, with_embeddings.view_depth)   # the rest is the same
    assert record.info()["embedding_dim"] == 0
    scene = PreparedScene.from_record(record)
    assert not scene.has_embeddings and PreparedScene.from_record(with_embeddings).has_embeddings
    f = decode_frame(frame.color_png, frame.depth_png, frame.intrinsics.fx, frame.intrinsics.fy,
                     frame.intrinsics.cx, frame.intrinsics.cy)
    for method in ("paper", "hybrid"):
        out = localize(bundle, scene, f.color, f.depth, f.intrinsics, LocalizeConfig(method=method))
        assert out.world_from_camera is not None and out.feature_names == VIEW_FEATURES
        assert "encode" not in out.timing_ms
    with pytest.raises(ValueError, match="view index"):
        prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                      np.array([0.0, 0.0, 1.0]), bundle, scene_id="none", views=None, embed=False)


def test_a_paper_worker_keeps_using_embeddings_it_cut_by_level(prepared, frame):
    """Cutting the embeddings by level drops the matrix from the worker's copy; the scene still
    counts as one with embeddings, so the paper method keeps running on it."""
    bundle, record, _ = prepared
    scene = PreparedScene.from_record(record)
    scene.embedding_levels(bundle.level_dims)
    assert scene.record.embeddings.shape[1] == 0 and scene.has_embeddings
    f = decode_frame(frame.color_png, frame.depth_png, frame.intrinsics.fx, frame.intrinsics.fy,
                     frame.intrinsics.cx, frame.intrinsics.cy)
    out = localize(bundle, scene, f.color, f.depth, f.intrinsics, PAPER)
    assert "encode" in out.timing_ms and "route" in out.timing_ms


TWIN = np.diag([-1.0, -1.0, 1.0])   # half a turn about the vertical


def _twin_room(room, keep_box: bool):
    """The box room, chequered alike on opposite walls (a checker of |x|, |y| and z; the
    fixture's checker is not, and the colour check tells the two apart, as it should): without
    its movable box, the same room turned by half a turn (TWIN). Returns vertices, faces,
    colours, semantic colours and the movable mask."""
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
    return vertices, faces, colors, room.semantic[keep], movable


def _localize_twin(bundles, room, keep_box: bool, configs):
    from core.geometry import Intrinsics, look_at
    from core.render import MeshRenderer

    bundle = next(iter(bundles.values()))
    vertices, faces, colors, semantic, movable = _twin_room(room, keep_box)
    record = prepare_scene(vertices, faces, colors, semantic, movable, np.array([0.0, 0.0, 1.0]), bundle,
                           scene_id="twin")
    record.version = 1
    scene = PreparedScene.from_record(record, keep_embeddings=False)
    intr = Intrinsics(260.0, 260.0, 160.0, 120.0, 320, 240)
    pose = look_at(np.array([-0.8, -0.5, 0.2]), np.array([2.0, 0.8, -0.5]), np.array([0.0, 0.0, 1.0]))
    render = MeshRenderer(vertices, faces, colors).render(pose, intr)
    if keep_box:  # the box is in view: the frame sees where it stands
        assert movable[render.vertex[render.vertex >= 0]].mean() > 0.05
    return pose, [localize(bundle, scene, render.color, render.depth.astype(np.float32), intr, c) for c in configs]


def test_a_room_that_fits_its_half_turned_twin_is_ambiguous(bundles, room):
    """The twin room without its box: a frame fits its true pose and the twin's equally, so
    the answer is 'limited' with reason 'ambiguous' and a confidence of at most 0.5, whatever the
    logistic model says. With the rule off (ambiguity_margin=0) only that model decides."""
    from core.confidence import AMBIGUOUS_CONFIDENCE

    pose, (out, off) = _localize_twin(bundles, room, False, [LocalizeConfig(), LocalizeConfig(ambiguity_margin=0.0)])
    margin = out.confidence_features[VIEW_FEATURES.index("margin")]
    assert out.world_from_camera is not None and margin < 0.01
    assert out.status == "limited" and out.reason == "ambiguous" and out.confidence <= AMBIGUOUS_CONFIDENCE
    # the answer is one of the two poses (the other is its twin)
    t = out.world_from_camera[:3, 3]
    assert min(np.linalg.norm(t - pose[:3, 3]), np.linalg.norm(t - TWIN @ pose[:3, 3])) < 0.05
    assert off.reason != "ambiguous" and off.confidence >= out.confidence


def test_a_movable_object_that_has_not_moved_tells_the_room_from_its_twin_when_weighed(bundles, room):
    """The same twin room with its box, a movable object that stands where it was scanned. The
    static surfaces alone fit the frame at the true pose and the twin's alike, so by default
    (candidates compared on the static surfaces) the answer is ambiguous, as above; with the
    whole mesh's fit weighed in (movable_weight), only the true pose fits."""
    from core.confidence import AMBIGUITY_MARGIN
    from methods.views.retrieve import RetrieveConfig

    weighed = LocalizeConfig(retrieve=RetrieveConfig(movable_weight=0.5))
    pose, (default, out) = _localize_twin(bundles, room, True, [LocalizeConfig(), weighed])
    assert default.reason == "ambiguous" and default.status == "limited"
    assert out.status == "ok" and out.reason is None
    assert np.linalg.norm(out.world_from_camera[:3, 3] - pose[:3, 3]) < 0.05
    margin = VIEW_FEATURES.index("margin")
    assert default.confidence_features[margin] < AMBIGUITY_MARGIN < out.confidence_features[margin]
