"""'gatsloc' on its own: the encoder's input, the pose envelope of the learned views, the table
learned from them, routing, and answers on the committed sample scene (a changed configuration
the encoder never saw)."""
from __future__ import annotations

import numpy as np
import pytest

from core.geometry import Intrinsics, rotation_error_deg
from core.mesh import MeshArrays, SceneMesh
from core.render import MeshRenderer
from core.timing import StageClock
from methods import build
from methods.base import Frame
from methods.gatsloc import GatsLoc
from methods.gatsloc.encoder import GridEncoder, grid_input
from methods.gatsloc.match import MatchConfig, cell_depths, route
from methods.gatsloc.table import LearnConfig, VertexTable, envelope_poses, voxel_rows
from scenes import open_dataset
from service.scene.registration import load_record, prepare_record

SAMPLE = "scenes/sample"


@pytest.fixture(scope="module")
def encoder(shipped_models) -> GridEncoder:
    return GridEncoder(str(shipped_models / "gatsloc-grid"), threads=1)


@pytest.fixture(scope="module")
def sample():
    ds = open_dataset(SAMPLE)
    mesh = ds.reference_mesh("sample")
    frames = list(ds.frames(ds.sequences()[0]))
    return mesh, frames


@pytest.fixture(scope="module")
def learned(sample):
    """The sample scene registered and learned from 400 views, loaded by a worker."""
    mesh, _ = sample
    method = build("gatsloc", overrides={"learn": {"views": 400}})
    record = prepare_record(mesh, [method], "sample")
    record.version = 1
    return method, record, load_record(record, [method])


def test_grid_input_keeps_aspect_and_pads():
    intr = Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    color = np.full((480, 640, 3), 100, np.uint8)
    depth = np.full((480, 640), 2.0, np.float32)
    depth[:10] = np.nan
    gi = grid_input(color, depth, intr)
    assert gi.x.shape == (1, 5, 256, 320) and gi.depth.shape == (240, 320)
    assert gi.intrinsics.fx == pytest.approx(250.0) and gi.intrinsics.width == 320
    assert np.all(gi.x[0, :, 240:] == 0)                         # padding carries nothing
    assert np.all(gi.x[0, 4, :5] == 0) and np.all(gi.x[0, 4, 10:240] == 1)   # NaN depth is no depth
    blind = grid_input(color, None, intr)
    assert np.all(blind.x[0, 3:] == 0)
    portrait = grid_input(np.zeros((640, 480, 3), np.uint8), None, Intrinsics(500.0, 500.0, 239.5, 319.5, 480, 640))
    assert portrait.x.shape[3] == 320 and portrait.x.shape[2] % 32 == 0 and portrait.depth.shape == (427, 320)


def test_cell_depths_take_a_valid_pixel_of_the_cell():
    intr = Intrinsics(250.0, 250.0, 159.5, 119.5, 320, 240)
    depth = np.zeros((240, 320), np.float32)
    depth[:8, :8] = 1.0          # cell 0: full
    depth[0:8, 8:16:2] = 3.0     # cell 1: half its pixels, not the centre
    depth[8:10, 0:2] = 2.0       # cell 40: four pixels only (too few)
    z = cell_depths(grid_input(np.zeros((240, 320, 3), np.uint8), depth, intr), 8)
    assert z[0] == 1.0 and z[1] == 3.0 and z[40] == 0.0 and z[2] == 0.0


def test_voxel_rows_group_static_vertices_only():
    v = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.2, 0, 0], [0.21, 0, 0]])
    rows, m = voxel_rows(v, np.array([True, True, True, False]), 0.06)
    assert m == 2 and rows[0] == rows[1] != rows[2] and rows[3] == -1


def test_envelope_spans_heights_pitch_and_roll(sample):
    mesh, _ = sample
    cfg = LearnConfig(views=200)
    renderer = MeshRenderer(mesh.vertices, mesh.faces, mesh.colors)
    poses = envelope_poses(mesh.vertices, mesh.up, renderer, cfg)
    assert len(poses) >= 150
    heights = poses[:, 2, 3]
    assert heights.min() < 0.6 and heights.max() > 1.9          # floor to ceiling of a 2.5 m room
    forward, right = poses[:, :3, 2], poses[:, :3, 0]
    pitch = np.degrees(np.arcsin(np.clip(forward[:, 2], -1, 1)))
    roll = np.degrees(np.arcsin(np.clip(right[:, 2], -1, 1)))
    assert pitch.min() < -40 and pitch.max() > 40 and np.abs(pitch).max() <= cfg.max_pitch_deg + 1e-6
    assert np.abs(roll).max() > 20 and np.abs(roll).max() <= cfg.max_roll_deg + 1e-6
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    assert np.all((poses[:, :3, 3] > lo) & (poses[:, :3, 3] < hi))


def test_depth_bins_keep_distances_apart():
    from methods.gatsloc.table import depth_bin

    assert depth_bin(np.array([0.5, 1.5, 2.9, 3.0, 7.0]), (1.5, 3.0)).tolist() == [0, 1, 1, 2, 2]


@pytest.mark.slow
def test_learned_table(learned, sample):
    method, record, scene = learned
    mesh, _ = sample
    table = VertexTable.from_arrays(record.artifacts["gatsloc"].arrays)
    assert 1000 < len(table) < len(mesh.vertices)
    bins = len(LearnConfig().depth_bins) + 1
    assert table.fine.dtype == np.int8 and table.fine.shape[1:] == (bins, method.encoder().dim)
    assert np.allclose(np.linalg.norm(table.fine.astype(np.float32) / 127, axis=2), 1.0, atol=0.02)
    lo, hi = mesh.vertices.min(axis=0) - 0.05, mesh.vertices.max(axis=0) + 0.05
    assert np.all((table.points >= lo) & (table.points <= hi))
    assert record.artifacts["gatsloc"].meta["encoder"] == "gatsloc-grid"
    assert record.artifacts["gatsloc"].nbytes < 40e6 * len(mesh.vertices) / 100_000


@pytest.mark.slow
def test_route_matches_are_one_to_one(learned, sample):
    method, _, scene = learned
    _, frames = sample
    f = frames[0]
    state = scene.state("gatsloc")
    gi = grid_input(f.color, f.depth, f.intrinsics)
    fine, coarse = state.encoder.encode(gi.x)
    for gate in ("cell", "none"):
        m = route(gi, fine, coarse, state.table, state.matrices, MatchConfig(gate=gate))
        assert len(m) > 20
        assert len(np.unique(m.cell)) == len(m) and len(np.unique(m.row)) == len(m)
        assert np.all(m.camera[:, 2] > 0) and np.all(m.score >= MatchConfig().min_similarity)


@pytest.mark.slow
def test_localizes_the_sample_scene(learned, sample):
    """A changed configuration the encoder never saw, learned from 400 renders only."""
    method, _, scene = learned
    _, frames = sample
    right = 0
    for f in frames:
        out = method.localize(Frame(f.color, f.depth, f.intrinsics), scene)
        assert out.method == "gatsloc" and 0.0 <= out.confidence <= 1.0
        if out.world_from_camera is not None:
            t = np.linalg.norm(out.world_from_camera[:3, 3] - f.world_from_camera[:3, 3])
            r = rotation_error_deg(out.world_from_camera[:3, :3], f.world_from_camera[:3, :3])
            right += int(t <= 0.05 and r <= 5.0)
    assert right >= len(frames) // 2


@pytest.mark.slow
def test_hypotheses_are_distinct_poses(learned, sample):
    method, _, scene = learned
    _, frames = sample
    f = frames[0]
    poses, n = method.hypotheses(Frame(f.color, f.depth, f.intrinsics), scene, StageClock())
    assert n > 0 and 1 <= len(poses) <= method.config.hypotheses
    if len(poses) > 1:
        assert not np.allclose(poses[0], poses[1])


def test_without_the_encoder_the_method_is_unavailable(tmp_path, room):
    from methods.base import MethodUnavailable, Registration, Resources
    from methods.gatsloc import GatsLocConfig

    method = GatsLoc(GatsLocConfig(), Resources(models_dir=str(tmp_path)))
    mesh = SceneMesh(room.vertices, room.faces, room.colors, room.semantic, room.movable, np.array([0.0, 0, 1]))
    with pytest.raises(MethodUnavailable, match="gatsloc-grid"):
        method.prepare(Registration(MeshArrays.of(mesh)), StageClock())


def test_gate_groups_split_crowded_voxels():
    from methods.gatsloc.match import _groups

    pts = np.array([[0.01 * i, 0.0, 0.0] for i in range(11)] + [[1.0, 1.0, 1.0]], np.float32)
    group_of, members = _groups(pts, 0.18, 4)
    # eleven rows in one voxel -> groups of 4, 4 and 3; the far row alone
    sizes = sorted(int((members[g] >= 0).sum()) for g in range(len(members)))
    assert sizes == [1, 3, 4, 4]
    for g in range(len(members)):
        rows = members[g][members[g] >= 0]
        assert np.all(group_of[rows] == g)
    assert len(np.unique(np.concatenate([m[m >= 0] for m in members]))) == len(pts)


def test_ratio_test_vetoes_only_far_rows_that_score_close():
    """_finish keeps a fine cell when no candidate row more than ratio_distance from its best
    scores within `ratio` of it: the same cells as the test written out over every candidate."""
    from methods.gatsloc.match import _finish

    rng = np.random.default_rng(3)
    gi = grid_input(np.zeros((96, 128, 3), np.uint8), np.full((96, 128), 2.0, np.float32),
                    Intrinsics(100.0, 100.0, 64.0, 48.0, 128, 96))
    hf, wf = gi.grid_shape
    m, k, f = 200, 12, hf * wf
    table = VertexTable(np.zeros((m, 3, 4), np.int8), np.zeros((m, 3, 4), np.int8),
                        rng.uniform(0, 1.0, (m, 3)).astype(np.float32), np.ones(m, np.int32), np.array([1.5, 3.0]))
    fcells = np.arange(f)
    cand = np.stack([rng.choice(m, k, replace=False) for _ in range(f)])
    sims = rng.uniform(0.3, 0.9, (f, k)).astype(np.float32)
    cfg = MatchConfig(ratio=0.05, ratio_distance=0.25, min_similarity=0.3, max_matches=10_000)
    z = np.full(f, 2.0, np.float32)
    out = _finish(gi, fcells, cand, sims, table, z, cfg, np.zeros(0, np.int64), np.zeros(0, np.int64))
    best = np.argmax(sims, axis=1)
    r1 = cand[fcells, best]
    dist = np.linalg.norm(table.points[cand] - table.points[r1][:, None], axis=-1)
    s2 = np.where(dist > cfg.ratio_distance, sims, -1.0).max(axis=1)
    passing = set(np.flatnonzero(sims[fcells, best] - s2 >= cfg.ratio))
    assert 0 < len(passing) < f
    assert set(out.cell.tolist()) <= passing
    # one cell per row: each passing row is kept by its best-scoring cell
    claims = {}
    for c in passing:
        if r1[c] not in claims or sims[c, best[c]] > sims[claims[r1[c]], best[claims[r1[c]]]]:
            claims[r1[c]] = c
    assert sorted(out.cell.tolist()) == sorted(claims.values())
    assert np.all(out.camera[:, 2] == 2.0)
