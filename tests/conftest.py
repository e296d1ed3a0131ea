"""Shared fixtures: the shipped models folder (real ONNX, no torch needed), a small synthetic
room with a movable box and a rendered RGB-D frame of it, and a Redis server (the one given by
--redis-url, else the machine's on 127.0.0.1:6379 under a key prefix of this run, else one
started on a free loopback port).

Test-only knobs are pytest options (`pytest --help`, group "reloc"), not environment variables;
services the tests start in subprocesses are configured by the operational RELOC_* variables.
Markers: `slow` (a test of more than about 5 s: `pytest -m "not slow"` skips them) and `redis`
(talks to a real Redis server)."""
from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import time
import uuid
from dataclasses import dataclass
from datetime import UTC
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from core.geometry import Intrinsics, look_at

# Services started by the tests (in process and as subprocesses) render a sparse view index
# (preset `sparse`), so that the many registrations stay quick; the tests of the
# view index itself and of localisation accuracy set their own sizes.
os.environ.setdefault("RELOC_PRESET", "sparse")

ROOM_EXTENTS = (4.0, 3.0, 2.5)
MOVABLE_COLOR = (200, 30, 30)
WALL_COLOR = (90, 90, 200)


SHIPPED_MODELS = Path(__file__).resolve().parent.parent / "models"
# fixtures that talk to a real Redis: a test using one is marked `redis`
REDIS_FIXTURES = {"redis_url", "redis_prefix", "own_redis", "private_redis", "redis_store", "persistent_redis"}


def pytest_addoption(parser):
    group = parser.getgroup("reloc", "reloc test options")
    group.addoption("--redis-url", default=None,
                    help="the Redis the tests use (default: 127.0.0.1:6379 when it answers, else a redis-server "
                         "started for the run)")
    group.addoption("--fuzz-seconds", type=int, default=25,
                    help="time budget of each schemathesis run of tests/reliability (default 25)")
    group.addoption("--reliability-results", default=None, metavar="FILE",
                    help="write the reliability tally as JSON to FILE (tests/reliability/results_table.py prints it)")
    group.addoption("--mesh-cache", default=None, metavar="DIR",
                    help="folder of the resampled-mesh cache (scenes.resample) for the tests that use the "
                         "`mesh_cache` fixture (default: the package's own, data/cache/meshes)")


def pytest_collection_modifyitems(items):
    for item in items:
        if REDIS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.redis)


@pytest.fixture(scope="session")
def shipped_models() -> Path:
    """The models/ folder of the repository: the shipped ONNX model(s), loadable without torch."""
    from methods.base import DEFAULT_MODEL

    assert (SHIPPED_MODELS / DEFAULT_MODEL / "mesh_encoder.onnx").exists(), "the shipped model is missing"
    return SHIPPED_MODELS


@pytest.fixture(scope="session")
def model_root(shipped_models) -> Path:
    """A models/ folder holding the default model (the shipped one; tests/train exports its own
    random-weight model with torch)."""
    return shipped_models


@pytest.fixture(scope="session")
def bundles(shipped_models):
    """The shipped models loaded once per session (one ONNX thread each), by name."""
    from methods import load_models

    out = load_models(shipped_models, threads=1)
    assert out, "the shipped model did not load"
    return out


@pytest.fixture
def mesh_cache(request, monkeypatch) -> Path:
    """The resampled-mesh cache of scenes.resample for this test: --mesh-cache when given, else
    the package's default folder."""
    from scenes import resample

    given = request.config.getoption("--mesh-cache")
    folder = Path(given) if given else resample.cache_dir()
    monkeypatch.setattr(resample, "cache_dir", lambda: folder)
    return folder


@pytest.fixture
def open_client():
    """open_client(settings, store=None, models=None) -> an entered TestClient of the app on
    `store` (default a fresh memory store) with the loaded model bundles `models` (default
    none: the default method reads none); server errors become 500s; closed after the test."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.store.memory import MemoryStore

    clients = []

    def open_(settings, store=None, models=None) -> TestClient:
        client = TestClient(create_app(settings, store=store if store is not None else MemoryStore(),
                                       bundles={} if models is None else models), raise_server_exceptions=False)
        client.__enter__()
        clients.append(client)
        return client

    yield open_
    for c in clients:
        c.__exit__(None, None, None)


# (mesh digest, methods and their configs) -> (record, steps) of a registration run earlier
_REGISTERED: dict[tuple, tuple] = {}


@pytest.fixture
def fast_registration(monkeypatch):
    """Registrations through the service (`service.jobs.work.prepare_record`) of a mesh registered
    before under the same methods and configs reuse that registration's artifacts instead of
    computing them again (the API tests register the same room hundreds of times; what
    registration computes is tested on its own, tests/methods). Everything else of a
    registration (upload, validation, the store, the worker's cache) runs as always."""
    import dataclasses
    import hashlib
    from datetime import datetime

    import service.jobs.work
    from methods.base import describe

    real = service.jobs.work.prepare_record

    def prepare_record(mesh, methods, scene_id="scene", model="", keyframes=None, timing_ms=None, progress=None,
                       scan_poses=None):
        if keyframes or scan_poses is not None:
            return real(mesh, methods, scene_id, model, keyframes, timing_ms, progress, scan_poses)
        digest = hashlib.sha1()
        for arr in (mesh.vertices, mesh.faces, mesh.colors, mesh.semantic_colors, mesh.movable, mesh.up):
            a = np.ascontiguousarray(arr) if arr is not None else np.zeros(0)
            digest.update(f"{a.dtype}{a.shape}".encode())
            digest.update(a.tobytes())
        key = (digest.hexdigest(), model, tuple((m.name, repr(describe(m.config))) for m in methods))
        if key not in _REGISTERED:
            steps: dict[str, float] = {}
            _REGISTERED[key] = (real(mesh, methods, scene_id, model, None, steps, progress), steps)
        record, steps = _REGISTERED[key]
        if timing_ms is not None:
            timing_ms.update(steps)
        now = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        return dataclasses.replace(record, scene_id=scene_id, artifacts=dict(record.artifacts), registered_at=now,
                                   version=0)

    monkeypatch.setattr(service.jobs.work, "prepare_record", prepare_record)


@dataclass
class Room:
    vertices: np.ndarray   # (N, 3) float32
    faces: np.ndarray      # (M, 3) int32
    colors: np.ndarray     # (N, 3) uint8
    semantic: np.ndarray   # (N, 3) uint8
    movable: np.ndarray    # (N,) bool
    mesh_ply: bytes
    semantic_ply: bytes


def _ply(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> bytes:
    import trimesh

    m = trimesh.Trimesh(vertices, faces, vertex_colors=np.c_[colors, np.full(len(colors), 255)], process=False)
    return m.export(file_type="ply")


def make_room(max_edge: float = 0.25) -> Room:
    """An inward-facing box room with a checker pattern and a movable box on the floor."""
    import trimesh

    walls = trimesh.creation.box(extents=ROOM_EXTENTS)
    walls.invert()
    cube = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    cube.apply_translation((1.0, 0.5, -ROOM_EXTENTS[2] / 2 + 0.3))
    parts = []
    for mesh, movable in ((walls, False), (cube, True)):
        v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge)
        parts.append((v, f, movable))
    offset = len(parts[0][0])
    vertices = np.concatenate([parts[0][0], parts[1][0]]).astype(np.float32)
    faces = np.concatenate([parts[0][1], parts[1][1] + offset]).astype(np.int32)
    movable = np.r_[np.zeros(offset, bool), np.ones(len(parts[1][0]), bool)]
    checker = (np.floor(vertices[:, 0] * 2) + np.floor(vertices[:, 1] * 2) + np.floor(vertices[:, 2] * 2)) % 2
    colors = np.where(checker[:, None] > 0, [230, 220, 200], [40, 60, 90]).astype(np.uint8)
    colors[movable] = (250, 200, 0)
    semantic = np.where(movable[:, None], MOVABLE_COLOR, WALL_COLOR).astype(np.uint8)
    return Room(vertices, faces, colors, semantic, movable, _ply(vertices, faces, colors),
                _ply(vertices, faces, semantic))


@pytest.fixture(scope="session")
def room() -> Room:
    return make_room()


@pytest.fixture(scope="session")
def room_factory():
    """make_room(max_edge) for tests that need rooms of several sizes."""
    return make_room


def png_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


@dataclass
class RgbdFrame:
    color_png: bytes
    depth_png: bytes
    intrinsics: Intrinsics
    world_from_camera: np.ndarray

    def form(self, **override) -> dict[str, str]:
        i = self.intrinsics
        out = {"fx": str(i.fx), "fy": str(i.fy), "cx": str(i.cx), "cy": str(i.cy)}
        out.update({k: str(v) for k, v in override.items()})
        return out

    def files(self, rgb: bytes | None = None, depth: bytes | None = None) -> dict:
        return {"rgb": ("rgb.png", rgb if rgb is not None else self.color_png, "image/png"),
                "depth": ("depth.png", depth if depth is not None else self.depth_png, "image/png")}


@pytest.fixture(scope="session")
def frame(room) -> RgbdFrame:
    from core.render import MeshRenderer

    intr = Intrinsics(260.0, 260.0, 160.0, 120.0, 320, 240)
    world_from_camera = look_at(np.array([-0.8, -0.5, 0.2]), np.array([2.0, 0.8, -0.5]), np.array([0.0, 0.0, 1.0]))
    render = MeshRenderer(room.vertices, room.faces, room.colors).render(world_from_camera, intr)
    depth_mm = np.clip(np.rint(render.depth * 1000.0), 0, 65535).astype(np.uint16)
    assert np.count_nonzero(depth_mm) > 0.9 * depth_mm.size
    return RgbdFrame(png_bytes(render.color), png_bytes(depth_mm), intr, world_from_camera)


# ---------------------------------------------------------------------- Redis


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _redis_answers(port: int) -> bool:
    import redis

    try:
        return bool(redis.Redis(host="127.0.0.1", port=port, socket_timeout=0.5, socket_connect_timeout=0.5).ping())
    except Exception:
        return False


class RedisServer:
    """A redis-server of our own on a free loopback port; can be stopped and restarted on the
    same port for fault tests. `persistent`: an append-only file fsynced at every write, so a
    stop and a start keep the data."""

    def __init__(self, tmp: Path, persistent: bool = False, timeout_s: float = 10.0) -> None:
        self.port, self.tmp, self.proc = free_port(), tmp, None
        self.persistent, self.timeout_s = persistent, timeout_s

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        exe = shutil.which("redis-server")
        if exe is None:
            pytest.fail("redis-server is not installed (make setup installs it)")
        aof = ["--appendonly", "yes", "--appendfsync", "always"] if self.persistent else ["--appendonly", "no"]
        self.proc = subprocess.Popen([exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      *aof, "--dir", str(self.tmp)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + self.timeout_s
        while not _redis_answers(self.port):
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("redis-server did not start")
            time.sleep(0.05)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(self.timeout_s)
        self.proc = None


@pytest.fixture(scope="session")
def redis_url(request, tmp_path_factory):
    """URL of a Redis for this run: --redis-url when given, else 127.0.0.1:6379 when it answers,
    else our own server."""
    given = request.config.getoption("--redis-url")
    if given:
        yield given
        return
    if _redis_answers(6379):
        yield "redis://127.0.0.1:6379/0"
        return
    server = RedisServer(tmp_path_factory.mktemp("redis"))
    server.start()
    try:
        yield server.url
    finally:
        server.stop()


@pytest.fixture
def redis_prefix(redis_url):
    """A key prefix of its own per test; every key under it, and RQ's keys of job queues named
    under it, are deleted afterwards."""
    import redis

    from service.jobs.queue import purge_queues
    from service.store.redis import RedisStore

    prefix = f"reloc-test-{uuid.uuid4().hex[:12]}:"
    yield prefix
    RedisStore(redis_url, prefix=prefix).purge()
    client = redis.Redis.from_url(redis_url)
    purge_queues(client, prefix)  # RQ's keys of the test's job queues
    client.close()


@pytest.fixture
def own_redis(tmp_path):
    """A redis-server started for this test alone (fault tests stop and restart it)."""
    server = RedisServer(tmp_path)
    server.start()
    try:
        yield server
    finally:
        server.stop()
