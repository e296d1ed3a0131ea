"""Jobs in the embedded setup (the memory store; jobs in a thread of the API process), and the
parts every backend shares: progress with an ETA, cancellation that leaves the scene as it was,
learning after the registration and its replacement, failures as the status a waiting
registration answers with. tests/service/test_workers.py runs the same on real workers."""
from __future__ import annotations

import time

import pytest

import methods
from service.jobs import Tracker
from service.settings import Settings
from tests.service.slow_methods import PLUGINS

TOKEN = "jobs-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
TERMINAL = ("done", "failed", "cancelled")


@pytest.fixture
def serve(monkeypatch, open_client):
    """serve(register_s, learn_s) -> a TestClient of the embedded service running views and
    the two slow test methods."""
    monkeypatch.setattr(methods, "REGISTRY", dict(methods.REGISTRY))  # RELOC_PLUGINS adds to a copy

    def make(register_s: float = 0.0, learn_s: float = 0.0):
        monkeypatch.setenv("RELOC_TEST_REGISTER_S", str(register_s))
        monkeypatch.setenv("RELOC_TEST_LEARN_S", str(learn_s))
        return open_client(Settings(sample_scene=False, admin_token=TOKEN, plugins=PLUGINS,
                                    methods="views,slowreg,slowlearn"))

    return make


def put(client, room, scene_id: str = "room", wait: bool = True):
    return client.put(f"/admin/scenes/{scene_id}", headers=ADMIN, files={"mesh": ("mesh.ply", room.mesh_ply)},
                      data={"wait": "true" if wait else "false"})


def until(client, job_id: str, done, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/admin/jobs/{job_id}", headers=ADMIN).json()
        if done(job):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.02)


def test_tracker_reports_progress_with_an_eta():
    saved = []
    t = Tracker(lambda p, eta: saved.append((p, eta)), every=0.0)
    t(0.0)
    assert saved[-1] == (0.0, None)
    time.sleep(0.05)
    t(0.5)
    assert saved[-1][0] == 0.5 and saved[-1][1] == pytest.approx(0.05, abs=0.03)
    t(0.25)  # progress never goes back
    assert saved[-1][0] == 0.5
    t.part(0.5, 1.0)(0.5)
    assert saved[-1][0] == 0.75
    t(1.0)
    assert saved[-1] == (1.0, 0.0)


def test_registration_answers_once_localisable_and_learning_follows(serve, room):
    c = serve(learn_s=1.0)
    r = put(c, room)
    assert r.status_code == 201, r.text
    info = r.json()
    assert info["methods"] == ["slowreg", "views"] and info["learning"]["kind"] == "learn"
    job = until(c, info["learning"]["job_id"], lambda j: j["status"] in TERMINAL)
    assert job["status"] == "done" and job["progress"] == 1.0 and job["version"] == 1
    scene = c.get("/scenes/room").json()
    assert scene["methods"] == ["slowlearn", "slowreg", "views"] and scene["learning"]["status"] == "done"
    text = c.get("/metrics").text
    assert 'reloc_jobs_total{kind="learn",outcome="done"} 1' in text
    assert 'reloc_jobs_total{kind="register",outcome="done"} 1' in text
    assert 'reloc_job_duration_seconds_count{kind="learn"} 1' in text


@pytest.mark.slow
def test_accepted_registration_shows_progress_and_can_be_cancelled(serve, room):
    c = serve(register_s=3.0)
    assert put(c, room).status_code == 201
    r = put(c, room, wait=False)
    assert r.status_code == 202 and r.headers["location"] == r.json()["status_url"]
    job_id = r.json()["job_id"]
    running = until(c, job_id, lambda j: j["status"] == "running" and j["progress"] > 0.2)
    assert running["eta_s"] is not None and running["eta_s"] > 0
    assert c.delete(f"/admin/jobs/{job_id}", headers=ADMIN).status_code == 204
    done = until(c, job_id, lambda j: j["status"] in TERMINAL)
    assert done["status"] == "cancelled" and done["progress"] < 1.0
    assert c.get("/scenes/room").json()["version"] == 1
    again = c.delete(f"/admin/jobs/{job_id}", headers=ADMIN)
    assert again.status_code == 409 and set(again.json()) == {"detail"}
    assert c.get("/admin/jobs/unknown", headers=ADMIN).status_code == 404
    assert c.get("/admin/jobs/bad id!", headers=ADMIN).status_code in (404, 422)
    assert c.get(f"/admin/jobs/{job_id}").status_code == 401


@pytest.mark.slow
def test_a_replacement_cancels_the_learning_of_the_version_it_replaces(serve, room):
    c = serve(learn_s=4.0)
    first = put(c, room).json()
    until(c, first["learning"]["job_id"], lambda j: j["status"] == "running")
    second = put(c, room).json()
    assert second["version"] == 2
    old = until(c, first["learning"]["job_id"], lambda j: j["status"] in TERMINAL)
    assert old["status"] == "cancelled"
    new = until(c, second["learning"]["job_id"], lambda j: j["status"] in TERMINAL, 60)
    assert new["status"] == "done" and new["version"] == 2
    assert c.get("/scenes/room").json()["methods"] == ["slowlearn", "slowreg", "views"]


def test_a_failed_registration_answers_its_status_and_keeps_the_scene(serve, room):
    c = serve()
    assert put(c, room).status_code == 201
    bad = c.put("/admin/scenes/room", headers=ADMIN, files={"mesh": ("mesh.ply", b"not a mesh")})
    assert bad.status_code == 422 and "mesh" in bad.json()["detail"]
    queued = c.put("/admin/scenes/room", headers=ADMIN, files={"mesh": ("mesh.ply", b"not a mesh")},
                   data={"wait": "false"})
    job = until(c, queued.json()["job_id"], lambda j: j["status"] in TERMINAL)
    assert job["status"] == "failed" and "mesh" in job["error"]
    assert c.get("/scenes/room").json()["version"] == 1


def test_an_upload_wrong_at_a_glance_is_refused_before_a_job_is_queued(serve, room):
    c = serve()
    for files, data in (({"mesh": ("mesh.pdf", b"%PDF-1.4")}, {}),
                        ({"mesh": ("mesh.ply", room.mesh_ply)}, {"up": "{}"}),
                        ({"mesh": ("mesh.ply", room.mesh_ply)}, {"dynamic_classes": "[[300, 0]]"}),
                        ({"mesh": ("mesh.ply", b"")}, {})):
        r = c.put("/admin/scenes/room", headers=ADMIN, files=files, data={"wait": "false", **data})
        assert r.status_code == 422 and set(r.json()) == {"detail"}, r.text
    assert 'reloc_jobs_total{kind="register"' not in c.get("/metrics").text  # no job was queued
    assert c.get("/scenes/room").status_code == 404
