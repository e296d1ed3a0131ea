from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from core.geometry import LEVEL_DIMS, LEVEL_SHAPES, Intrinsics
from methods.base import DEFAULT_MODEL
from methods.paper.encoders import ModelBundle, available_models
from methods.paper.preprocess import prepare_frame


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory, shipped_models):
    """A copy of the shipped default model, installed as 'rnd' in a models folder of its own."""
    out = tmp_path_factory.mktemp("models") / "rnd"
    shutil.copytree(shipped_models / DEFAULT_MODEL, out)
    return str(out)


def _other_model(src: str, dst) -> str:
    """A copy of the model at `src` whose metadata says it is another model (another version)."""
    import json

    import onnx

    shutil.copytree(src, dst)
    for name in ("mesh_encoder.onnx", "image_encoder.onnx"):
        model = onnx.load(os.path.join(dst, name))
        for prop in model.metadata_props:
            if prop.key == "reloc":
                meta = json.loads(prop.value)
                meta["version"] = f"{meta.get('version', '')}-other"
                prop.value = json.dumps(meta)
        onnx.save(model, os.path.join(dst, name))
    return str(dst)


def test_encode_image_shapes(bundle_dir):
    b = ModelBundle.load(bundle_dir)
    rng = np.random.default_rng(0)
    nf = prepare_frame(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                       rng.uniform(0.5, 4, (480, 640)).astype(np.float32), Intrinsics(500, 500, 320, 240, 640, 480))
    emb = b.encode_image(nf)
    assert [lv.shape for lv in emb.levels] == [(r * c, d) for (r, c), d in zip(LEVEL_SHAPES, LEVEL_DIMS, strict=True)]
    assert all(np.all(np.isfinite(lv)) for lv in emb.levels)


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
    other = _other_model(bundle_dir, tmp_path / "other")
    ModelBundle.load(other)   # whole, it loads
    mixed = tmp_path / "mixed"
    shutil.copytree(bundle_dir, mixed)
    shutil.copy(os.path.join(other, "mesh_encoder.onnx"), mixed / "mesh_encoder.onnx")
    with pytest.raises(ValueError):
        ModelBundle.load(str(mixed))


def test_available_models_and_default(bundle_dir):
    root = os.path.dirname(bundle_dir)
    assert available_models(root) == {"rnd": bundle_dir}
    assert isinstance(DEFAULT_MODEL, str) and DEFAULT_MODEL
