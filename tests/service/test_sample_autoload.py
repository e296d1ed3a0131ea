"""The sample scene is registered at start when configured and absent, and not again when present."""
from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

import service.runtime
from service.app import create_app
from service.settings import REPO_ROOT, Settings
from service.store import MemoryStore


def sample_dir(tmp_path, room):
    d = tmp_path / "sample"
    d.mkdir()
    (d / "mesh.ply").write_bytes(room.mesh_ply)
    (d / "semantic.ply").write_bytes(room.semantic_ply)
    (d / "scene.json").write_text(json.dumps({"up": [0, 0, 1], "dynamic_classes": [[200, 30, 30]],
                                              "intrinsics": {"fx": 260, "fy": 260, "cx": 160, "cy": 120,
                                                             "width": 320, "height": 240}, "depth_scale": 1000}))
    return d


@pytest.mark.usefixtures("fast_registration")
def test_sample_registered_once(tmp_path, room, frame, monkeypatch):
    store = MemoryStore()
    monkeypatch.setattr(service.runtime, "SAMPLE_SCENE_DIR", sample_dir(tmp_path, room))
    monkeypatch.setattr(service.runtime, "SAMPLE_SCENE_ID", "first")
    s = Settings(sample_scene=True)
    with TestClient(create_app(s, store=store, bundles={})) as c:
        info = c.get("/scenes/first").json()
        assert info["version"] == 1 and info["static_vertices"] == int((~room.movable).sum())
        assert info["methods"] == ["views"]
        r = c.post("/scenes/first/localize", files=frame.files(), data=frame.form())
        assert r.status_code == 200 and r.json()["method"] == "views"
    with TestClient(create_app(s, store=store, bundles={})) as c:
        assert c.get("/scenes/first").json()["version"] == 1


def test_sample_off_or_missing(tmp_path, monkeypatch):
    for on, directory in ((False, service.runtime.SAMPLE_SCENE_DIR), (True, tmp_path / "none")):
        monkeypatch.setattr(service.runtime, "SAMPLE_SCENE_DIR", directory)
        with TestClient(create_app(Settings(sample_scene=on), store=MemoryStore(), bundles={})) as c:
            assert c.get("/scenes").json() == {"scenes": []}
            assert c.get("/healthz").status_code == 200


def test_default_settings_point_at_the_repository(monkeypatch):
    import os

    for key in [k for k in os.environ if k.startswith("RELOC_")]:
        monkeypatch.delenv(key)
    s = Settings()
    assert s.sample_scene and service.runtime.SAMPLE_SCENE_DIR == REPO_ROOT / "scenes" / "sample"
    assert service.runtime.SAMPLE_SCENE_ID == "sample" and (service.runtime.SAMPLE_SCENE_DIR / "mesh.ply").exists()
    assert s.models_dir == REPO_ROOT / "models" and s.store == "memory" and s.port == 8000
    assert s.method == "views" and s.method_names == ["views"] and s.presets == {"views": "default"}


def test_shipped_sample_scene_registers_and_localizes():
    """What `make run` does with scenes/sample (the default method reads no model; the test
    services' sparse view index, RELOC_PRESET=sparse)."""
    sample = REPO_ROOT / "scenes" / "sample"
    meta = json.loads((sample / "scene.json").read_text())
    intr = meta["intrinsics"]
    color = sorted((sample / "frames").glob("frame-*.color.*"))[0]
    depth = color.with_name(color.name.split(".")[0] + ".depth.png")
    s = Settings(sample_scene=True)
    with TestClient(create_app(s, store=MemoryStore())) as c:
        info = c.get("/scenes/sample").json()
        assert info["vertices"] == meta["vertices"] and info["static_vertices"] < info["vertices"]
        r = c.post("/scenes/sample/localize",
                   files={"rgb": (color.name, color.read_bytes()), "depth": (depth.name, depth.read_bytes())},
                   data={k: str(intr[k]) for k in ("fx", "fy", "cx", "cy")} | {"depth_scale": str(meta["depth_scale"])})
        assert r.status_code == 200, r.text
        assert r.json()["scene_version"] == info["version"] and r.json()["nan"] == (r.json()["pose"] is None)
