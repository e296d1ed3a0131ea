"""`reloc register SCENE_ID MESH`: register a scene with a running service and follow its jobs.

The mesh is uploaded with wait=false; the registration job and then the scene's learn job are
polled and drawn as progress bars with the ETA the jobs report. The final SceneInfo is printed
on stdout as JSON; the exit status is 0 when every job followed ended done.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path
from typing import Any

BAR = 30


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene_id")
    p.add_argument("mesh", type=Path, help=".ply, .obj, .glb or .off in metres")
    p.add_argument("--semantic", type=Path, help="semantic mesh (same vertices, class colours)")
    p.add_argument("--dynamic-classes", help="JSON [[r, g, b], ...] colours of movable classes")
    p.add_argument("--up", help="JSON [x, y, z] up direction (default [0, 0, 1])")
    p.add_argument("--model", help="installed model name")
    p.add_argument("--url", default=os.environ.get("RELOC_URL", "http://127.0.0.1:8000"),
                   help="the service (default $RELOC_URL or http://127.0.0.1:8000)")
    p.add_argument("--token", default=os.environ.get("RELOC_ADMIN_TOKEN"),
                   help="admin token (default $RELOC_ADMIN_TOKEN)")
    p.add_argument("--no-learn", action="store_true", help="return once the scene can be localised; do not "
                                                          "follow its learn job")
    p.add_argument("--poll", type=float, default=0.5, help="seconds between polls")


def multipart(fields: dict[str, str], files: dict[str, tuple[str, bytes]]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    out = bytearray()
    for name, value in fields.items():
        out += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n").encode()
    for name, (filename, data) in files.items():
        out += (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{filename}\"\r\n"
                "Content-Type: application/octet-stream\r\n\r\n").encode()
        out += data + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out), f"multipart/form-data; boundary={boundary}"


class Client:
    def __init__(self, url: str, token: str | None) -> None:
        self.url, self.token = url.rstrip("/"), token

    def call(self, method: str, path: str, body: bytes | None = None,
             content_type: str | None = None) -> tuple[int, Any]:
        req = urllib.request.Request(self.url + path, data=body, method=method)
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        if content_type:
            req.add_header("Content-Type", content_type)
        try:
            with urllib.request.urlopen(req, timeout=600) as resp:
                raw = resp.read()
                return resp.status, json.loads(raw) if raw else None
        except urllib.error.HTTPError as exc:
            raw = exc.read()
            try:
                return exc.code, json.loads(raw)
            except ValueError:
                return exc.code, {"detail": raw.decode(errors="replace")}


def bar(job: dict[str, Any]) -> str:
    p = float(job.get("progress") or 0.0)
    eta = job.get("eta_s")
    left = "?" if eta is None else f"{int(eta) // 60}m{int(eta) % 60:02d}s"
    filled = int(round(BAR * p))
    return (f"{job['kind']:8s} {job['scene_id']} [{'#' * filled}{'.' * (BAR - filled)}] {100 * p:3.0f}% "
            f"{job['status']:9s} ETA {left}")


def follow(client: Client, job_id: str, poll: float) -> dict[str, Any]:
    """Poll one job until it ends, drawing its bar on stderr; its last record."""
    tty = sys.stderr.isatty()
    last_line = 0.0
    while True:
        code, job = client.call("GET", f"/admin/jobs/{job_id}")
        if code != 200:
            raise SystemExit(f"reloc register: GET /admin/jobs/{job_id} answered {code}: {job}")
        done = job["status"] in ("done", "failed", "cancelled")
        now = time.monotonic()
        if tty:
            sys.stderr.write("\r" + bar(job) + ("\n" if done else ""))
            sys.stderr.flush()
        elif done or now - last_line >= 2.0:
            last_line = now
            sys.stderr.write(bar(job) + "\n")
        if done:
            if job.get("error") and job["status"] != "done":
                sys.stderr.write(f"{job['kind']} {job['status']}: {job['error']}\n")
            return job
        time.sleep(poll)


def run(args: argparse.Namespace) -> int:
    fields = {"wait": "false"}
    for name, value in (("dynamic_classes", args.dynamic_classes), ("up", args.up), ("model", args.model)):
        if value is not None:
            fields[name] = value
    files = {"mesh": (args.mesh.name, args.mesh.read_bytes())}
    if args.semantic is not None:
        files["semantic_mesh"] = (args.semantic.name, args.semantic.read_bytes())
    body, ctype = multipart(fields, files)
    client = Client(args.url, args.token)
    code, answer = client.call("PUT", f"/admin/scenes/{args.scene_id}", body, ctype)
    if code != 202:
        print(f"reloc register: PUT answered {code}: {answer.get('detail', answer) if answer else ''}",
              file=sys.stderr)
        return 1
    job = follow(client, answer["job_id"], args.poll)
    if job["status"] != "done":
        return 1
    info = job["result"]
    learning = info.get("learning")
    if learning and not args.no_learn:
        learned = follow(client, learning["job_id"], args.poll)
        code, info = client.call("GET", f"/scenes/{args.scene_id}")
        if learned["status"] != "done":
            print(json.dumps(info, indent=2))
            return 1
    print(json.dumps(info, indent=2))
    return 0
