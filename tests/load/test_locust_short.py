"""A short locust run against a server of our own (memory store, the default method, the
sparse view index of the test services): it must pass with a loose p95 bound and re-register
a scene while localising over two scenes; it must fail on an impossible p95 bound; and it must
refuse any host but 127.0.0.1. The locustfile is configured by its own command-line arguments
(`--scenes`, `--p95-ms`, ...), never by this process's environment."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from core.mesh import SceneMesh
from tests.conftest import MOVABLE_COLOR
from tools.bench.common import ServerProcess

LOCUSTFILE = Path(__file__).with_name("locustfile.py")
SCENES = ("load-a", "load-b")


@pytest.fixture(scope="module")
def load_setup(model_root, room, frame, tmp_path_factory):
    """A running server with two scenes, and a frames folder + mesh folder for locust."""
    tmp = tmp_path_factory.mktemp("load")
    frames = tmp / "frames"
    frames.mkdir()
    (frames / "frame-000000.color.png").write_bytes(frame.color_png)
    (frames / "frame-000000.depth.png").write_bytes(frame.depth_png)
    i = frame.intrinsics
    meta = {"intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width, "height": i.height},
            "dynamic_classes": [list(MOVABLE_COLOR)], "up": [0.0, 0.0, 1.0]}
    (frames / "scene.json").write_text(json.dumps(meta))
    mesh_dir = tmp / "mesh"
    mesh_dir.mkdir()
    (mesh_dir / "mesh.ply").write_bytes(room.mesh_ply)
    (mesh_dir / "semantic.ply").write_bytes(room.semantic_ply)
    (mesh_dir / "scene.json").write_text(json.dumps(meta))
    mesh = SceneMesh(room.vertices, room.faces, room.colors, room.semantic, room.movable, np.array([0.0, 0.0, 1.0]))
    env = {"RELOC_STORE": "memory", "RELOC_MODELS_DIR": str(model_root), "RELOC_WORKERS": "1",
           "RELOC_ORT_THREADS": "1", "RELOC_PRESET": os.environ.get("RELOC_PRESET", "sparse")}
    with ServerProcess(env, str(tmp / "server.log")) as server:
        for scene_id in SCENES:
            code, _, body = server.register(scene_id, mesh, room.mesh_ply, room.semantic_ply)
            assert code == 201, body
        yield server, frames, mesh_dir


def _locust(server_url: str, options: dict[str, str], seconds: int, users: int = 3) -> subprocess.CompletedProcess:
    """locust -f locustfile.py with the locustfile's own options (--name value)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RELOC_")}
    args = [a for name, value in options.items() for a in (f"--{name}", value)]
    return subprocess.run([sys.executable, "-m", "locust", "-f", str(LOCUSTFILE), "--headless", "-u", str(users),
                           "-r", str(users), "-t", f"{seconds}s", "--host", server_url, "--only-summary",
                           "--stop-timeout", "10", *args],
                          env=env, capture_output=True, text=True, timeout=seconds + 40)


def _summary(out: str) -> dict:
    line = [ln for ln in out.splitlines() if ln.startswith("reloc load summary: ")]
    assert line, out
    return json.loads(line[-1].split(": ", 1)[1])


@pytest.mark.slow   # a server of its own and locust runs of seconds
def test_short_load_run_passes_and_reregisters(load_setup):
    server, frames, mesh_dir = load_setup
    before = httpx.get(f"{server.url}/scenes/{SCENES[0]}").json()["version"]
    run = _locust(server.url, {"scenes": ",".join(SCENES), "frames": str(frames), "admin-token": server.admin_token,
                               "reregister-mesh": str(mesh_dir / "mesh.ply"), "reregister-s": "3",
                               "p95-ms": "20000", "max-requests": "400"}, seconds=12)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    s = _summary(run.stdout)
    assert s["localize_requests"] > 0 and s["total_failures"] == 0
    assert s["reregistrations"] >= 1
    assert httpx.get(f"{server.url}/scenes/{SCENES[0]}").json()["version"] > before


@pytest.mark.slow   # a server of its own and locust runs of seconds
def test_exits_non_zero_when_p95_exceeds_the_bound(load_setup):
    server, frames, _ = load_setup
    run = _locust(server.url, {"scenes": SCENES[1], "frames": str(frames), "p95-ms": "0.001", "max-requests": "5"},
                  seconds=8, users=2)
    assert run.returncode == 1, run.stdout[-2000:] + run.stderr[-2000:]
    assert "p95" in run.stdout and "reloc load FAILED" in run.stdout
    assert _summary(run.stdout)["localize_requests"] <= 6  # bounded by the request count


@pytest.mark.slow   # a server of its own and locust runs of seconds
def test_exits_non_zero_on_unknown_scene(load_setup):
    server, frames, _ = load_setup
    run = _locust(server.url, {"scenes": "no-such-scene", "frames": str(frames), "p95-ms": "20000",
                               "max-requests": "3"}, seconds=8, users=2)
    assert run.returncode == 1
    assert _summary(run.stdout)["localize_failures"] >= 1


def test_refuses_hosts_other_than_loopback():
    run = subprocess.run([sys.executable, "-m", "locust", "-f", str(LOCUSTFILE), "--headless", "-u", "1", "-r", "1",
                          "-t", "2s", "--host", "http://192.0.2.1:8000"], capture_output=True, text=True, timeout=60)
    assert run.returncode != 0
    assert "127.0.0.1" in run.stdout + run.stderr

