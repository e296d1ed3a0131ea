from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from models.train.export import export_random_model
from core.geometry import Intrinsics, LEVEL_DIMS, LEVEL_SHAPES
from methods.paper.encoders import DEFAULT_MODEL, ModelBundle, available_models
from methods.paper.preprocess import prepare_frame


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return export_random_model(str(tmp_path_factory.mktemp("models") / "rnd"), seed=0)


def test_encode_image_shapes(bundle_dir):
    b = ModelBundle.load(bundle_dir)
    rng = np.random.default_rng(0)
    nf = prepare_frame(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                       rng.uniform(0.5, 4, (480, 640)).astype(np.float32), Intrinsics(500, 500, 320, 240, 640, 480))
    emb = b.encode_image(nf)
    assert [l.shape for l in emb.levels] == [(r * c, d) for (r, c), d in zip(LEVEL_SHAPES, LEVEL_DIMS)]
    assert all(np.all(np.isfinite(l)) for l in emb.levels)


def test_embed_mesh_checks_inputs(bundle_dir):
    b = ModelBundle.load(bundle_dir)
    with pytest.raises(ValueError):
        b.embed_mesh(np.zeros((10, 11), np.float32), np.zeros((10, b.neighbours), np.int32))
    with pytest.raises(ValueError):
        b.embed_mesh(np.zeros((10, 12), np.float32), np.zeros((10, b.neighbours + 1), np.int32))
    assert b.embed_mesh(np.zeros((0, 12), np.float32), np.zeros((0, b.neighbours), np.int32)).shape == (0, 768)


def test_load_rejects_incomplete_or_mismatched_dirs(bundle_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(bundle_dir, broken)
    os.remove(broken / "heads.npz")
    with pytest.raises(FileNotFoundError):
        ModelBundle.load(str(broken))
    other = export_random_model(str(tmp_path / "other"), seed=5)
    mixed = tmp_path / "mixed"
    shutil.copytree(bundle_dir, mixed)
    shutil.copy(os.path.join(other, "mesh_encoder.onnx"), mixed / "mesh_encoder.onnx")
    with pytest.raises(ValueError):
        ModelBundle.load(str(mixed))


def test_available_models_and_default(bundle_dir):
    root = os.path.dirname(bundle_dir)
    assert available_models(root) == {"rnd": bundle_dir}
    assert isinstance(DEFAULT_MODEL, str) and DEFAULT_MODEL
