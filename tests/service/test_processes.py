"""Real `reloc serve` processes: two of them against one Redis (register through one, localize
through the other, replacements under concurrent localisation never mix versions), the refusal
of the in-memory store with several workers, and graceful shutdown on SIGTERM."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

TOKEN = "proc-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
RELOC = str(Path(sys.executable).parent / "reloc")


def serve_env(model_root: Path, **extra: str) -> dict[str, str]:
    """The environment of a `reloc serve` of these tests: the operational RELOC_* variables only
    (the sparse view index of the test services, RELOC_PRESET)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RELOC_")}
    env.update({"RELOC_MODELS_DIR": str(model_root), "RELOC_ADMIN_TOKEN": TOKEN, "RELOC_SAMPLE_SCENE": "false",
                "RELOC_ORT_THREADS": "1", "RELOC_LOG_LEVEL": "INFO",
                "RELOC_PRESET": os.environ.get("RELOC_PRESET", "sparse")})
    env.update(extra)
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(log, "wb")
        self.proc = subprocess.Popen([RELOC, "serve", "--port", str(self.port)], env=env, stdout=self.log,
                                     stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {Path(self.log.name).read_text()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("server not ready in time")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def two_servers(model_root, redis_url, tmp_path_factory):
    from service.store.redis import RedisStore

    prefix = f"reloc-proc-{os.getpid()}-{time.monotonic_ns()}:"
    env = serve_env(model_root, RELOC_STORE="redis", RELOC_JOBS="inline", RELOC_REDIS_URL=redis_url,
                    RELOC_REDIS_PREFIX=prefix)
    logs = tmp_path_factory.mktemp("serve")
    servers = [Server(env, logs / "a.log"), Server(env, logs / "b.log")]
    try:
        for s in servers:
            s.wait_ready()
        yield servers
    finally:
        for s in servers:
            s.stop()
        RedisStore(redis_url, prefix=prefix).purge()


def put(url: str, mesh: bytes, scene_id: str = "shared") -> httpx.Response:
    return httpx.put(f"{url}/admin/scenes/{scene_id}", headers=ADMIN, files={"mesh": ("m.ply", mesh)}, timeout=60)


def post_localize(url: str, frame, scene_id: str = "shared") -> httpx.Response:
    return httpx.post(f"{url}/scenes/{scene_id}/localize", files=frame.files(), data=frame.form(), timeout=60)


def wait_for_inflight(url: str, result: dict, seconds: float = 30.0) -> bool:
    """Whether the worker's localisation queue (/metrics' reloc_localize_queue_depth) showed a
    request before `result` got its answer."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and "r" not in result:
        text = httpx.get(f"{url}/metrics", timeout=5).text
        depth = [float(line.split()[-1]) for line in text.splitlines()
                 if line.startswith("reloc_localize_queue_depth")]
        if depth and max(depth) >= 1:
            return True
        time.sleep(0.002)
    return False


@pytest.mark.slow
def test_register_through_one_localize_through_other(two_servers, room, frame):
    a, b = two_servers
    r = put(a.url, room.mesh_ply)
    assert r.status_code in (200, 201), r.text
    version = r.json()["version"]
    assert httpx.get(f"{b.url}/scenes/shared").json()["version"] == version
    r = post_localize(b.url, frame)
    assert r.status_code == 200, r.text
    assert r.json()["scene_version"] == version and r.json()["scene_vertices"] == len(room.vertices)
    assert httpx.delete(f"{b.url}/admin/scenes/shared", headers=ADMIN).status_code == 204
    assert post_localize(a.url, frame).status_code == 404


@pytest.mark.slow
def test_replacement_under_concurrent_localize_never_mixes(two_servers, frame, room_factory):
    a, b = two_servers
    # Versions of different sizes, so each answer tells which arrays it really used.
    meshes = [room_factory(max_edge=e).mesh_ply for e in (0.5, 0.35, 0.25, 0.3)]
    first = put(a.url, meshes[0], "mix")
    assert first.status_code in (200, 201)
    vertices_of = {first.json()["version"]: first.json()["vertices"]}
    stop = threading.Event()
    answers: list[httpx.Response] = []

    def client(url: str) -> None:
        while not stop.is_set():
            answers.append(post_localize(url, frame, "mix"))

    with ThreadPoolExecutor(4) as pool:
        futures = [pool.submit(client, url) for url in (a.url, b.url, a.url, b.url)]
        for i, mesh in enumerate(meshes[1:]):
            r = put((a.url, b.url)[i % 2], mesh, "mix")
            assert r.status_code == 200, r.text
            vertices_of[r.json()["version"]] = r.json()["vertices"]
            time.sleep(0.3)
        stop.set()
        for f in futures:
            f.result()
    assert len(answers) >= 8
    assert all(r.status_code == 200 for r in answers), [r.text for r in answers if r.status_code != 200][:3]
    seen = set()
    for r in answers:
        body = r.json()
        assert body["scene_vertices"] == vertices_of[body["scene_version"]]
        seen.add(body["scene_version"])
    assert len(seen) >= 2  # the replacements really happened while clients were localising
    final = max(vertices_of)
    assert post_localize(b.url, frame, "mix").json()["scene_version"] == final


def test_memory_store_with_several_workers_refused(model_root):
    r = subprocess.run([RELOC, "serve"], env=serve_env(model_root, RELOC_WORKERS="2", RELOC_STORE="memory"),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "RELOC_STORE=redis" in r.stderr


@pytest.mark.slow
def test_graceful_shutdown_finishes_inflight_request(model_root, room, frame, tmp_path):
    s = Server(serve_env(model_root), tmp_path / "s.log")
    try:
        s.wait_ready()
        assert put(s.url, room.mesh_ply, "g").status_code == 201
        result: dict = {}

        def call() -> None:
            result["r"] = post_localize(s.url, frame, "g")

        t = threading.Thread(target=call)
        t.start()
        # SIGTERM once the worker holds the request (a fixed sleep loses the race on a loaded
        # machine: the signal then comes before the connection is accepted)
        assert wait_for_inflight(s.url, result), "the localisation never showed in the worker's queue"
        s.proc.send_signal(signal.SIGTERM)
        t.join(30)
        assert result["r"].status_code == 200
        # uvicorn re-raises SIGTERM once it has shut down cleanly, as a process killed by it should.
        assert s.proc.wait(30) in (0, -signal.SIGTERM)
    finally:
        s.stop()
    assert "Application shutdown complete" in (tmp_path / "s.log").read_text()


@pytest.mark.slow
def test_saturated_worker_answers_429_at_once(model_root, room, frame, tmp_path):
    from service.runtime import RETRY_AFTER_S

    s = Server(serve_env(model_root, RELOC_QUEUE_SIZE="1"), tmp_path / "q.log")
    try:
        s.wait_ready()
        assert put(s.url, room.mesh_ply, "q").status_code == 201
        with ThreadPoolExecutor(6) as pool:
            answers = list(pool.map(lambda _: post_localize(s.url, frame, "q"), range(6)))
        codes = sorted(r.status_code for r in answers)
        assert set(codes) == {200, 429}, codes
        busy = next(r for r in answers if r.status_code == 429)
        assert busy.headers["retry-after"] == str(RETRY_AFTER_S) and "retry" in busy.json()["detail"]
        assert busy.elapsed.total_seconds() < 2.0  # refused at once, not after waiting
        assert "reloc_localize_rejected_total" in httpx.get(f"{s.url}/metrics").text
    finally:
        s.stop()
