"""Security: admin auth (401, constant-time comparison, no oracle on scene existence), the
scene-id key space (path traversal, Redis key injection, unicode), configurable limits, no
stack traces in any answer, and a Docker image that runs as non-root without baked secrets."""
from __future__ import annotations

import inspect
import re
import uuid

import pytest
from pydantic import ValidationError

from service.api import deps
from service.settings import REPO_ROOT, Settings
from service.store.base import SCENE_ID_PATTERN
from service.store.redis import RedisStore
from tests.reliability.helpers import (
    ADMIN,
    TOKEN,
    TRACE_MARKERS,
    assert_clean_error,
    assert_unchanged,
    register,
    snapshot,
)

WRONG_AUTH = [
    {}, {"Authorization": ""}, {"Authorization": "Bearer"}, {"Authorization": "Bearer "},
    {"Authorization": "Bearer wrong"}, {"Authorization": f"Bearer {TOKEN[:-1]}"},
    {"Authorization": f"Bearer {TOKEN}x"}, {"Authorization": f"Bearer {TOKEN.upper()}"},
    {"Authorization": f"Basic {TOKEN}"}, {"Authorization": TOKEN}, {"Authorization": f"Bearer{TOKEN}"},
    {"Authorization": f"Token {TOKEN}"}, {"X-Admin-Token": TOKEN},
    {"Authorization": "Bearer \u00ff\u00fe".encode("latin-1")},
    {"Authorization": f"Bearer {TOKEN} {TOKEN}"},
]


def test_admin_without_or_with_wrong_token_is_401(make_app, room, tally):
    c = make_app()
    assert register(c, room).status_code == 201
    before = snapshot(c, "room")
    for headers in WRONG_AUTH:
        for method, path in (("PUT", "/admin/scenes/room"), ("PUT", "/admin/scenes/new"),
                             ("DELETE", "/admin/scenes/room"), ("DELETE", "/admin/scenes/ghost")):
            kw = {"files": {"mesh": ("m.ply", room.mesh_ply)}} if method == "PUT" else {}
            r = c.request(method, path, headers=headers, **kw)
            tally.add("admin call without / with wrong token", f"{method} /admin/scenes/{{id}}", r.status_code)
            assert_clean_error(r, 401, "admin token", what=str(headers))
            assert r.headers.get("www-authenticate") == "Bearer"
            # the same answer whether the scene exists or not: no oracle for scene ids
            assert r.json()["detail"] == "missing or wrong admin token (Authorization: Bearer <token>)"
    assert_unchanged(c, "room", before)
    assert c.get("/scenes/new").status_code == 404
    assert c.put("/admin/scenes/new", headers={"Authorization": f"bearer {TOKEN}"},
                 files={"mesh": ("m.ply", room.mesh_ply)}).status_code == 201  # the scheme is case-insensitive
    tally.note("security", "admin auth", f"{len(WRONG_AUTH)} wrong or missing Authorization forms x 4 calls: all 401 "
               "with WWW-Authenticate, one detail whether the scene exists or not; hmac.compare_digest asserted")


def test_token_is_compared_in_constant_time(make_app, monkeypatch):
    source = inspect.getsource(deps)
    assert "hmac.compare_digest" in inspect.getsource(deps._equal)
    assert not re.search(r"(token|admin_token|key)\s*==|==\s*(settings\.admin_token|key)\b", source)
    calls = []
    real = deps.hmac.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(deps.hmac, "compare_digest", spy)
    c = make_app(api_keys="k1,k2,k3")
    assert c.delete("/admin/scenes/x", headers={"Authorization": "Bearer nope"}).status_code == 401
    assert calls == [(b"nope", TOKEN.encode())]
    calls.clear()
    assert c.delete("/admin/scenes/x", headers=ADMIN).status_code == 404
    assert calls == [(TOKEN.encode(), TOKEN.encode())]
    # API keys: every configured key is compared (no early exit that would time the match)
    calls.clear()
    r = c.post("/scenes/x/localize", headers={"X-API-Key": "k1"}, files={"rgb": ("a", b"x"), "depth": ("b", b"y")},
               data={"fx": "1", "fy": "1", "cx": "1", "cy": "1"})
    assert r.status_code != 401 and len(calls) == 3


def test_empty_admin_token_disables_admin_not_opens_it(make_app, room):
    for token in (None, "", "   "):
        c = make_app(admin_token=token)
        for headers in ({}, {"Authorization": "Bearer "}, {"Authorization": "Bearer"}, {"Authorization": "Bearer   "}):
            r = c.put("/admin/scenes/x", headers=headers, files={"mesh": ("m.ply", room.mesh_ply)})
            assert_clean_error(r, 503, "disabled")
        assert c.get("/scenes").json() == {"scenes": []}


# ---------------------------------------------------------------------- key space

# (Literal "." and ".." segments are resolved by any HTTP client before sending; their encoded
# forms below reach the server.)
ESCAPES = ["...", "..%2F..%2Fetc%2Fpasswd", "%2e%2e", "%2e%2e%2f%2e%2e", "..%5C..%5Cwin.ini", "a%2Fb",
           "%2F", "a:b", "a:b*", "*", "a*", "%3F", "a%3Fb", "[ab]", "a%20b", "a%09b", "a%0d%0aSET%20x%201",
           "a%00b", "%C3%BC", "%F0%9D%94%98", "caf%C3%A9", "%EF%BC%8E%EF%BC%8E", "a" * 65, ".hidden", "ptr:x",
           "v:x:1:meta",
           "%252e%252e", "a%7Cb", "a;b", "a'b", "a%22b", "{x}", "a$b", "~x", "a,b", "a+b", "a=b", "@", "%", "a\\b"]
# array keys: a:<mesh array>:<chunk> or a:<method>.<array>:<chunk>
LAYOUT = re.compile(r"^(ids|seq:(?P<a>[^:]+)|ptr:(?P<b>[^:]+)|claim:job:[0-9a-f]{32}"
                    r"|v:(?P<c>[^:]+):\d+:(meta|a:[a-z_]+(\.[A-Za-z0-9_]+)?:\d+))$")


def test_scene_id_cannot_escape_key_space(make_app, room, frame, private_redis, tally):
    prefix = f"sec-{uuid.uuid4().hex[:8]}:"
    store = RedisStore(private_redis.url, prefix=prefix)
    c = make_app(scene_store=store)
    assert register(c, room).status_code == 201
    before = snapshot(c, "room")
    keys_before = {k.decode() for k in store._r.keys("*")}
    for sid in ESCAPES:
        for method, path, kw in (
                ("GET", f"/scenes/{sid}", {}),
                ("POST", f"/scenes/{sid}/localize", {"files": frame.files(), "data": frame.form()}),
                ("PUT", f"/admin/scenes/{sid}", {"files": {"mesh": ("m.ply", room.mesh_ply)}, "headers": ADMIN}),
                ("DELETE", f"/admin/scenes/{sid}", {"headers": ADMIN})):
            r = c.request(method, path, **kw)
            if method == "GET" and r.status_code == 200:  # "%2F" collapses into GET /scenes: the public list
                assert r.json() == c.get("/scenes").json(), sid
                continue
            tally.add("scene_id outside its key space", "all 4 routes", r.status_code)
            # 422 by the id rule, or 404/405 when the decoded path no longer names one of our routes
            assert_clean_error(r, {404, 405, 422}, what=f"{method} {sid}")
    keys_after = {k.decode() for k in store._r.keys("*")}
    assert keys_after == keys_before, sorted(keys_after ^ keys_before)[:5]
    assert_unchanged(c, "room", before)
    # the store itself refuses such ids too (defence in depth behind the API's check)
    for sid in ("a:b", "a*", "../x", ".x", "", "a" * 65, "ü", "a b", "a\nb"):
        for call in (lambda sid=sid: store.head(sid), lambda sid=sid: store.get(sid),
                     lambda sid=sid: store.delete(sid)):
            with pytest.raises(ValueError):
                call()
    store.purge()


def test_ids_that_look_like_key_parts_do_not_collide(make_app, room, frame, private_redis):
    prefix = f"sec2-{uuid.uuid4().hex[:8]}:"
    store = RedisStore(private_redis.url, prefix=prefix)
    c = make_app(scene_store=store)
    names = ["ids", "seq", "ptr", "v", "a", "meta", "1", "-", "_", "a.b", "ids.", "-.-", "ptr.x", "A" * 64]
    for sid in names:
        r = c.put(f"/admin/scenes/{sid}", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)})
        assert r.status_code == 201 and r.json()["scene_id"] == sid, r.text
    assert sorted(s["scene_id"] for s in c.get("/scenes").json()["scenes"]) == sorted(names)
    for key in (k.decode()[len(prefix):] for k in store._r.keys("*")):
        m = LAYOUT.match(key)
        assert m, key
        sid = m.group("a") or m.group("b") or m.group("c")
        assert sid is None or re.match(SCENE_ID_PATTERN, sid), key
    assert c.post("/scenes/ids/localize", files=frame.files(), data=frame.form()).status_code == 200
    for sid in names:
        assert c.delete(f"/admin/scenes/{sid}", headers=ADMIN).status_code == 204
    assert c.get("/scenes").json() == {"scenes": []}
    store.purge()


# ---------------------------------------------------------------------- limits and traces


def test_limits_are_configurable_from_the_environment(monkeypatch, room, frame):
    from fastapi.testclient import TestClient

    from service.app import create_app

    env = {"RELOC_MAX_BODY_BYTES": "4096", "RELOC_MAX_MESH_BODY_BYTES": "2048", "RELOC_MAX_VERTICES": "10",
           "RELOC_MAX_IMAGE_PIXELS": "1000", "RELOC_ADMIN_TOKEN": TOKEN, "RELOC_SAMPLE_SCENE": "false"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    s = Settings()
    assert (s.max_body_bytes, s.max_mesh_body_bytes, s.max_vertices, s.max_image_pixels) == (4096, 2048, 10, 1000)
    with TestClient(create_app(s, bundles={}), raise_server_exceptions=False) as c:
        assert_clean_error(c.put("/admin/scenes/r", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)}), 413)
        assert_clean_error(c.post("/scenes/r/localize", files=frame.files(), data=frame.form()), 413)
        tiny = b"OFF\n12 1 0\n" + b"0 0 0\n" * 12 + b"3 0 1 2\n"
        assert_clean_error(c.put("/admin/scenes/r", headers=ADMIN, files={"mesh": ("m.off", tiny)}), 422, "allowed")
    monkeypatch.setenv("RELOC_MAX_BODY_BYTES", "-1")
    with pytest.raises(ValidationError):
        Settings()


def test_no_stack_traces_in_answers(make_app, room, frame, monkeypatch, tally):
    c = make_app()
    assert register(c, room).status_code == 201
    runtime = c.app.state.runtime
    secret = "boom in /work/main/service/secret.py with password=hunter2"

    def explode(*_args, **_kwargs):
        raise RuntimeError(secret)

    tries = [
        (runtime, "localize_sync", lambda: c.post("/scenes/room/localize", files=frame.files(), data=frame.form())),
        (runtime.registrar, "register", lambda: c.put("/admin/scenes/room", headers=ADMIN,
                                                  files={"mesh": ("m.ply", room.mesh_ply)})),
        (runtime.store, "list", lambda: c.get("/scenes")),
        (runtime.store, "head", lambda: c.get("/scenes/room")),
        (runtime, "readiness_problem", lambda: c.get("/readyz")),
    ]
    for obj, name, call in tries:
        with monkeypatch.context() as m:
            m.setattr(obj, name, explode)
            r = call()
        assert r.status_code == 500
        assert r.json() == {"detail": "internal error; quote the X-Request-ID when reporting it"}
        assert r.headers.get("x-request-id")
        for marker in (*TRACE_MARKERS, "hunter2", "RuntimeError", "boom"):
            assert marker not in r.text
    for r in (c.get("/nowhere"), c.post("/scenes"), c.patch("/scenes/room"), c.get("/scenes/room/localize")):
        assert r.status_code in (404, 405) and set(r.json()) == {"detail"}
    tally.note("security", "forced internal errors", f"{len(tries)} routes with an exception raised inside: 500 "
               "with the fixed detail and X-Request-ID, no message, type, path or trace in the body")
    assert c.post("/scenes/room/localize", files=frame.files(), data=frame.form()).status_code == 200


def test_dockerfile_runs_as_non_root_without_secrets():
    lines = [ln.strip() for ln in (REPO_ROOT / "Dockerfile").read_text().splitlines()
             if ln.strip() and not ln.strip().startswith("#")]
    instr = [(ln.split()[0].upper(), ln) for ln in lines if re.match(r"^[A-Za-z]+\s", ln)]
    users = [(i, ln.split()[1]) for i, (op, ln) in enumerate(instr) if op == "USER"]
    assert users, "the image must switch to a non-root USER"
    last_at, last_user = users[-1]
    uid = last_user.split(":")[0]
    assert uid not in ("root", "0") and not last_user.endswith(":0"), last_user
    # nothing after the switch runs as root again, and the process itself starts after it
    assert not any(op == "RUN" for op, _ in instr[last_at + 1:])
    assert any(op in ("CMD", "ENTRYPOINT") for op, _ in instr[last_at + 1:])
    text = "\n".join(lines)
    if uid.isdigit():  # the uid is a real account made in the image
        assert re.search(rf"useradd[^\n]*--uid\s+{uid}\b", text), "USER uid is not created by useradd"
    # no token or key baked into the image
    assert not re.search(r"RELOC_(ADMIN_TOKEN|API_KEYS)\s*=", text)
    assert "chmod -R 777" not in text and "chmod 777" not in text


def test_unauthenticated_upload_gets_no_more_than_the_public_body_limit(room):
    """The large mesh limit is for the admin only: without the token a PUT body is capped at the
    general limit, so nobody can make the service buffer a 256 MiB upload just to answer 401."""
    import httpx

    from service.app import create_app
    from tests.reliability.helpers import live_server, settings

    app = create_app(settings(max_body_bytes=64 * 1024, max_mesh_body_bytes=256 * 1024 * 1024), bundles={})
    sent = {"bytes": 0}

    def body():
        for _ in range(192 * 16):  # 192 MiB: under the mesh limit, far over the public one
            sent["bytes"] += 65536
            yield b"\0" * 65536

    headers = {"Content-Type": "multipart/form-data; boundary=b"}
    with live_server(app) as url:
        for auth in ({}, {"Authorization": "Bearer wrong"}):
            sent["bytes"] = 0
            try:
                r = httpx.put(f"{url}/admin/scenes/x", content=body(), headers={**headers, **auth}, timeout=30)
                status = r.status_code
            except httpx.HTTPError:
                status = None
            # refused once the public limit is crossed (what was sent past it sat in socket buffers)
            assert status in (401, 413) and sent["bytes"] < 48 * 1024 * 1024, (status, sent["bytes"])
        # with the token the mesh limit applies
        r = httpx.put(f"{url}/admin/scenes/x", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)}, timeout=30)
        assert r.status_code == 201, r.text
        big = room.mesh_ply + b"\n" * (200 * 1024)  # over 64 KiB, under 256 MiB
        r = httpx.put(f"{url}/admin/scenes/x", headers=ADMIN, files={"mesh": ("m.ply", big)}, timeout=30)
        assert r.status_code != 413, r.text
        r = httpx.put(f"{url}/admin/scenes/x", files={"mesh": ("m.ply", big)}, timeout=30)
        assert r.status_code == 413, r.text


def test_request_id_from_client_is_sanitised(make_app):
    c = make_app()
    assert c.get("/healthz", headers={"X-Request-ID": "client-42.a:b"}).headers["x-request-id"] == "client-42.a:b"
    for bad in ("a" * 129, "a b", "a\tb", "<script>", "a;b", "é".encode(), "x\x7f"):
        rid = c.get("/healthz", headers={"X-Request-ID": bad}).headers["x-request-id"]
        assert re.fullmatch(r"[0-9a-f]{32}", rid), (bad, rid)  # replaced, never echoed
