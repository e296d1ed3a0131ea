"""Every endpoint and every error of the public contract (shared/API.md), against the in-memory
store and a real Redis. The service runs the default method ('views', no model) unless a test
says otherwise; registrations reuse the artifacts of an identical earlier one
(`fast_registration`)."""
from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

from service.settings import Settings
from service.store import MemoryStore
from service.store.redis import RedisStore
from tests.support import settled

TOKEN = "s3cret-admin-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
SCENE_INFO_KEYS = {"scene_id", "version", "vertices", "faces", "static_vertices", "registered_at", "model",
                   "methods", "learning"}
RESULT_KEYS = {"scene_id", "scene_version", "pose", "nan", "status", "reason", "confidence", "inliers", "timing_ms",
               "method"}
pytestmark = pytest.mark.usefixtures("fast_registration")


def settings(**kw) -> Settings:
    base = dict(sample_scene=False, admin_token=TOKEN, log_json=True)
    base.update(kw)
    return Settings(**base)


@pytest.fixture(params=["memory", pytest.param("redis", marks=pytest.mark.redis)])
def store_kind(request):
    return request.param


@pytest.fixture
def make_client(request, store_kind, open_client):
    """make_client(models=None, **settings) -> a TestClient on a fresh app and store of the
    parametrised kind; models: the loaded model bundles (default none: the default method
    reads none)."""

    def make(store=None, models=None, **kw):
        if store is None:
            store = MemoryStore() if store_kind == "memory" else \
                RedisStore(request.getfixturevalue("redis_url"), prefix=request.getfixturevalue("redis_prefix"))
        # the API on either store; jobs run in this process (tests/service/test_workers.py: on workers)
        return open_client(settings(store=store_kind, jobs="inline", **kw), store, models)

    return make


def register(client, room, scene_id="room", **data):
    files = {"mesh": ("mesh.ply", room.mesh_ply, "application/octet-stream"),
             "semantic_mesh": ("semantic.ply", room.semantic_ply, "application/octet-stream")}
    form = {"dynamic_classes": "[[200, 30, 30]]", **data}
    return settled(client, client.put(f"/admin/scenes/{scene_id}", headers=ADMIN, files=files, data=form), ADMIN)


def localize(client, frame, scene_id="room", rgb=None, depth=None, headers=None, **form):
    return client.post(f"/scenes/{scene_id}/localize", files=frame.files(rgb, depth), data=frame.form(**form),
                       headers=headers or {})


def assert_error(resp, status: int, contains: str = ""):
    assert resp.status_code == status, resp.text
    body = resp.json()
    assert set(body) == {"detail"} and isinstance(body["detail"], str) and body["detail"]
    assert contains.lower() in body["detail"].lower(), body["detail"]
    assert "Traceback" not in resp.text


def png(array) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


# ---------------------------------------------------------------------- happy path


def test_health_and_ready(make_client):
    c = make_client()
    assert c.get("/healthz").json() == {"status": "ok"}
    r = c.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready"
    assert r.json()["methods"] == ["views"] and r.json()["models"] == []   # the default method reads no model


def test_ready_with_models_for_the_methods_that_read_them(make_client, bundles):
    c = make_client(models=bundles, method="paper", methods="views,paper")
    r = c.get("/readyz")
    assert r.status_code == 200, r.text
    assert r.json()["methods"] == ["paper", "views"] and r.json()["models"] == sorted(bundles)
    assert r.json()["default_model"] in bundles


def test_register_list_get_replace_delete(make_client, room):
    c = make_client()
    assert c.get("/scenes").json() == {"scenes": []}
    r = register(c, room)
    assert r.status_code == 201, r.text
    info = r.json()
    assert SCENE_INFO_KEYS <= set(info)
    assert info["methods"] == ["views"] and info["learning"] is None
    assert info["version"] == 1 and info["vertices"] == len(room.vertices) and info["faces"] == len(room.faces)
    assert info["static_vertices"] == int((~room.movable).sum())
    assert c.get("/scenes/room").json() == info
    assert [s["scene_id"] for s in c.get("/scenes").json()["scenes"]] == ["room"]
    r2 = register(c, room, up="[0, -1, 0]")
    assert r2.status_code == 200 and r2.json()["version"] == 2 and r2.json()["up"] == [0.0, -1.0, 0.0]
    assert c.delete("/admin/scenes/room", headers=ADMIN).status_code == 204
    assert_error(c.get("/scenes/room"), 404, "not registered")
    assert_error(c.delete("/admin/scenes/room", headers=ADMIN), 404)
    assert c.get("/scenes").json() == {"scenes": []}


def test_without_semantic_mesh_all_static(make_client, room):
    c = make_client()
    r = c.put("/admin/scenes/plain", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)})
    assert r.status_code == 201 and r.json()["static_vertices"] == len(room.vertices)


def test_localize_answers_contract(make_client, room, frame):
    c = make_client()
    register(c, room)
    r = localize(c, frame, headers={"X-Request-ID": "client-req-42"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert RESULT_KEYS <= set(body)
    assert body["scene_id"] == "room" and body["scene_version"] == 1 and body["method"] == "views"
    assert body["status"] in ("ok", "limited", "failed")
    assert 0.0 <= body["confidence"] <= 1.0 and body["inliers"] >= 0
    assert body["nan"] == (body["pose"] is None)
    if body["nan"]:
        assert body["status"] == "failed" and body["reason"]
    else:
        pose = np.array(body["pose"])
        assert pose.shape == (4, 4) and np.allclose(pose[3], [0, 0, 0, 1])
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
        assert (body["status"] == "ok") == (body["reason"] is None)
    # the default method's stages (view retrieval + verified ICP)
    assert {"decode", "thumbnail", "retrieve", "verify", "refine", "total"} <= set(body["timing_ms"])
    assert r.headers["x-request-id"] == "client-req-42" and body["request_id"] == "client-req-42"


def test_localize_accepts_jpeg_and_depth_of_other_resolution(make_client, room, frame):
    c = make_client()
    register(c, room)
    color = np.asarray(Image.open(io.BytesIO(frame.color_png)))
    buf = io.BytesIO()
    Image.fromarray(color).save(buf, format="JPEG")
    depth = np.asarray(Image.open(io.BytesIO(frame.depth_png)))[::2, ::2].copy()
    r = c.post("/scenes/room/localize", files={"rgb": ("a.jpg", buf.getvalue(), "image/jpeg"),
                                               "depth": ("d.png", png(depth), "image/png")},
               data=frame.form(depth_scale=1000))
    assert r.status_code == 200, r.text


def test_all_zero_depth_is_failed_not_error(make_client, room, frame):
    c = make_client()
    register(c, room)
    r = localize(c, frame, depth=png(np.zeros((240, 320), np.uint16)))
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "failed" and body["nan"] and body["pose"] is None
    assert body["reason"] == "depth_mostly_missing"


def test_a_frame_without_depth_is_failed_not_error(make_client, room, frame):
    """The contract makes depth optional: a colour-only frame is valid input, and until a method
    localises from colour alone it gets no pose (a 200 with status failed), never a 422. A bad
    rgb without depth is still a 422."""
    c = make_client()
    register(c, room)
    r = c.post("/scenes/room/localize", files={"rgb": ("rgb.png", frame.color_png, "image/png")}, data=frame.form())
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "failed" and body["nan"] and body["pose"] is None
    assert body["reason"] == "depth_mostly_missing"
    bad = c.post("/scenes/room/localize", files={"rgb": ("rgb.png", b"not a png", "image/png")}, data=frame.form())
    assert bad.status_code == 422
    assert localize(c, frame).json()["status"] == "ok"     # the scene still answers RGB-D frames


def test_depth_beyond_range_is_no_measurement(make_client, room, frame):
    c = make_client()
    register(c, room)
    r = localize(c, frame, depth=png(np.full((240, 320), 65535, np.uint16)))
    assert r.json()["reason"] == "depth_mostly_missing"


def test_metrics_count_requests_and_outcomes(make_client, room, frame):
    c = make_client()
    register(c, room)
    localize(c, frame)
    c.get("/scenes/nope")
    text = c.get("/metrics").text
    assert 'reloc_http_requests_total{method="POST",route="/scenes/{scene_id}/localize",status="200"} 1' in text
    assert 'reloc_http_requests_total{method="GET",route="/scenes/{scene_id}",status="404"} 1' in text
    assert "reloc_http_request_duration_seconds_bucket" in text
    assert "reloc_localize_outcomes_total{status=" in text
    assert 'reloc_localize_stage_seconds_count{stage="retrieve"} 1' in text


# ---------------------------------------------------------------------- errors


def test_admin_auth(make_client, room):
    c = make_client()
    files = {"mesh": ("m.ply", room.mesh_ply)}
    assert_error(c.put("/admin/scenes/x", files=files), 401, "admin token")
    assert_error(c.put("/admin/scenes/x", files=files, headers={"Authorization": "Bearer wrong"}), 401)
    assert_error(c.put("/admin/scenes/x", files=files, headers={"Authorization": f"Basic {TOKEN}"}), 401)
    assert_error(c.delete("/admin/scenes/x"), 401)
    assert c.put("/admin/scenes/x", files=files, headers=ADMIN).status_code == 201
    assert c.get("/scenes/x").json()["version"] == 1


def test_admin_disabled_without_token(make_client, room):
    c = make_client(admin_token=None)
    assert_error(c.put("/admin/scenes/x", files={"mesh": ("m.ply", room.mesh_ply)}, headers=ADMIN), 503,
                 "RELOC_ADMIN_TOKEN")
    assert_error(c.delete("/admin/scenes/x", headers=ADMIN), 503)


def test_api_keys(make_client, room, frame):
    c = make_client(api_keys="k1, k2")
    register(c, room)
    assert_error(localize(c, frame), 401, "X-API-Key")
    assert_error(localize(c, frame, headers={"X-API-Key": "k3"}), 401)
    assert localize(c, frame, headers={"X-API-Key": "k2"}).status_code == 200
    assert c.get("/scenes/room").status_code == 200  # only localize needs a key


@pytest.mark.parametrize("scene_id", [".hidden", "a" * 65, "a b", "a:b", "ab*", "%C3%A9t%C3%A9", "..x", "a%00"])
def test_bad_scene_id_is_422(make_client, room, frame, scene_id):
    c = make_client()
    assert_error(c.get(f"/scenes/{scene_id}"), 422, "scene_id")
    assert_error(localize(c, frame, scene_id=scene_id), 422, "scene_id")
    assert_error(c.put(f"/admin/scenes/{scene_id}", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)}),
                 422, "scene_id")
    assert_error(c.delete(f"/admin/scenes/{scene_id}", headers=ADMIN), 422, "scene_id")


def test_longest_and_odd_valid_scene_ids(make_client, room):
    c = make_client()
    for sid in ("a" * 64, "A.b-c_9", "-x", "_"):
        r = c.put(f"/admin/scenes/{sid}", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)})
        assert r.status_code == 201 and r.json()["scene_id"] == sid


def test_unknown_scene_localize_404(make_client, frame):
    c = make_client()
    assert_error(localize(c, frame, scene_id="ghost"), 404, "ghost")


@pytest.mark.parametrize("case", ["rgba", "grey", "truncated", "depth8", "depth_rgb", "aspect", "not_image"])
def test_bad_images_are_422(make_client, room, frame, case):
    c = make_client()
    register(c, room)
    color = np.asarray(Image.open(io.BytesIO(frame.color_png)))
    kw = {
        "rgba": {"rgb": png(np.dstack([color, np.full(color.shape[:2], 255, np.uint8)]))},
        "grey": {"rgb": png(color[..., 0].copy())},
        "truncated": {"rgb": frame.color_png[: len(frame.color_png) // 2]},
        "depth8": {"depth": png(np.full((240, 320), 100, np.uint8))},
        "depth_rgb": {"depth": png(color)},
        "aspect": {"depth": png(np.full((240, 240), 1000, np.uint16))},
        "not_image": {"rgb": b"hello world"},
    }[case]
    assert_error(localize(c, frame, **kw), 422)


@pytest.mark.parametrize("form", [{"fx": "0"}, {"fy": "-3"}, {"fx": "nan"}, {"cy": "inf"}, {"cx": "5000"},
                                  {"cy": "-1"}, {"fx": "abc"}, {"depth_scale": "0"}, {"depth_scale": "-1000"}])
def test_bad_intrinsics_are_422(make_client, room, frame, form):
    c = make_client()
    register(c, room)
    assert_error(localize(c, frame, **form), 422)


def test_missing_fields_and_wrong_content_type_are_422(make_client, room, frame):
    c = make_client()
    register(c, room)
    assert_error(c.post("/scenes/room/localize", files={"depth": ("d.png", frame.depth_png)}, data=frame.form()),
                 422, "'rgb' is required")
    assert_error(c.post("/scenes/room/localize", files=frame.files(), data={"fx": "1"}), 422, "required")
    assert_error(c.post("/scenes/room/localize", json={"rgb": "x"}), 422)
    assert_error(c.put("/admin/scenes/room", headers=ADMIN, data={"up": "[0,0,1]"}), 422,
                 "needs 'mesh', 'frames' or both")


@pytest.mark.parametrize("case", ["garbage", "no_colour", "semantic_count", "dynamic_json", "up", "model", "nan"])
def test_bad_registration_is_422_and_keeps_old_version(make_client, room, frame, case, request):
    import trimesh

    # a model name is checked where a method reads models: the paper method's
    c = make_client(models=request.getfixturevalue("bundles"), methods="views,paper") if case == "model" \
        else make_client()
    assert register(c, room).status_code == 201
    sphere = trimesh.creation.icosphere(subdivisions=1)
    files = {"mesh": ("m.ply", room.mesh_ply)}
    data: dict[str, str] = {}
    if case == "garbage":
        files = {"mesh": ("m.ply", b"ply\nthis is not a mesh")}
    elif case == "no_colour":
        files = {"mesh": ("m.ply", sphere.export(file_type="ply"))}
    elif case == "semantic_count":
        sphere.visual.vertex_colors = np.tile([1, 2, 3, 255], (len(sphere.vertices), 1))
        files["semantic_mesh"] = ("s.ply", sphere.export(file_type="ply"))
    elif case == "dynamic_json":
        data["dynamic_classes"] = "[[1, 2"
    elif case == "up":
        data["up"] = "[0, 0, 0]"
    elif case == "model":
        data["model"] = "no-such-model"
    elif case == "nan":
        files = {"mesh": ("m.off", b"COFF\n3 1 0\n0 0 0 1 2 3\nnan 0 0 1 2 3\n0 1 0 1 2 3\n3 0 1 2\n")}
    assert_error(c.put("/admin/scenes/room", headers=ADMIN, files=files, data=data), 422)
    assert c.get("/scenes/room").json()["version"] == 1  # no partial state
    assert localize(c, frame).json()["scene_version"] == 1


def test_body_limit_413_declared_and_streamed(make_client, room, frame):
    c = make_client(max_body_bytes=64 * 1024, max_mesh_body_bytes=1024 * 1024)
    register(c, room)
    big = frame.color_png + b"\x00" * (100 * 1024)
    assert_error(localize(c, frame, rgb=big), 413, "larger than")

    def chunks():  # no Content-Length: the limit must hold while streaming
        for _ in range(200):
            yield b"x" * 4096

    r = c.post("/scenes/room/localize", content=chunks(), headers={"Content-Type": "multipart/form-data; boundary=b"})
    assert_error(r, 413)
    r = c.post("/scenes/room/localize", content=b"x" * 10, headers={"Content-Length": str(10 ** 10),
                                                                     "Content-Type": "multipart/form-data; boundary=b"})
    assert_error(r, 413)
    # mesh uploads have their own, larger limit
    assert register(c, room, scene_id="other").status_code == 201


def test_queue_full_is_429_with_retry_after(make_client, room, frame, monkeypatch):
    import service.app
    import service.runtime

    monkeypatch.setattr(service.runtime, "RETRY_AFTER_S", 3)
    monkeypatch.setattr(service.app, "RETRY_AFTER_S", 3)
    c = make_client(queue_size=2)
    register(c, room)
    queue = c.app.state.runtime.localize_queue
    queue.inside = 2  # two localisations pending
    r = localize(c, frame)
    assert_error(r, 429, "retry")
    assert r.headers["retry-after"] == "3"
    queue.inside = 0
    assert localize(c, frame).status_code == 200
    text = c.get("/metrics").text
    assert "reloc_localize_rejected_total 1" in text
    assert 'reloc_http_requests_total{method="POST",route="/scenes/{scene_id}/localize",status="429"} 1' in text


def test_readyz_503_without_models(make_client, room):
    """A method that reads models and none installed: not ready. The default method reads none."""
    c = make_client(models={}, methods="views,paper")
    assert_error(c.get("/readyz"), 503, "no model")
    assert_error(register(c, room), 503, "no model")
    assert make_client(models={}).get("/readyz").status_code == 200


def test_unknown_routes_are_json(make_client):
    c = make_client()
    assert_error(c.get("/nope"), 404)
    assert_error(c.post("/scenes"), 405)


@pytest.mark.parametrize("pose_ok", [True, False])
def test_pose_shaping(make_client, room, frame, monkeypatch, pose_ok):
    """A pose comes back as a 4x4 list; a non-finite one is never sent (nan, failed instead)."""
    from methods.base import Outcome
    from methods.views import Views

    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = [0.5, -1.0, 2.0]
    if not pose_ok:
        world_from_camera[0, 0] = np.nan
    monkeypatch.setattr(Views, "answer", lambda *_a, **_k: Outcome(
        world_from_camera, 0.8, "ok", None, 42, {"encode": 1.0}))
    c = make_client()
    register(c, room)
    body = localize(c, frame).json()
    if pose_ok:
        assert body["pose"] == world_from_camera.tolist() and not body["nan"]
        assert (body["status"], body["reason"], body["inliers"], body["confidence"]) == ("ok", None, 42, 0.8)
        assert body["method"] == "views" and body["timing_ms"]["encode"] == 1.0
    else:
        assert body["pose"] is None and body["nan"] and body["status"] == "failed" and body["confidence"] == 0.0


def test_internal_error_is_json_500_without_trace(make_client, room, frame, monkeypatch):
    from methods.views import Views

    def boom(*_args, **_kwargs):
        raise RuntimeError("secret internals /etc/passwd")

    monkeypatch.setattr(Views, "answer", boom)
    c = make_client()
    register(c, room)
    r = localize(c, frame, headers={"X-Request-ID": "trace-me"})
    assert_error(r, 500, "X-Request-ID")
    assert "secret" not in r.text and r.headers["x-request-id"] == "trace-me"


def test_405_lists_every_allowed_method(make_client):
    c = make_client()
    r = c.options("/admin/scenes/x")
    assert_error(r, 405)
    assert set(r.headers["allow"].split(", ")) == {"PUT", "DELETE"}


def test_registration_warms_the_worker_cache(make_client, room, frame):
    c = make_client()
    register(c, room)
    runtime = c.app.state.runtime
    assert runtime.cache.misses == 1 and len(runtime.cache) == 1
    r = localize(c, frame)
    assert r.status_code == 200 and runtime.cache.misses == 1 and runtime.cache.hits >= 1


def test_localize_names_a_method(make_client, room, frame):
    """method= picks one of the methods the service runs and the scene has artifacts of; any
    other name is 422 and says which ones answer."""
    c = make_client()
    register(c, room)
    r = localize(c, frame, method="views")
    assert r.status_code == 200 and r.json()["method"] == "views"
    assert_error(localize(c, frame, method="paper"), 422, "not run by this service")
    assert_error(localize(c, frame, method="no-such-method"), 422, "views")


def test_a_scene_without_a_methods_artifacts_says_so(make_client, room, frame, bundles):
    """A scene registered by a deployment of 'views' alone, read by one that also runs 'paper':
    the views method answers it, the paper method is 422 (register it again)."""
    views_only = make_client()
    register(views_only, room)
    both = make_client(store=views_only.app.state.runtime.store, models=bundles, methods="views,paper")
    assert both.get("/scenes/room").json()["methods"] == ["views"]
    assert localize(both, frame).json()["method"] == "views"
    assert_error(localize(both, frame, method="paper"), 422, "no 'paper' artifacts")
    r = register(both, room)  # the paper method's embeddings come with the learn job that follows
    assert r.status_code == 200 and r.json()["methods"] == ["views"] and r.json()["learning"]["kind"] == "learn"
    assert both.get("/scenes/room").json()["methods"] == ["paper", "views"]
    assert localize(both, frame, method="paper").json()["method"] == "paper"


def test_localize_with_a_prior(make_client, room, frame):
    """The true pose a little off as the prior: found near it, without retrieval; the same
    prior 1 m off with prior_only: failed, not_near_prior."""
    import json

    c = make_client()
    register(c, room)
    prior = frame.world_from_camera.copy()
    prior[:3, 3] += [0.05, -0.05, 0.02]
    r = localize(c, frame, prior=json.dumps(prior.tolist()))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["from_prior"] is True and body["status"] == "ok"
    assert np.linalg.norm(np.array(body["pose"])[:3, 3] - frame.world_from_camera[:3, 3]) < 0.05
    assert "track" in body["timing_ms"] and "retrieve" not in body["timing_ms"]
    assert localize(c, frame).json()["from_prior"] is False
    prior[:3, 3] += [1.0, 0.0, 0.0]
    far = localize(c, frame, prior=json.dumps(prior.tolist()), prior_only="true", prior_radius_m="0.3").json()
    assert far["status"] == "failed" and far["reason"] == "not_near_prior" and far["pose"] is None


@pytest.mark.parametrize("form, contains", [
    ({"prior": "[[1, 0, 0]]"}, "4x4"),
    ({"prior": "not json"}, "json"),
    ({"prior": json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, float("nan")], [0, 0, 0, 1]])}, "non-finite"),
    ({"prior": json.dumps([[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])}, "rigid"),
    ({"prior": json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]])}, "rigid"),
    ({"prior": json.dumps(np.eye(4).tolist()), "prior_radius_m": "-1"}, "prior_radius_m"),
    ({"prior": json.dumps(np.eye(4).tolist()), "prior_angle_deg": "0"}, "prior_angle_deg"),
    ({"prior_only": "true"}, "need a prior"),
])
def test_bad_prior_is_422(make_client, room, frame, form, contains):
    c = make_client()
    register(c, room)
    assert_error(localize(c, frame, **form), 422, contains)


def _turned(v: np.ndarray, degrees: float) -> np.ndarray:
    """v turned by `degrees` about an axis perpendicular to it."""
    from scipy.spatial.transform import Rotation

    axis = np.cross(v, [1.0, 0.0, 0.0] if abs(v[0]) < 0.9 else [0.0, 1.0, 0.0])
    return Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).apply(v)


@pytest.mark.slow
def test_localize_honours_gravity(make_client, room, frame):
    """The frame's true gravity (camera coordinates, any length) 2 degrees off: the same right
    answer; a gravity 20 degrees off the truth: whatever the answer, it agrees with the gravity
    sent within 5 degrees, and it is not 'ok'."""
    from core.geometry import rotation_error_deg
    from core.gravity import Gravity

    c = make_client()
    register(c, room)
    up = np.array([0.0, 0.0, 1.0])
    true = frame.world_from_camera[:3, :3].T @ -up
    near = localize(c, frame, gravity=json.dumps((9.81 * _turned(true, 2.0)).tolist()))
    assert near.status_code == 200, near.text
    body = near.json()
    assert body["status"] == "ok"
    pose = np.array(body["pose"])
    assert np.linalg.norm(pose[:3, 3] - frame.world_from_camera[:3, 3]) < 0.05
    assert rotation_error_deg(pose[:3, :3], frame.world_from_camera[:3, :3]) < 5.0
    off = _turned(true, 20.0)
    far = localize(c, frame, gravity=json.dumps(off.tolist())).json()
    assert far["status"] != "ok"
    if far["pose"] is not None:
        assert float(Gravity.of(off, up).angle_deg(np.array(far["pose"]))) <= 5.0 + 1e-6


@pytest.mark.parametrize("gravity, contains", [
    ("[0, 1]", "three"), ("down", "json"), ("[0, 0, 0]", "zero"), ('[0, "a", 1]', "json"),
    (json.dumps([0.0, float("nan"), 1.0]), "finite"),
])
def test_bad_gravity_is_422(make_client, room, frame, gravity, contains):
    c = make_client()
    register(c, room)
    assert_error(localize(c, frame, gravity=gravity), 422, contains)


def test_render_draws_the_mesh_at_a_pose(make_client, room, frame):
    """The mesh rendered at the frame's own pose and intrinsics is the frame (a render of it)."""
    c = make_client()
    register(c, room)
    i = frame.intrinsics
    query = {"pose": json.dumps(frame.world_from_camera.tolist()), "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
             "width": i.width, "height": i.height}
    r = c.get("/scenes/room/render", params=query)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    drawn = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB"))
    expected = np.asarray(Image.open(io.BytesIO(frame.color_png)).convert("RGB"))
    assert drawn.shape == (i.height, i.width, 3)
    assert np.mean(np.abs(drawn.astype(int) - expected.astype(int)) <= 2) > 0.99
    assert_error(c.get("/scenes/nope/render", params=query), 404)
    for bad, contains in (({"pose": "[[1, 0]]"}, "4x4"), ({"width": 4000}, "1920"), ({"cx": -5}, "principal point"),
                          ({"fx": 0}, "positive")):
        assert_error(c.get("/scenes/room/render", params={**query, **bad}), 422, contains)
