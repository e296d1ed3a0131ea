"""Helpers of the reliability suite: settings and clients, the clean-error assertion, scene
snapshots, a live uvicorn server in a thread, `reloc serve` processes, a persistent Redis of
our own, and the tally of bad inputs tried."""
from __future__ import annotations

import os
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient

from service.settings import Settings
from tests.conftest import RedisServer, free_port
from tests.support import settled

TOKEN = "reliability-admin-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
TRACE_MARKERS = ("Traceback", 'File "', "site-packages", "/work/", "raise ", "Exception:")


def settings(**kw) -> Settings:
    base = dict(sample_scene=False, admin_token=TOKEN, log_json=True, log_level="WARNING")
    base.update(kw)
    return Settings(**base)


def assert_clean_error(resp, statuses: set[int] | int, contains: str = "", what: str = "") -> None:
    """A documented 4xx: `{"detail": "<non-empty sentence>"}`, no trace or source path in it."""
    statuses = {statuses} if isinstance(statuses, int) else statuses
    assert resp.status_code in statuses, (what, resp.status_code, resp.text[:300])
    body = resp.json()
    assert set(body) == {"detail"} and isinstance(body["detail"], str), body
    assert len(body["detail"]) >= 8 and " " in body["detail"], body["detail"]
    assert contains.lower() in body["detail"].lower(), body["detail"]
    for marker in TRACE_MARKERS:
        assert marker not in resp.text, resp.text


# ---------------------------------------------------------------------- tally


class Tally:
    """kind -> counts of tries by status; exported as JSON at the end of the session."""

    def __init__(self) -> None:
        self.kinds: dict[str, dict] = defaultdict(
            lambda: {"endpoints": set(), "tried": 0, "statuses": defaultdict(int)})
        self.extra: dict[str, dict] = {}

    def add(self, kind: str, endpoint: str, status: int) -> None:
        k = self.kinds[kind]
        k["endpoints"].add(endpoint)
        k["tried"] += 1
        k["statuses"][str(status)] += 1

    def note(self, section: str, name: str, value) -> None:
        """A free-form result (a fault scenario's observed behaviour, a fuzzing phase's counts)."""
        self.extra.setdefault(section, {})[name] = value

    def as_dict(self) -> dict:
        out = {}
        for kind, k in sorted(self.kinds.items()):
            st = {s: n for s, n in sorted(k["statuses"].items())}
            out[kind] = {"endpoint": ", ".join(sorted(k["endpoints"])), "tried": k["tried"], "statuses": st,
                         "4xx": sum(n for s, n in st.items() if s.startswith("4")),
                         "5xx": sum(n for s, n in st.items() if s.startswith("5"))}
        return {"bad_input": out, **self.extra}


TALLY = Tally()


def register(client: TestClient, room, scene_id: str = "room", semantic: bool = True, **form):
    files = {"mesh": ("mesh.ply", room.mesh_ply, "application/octet-stream")}
    data = dict(form)
    if semantic:
        files["semantic_mesh"] = ("semantic.ply", room.semantic_ply, "application/octet-stream")
        data.setdefault("dynamic_classes", "[[200, 30, 30]]")
    return settled(client, client.put(f"/admin/scenes/{scene_id}", headers=ADMIN, files=files, data=data), ADMIN)


def snapshot(client: TestClient, scene_id: str) -> tuple[dict, dict[str, np.ndarray], dict]:
    """(SceneInfo, every array by its store name, each method's artifact metadata) of the
    scene's current version, read from the store."""
    runtime = client.app.state.runtime
    record = runtime.store.get(scene_id)
    return (runtime.store.head(scene_id), {k: np.array(v) for k, v in record.arrays().items()},
            {m: a.meta for m, a in record.artifacts.items()})


def assert_same_record(after, before) -> None:
    """Two SceneRecords hold the same mesh and artifacts, array for array."""
    assert after.info() == before.info() and sorted(after.arrays()) == sorted(before.arrays())
    for name, arr in before.arrays().items():
        np.testing.assert_array_equal(after.arrays()[name], arr, err_msg=f"{before.scene_id}.{name}")
    assert {m: a.meta for m, a in after.artifacts.items()} == {m: a.meta for m, a in before.artifacts.items()}


def assert_unchanged(client: TestClient, scene_id: str, before: tuple[dict, dict[str, np.ndarray], dict]) -> None:
    info, arrays, meta = snapshot(client, scene_id)
    assert info == before[0] and meta == before[2] and sorted(arrays) == sorted(before[1])
    for name, arr in before[1].items():
        np.testing.assert_array_equal(arrays[name], arr, err_msg=name)


# ---------------------------------------------------------------------- live server


@contextmanager
def live_server(app) -> Iterator[str]:
    """uvicorn serving `app` in a thread of this process; yields its base URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="on", timeout_graceful_shutdown=5))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(15)


# ---------------------------------------------------------------------- processes


def persistent_redis_server(directory: Path) -> RedisServer:
    """A redis-server of our own whose data survives a stop and a start on the same port."""
    return RedisServer(directory, persistent=True, timeout_s=15.0)


class ServeProcess:
    """`reloc serve` in a process of its own (the real entry point), logging to a file."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        import subprocess
        import sys

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log
        self._log = open(log, "ab")
        exe = str(Path(sys.executable).parent / "reloc")
        self.proc = subprocess.Popen([exe, "serve", "--port", str(self.port)], env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT)

    def wait_ready(self, timeout: float = 90.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"reloc serve exited {self.proc.returncode}: {self.log_path.read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("reloc serve not ready in time")

    def kill(self, sig: int) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(30)
        finally:
            self._log.close()


def serve_env(model_root: Path, **extra: str) -> dict[str, str]:
    """The environment of a `reloc serve` of this suite: the operational RELOC_* variables only
    (the sparse view index of the test services, RELOC_PRESET)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RELOC_")}
    env.update({"RELOC_MODELS_DIR": str(model_root), "RELOC_ADMIN_TOKEN": TOKEN, "RELOC_SAMPLE_SCENE": "false",
                "RELOC_ORT_THREADS": "1", "RELOC_LOG_LEVEL": "WARNING",
                "RELOC_PRESET": os.environ.get("RELOC_PRESET", "sparse")})
    env.update(extra)
    return env
