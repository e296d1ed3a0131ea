"""Property-based fuzzing of every operation of the app's own OpenAPI document with
schemathesis (examples, coverage, fuzzing and stateful phases), against a live server.

Two runs, each over all operations and all four phases:
- "pure": positive and negative data exactly as schemathesis generates it.
- "real payloads": positive data only, with a deterministic share of meshes and frames
  swapped for real ones by tests/reliability/st_hooks.py, so that registrations succeed,
  the stateful phase follows the links of created scenes (get, localize, delete) and
  localisation runs the whole pipeline.

Checks: all of schemathesis's, except `positive_data_acceptance`: the schema can only say
"binary" for a mesh or an image, so schema-valid random bytes are rightly refused with 422.
Everything else must hold: no 5xx, status codes, content types, headers and bodies as
documented, invalid data rejected, deleted scenes gone, created scenes available, and so on.
In the "real payloads" run `negative_data_rejection` is off too: schemathesis 4.32 re-validates
a binary field that a hook overwrote as a schema violation (checked: even an untouched
generated body turns "negative" once its `mesh` is replaced by a Binary), so it would report
the accepted real mesh as "schema-violating request accepted". The "pure" run keeps it.
Budget: about 25 s per run (`pytest --fuzz-seconds N` sets it).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import httpx
import pytest

from service.app import create_app
from service.settings import REPO_ROOT
from tests.reliability.helpers import ADMIN, TOKEN, live_server, settings

ST = str(Path(sys.executable).parent / "schemathesis")


@pytest.mark.slow
@pytest.mark.usefixtures("fast_registration")
@pytest.mark.parametrize("run", ["pure", "real payloads"])
def test_schemathesis_all_operations_and_phases(room, frame, tmp_path, tally, run, pytestconfig):
    files = tmp_path / "files"
    files.mkdir()
    (files / "mesh.ply").write_bytes(room.mesh_ply)
    (files / "semantic.ply").write_bytes(room.semantic_ply)
    (files / "rgb.png").write_bytes(frame.color_png)
    (files / "depth.png").write_bytes(frame.depth_png)
    i = frame.intrinsics
    (files / "intrinsics.json").write_text(json.dumps({"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}))
    log = tmp_path / "calls.log"
    budget = int(pytestconfig.getoption("--fuzz-seconds"))
    app = create_app(settings(queue_size=64), bundles={})
    operations = sum(len(ops) for ops in app.openapi()["paths"].values())
    with live_server(app) as url:
        # the schema's example id, so example-driven cases reach a real scene
        r = httpx.put(f"{url}/admin/scenes/office", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)}, timeout=30)
        assert r.status_code == 201, r.text
        stop = threading.Event()

        def keep_fixed() -> None:  # the fuzzer deletes every scene it finds; this one comes back
            while not stop.is_set():
                try:
                    if httpx.get(f"{url}/scenes/fixed", timeout=10).status_code == 404:
                        httpx.put(f"{url}/admin/scenes/fixed", headers=ADMIN,
                                  files={"mesh": ("m.ply", room.mesh_ply)}, timeout=30)
                except httpx.HTTPError:
                    pass
                stop.wait(0.5)

        keeper = threading.Thread(target=keep_fixed, daemon=True)
        keeper.start()
        excluded = "positive_data_acceptance" + ("" if run == "pure" else ",negative_data_rejection")
        cmd = [ST, "run", f"{url}/openapi.json", "--checks", "all", "--exclude-checks", excluded,
               "--phases", "examples,coverage,fuzzing,stateful", "-n", "25", "--max-time", str(budget),
               "--seed", "20261212", "-w", "1", "--generation-database", "none", "--no-color",
               "-H", f"Authorization: Bearer {TOKEN}", "--request-timeout", "20",
               "--report", "json", "--report-dir", str(tmp_path / "report"),
               "--mode", "all" if run == "pure" else "positive"]
        env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.reliability.st_hooks", "RELIABILITY_ST_FILES": str(files),
               "RELIABILITY_ST_LOG": str(log), "PYTHONPATH": str(REPO_ROOT),
               "RELIABILITY_ST_SWAP": "0" if run == "pure" else "1"}
        try:
            proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=budget + 90)
        finally:
            stop.set()
            keeper.join(30)
        assert httpx.get(f"{url}/healthz", timeout=5).status_code == 200
    start = proc.stdout.find("FAILURES")
    output = proc.stdout[start:start + 6000] + proc.stdout[-1500:] + proc.stderr[-2000:]
    report = json.loads(next((tmp_path / "report").glob("*.json")).read_text())
    calls = [line.split() for line in log.read_text().splitlines()] if log.exists() else []
    statuses = Counter(c[3] for c in calls)
    by_phase = Counter(c[0] for c in calls)
    created = sum(1 for c in calls if c[1] == "PUT" and c[3] in ("200", "201"))
    localized = sum(1 for c in calls if c[1] == "POST" and c[3] == "200")
    tally.note("schemathesis", run, {
        "operations": f"{report['operations']['tested']}/{report['operations']['total']}",
        "examples": report["test_cases"]["generated"], "requests": len(calls),
        "failures": report["test_cases"]["with_failures"] + len(report["errors"]),
        "statuses": dict(statuses), "per_phase_requests": dict(by_phase),
        "scenes_created": created, "localize_200": localized,
        "phases": {k: v["status"] for k, v in report["phases"].items()}, "seconds": round(report["running_time"], 1)})
    assert report["operations"]["total"] == operations and report["operations"]["tested"] == operations, output
    assert report["failures"] == [] and report["errors"] == [], output
    assert proc.returncode == 0, output
    assert not any(s.startswith("5") for s in statuses), statuses
    assert {p: s["status"] for p, s in report["phases"].items()} == {
        "examples": "success", "coverage": "success", "fuzzing": "success", "stateful": "success"}, output
    if run == "real payloads":  # the swapped-in inputs reached the real work
        assert created > 0 and localized > 0, (created, localized)
