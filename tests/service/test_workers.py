"""Registration and learning jobs on the real queue: a real Redis, `reloc serve` and `reloc
worker` processes started here, methods whose preparation takes as long as the test says
(tests/service/slow_methods.py, added with RELOC_PLUGINS).

What must hold: 202 and a job that polls to done; a scene answers while its learn job runs and
gains the method when it lands; a replacement cancels the replaced version's learning; a work
horse killed mid-job is retried and the old version answers meanwhile, without a duplicate
version; a worker killed outright takes its horse with it and the job is retried by another
after the heartbeat expires; cancelling a queued or a running job leaves the scene as it was;
queued jobs survive an API restart; two workers drain ten registrations, each exactly once.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.reliability.helpers import ADMIN, TOKEN, ServeProcess, serve_env
from tests.service.slow_methods import PLUGINS

REPO = Path(__file__).resolve().parents[2]
RELOC = str(Path(sys.executable).parent / "reloc")
TERMINAL = ("done", "failed", "cancelled")


def job_env(model_root: Path, redis_url: str, prefix: str, register_s: float, learn_s: float) -> dict[str, str]:
    return serve_env(model_root, RELOC_LOG_LEVEL="INFO", RELOC_LOG_JSON="false", RELOC_STORE="redis",
                     RELOC_REDIS_URL=redis_url, RELOC_REDIS_PREFIX=prefix, RELOC_PLUGINS=PLUGINS,
                     RELOC_METHODS="views,slowreg,slowlearn", RELOC_JOB_HEARTBEAT_S="1", RELOC_JOB_TTL_S="900",
                     RELOC_JOB_RETRIES="2", RELOC_TEST_REGISTER_S=str(register_s), RELOC_TEST_LEARN_S=str(learn_s),
                     PYTHONPATH=str(REPO))


class Proc:
    def __init__(self, args: list[str], env: dict[str, str], log: Path) -> None:
        self.args, self.env, self.log_path = args, env, log
        self.log = open(log, "ab")
        self.proc = subprocess.Popen(args, env=env, stdout=self.log, stderr=subprocess.STDOUT, cwd=REPO)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def children(self) -> list[int]:
        out = subprocess.run(["pgrep", "-P", str(self.pid)], capture_output=True, text=True).stdout
        return [int(x) for x in out.split()]

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


class Deployment:
    """One API process and any number of workers on one Redis prefix."""

    def __init__(self, env: dict[str, str], logs: Path) -> None:
        self.env, self.logs = env, logs
        self.api: ServeProcess | None = None
        self.workers: list[Proc] = []
        self.url = ""

    def start_api(self) -> None:
        self.api = ServeProcess(self.env, self.logs / f"api-{time.monotonic_ns()}.log")
        self.url = self.api.url
        self.api.wait_ready()

    def start_worker(self) -> Proc:
        import redis

        name = f"w{len(self.workers)}-{os.getpid()}-{time.monotonic_ns()}"
        worker = Proc([RELOC, "worker", "--name", name], self.env, self.logs / f"{name}.log")
        self.workers.append(worker)
        r = redis.Redis.from_url(self.env["RELOC_REDIS_URL"])
        deadline = time.monotonic() + 60
        while not r.exists(f"rq:worker:{name}"):
            if worker.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(worker.log_path.read_text())
            time.sleep(0.1)
        worker.name = name  # type: ignore[attr-defined]
        return worker

    def stop(self) -> None:
        for w in self.workers:
            w.stop()
        if self.api is not None:
            self.api.kill(signal.SIGTERM)

    # ------------------------------------------------------------------ calls
    def put(self, scene_id: str, room, wait: bool = False) -> httpx.Response:
        files = {"mesh": ("mesh.ply", room.mesh_ply), "semantic_mesh": ("semantic.ply", room.semantic_ply)}
        return httpx.put(f"{self.url}/admin/scenes/{scene_id}", headers=ADMIN, files=files,
                         data={"dynamic_classes": "[[200, 30, 30]]", "wait": "true" if wait else "false"}, timeout=120)

    def job(self, job_id: str) -> dict:
        r = httpx.get(f"{self.url}/admin/jobs/{job_id}", headers=ADMIN, timeout=10)
        assert r.status_code == 200, r.text
        return r.json()

    def until(self, job_id: str, done, timeout_s: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if done(job):
                return job
            assert time.monotonic() < deadline, f"job never reached the state: {job}"
            time.sleep(0.1)

    def ended(self, job_id: str, timeout_s: float = 60.0) -> dict:
        return self.until(job_id, lambda j: j["status"] in TERMINAL, timeout_s)

    def scene(self, scene_id: str) -> httpx.Response:
        return httpx.get(f"{self.url}/scenes/{scene_id}", timeout=10)

    def localize(self, frame, scene_id: str, **form) -> httpx.Response:
        return httpx.post(f"{self.url}/scenes/{scene_id}/localize", files=frame.files(), data=frame.form(**form),
                          timeout=30)

    def metric(self, name: str, **labels: str) -> float:
        text = httpx.get(self.url + "/metrics", timeout=10).text
        want = ",".join(f'{k}="{v}"' for k, v in labels.items())
        m = re.search(rf"^{re.escape(name)}\{{{re.escape(want)}\}} (\S+)$", text, re.M)
        return float(m.group(1)) if m else 0.0


@pytest.fixture
def deploy(model_root, redis_url, redis_prefix, tmp_path):
    """deploy(register_s, learn_s, workers=1, api=True) -> a started Deployment."""
    made: list[Deployment] = []

    def make(register_s: float = 0.0, learn_s: float = 0.0, workers: int = 1, api: bool = True) -> Deployment:
        d = Deployment(job_env(model_root, redis_url, redis_prefix, register_s, learn_s), tmp_path)
        made.append(d)
        if api:
            d.start_api()
        for _ in range(workers):
            d.start_worker()
        return d

    yield make
    for d in made:
        d.stop()


@pytest.mark.slow
def test_accepted_job_polls_to_done_and_learning_adds_its_method(deploy, room, frame):
    d = deploy(register_s=0.5, learn_s=4.0)
    r = d.put("room", room)
    assert r.status_code == 202, r.text
    body = r.json()
    assert r.headers["location"] == body["status_url"] == f"/admin/jobs/{body['job_id']}"
    assert body["job"]["status"] == "queued" and body["job"]["kind"] == "register"
    seen = []
    job = d.until(body["job_id"], lambda j: (seen.append(j) or j["status"] in TERMINAL))
    assert job["status"] == "done", job
    assert job["progress"] == 1.0 and job["attempts"] == 1 and job["worker"] == d.workers[0].name
    info = job["result"]
    assert info["version"] == 1 and info["methods"] == ["slowreg", "views"]
    learning = info["learning"]
    assert learning["kind"] == "learn" and learning["version"] == 1

    # the scene answers with the views method while its learning runs; the learned one not yet
    running = d.until(learning["job_id"], lambda j: j["status"] == "running" and j["progress"] > 0.1)
    assert running["eta_s"] is not None and running["eta_s"] > 0
    assert d.scene("room").json()["learning"]["status"] == "running"
    got = d.localize(frame, "room")
    assert got.status_code == 200 and got.json()["method"] == "views" and got.json()["scene_version"] == 1
    early = d.localize(frame, "room", method="slowlearn")
    assert early.status_code == 422 and "slowlearn" in early.json()["detail"]

    done = d.ended(learning["job_id"])
    assert done["status"] == "done", done
    scene = d.scene("room").json()
    assert scene["version"] == 1 and scene["methods"] == ["slowlearn", "slowreg", "views"]
    assert scene["learning"]["status"] == "done"
    late = d.localize(frame, "room", method="slowlearn")
    assert late.status_code == 200 and late.json()["method"] == "slowlearn"
    assert d.metric("reloc_jobs_total", kind="register", outcome="done") == 1
    assert d.metric("reloc_jobs_total", kind="learn", outcome="done") == 1
    assert d.metric("reloc_job_queue_length", kind="register") == 0
    progress = [j["progress"] for j in seen]
    assert progress == sorted(progress)

    # wait=true answers when the scene can be localised, with the job's SceneInfo
    again = d.put("room", room, wait=True)
    assert again.status_code == 200 and again.json()["version"] == 2


@pytest.mark.slow
def test_replacement_cancels_the_replaced_versions_learning(deploy, room):
    # two workers: one registration does not wait behind the other's learning
    d = deploy(register_s=0.2, learn_s=8.0, workers=2)
    first = d.put("room", room, wait=True).json()
    old = d.until(first["learning"]["job_id"], lambda j: j["status"] == "running")
    second = d.put("room", room, wait=True).json()
    assert second["version"] == 2 and second["learning"]["job_id"] != old["job_id"]
    assert d.ended(old["job_id"])["status"] == "cancelled"
    new = d.ended(second["learning"]["job_id"])
    assert new["status"] == "done" and new["version"] == 2
    assert d.scene("room").json()["methods"] == ["slowlearn", "slowreg", "views"]


@pytest.mark.slow
def test_killed_work_horse_is_retried_while_the_old_version_answers(deploy, room, frame):
    d = deploy(register_s=5.0)
    assert d.put("room", room, wait=True).json()["version"] == 1
    job_id = d.put("room", room).json()["job_id"]
    d.until(job_id, lambda j: j["status"] == "running" and j["progress"] > 0.2)
    horses = d.workers[0].children()
    assert len(horses) == 1
    os.kill(horses[0], signal.SIGKILL)
    retried = d.until(job_id, lambda j: j["attempts"] == 2 or j["status"] in TERMINAL, 30)
    assert retried["status"] in ("queued", "running") and "terminated" in (retried["error"] or ""), retried
    got = d.localize(frame, "room")
    assert got.status_code == 200 and got.json()["scene_version"] == 1
    done = d.ended(job_id)
    assert done["status"] == "done" and done["attempts"] == 2
    assert d.scene("room").json()["version"] == 2  # one new version, not two
    assert d.metric("reloc_jobs_total", kind="register", outcome="retried") == 1


@pytest.mark.slow
def test_killed_worker_takes_its_horse_and_another_worker_retries(deploy, room, frame):
    d = deploy(register_s=6.0, workers=1)
    assert d.put("room", room, wait=True).json()["version"] == 1
    job_id = d.put("room", room).json()["job_id"]
    d.until(job_id, lambda j: j["status"] == "running" and j["progress"] > 0.2)
    victim = d.workers[0]
    horse = victim.children()[0]
    d.start_worker()
    victim.proc.send_signal(signal.SIGKILL)
    victim.proc.wait(10)
    deadline = time.monotonic() + 5
    while Path(f"/proc/{horse}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{horse}").exists(), "the horse outlived its worker"
    # until its heartbeat expires the job shows running; the old version answers meanwhile
    assert d.job(job_id)["status"] == "running"
    assert d.localize(frame, "room").json()["scene_version"] == 1
    done = d.ended(job_id, timeout_s=150)
    assert done["status"] == "done" and done["attempts"] == 2 and done["worker"] == d.workers[1].name
    assert d.scene("room").json()["version"] == 2
    assert d.metric("reloc_jobs_total", kind="register", outcome="abandoned") == 1


@pytest.mark.slow
def test_cancel_queued_and_running_jobs_leaves_scenes_as_they_were(deploy, room, frame):
    d = deploy(register_s=5.0)
    assert d.put("room", room, wait=True).json()["version"] == 1
    running = d.put("room", room).json()["job_id"]
    queued = d.put("other", room).json()["job_id"]
    d.until(running, lambda j: j["status"] == "running" and j["progress"] > 0.2)
    assert d.job(queued)["status"] == "queued"

    assert httpx.delete(f"{d.url}/admin/jobs/{queued}", headers=ADMIN).status_code == 204
    assert d.job(queued)["status"] == "cancelled"
    assert httpx.delete(f"{d.url}/admin/jobs/{running}", headers=ADMIN).status_code == 204
    assert d.ended(running)["status"] == "cancelled"
    time.sleep(1.0)  # the worker would have taken the queued one by now
    assert d.job(queued)["status"] == "cancelled" and d.job(queued)["attempts"] == 0
    assert d.scene("room").json()["version"] == 1
    assert d.scene("other").status_code == 404
    assert d.localize(frame, "room").json()["scene_version"] == 1
    again = httpx.delete(f"{d.url}/admin/jobs/{running}", headers=ADMIN)
    assert again.status_code == 409 and "ended" in again.json()["detail"]
    assert httpx.delete(f"{d.url}/admin/jobs/nosuchjob", headers=ADMIN).status_code == 404
    assert httpx.get(f"{d.url}/admin/jobs/nosuchjob", headers=ADMIN).status_code == 404
    # the worker is free again and takes the next job
    assert d.put("other", room, wait=True).status_code == 201


@pytest.mark.slow
def test_queued_jobs_survive_an_api_restart(deploy, room):
    d = deploy(register_s=0.2, workers=0)
    ids = [d.put(f"s{i}", room).json()["job_id"] for i in range(3)]
    assert all(d.job(i)["status"] == "queued" for i in ids)
    d.api.kill(signal.SIGTERM)
    d.start_api()
    assert all(d.job(i)["status"] == "queued" for i in ids)
    d.start_worker()
    assert all(d.ended(i)["status"] == "done" for i in ids)
    listed = httpx.get(f"{d.url}/scenes", timeout=10).json()["scenes"]
    assert sorted(s["scene_id"] for s in listed) == ["s0", "s1", "s2"]


@pytest.mark.slow
def test_two_workers_drain_ten_registrations_each_exactly_once(deploy, room):
    d = deploy(register_s=0.5, workers=2)
    ids = {f"s{i}": d.put(f"s{i}", room).json()["job_id"] for i in range(10)}
    jobs = {scene: d.ended(job_id, timeout_s=120) for scene, job_id in ids.items()}
    assert all(j["status"] == "done" and j["attempts"] == 1 for j in jobs.values()), jobs
    assert {j["worker"] for j in jobs.values()} == {w.name for w in d.workers}
    for scene in ids:
        info = d.scene(scene).json()
        assert info["version"] == 1, info
    assert d.metric("reloc_jobs_total", kind="register", outcome="done") == 10


@pytest.mark.slow
def test_reloc_register_follows_both_jobs_with_progress_bars(deploy, room, tmp_path):
    d = deploy(register_s=1.0, learn_s=2.0)
    mesh = tmp_path / "mesh.ply"
    mesh.write_bytes(room.mesh_ply)
    out = subprocess.run([RELOC, "register", "room", str(mesh), "--url", d.url, "--token", TOKEN, "--poll", "0.2"],
                         capture_output=True, text=True, timeout=120, env=d.env)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["version"] == 1 and info["methods"] == ["slowlearn", "slowreg", "views"]
    lines = out.stderr.splitlines()
    assert any(line.startswith("register room [") and "100%" in line and "done" in line for line in lines), lines
    assert any(line.startswith("learn    room [") and "100%" in line for line in lines), lines
    assert any("ETA" in line for line in lines)
