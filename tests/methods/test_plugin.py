"""Adding a localisation method is one new module (a `methods.base.Method` subclass) plus one
registry line: here a method defined in this test, 'centroid', that stores the mesh's vertex
centroid as its artifact and answers the identity rotation at that point, 'limited'. The store,
the runtime and the HTTP API serve it without knowing it: registration stores its artifacts
(SceneInfo `methods`), a localisation names it (method=centroid), the Redis store round-trips
its arrays, and an unknown method name answers 422."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from fastapi.testclient import TestClient

import methods
from core.timing import StageClock
from methods.base import Artifacts, Frame, LoadedScene, Method, Outcome, Registration
from service.settings import Settings
from service.store.redis import RedisStore
from tests.support import settled

TOKEN = "plugin-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}


@dataclass
class CentroidConfig:
    confidence: float = 0.25
    min_valid_depth: float = 0.05


class Centroid(Method[CentroidConfig, np.ndarray]):
    """The pose at the mesh's vertex centroid, identity rotation: never trusted ('limited')."""

    name = "centroid"
    Config = CentroidConfig
    presets = {"default": {}, "sure": {"confidence": 0.9}}

    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        centroid = registration.mesh.vertices.astype(np.float64).mean(axis=0)
        clock.lap("centroid")
        return Artifacts({"centroid": centroid}, {"vertices": len(registration.mesh)}, self.format)

    def load(self, scene: LoadedScene) -> np.ndarray:
        return np.asarray(scene.artifacts[self.name].arrays["centroid"], np.float64)

    def answer(self, _frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        pose = np.eye(4)
        pose[:3, 3] = scene.state(self.name)
        clock.lap("centroid")
        return Outcome(pose, self.config.confidence, "limited", "low_confidence", 0, clock.times)


@pytest.fixture
def centroid(monkeypatch):
    """The one line that adds the method."""
    monkeypatch.setitem(methods.REGISTRY, "centroid", "tests.methods.test_plugin:Centroid")


@pytest.fixture
def serve(centroid, fast_registration, open_client):
    """serve(scene_store=None, **settings) -> an entered TestClient of the service (the
    views method and 'centroid' unless the settings say otherwise)."""
    del centroid, fast_registration  # requested for their side effect

    def make(scene_store=None, **kw):
        if isinstance(scene_store, RedisStore):
            kw.setdefault("store", "redis")
            kw.setdefault("jobs", "inline")
        s = Settings(**{"sample_scene": False, "admin_token": TOKEN, "methods": "views,centroid", **kw})
        return open_client(s, scene_store)

    return make


def register(client: TestClient, room, scene_id: str = "room"):
    files = {"mesh": ("mesh.ply", room.mesh_ply), "semantic_mesh": ("semantic.ply", room.semantic_ply)}
    return settled(client, client.put(f"/admin/scenes/{scene_id}", headers=ADMIN, files=files,
                                      data={"dynamic_classes": "[[200, 30, 30]]"}), ADMIN)


def localize(client: TestClient, frame, scene_id: str = "room", **form):
    return client.post(f"/scenes/{scene_id}/localize", files=frame.files(), data=frame.form(**form))


@pytest.mark.usefixtures("centroid")
def test_the_registry_line_is_all_the_registry_needs():
    cls = methods.method_class("centroid")
    assert issubclass(cls, Method) and cls.name == "centroid"
    assert methods.with_requirements(["centroid", "views"]) == ["centroid", "views"]
    assert methods.configure("centroid").confidence == 0.25
    assert methods.configure("centroid", {"centroid": "sure"}).confidence == 0.9
    assert methods.configure("centroid", overrides={"confidence": 0.5}).confidence == 0.5
    assert methods.parse_presets("sure", ["views", "centroid"]) == {"views": "default", "centroid": "sure"}
    assert Settings(methods="centroid", method="centroid", preset="").method_names == ["centroid"]
    # RELOC_PRESET names a preset of some method that runs, or the settings are refused
    with pytest.raises(Exception, match="no method of centroid has a preset 'sparse'"):
        Settings(methods="centroid", method="centroid", preset="sparse")
    assert Settings(methods="centroid", method="centroid", preset="sure").presets == {"centroid": "sure"}


def test_without_the_registry_line_the_method_is_unknown():
    assert "centroid" not in methods.REGISTRY
    with pytest.raises(ValueError, match="unknown method 'centroid'"):
        methods.method_class("centroid")
    with pytest.raises(Exception, match="unknown method"):
        Settings(methods="views,centroid")


def test_served_end_to_end(serve, room, frame):
    c = serve()
    assert c.get("/readyz").json()["methods"] == ["views", "centroid"]
    r = register(c, room)
    assert r.status_code == 201, r.text
    assert r.json()["methods"] == ["centroid", "views"]
    assert c.get("/scenes/room").json()["methods"] == ["centroid", "views"]
    record = c.app.state.runtime.store.get("room")
    centre = room.vertices.astype(np.float64).mean(axis=0)
    np.testing.assert_allclose(record.artifacts["centroid"].arrays["centroid"], centre)
    assert record.artifacts["centroid"].meta == {"vertices": len(room.vertices)}

    body = localize(c, frame, method="centroid").json()
    assert body["method"] == "centroid" and body["status"] == "limited" and body["reason"] == "low_confidence"
    assert body["confidence"] == 0.25 and body["scene_version"] == 1
    pose = np.array(body["pose"])
    np.testing.assert_allclose(pose[:3, :3], np.eye(3))
    np.testing.assert_allclose(pose[:3, 3], centre)
    assert "centroid" in body["timing_ms"] and "decode" in body["timing_ms"]
    # the configured method answers when none is named; every method shares the depth check
    assert localize(c, frame).json()["method"] == "views"
    from tests.conftest import png_bytes

    empty = c.post("/scenes/room/localize", files=frame.files(depth=png_bytes(np.zeros((240, 320), np.uint16))),
                   data={**frame.form(), "method": "centroid"}).json()
    assert (empty["method"], empty["status"], empty["reason"]) == ("centroid", "failed", "depth_mostly_missing")

    r = localize(c, frame, method="no-such-method")
    assert r.status_code == 422 and "no-such-method" in r.json()["detail"] and "centroid" in r.json()["detail"]
    text = c.get("/metrics").text
    assert 'reloc_localize_stage_seconds_count{stage="centroid"} 1' in text


def test_a_deployment_of_the_method_alone(serve, room, frame):
    """RELOC_METHOD=centroid RELOC_METHODS=centroid: registration prepares it alone, and it
    answers every localisation; the views method is not run, so naming it is 422."""
    c = serve(method="centroid", methods="centroid", preset="")
    assert register(c, room).json()["methods"] == ["centroid"]
    assert localize(c, frame).json()["method"] == "centroid"
    r = localize(c, frame, method="views")
    assert r.status_code == 422 and "not run by this service" in r.json()["detail"]


@pytest.mark.redis
def test_the_redis_store_round_trips_its_artifacts(serve, room, frame, redis_url, redis_prefix):
    """Registered through one worker, localised through another (its own cache, the same
    Redis): the artifacts of the new method travel as any method's do."""
    a = serve(RedisStore(redis_url, prefix=redis_prefix))
    assert register(a, room).status_code == 201
    b = serve(RedisStore(redis_url, prefix=redis_prefix))
    body = localize(b, frame, method="centroid").json()
    assert body["method"] == "centroid" and b.app.state.runtime.cache.misses == 1
    np.testing.assert_allclose(np.array(body["pose"])[:3, 3], room.vertices.astype(np.float64).mean(axis=0))

    store = RedisStore(redis_url, prefix=redis_prefix)
    keys = {k.decode() for k in store._r.scan_iter(match=f"{redis_prefix}v:room:1:a:centroid.*")}
    assert keys == {f"{redis_prefix}v:room:1:a:centroid.centroid:0"}
    got = store.get("room", methods=("centroid",))
    np.testing.assert_allclose(got.artifacts["centroid"].arrays["centroid"], room.vertices.astype(np.float64).mean(0))
    assert got.artifacts["views"].arrays == {} and got.info()["methods"] == ["centroid", "views"]
    # a worker that does not run the method leaves its arrays unread and never loads it
    c = serve(RedisStore(redis_url, prefix=redis_prefix), methods="views")
    assert localize(c, frame).json()["method"] == "views"
    r = localize(c, frame, method="centroid")
    assert r.status_code == 422 and "not run by this service" in r.json()["detail"]


class Blind(Centroid):
    """The centroid method as one that localises from colour alone (no depth check)."""

    name = "blind"
    answers_without_depth = True

    @dataclass
    class Config:
        confidence: float = 0.25


def test_a_frame_without_depth_goes_to_a_method_that_answers_from_colour(serve, room, frame, monkeypatch):
    """Whatever method the request names, a frame without depth is answered by a method of the
    scene that localises from colour alone; a frame with depth by the one named."""
    monkeypatch.setitem(methods.REGISTRY, "blind", "tests.methods.test_plugin:Blind")
    c = serve(methods="views,blind")
    assert register(c, room).status_code == 201
    colour_only = {"rgb": ("rgb.png", frame.color_png, "image/png")}
    for named in ({}, {"method": "views"}):
        body = c.post("/scenes/room/localize", files=colour_only, data=frame.form(**named)).json()
        assert body["method"] == "blind" and body["status"] == "limited"
    assert localize(c, frame).json()["method"] == "views"
    # a deployment without such a method answers as before: no depth, no pose
    d = serve(methods="views")
    assert register(d, room).status_code == 201
    body = d.post("/scenes/room/localize", files=colour_only, data=frame.form()).json()
    assert body["method"] == "views" and body["status"] == "failed" and body["reason"] == "depth_mostly_missing"
