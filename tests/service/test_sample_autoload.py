"""The sample scene is registered at start when configured and absent, and not again when present."""
from __future__ import annotations

import json

from fastapi.testclient import TestClient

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


def test_sample_registered_once(tmp_path, room, bundles, frame):
    store = MemoryStore()
    s = Settings(sample_scene=True, sample_scene_dir=sample_dir(tmp_path, room), sample_scene_id="sample")
    with TestClient(create_app(s, store=store, bundles=bundles)) as c:
        info = c.get("/scenes/sample").json()
        assert info["version"] == 1 and info["static_vertices"] == int((~room.movable).sum())
        assert c.post("/scenes/sample/localize", files=frame.files(), data=frame.form()).status_code == 200
    with TestClient(create_app(s, store=store, bundles=bundles)) as c:
        assert c.get("/scenes/sample").json()["version"] == 1


def test_sample_off_or_missing(tmp_path, bundles):
    for s in (Settings(sample_scene=False), Settings(sample_scene=True, sample_scene_dir=tmp_path / "none")):
        with TestClient(create_app(s, store=MemoryStore(), bundles=bundles)) as c:
            assert c.get("/scenes").json() == {"scenes": []}
            assert c.get("/healthz").status_code == 200


def test_default_settings_point_at_the_repository(monkeypatch):
    import os

    for key in [k for k in os.environ if k.startswith("RELOC_")]:
        monkeypatch.delenv(key)
    s = Settings()
    assert s.sample_scene and s.sample_scene_dir == REPO_ROOT / "scenes" / "sample"
    assert s.models_dir == REPO_ROOT / "models" and s.store == "memory" and s.port == 8000


def test_shipped_sample_scene_registers_and_localizes(bundles):
    """What `make run` does with scenes/sample, with the test model instead of the shipped one."""
    sample = REPO_ROOT / "scenes" / "sample"
    meta = json.loads((sample / "scene.json").read_text())
    intr = meta["intrinsics"]
    color = sorted((sample / "frames").glob("frame-*.color.*"))[0]
    depth = color.with_name(color.name.split(".")[0] + ".depth.png")
    s = Settings(sample_scene=True)
    with TestClient(create_app(s, store=MemoryStore(), bundles=bundles)) as c:
        info = c.get("/scenes/sample").json()
        assert info["vertices"] == meta["vertices"] and info["static_vertices"] < info["vertices"]
        r = c.post("/scenes/sample/localize",
                   files={"rgb": (color.name, color.read_bytes()), "depth": (depth.name, depth.read_bytes())},
                   data={k: str(intr[k]) for k in ("fx", "fy", "cx", "cy")} | {"depth_scale": str(meta["depth_scale"])})
        assert r.status_code == 200, r.text
        assert r.json()["scene_version"] == info["version"] and r.json()["nan"] == (r.json()["pose"] is None)
