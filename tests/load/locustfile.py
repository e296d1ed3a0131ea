"""Load test of a running `reloc serve` on 127.0.0.1: localisations over several scenes with
occasional re-registrations. Headless, bounded in time and in request count; exits non-zero
when any request fails or the localisations' p95 exceeds a bound.

    locust -f tests/load/locustfile.py --headless -u 5 -r 5 -t 60s --host http://127.0.0.1:8000

One user (when RELOC_ADMIN_TOKEN is set) re-registers a scene every RELOC_LOAD_REREGISTER_S
seconds; every other user is a closed-loop client (next frame as soon as the last answered),
so `-u 5` is concurrency 4 plus the admin. Configuration (environment):
- RELOC_LOAD_SCENES: comma list of registered scene ids to localise against (default: sample)
- RELOC_LOAD_FRAMES: folder of query frames `*.color.(png|jpg)` + `*.depth.png` (uint16 mm)
  (default: scenes/sample/frames); intrinsics from RELOC_LOAD_INTRINSICS "fx,fy,cx,cy" or the
  `intrinsics` of scene.json in that folder or its parent
- RELOC_ADMIN_TOKEN: enables re-registrations; RELOC_LOAD_REREGISTER_SCENE (default: the first
  scene), RELOC_LOAD_REREGISTER_MESH (default: scenes/sample/mesh.ply, with semantic.ply and
  scene.json beside it when present), RELOC_LOAD_REREGISTER_S (default 20)
- RELOC_LOAD_MAX_REQUESTS (default 5000): stop after this many requests in all
- RELOC_LOAD_MAX_SECONDS (default 600): stop after this long even without `-t`
- RELOC_LOAD_P95_MS (default 200): bound on the p95 of the localisations
"""
from __future__ import annotations

import glob
import json
import logging
import os
import random
import time
from urllib.parse import urlparse

import gevent
from locust import HttpUser, between, constant, events, task
from locust.exception import StopUser

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
log = logging.getLogger("reloc.load")
LOOPBACK = "127.0.0.1"
LOCALIZE_NAME = "POST /scenes/[scene_id]/localize"
REGISTER_NAME = "PUT /admin/scenes/[scene_id]"


def _env(name: str, default: str) -> str:
    value = os.environ.get(name, "").strip()
    return value or default


SCENES = [s.strip() for s in _env("RELOC_LOAD_SCENES", "sample").split(",") if s.strip()]
FRAMES_DIR = _env("RELOC_LOAD_FRAMES", os.path.join(REPO_ROOT, "scenes", "sample", "frames"))
ADMIN_TOKEN = os.environ.get("RELOC_ADMIN_TOKEN", "").strip()
REREGISTER_SCENE = _env("RELOC_LOAD_REREGISTER_SCENE", SCENES[0] if SCENES else "sample")
REREGISTER_MESH = _env("RELOC_LOAD_REREGISTER_MESH", os.path.join(REPO_ROOT, "scenes", "sample", "mesh.ply"))
REREGISTER_S = float(_env("RELOC_LOAD_REREGISTER_S", "20"))
MAX_REQUESTS = int(_env("RELOC_LOAD_MAX_REQUESTS", "5000"))
MAX_SECONDS = float(_env("RELOC_LOAD_MAX_SECONDS", "600"))
P95_MS = float(_env("RELOC_LOAD_P95_MS", "200"))


def _intrinsics(frames_dir: str) -> dict[str, str]:
    given = os.environ.get("RELOC_LOAD_INTRINSICS", "").strip()
    if given:
        fx, fy, cx, cy = (float(x) for x in given.split(","))
        return {"fx": repr(fx), "fy": repr(fy), "cx": repr(cx), "cy": repr(cy)}
    for folder in (frames_dir, os.path.dirname(os.path.normpath(frames_dir))):
        path = os.path.join(folder, "scene.json")
        if os.path.isfile(path):
            with open(path) as fh:
                k = json.load(fh)["intrinsics"]
            return {name: repr(float(k[name])) for name in ("fx", "fy", "cx", "cy")}
    raise SystemExit(f"no intrinsics: set RELOC_LOAD_INTRINSICS or put scene.json in {frames_dir}")


def _frames(frames_dir: str) -> list[tuple[bytes, str, bytes]]:
    """(rgb bytes, rgb content type, depth bytes) of every frame in the folder."""
    out = []
    for color in sorted(glob.glob(os.path.join(frames_dir, "*.color.*"))):
        depth = color.split(".color.")[0] + ".depth.png"
        if not os.path.isfile(depth):
            continue
        with open(color, "rb") as fh:
            rgb = fh.read()
        with open(depth, "rb") as fh:
            d = fh.read()
        out.append((rgb, "image/png" if color.endswith(".png") else "image/jpeg", d))
    if not out:
        raise SystemExit(f"no frames (*.color.png|jpg + *.depth.png) in {frames_dir}")
    return out


def _registration_form(mesh_path: str) -> tuple[dict, dict]:
    """(files, data) of PUT /admin/scenes/* for the mesh and what lies beside it."""
    folder = os.path.dirname(mesh_path)
    with open(mesh_path, "rb") as fh:
        files = {"mesh": (os.path.basename(mesh_path), fh.read(), "application/octet-stream")}
    semantic = os.path.join(folder, "semantic.ply")
    if os.path.isfile(semantic):
        with open(semantic, "rb") as fh:
            files["semantic_mesh"] = ("semantic.ply", fh.read(), "application/octet-stream")
    data = {}
    meta_path = os.path.join(folder, "scene.json")
    if os.path.isfile(meta_path):
        with open(meta_path) as fh:
            meta = json.load(fh)
        data = {"dynamic_classes": json.dumps(meta.get("dynamic_classes", [])),
                "up": json.dumps(meta.get("up", [0, 0, 1]))}
    return files, data


class _Shared:
    frames: list[tuple[bytes, str, bytes]] = []
    intrinsics: dict[str, str] = {}
    registration: tuple[dict, dict] | None = None
    requests = 0
    started = 0.0
    environment = None


@events.init.add_listener
def _on_init(environment, **_kw) -> None:
    host = environment.host or ""
    if urlparse(host).hostname != LOOPBACK:
        # this file only ever loads a service on this machine
        log.error("refusing to run: --host must be http://127.0.0.1:PORT, got %r", host)
        environment.process_exit_code = 2
        raise SystemExit(2)
    _Shared.environment = environment
    _Shared.frames = _frames(FRAMES_DIR)
    _Shared.intrinsics = _intrinsics(FRAMES_DIR)
    if ADMIN_TOKEN and os.path.isfile(REREGISTER_MESH):
        _Shared.registration = _registration_form(REREGISTER_MESH)


@events.test_start.add_listener
def _on_start(environment, **_kw) -> None:
    _Shared.started = time.monotonic()

    def stop_later() -> None:
        gevent.sleep(MAX_SECONDS)
        log.warning("RELOC_LOAD_MAX_SECONDS=%s reached, stopping", MAX_SECONDS)
        environment.runner.quit()

    gevent.spawn(stop_later)


@events.request.add_listener
def _on_request(**_kw) -> None:
    _Shared.requests += 1
    if _Shared.requests == MAX_REQUESTS:
        log.warning("RELOC_LOAD_MAX_REQUESTS=%s reached, stopping", MAX_REQUESTS)
        gevent.spawn(_Shared.environment.runner.quit)


@events.quitting.add_listener
def _on_quitting(environment, **_kw) -> None:
    stats = environment.stats
    loc = stats.get(LOCALIZE_NAME, "POST")
    reg = stats.get(REGISTER_NAME, "PUT")
    elapsed = max(time.monotonic() - _Shared.started, 1e-9) if _Shared.started else float("nan")
    p95 = loc.get_response_time_percentile(0.95) if loc.num_requests else float("nan")
    summary = {"localize_requests": loc.num_requests, "localize_failures": loc.num_failures,
               "localize_p50_ms": loc.get_response_time_percentile(0.5) if loc.num_requests else None,
               "localize_p95_ms": p95, "localize_per_s": loc.total_rps if loc.num_requests else 0.0,
               "reregistrations": reg.num_requests, "reregistration_failures": reg.num_failures,
               "total_failures": stats.total.num_failures, "p95_bound_ms": P95_MS, "elapsed_s": elapsed}
    print("reloc load summary: " + json.dumps(summary))
    problems = []
    if stats.total.num_failures:
        problems.append(f"{stats.total.num_failures} failed requests")
    if not loc.num_requests:
        problems.append("no localisation was made")
    elif p95 > P95_MS:
        problems.append(f"localize p95 {p95:.0f} ms > {P95_MS:.0f} ms")
    if problems:
        print("reloc load FAILED: " + "; ".join(problems))
        environment.process_exit_code = 1
    else:
        environment.process_exit_code = 0


class LocalizeUser(HttpUser):
    """A closed-loop client: one frame, to a random scene of RELOC_LOAD_SCENES, at a time."""

    wait_time = constant(0)
    weight = 10

    @task
    def localize(self) -> None:
        rgb, rgb_type, depth = random.choice(_Shared.frames)
        scene_id = random.choice(SCENES)
        with self.client.post(f"/scenes/{scene_id}/localize", name=LOCALIZE_NAME, data=_Shared.intrinsics,
                              files={"rgb": ("rgb", rgb, rgb_type), "depth": ("depth.png", depth, "image/png")},
                              catch_response=True, timeout=60) as r:
            if r.status_code != 200:
                r.failure(f"HTTP {r.status_code}: {r.text[:200]}")
                return
            try:
                body = r.json()
            except ValueError:
                r.failure("localize answered 200 without JSON")
                return
            if body.get("status") not in ("ok", "limited", "failed") or body.get("scene_id") != scene_id:
                r.failure(f"unexpected localize answer: {str(body)[:200]}")
            elif body["status"] != "failed" and len(body.get("pose") or []) != 4:
                r.failure("a pose that is not 4x4")


class ReregisterUser(HttpUser):
    """Replaces RELOC_LOAD_REREGISTER_SCENE every RELOC_LOAD_REREGISTER_S seconds (admin)."""

    fixed_count = 1
    wait_time = between(REREGISTER_S, REREGISTER_S * 1.05)

    def on_start(self) -> None:
        if _Shared.registration is None:
            raise StopUser()
        # the first replacement comes after one period, not at once
        gevent.sleep(REREGISTER_S)

    @task
    def reregister(self) -> None:
        files, data = _Shared.registration
        with self.client.put(f"/admin/scenes/{REREGISTER_SCENE}", name=REGISTER_NAME, files=files, data=data,
                             headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}, catch_response=True,
                             timeout=300) as r:
            if r.status_code not in (200, 201):
                r.failure(f"HTTP {r.status_code}: {r.text[:200]}")
