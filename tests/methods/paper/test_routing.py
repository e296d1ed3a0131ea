from __future__ import annotations

import numpy as np
import pytest

from core.geometry import LEVEL_DIMS, LEVEL_SHAPES, Intrinsics, pixel_of_cell
from methods.paper.correspond import correspondences
from methods.paper.encoders import Heads, ImageEmbedding, ModelBundle
from methods.paper.preprocess import prepare_frame
from methods.paper.routing import Routed, RoutingConfig, route
from models.train.labels import cells_and_offsets


@pytest.fixture(scope="module")
def bundle(shipped_models):
    """The shipped default model, loaded for this module alone (the tests replace its heads)."""
    from methods.base import DEFAULT_MODEL

    return ModelBundle.load(str(shipped_models / DEFAULT_MODEL), threads=1)


def _logit(p):
    return float(np.log(p / (1 - p)))


@pytest.fixture()
def hand_made(bundle):
    """Cells with random embeddings; 6 vertices whose embedding at every level is that of the
    cell their pixel falls in (plus noise), 30 vertices unlike the image. Heads accept small
    |f - e| and reject large ones; the offset head always says (0.25, 0.75)."""
    rng = np.random.default_rng(0)
    levels = [rng.normal(size=(r * c, d)).astype(np.float32)
              for (r, c), d in zip(LEVEL_SHAPES, LEVEL_DIMS, strict=True)]
    uv = np.array([[10.0, 10.0], [500.0, 280.0], [256.0, 144.0], [100.0, 200.0], [300.0, 20.0], [511.0, 0.0]])
    cells, _ = cells_and_offsets(uv)
    pos = np.concatenate([levels[lv][cells[:, lv]] for lv in range(7)], axis=1)
    pos += rng.normal(scale=0.01, size=pos.shape)
    neg = rng.normal(size=(30, 768)) + 5.0
    emb = np.concatenate([neg[:10], pos, neg[10:]]).astype(np.float16)
    heads = Heads([-np.ones(d, np.float32) for d in LEVEL_DIMS], [8.0] * 7,
                  np.zeros((2, 128), np.float32), np.array([_logit(0.25), _logit(0.75)], np.float32))
    bundle.heads = heads
    bundle._in_image = None  # the ONNX copy of the level-0 head holds the random weights
    return bundle, emb, ImageEmbedding(levels), cells, np.arange(10, 16)


def test_routes_hand_made_case_exactly(hand_made):
    bundle, emb, image, cells, positives = hand_made
    r = route(bundle, emb, image, RoutingConfig(keep_trace=True, min_in_image=0))
    assert r.level_counts == [6] * 7
    order = np.argsort(r.vertex_index)
    np.testing.assert_array_equal(r.vertex_index[order], positives)
    np.testing.assert_array_equal(r.cell[order], cells[:, 6])
    expect = pixel_of_cell(cells[:, 6], np.tile([0.25, 0.75], (6, 1)))
    np.testing.assert_allclose(r.uv[order], expect, atol=1e-3)
    assert np.all((r.confidence > 0.9) & (r.confidence <= 1.0))
    # the trace holds the true cell of every vertex at every level
    for level, (v, c) in enumerate(r.trace):
        got = {(int(a), int(b)) for a, b in zip(v, c, strict=True)}
        assert {(int(p), int(cells[i, level])) for i, p in enumerate(positives)} <= got


def test_brute_force_start_level_agrees(hand_made):
    bundle, emb, image, cells, positives = hand_made
    r = route(bundle, emb, image, RoutingConfig(start_level=4, min_in_image=0))
    order = np.argsort(r.vertex_index)
    np.testing.assert_array_equal(r.vertex_index[order], positives)
    np.testing.assert_array_equal(r.cell[order], cells[:, 6])


def test_candidates_multiply_hypotheses_without_confidence_filter(hand_made):
    bundle, emb, image, _, _ = hand_made
    cfg = RoutingConfig(in_image_threshold=0.0, confidence_threshold=(0.0,) * 6, candidates=(1, 3, 3, 3, 3, 4))
    r = route(bundle, emb, image, cfg)
    n = len(emb)
    assert len(r) == 4 * n           # every vertex keeps 4 final cells
    assert r.level_counts == [n] * 7
    counts = np.bincount(r.vertex_index, minlength=n)
    assert np.all(counts == 4)
    # no (vertex, cell) pair twice
    assert len(np.unique(r.vertex_index * 4096 + r.cell)) == len(r)
    assert r.uv.shape == (len(r), 2) and np.all(r.uv >= 0) and np.all(r.uv[:, 0] < 512) and np.all(r.uv[:, 1] < 288)


def test_nothing_in_image_gives_empty_result(hand_made):
    bundle, emb, image, _, _ = hand_made
    r = route(bundle, emb[:10], image, RoutingConfig(min_in_image=0))
    assert len(r) == 0 and r.uv.shape == (0, 2) and r.level_counts == [0] * 7


def test_bad_inputs(hand_made):
    bundle, emb, image, _, _ = hand_made
    with pytest.raises(ValueError):
        route(bundle, emb[:, :700], image)
    with pytest.raises(ValueError):
        route(bundle, emb, image, RoutingConfig(candidates=(1, 3)))


def test_correspondences_lift_pixels_with_depth():
    intr = Intrinsics(400.0, 400.0, 320.0, 240.0, 640, 480)
    nf = prepare_frame(np.zeros((480, 640, 3), np.uint8), np.full((480, 640), 2.0, np.float32), intr)
    routed = Routed(np.array([0, 1]), np.array([0, 0]), np.array([[256.0, 144.0], [0.5, 0.5]], np.float32),
                    np.array([0.9, 0.4], np.float32), [2] * 7)
    world = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    c = correspondences(routed, nf, world, np.array([True, False]))
    np.testing.assert_allclose(c.camera_points[0], [0.0, 0.0, 2.0], atol=1e-6)
    # pixel (0.5, 0.5) of the net image is the original pixel (0.625, 0.833)
    np.testing.assert_allclose(c.camera_points[1],
                               [(0.625 - 320) / 400 * 2, (0.5 * 480 / 288 - 240) / 400 * 2, 2.0], atol=1e-6)
    np.testing.assert_array_equal(c.static, [True, False])
    np.testing.assert_allclose(c.world_points, world)


def test_correspondences_undo_portrait_rotation():
    intr = Intrinsics(400.0, 400.0, 240.0, 320.0, 480, 640)
    nf = prepare_frame(np.zeros((640, 480, 3), np.uint8), np.full((640, 480), 2.0, np.float32), intr)
    point = np.array([0.3, -0.2, 2.0])  # original (portrait) camera frame
    u, v = 400 * 0.3 / 2 + 240, 400 * -0.2 / 2 + 320
    uv_net = np.array([[(640 - v) * 512 / 640, u * 288 / 480]], np.float32)
    routed = Routed(np.array([0]), np.array([0]), uv_net, np.array([1.0], np.float32), [1] * 7)
    c = correspondences(routed, nf, np.zeros((1, 3)), np.array([True]))
    np.testing.assert_allclose(c.camera_points[0], point, atol=2e-2)  # nearest-pixel depth, 1 px


def test_unsure_heads_rank_instead_of_emptying(hand_made):
    bundle, emb, image, _, _ = hand_made
    cfg = RoutingConfig(min_in_image=0, in_image_threshold=0.0, confidence_threshold=(1.0,) * 6, min_keep_fraction=0.5)
    r = route(bundle, emb, image, cfg)
    assert r.level_counts[0] == len(emb) and 0 < r.level_counts[-1] < len(emb)
    # the true vertices have the most confident hypotheses, so they survive the ranking
    assert set(range(10, 16)) <= set(r.vertex_index.tolist())


def test_split_levels_route_the_same_as_the_matrix(bundle):
    """route() on the per-level contiguous split gives the hypotheses of route() on the whole
    matrix, and refuses a split of the wrong widths."""
    from methods.paper.routing import split_levels

    rng = np.random.default_rng(5)
    emb = rng.normal(size=(3000, 768)).astype(np.float16)
    image = ImageEmbedding([rng.normal(size=(r * c, d)).astype(np.float32)
                            for (r, c), d in zip(LEVEL_SHAPES, LEVEL_DIMS, strict=True)])
    levels = split_levels(emb, LEVEL_DIMS)
    assert len(levels) == len(LEVEL_DIMS)
    assert all(e.flags.c_contiguous and e.shape == (3000, d) for e, d in zip(levels, LEVEL_DIMS, strict=True))
    cfg = RoutingConfig(min_in_image=500)
    a, b = route(bundle, emb, image, cfg), route(bundle, levels, image, cfg)
    assert len(a) > 0 and a.level_counts == b.level_counts
    for name in ("vertex_index", "cell", "uv", "confidence"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    with pytest.raises(ValueError):
        route(bundle, levels[:-1], image, cfg)
    with pytest.raises(ValueError):
        route(bundle, [levels[0][:10]] + levels[1:], image, cfg)


def test_loaded_scene_holds_its_embeddings_split_by_level(bundle):
    """A worker cuts a scene's stored embeddings per level once, when it loads the scene for
    the paper method (the stored artifacts are untouched)."""
    from core.icp import NO_GRID
    from core.mesh import MeshArrays
    from methods import build
    from methods.base import Artifacts, LoadedScene, Resources

    rng = np.random.default_rng(0)
    n = 400
    vertices = rng.normal(size=(n, 3)).astype(np.float32)
    faces = rng.integers(0, n, size=(2 * n, 3)).astype(np.int32)
    mesh = MeshArrays(vertices, faces, rng.normal(size=(n, 3)).astype(np.float32),
                      rng.integers(0, 255, (n, 3)).astype(np.uint8), np.ones(n, bool), np.array([0.0, 0.0, 1.0]))
    embeddings = rng.normal(size=(n, sum(bundle.level_dims))).astype(np.float16)
    art = Artifacts({"embeddings": embeddings, "icp_grid": NO_GRID}, {"model": bundle.name})
    scene = LoadedScene("s", 1, mesh, {"paper": art}, bundle.name)
    paper = build("paper", resources=Resources({bundle.name: bundle}, bundle.name))
    state = paper.load(scene)
    assert [e.shape for e in state.levels] == [(n, d) for d in bundle.level_dims]
    assert all(e.flags.c_contiguous for e in state.levels)
    np.testing.assert_array_equal(np.concatenate(state.levels, axis=1), embeddings)
    assert art.arrays["embeddings"] is embeddings and state.bundle is bundle


def test_float16_rows_convert_to_the_same_bits():
    from methods.paper.encoders import as_float32

    every = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16)   # NaNs, infs, subnormals too
    rows = np.random.default_rng(0).permutation(every).reshape(256, 256)[:, ::3]     # a strided view
    for x in (every, rows):
        assert np.array_equal(as_float32(x).view(np.uint32), x.astype(np.float32).view(np.uint32))
        assert as_float32(x).shape == x.shape and as_float32(x).dtype == np.float32
    f = np.ones((4, 3), np.float32)
    assert as_float32(f) is f
