"""ONNX export: torch vs onnxruntime parity, metadata in the files, the random fixture model."""
from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from core.geometry import LEVEL_DIMS, LEVEL_SHAPES, Intrinsics
from methods.paper.encoders import ModelBundle
from methods.paper.preprocess import NetFrame
from models.train.export import export_model, export_random_model
from models.train.networks import GatsLoc, NetConfig


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(3)
    model = GatsLoc(NetConfig.tiny())
    # Non-trivial batch-norm statistics, so that eval-mode export is really exercised.
    model.image.train()
    with torch.no_grad():
        for _ in range(2):
            model.image(torch.randn(2, 4, 288, 512) * 2 + 0.5)
    model.eval()
    out = str(tmp_path_factory.mktemp("m") / "parity")
    export_model(model, out, "parity")
    return model, out


def test_image_encoder_parity(exported):
    model, out = exported
    bundle = ModelBundle.load(out)
    x = np.random.default_rng(0).normal(size=(1, 4, 288, 512)).astype(np.float32)
    frame = NetFrame(x, np.zeros((288, 512, 3), np.uint8), np.zeros((288, 512), np.float32),
                     Intrinsics(1, 1, 1, 1, 512, 288), np.eye(4), False)
    got = bundle.encode_image(frame).levels
    with torch.no_grad():
        ref = [t[0].numpy() for t in model.image(torch.from_numpy(x))]
    for g, r, shape, dim in zip(got, ref, LEVEL_SHAPES, LEVEL_DIMS, strict=True):
        assert g.shape == (shape[0] * shape[1], dim)
        assert np.max(np.abs(g - r)) < 1e-4 * max(1.0, np.max(np.abs(r)))


@pytest.mark.parametrize("n", [1, 37, 500])
def test_mesh_encoder_parity_dynamic_vertex_count(exported, n):
    model, out = exported
    bundle = ModelBundle.load(out)
    rng = np.random.default_rng(n)
    feats = rng.normal(size=(n, 12)).astype(np.float32)
    nbr = rng.integers(-1, n, (n, bundle.neighbours)).astype(np.int32)
    got = bundle.embed_mesh(feats, nbr)
    with torch.no_grad():
        ref = model.mesh(torch.from_numpy(feats), torch.from_numpy(nbr.astype(np.int64))).numpy()
    assert got.shape == (n, 768) and got.dtype == np.float16
    # float16 storage: relative error ~1e-3
    assert np.max(np.abs(got.astype(np.float32) - ref)) < 2e-3 * max(1.0, np.max(np.abs(ref)))


def test_metadata_is_in_the_files(exported):
    _, out = exported
    for f in ("image_encoder.onnx", "mesh_encoder.onnx"):
        props = {p.key: p.value for p in onnx.load(f"{out}/{f}").metadata_props}
        meta = json.loads(props["reloc"])
        assert meta["level_shapes"] == [list(s) for s in LEVEL_SHAPES]
        assert meta["level_dims"] == list(LEVEL_DIMS)
        assert (meta["input_height"], meta["input_width"]) == (288, 512)
        assert meta["width"] == NetConfig.tiny().width
        assert "normalisation" in meta and "version" in meta


def test_random_model_loads(tmp_path):
    path = export_random_model(str(tmp_path / "rnd"), seed=1)
    bundle = ModelBundle.load(path)
    assert bundle.meta["trained"] is False
    assert bundle.level_dims == list(LEVEL_DIMS)


def test_planned_mesh_forward_equals_full_forward():
    import trimesh

    from models.train.data import layer_plan
    torch.manual_seed(0)
    enc = GatsLoc(NetConfig.tiny()).mesh.eval()
    m = trimesh.creation.icosphere(subdivisions=4)
    from methods.paper.features import neighbour_lists
    nbr = neighbour_lists(m.faces, len(m.vertices), 8).astype(np.int64)
    feats = torch.randn(len(m.vertices), 12)
    wanted = np.array([3, 17, 400, 2000])
    ball, plan = layer_plan(nbr, wanted, len(enc.blocks))
    assert len(ball) < len(m.vertices)
    with torch.no_grad():
        full = enc(feats, torch.from_numpy(nbr))[wanted]
        part = enc.forward_plan(feats[torch.from_numpy(ball)],
                                [(torch.from_numpy(r), torch.from_numpy(n)) for r, n in plan])
    torch.testing.assert_close(part, full, atol=1e-5, rtol=1e-5)


def test_in_image_head_onnx_matches_numpy(exported):
    _, out = exported
    bundle = ModelBundle.load(out)
    assert bundle._in_image is not None
    rng = np.random.default_rng(1)
    e0 = rng.normal(size=(300, 256)).astype(np.float16)
    f0 = rng.normal(size=256).astype(np.float32)
    np.testing.assert_allclose(bundle.in_image_probability(e0, f0), bundle.heads.confidence(0, f0[None], e0), atol=1e-5)
