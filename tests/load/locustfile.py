"""Load test of a running `reloc serve` on 127.0.0.1: localisations over several scenes with
occasional re-registrations. Headless, bounded in time and in request count; exits non-zero
when any request fails or the localisations' p95 exceeds a bound.

    locust -f tests/load/locustfile.py --headless -u 5 -r 5 -t 60s --host http://127.0.0.1:8000 \
        --scenes sample --p95-ms 200

One user (when --admin-token is given) re-registers a scene every --reregister-s seconds;
every other user is a closed-loop client (next frame as soon as the last answered), so `-u 5`
is concurrency 4 plus the admin. Configuration: custom arguments of locust's command line
(OPTIONS below):
- --scenes: comma list of registered scene ids to localise against (default: sample)
- --frames: folder of query frames `*.color.(png|jpg)` + `*.depth.png` (uint16 mm)
  (default: scenes/sample/frames); intrinsics from --intrinsics "fx,fy,cx,cy" or the
  `intrinsics` of scene.json in that folder or its parent
- --admin-token: enables re-registrations; --reregister-scene (default: the first scene),
  --reregister-mesh (default: scenes/sample/mesh.ply, with semantic.ply and scene.json beside
  it when present), --reregister-s (default 20)
- --max-requests (default 5000): stop after this many requests in all
- --max-seconds (default 600): stop after this long even without `-t`
- --p95-ms (default 200): bound on the p95 of the localisations
"""
from __future__ import annotations

import glob
import json
import logging
import os
import random
import time
from dataclasses import dataclass
from urllib.parse import urlparse

import gevent
from locust import HttpUser, constant, events, task
from locust.exception import StopUser

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
log = logging.getLogger("reloc.load")
LOOPBACK = "127.0.0.1"
LOCALIZE_NAME = "POST /scenes/[scene_id]/localize"
REGISTER_NAME = "PUT /admin/scenes/[scene_id]"
SAMPLE_FRAMES = os.path.join(REPO_ROOT, "scenes", "sample", "frames")
SAMPLE_MESH = os.path.join(REPO_ROOT, "scenes", "sample", "mesh.ply")

# option (dest), default, help
OPTIONS: list[tuple[str, str, str]] = [
    ("scenes", "sample", "comma list of registered scene ids to localise against"),
    ("frames", SAMPLE_FRAMES, "folder of *.color.(png|jpg) + *.depth.png query frames"),
    ("intrinsics", "", "fx,fy,cx,cy of the frames (default: scene.json beside them)"),
    ("admin_token", "", "the service's admin token: enables the re-registrations"),
    ("reregister_scene", "", "scene re-registered (default: the first scene)"),
    ("reregister_mesh", SAMPLE_MESH,
     "mesh of the re-registrations (semantic.ply and scene.json beside it are sent too)"),
    ("reregister_s", "20", "seconds between re-registrations"),
    ("max_requests", "5000", "stop after this many requests in all"),
    ("max_seconds", "600", "stop after this long even without -t"),
    ("p95_ms", "200", "bound on the p95 of the localisations (ms)"),
]


@events.init_command_line_parser.add_listener
def _add_arguments(parser) -> None:
    for dest, default, text in OPTIONS:
        parser.add_argument(f"--{dest.replace('_', '-')}", dest=dest, default=default,
                            include_in_web_ui=False, help=f"{text} (default {default!r})")


@dataclass
class Config:
    scenes: list[str]
    frames: str
    intrinsics: str
    admin_token: str
    reregister_scene: str
    reregister_mesh: str
    reregister_s: float
    max_requests: int
    max_seconds: float
    p95_ms: float

    @classmethod
    def of(cls, options) -> Config:
        def get(dest: str, default: str) -> str:
            value = getattr(options, dest, None) if options is not None else None
            return str(value).strip() if value is not None and str(value).strip() else default

        raw = {dest: get(dest, default) for dest, default, _ in OPTIONS}
        scenes = [s.strip() for s in raw["scenes"].split(",") if s.strip()]
        return cls(scenes, raw["frames"], raw["intrinsics"], raw["admin_token"],
                   raw["reregister_scene"] or (scenes[0] if scenes else "sample"), raw["reregister_mesh"],
                   float(raw["reregister_s"]), int(raw["max_requests"]), float(raw["max_seconds"]),
                   float(raw["p95_ms"]))


def _intrinsics(frames_dir: str, given: str) -> dict[str, str]:
    if given:
        fx, fy, cx, cy = (float(x) for x in given.split(","))
        return {"fx": repr(fx), "fy": repr(fy), "cx": repr(cx), "cy": repr(cy)}
    for folder in (frames_dir, os.path.dirname(os.path.normpath(frames_dir))):
        path = os.path.join(folder, "scene.json")
        if os.path.isfile(path):
            with open(path) as fh:
                k = json.load(fh)["intrinsics"]
            return {name: repr(float(k[name])) for name in ("fx", "fy", "cx", "cy")}
    raise SystemExit(f"no intrinsics: pass --intrinsics or put scene.json in {frames_dir}")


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
    config: Config = Config.of(None)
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
    config = _Shared.config = Config.of(environment.parsed_options)
    _Shared.frames = _frames(config.frames)
    _Shared.intrinsics = _intrinsics(config.frames, config.intrinsics)
    if config.admin_token and os.path.isfile(config.reregister_mesh):
        _Shared.registration = _registration_form(config.reregister_mesh)


@events.test_start.add_listener
def _on_start(environment, **_kw) -> None:
    _Shared.started = time.monotonic()

    def stop_later() -> None:
        gevent.sleep(_Shared.config.max_seconds)
        log.warning("--max-seconds %s reached, stopping", _Shared.config.max_seconds)
        environment.runner.quit()

    gevent.spawn(stop_later)


@events.request.add_listener
def _on_request(**_kw) -> None:
    _Shared.requests += 1
    if _Shared.requests == _Shared.config.max_requests:
        log.warning("--max-requests %s reached, stopping", _Shared.config.max_requests)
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
               "total_failures": stats.total.num_failures, "p95_bound_ms": _Shared.config.p95_ms,
               "elapsed_s": elapsed}
    print("reloc load summary: " + json.dumps(summary))
    problems = []
    if stats.total.num_failures:
        problems.append(f"{stats.total.num_failures} failed requests")
    if not loc.num_requests:
        problems.append("no localisation was made")
    elif p95 > _Shared.config.p95_ms:
        problems.append(f"localize p95 {p95:.0f} ms > {_Shared.config.p95_ms:.0f} ms")
    if problems:
        print("reloc load FAILED: " + "; ".join(problems))
        environment.process_exit_code = 1
    else:
        environment.process_exit_code = 0


class LocalizeUser(HttpUser):
    """A closed-loop client: one frame, to a random scene of --scenes, at a time."""

    wait_time = constant(0)
    weight = 10

    @task
    def localize(self) -> None:
        rgb, rgb_type, depth = random.choice(_Shared.frames)
        scene_id = random.choice(_Shared.config.scenes)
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
    """Replaces --reregister-scene every --reregister-s seconds (admin)."""

    fixed_count = 1

    def wait_time(self) -> float:
        period = _Shared.config.reregister_s
        return random.uniform(period, period * 1.05)

    def on_start(self) -> None:
        if _Shared.registration is None:
            raise StopUser()
        # the first replacement comes after one period, not at once
        gevent.sleep(_Shared.config.reregister_s)

    @task
    def reregister(self) -> None:
        files, data = _Shared.registration
        config = _Shared.config
        with self.client.put(f"/admin/scenes/{config.reregister_scene}", name=REGISTER_NAME, files=files, data=data,
                             headers={"Authorization": f"Bearer {config.admin_token}"}, catch_response=True,
                             timeout=300) as r:
            if r.status_code not in (200, 201):
                r.failure(f"HTTP {r.status_code}: {r.text[:200]}")
