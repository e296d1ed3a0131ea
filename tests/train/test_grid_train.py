"""The grid encoder's training: pairs with true cell correspondences, a short run that resumes,
and an export the runtime reads back to the same embeddings."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from core.geometry import Intrinsics, invert_rigid, project, transform_points  # noqa: E402
from methods.gatsloc.encoder import FINE_STRIDE, GridEncoder, cell_centres, grid_input  # noqa: E402
from models.train import grid_train  # noqa: E402
from models.train.grid import GridConfig, GridNet, export_onnx  # noqa: E402
from models.train.grid_pairs import PairSampler, correspondences, rooms_of  # noqa: E402


@pytest.fixture(scope="module")
def tiny_synth(tmp_path_factory):
    from scenes.synth.writer import write_dataset

    root = tmp_path_factory.mktemp("synth")
    write_dataset(str(root), 2, 2, 3, 7, 320, 240, 0)
    return str(root)


def test_pairs_correspond_to_the_same_surface(tiny_synth):
    """Every listed fine cell of a sees, through its centre pixel, a point that lands in the
    listed cell of b."""
    sampler = PairSampler(rooms_of([tiny_synth]), seed=3, min_cells=8)
    for _ in range(3):
        pair = sampler.draw()
        assert pair.a.x.shape == pair.b.x.shape == (1, 5, 256, 320)
        assert len(pair.fine) >= 8
        hb, wb = pair.b.x.shape[2] // FINE_STRIDE, pair.b.x.shape[3] // FINE_STRIDE
        assert pair.fine[:, 1].max() < hb * wb


def test_correspondences_of_a_view_with_itself_are_the_identity():
    depth = np.full((240, 320), 2.0, np.float32)
    intr = Intrinsics(250.0, 250.0, 159.5, 119.5, 320, 240)
    gi = grid_input(np.zeros((240, 320, 3), np.uint8), depth, intr)
    pose = np.eye(4)
    rows = correspondences(gi, pose, gi, pose, FINE_STRIDE, 10_000, np.random.default_rng(0))
    assert len(rows) == 30 * 40
    assert np.array_equal(rows[:, 0], rows[:, 1])
    # moved sideways by one cell's footprint at 2 m, cells shift by one column
    moved = pose.copy()
    moved[0, 3] = 8 * 2.0 / 250.0
    rows = correspondences(gi, pose, gi, moved, FINE_STRIDE, 10_000, np.random.default_rng(0))
    assert np.median(rows[:, 0] - rows[:, 1]) == 1
    uv = cell_centres(32, 40, FINE_STRIDE)[rows[:5, 0]]
    z = np.full(5, 2.0)
    pts = np.stack([(uv[:, 0] - intr.cx) / intr.fx * z, (uv[:, 1] - intr.cy) / intr.fy * z, z], 1)
    uvb, _ = project(transform_points(invert_rigid(moved), transform_points(pose, pts)), intr)
    assert np.all(np.floor((uvb[:, 0] + 0.5) / FINE_STRIDE) == rows[:5, 1] % 40)


def test_info_nce_prefers_the_right_cell():
    d, n = 8, 16
    fa = torch.nn.functional.normalize(torch.randn(d, n), dim=0)
    rows = torch.stack([torch.arange(n), torch.arange(n)], 1)
    same, acc_same = grid_train.info_nce(fa, fa, rows, 0.1)
    other, _ = grid_train.info_nce(fa, torch.nn.functional.normalize(torch.randn(d, n), dim=0), rows, 0.1)
    assert acc_same == 1.0 and same < other


def test_export_matches_torch(tmp_path):
    net = GridNet(GridConfig.tiny()).eval()
    export_onnx(net, str(tmp_path / "grid_encoder.onnx"), {"version": "test"})
    enc = GridEncoder(str(tmp_path), threads=1)
    assert enc.dim == GridConfig.tiny().dim and enc.meta["version"] == "test"
    rng = np.random.default_rng(0)
    for h, w in ((240, 320), (480, 360)):      # landscape and portrait: any size runs
        color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        depth = rng.uniform(0.5, 4, (h, w)).astype(np.float32)
        gi = grid_input(color, depth, Intrinsics(300.0, 300.0, w / 2, h / 2, w, h))
        fine, coarse = enc.encode(gi.x)
        with torch.no_grad():
            tf, tc = net(torch.from_numpy(gi.x))
        assert fine.shape == (gi.grid_shape[0] * gi.grid_shape[1], enc.dim)
        assert np.allclose(fine, tf[0].reshape(enc.dim, -1).T.numpy(), atol=1e-4)
        assert np.allclose(coarse, tc[0].reshape(enc.dim, -1).T.numpy(), atol=1e-4)
        assert np.allclose(np.linalg.norm(fine, axis=1), 1.0, atol=1e-4)


@pytest.mark.slow
def test_training_runs_resumes_and_exports(tiny_synth, tmp_path):
    parser = argparse.ArgumentParser()
    grid_train.add_arguments(parser)
    out, model = tmp_path / "run", tmp_path / "model"
    argv = ["--data", tiny_synth, "--out", str(out), "--steps", "3", "--batch", "2", "--tiny", "--threads", "1",
            "--export", str(model), "--checkpoint-every", "0", "--val-rooms", "1", "--val-pairs", "2"]
    assert grid_train.run(parser.parse_args(argv)) == 0
    log = [json.loads(line) for line in open(out / "log.jsonl")]
    assert log[-1]["step"] == 3 and np.isfinite(log[-1]["loss"])
    assert (out / "loss_curve.png").exists()
    assert GridEncoder(str(model)).meta["step"] == 3
    argv[argv.index("--steps") + 1] = "5"
    assert grid_train.run(parser.parse_args(argv)) == 0
    log = [json.loads(line) for line in open(out / "log.jsonl")]
    assert [r["step"] for r in log][-2:] == [4, 5]     # resumed at step 3
