"""Registration from an RGB-D scan (`frames`, a .zip or .tar): a mesh fused from it when there is
no mesh, and every kind of bad archive refused with a 422 that says what is wrong, storing
nothing."""
from __future__ import annotations

import io
import json
import tarfile
import zipfile

import numpy as np
import pytest
from PIL import Image

from core.geometry import Intrinsics
from core.render import MeshRenderer
from service.settings import Settings
from tests.conftest import look_at

TOKEN = "frames-test-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
INTR = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)


def png(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def pose_text(pose: np.ndarray) -> bytes:
    return "\n".join(" ".join(f"{x:.9f}" for x in row) for row in pose).encode()


@pytest.fixture(scope="module")
def scan(room) -> dict[str, bytes]:
    """A scan of the room: 24 renders from near its centre, turning and tilting."""
    renderer = MeshRenderer(room.vertices, room.faces, room.colors)
    files = {"camera.json": json.dumps({"fx": INTR.fx, "fy": INTR.fy, "cx": INTR.cx, "cy": INTR.cy,
                                        "width": INTR.width, "height": INTR.height,
                                        "depth_scale": 1000}).encode()}
    for i in range(24):
        yaw, pitch = 2 * np.pi * i / 12, 0.6 * np.sin(1.7 * i)
        eye = np.array([0.3 * np.cos(3 * yaw), 0.3 * np.sin(3 * yaw), 0.1])
        target = eye + np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
        pose = look_at(eye, target, np.array([0.0, 0.0, 1.0]))
        r = renderer.render(pose, INTR)
        files[f"frame-{i:06d}.color.png"] = png(r.color)
        files[f"frame-{i:06d}.depth.png"] = png(np.clip(np.rint(r.depth * 1000), 0, 65535).astype(np.uint16))
        files[f"frame-{i:06d}.pose.txt"] = pose_text(pose)
    return files


def zipped(files: dict[str, bytes], compress: int = zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compress) as zf:
        for name, content in files.items():
            zf.writestr(name, content)
    return buf.getvalue()


def tarred(files: dict[str, bytes], links: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        for name, content in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(content)
            tf.addfile(info, io.BytesIO(content))
        for name, target in (links or {}).items():
            info = tarfile.TarInfo(name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            tf.addfile(info)
    return buf.getvalue()


@pytest.fixture
def client(open_client):
    return open_client(Settings(sample_scene=False, admin_token=TOKEN, jobs="inline"))


def put(client, scene_id: str, archive: bytes, name: str = "scan.zip", **files):
    return client.put(f"/admin/scenes/{scene_id}", headers=ADMIN, files={"frames": (name, archive), **files})


@pytest.mark.slow
@pytest.mark.parametrize("pack", ["zip", "tar"])
def test_a_scan_without_a_mesh_is_fused_and_localises(client, scan, frame, pack):
    archive = zipped({f"scan/{k}": v for k, v in scan.items()}) if pack == "zip" else tarred(scan)
    r = put(client, "fused", archive, f"scan.{pack}")
    assert r.status_code == 201, r.text
    info = r.json()
    assert info["vertices"] > 1000 and info["faces"] > 1000 and "views" in info["methods"]
    loc = client.post("/scenes/fused/localize", files=frame.files(), data=frame.form()).json()
    assert loc["pose"] is not None, loc
    assert np.linalg.norm(np.array(loc["pose"])[:3, 3] - frame.world_from_camera[:3, 3]) < 0.05, loc


@pytest.mark.slow
def test_a_scan_beside_a_mesh_gives_its_frames_as_views(client, scan, room):
    r = put(client, "both", zipped(scan), mesh=("mesh.ply", room.mesh_ply))
    assert r.status_code == 201, r.text
    assert r.json()["vertices"] == len(room.vertices)


def _without(files: dict[str, bytes], name: str) -> dict[str, bytes]:
    return {k: v for k, v in files.items() if k != name}


def _replaced(files: dict[str, bytes], name: str, content: bytes) -> dict[str, bytes]:
    return {**files, name: content}


BAD = {
    "missing pose": (lambda s: zipped(_without(s, "frame-000003.pose.txt")), "frame-000003 has no pose"),
    "missing camera": (lambda s: zipped(_without(s, "camera.json")), "camera.json"),
    "mismatched size": (lambda s: zipped(_replaced(s, "frame-000002.depth.png", png(np.zeros((100, 100), np.uint16)))),
                        "camera.json says 320 x 240"),
    "8-bit depth": (lambda s: zipped(_replaced(s, "frame-000002.depth.png", png(np.zeros((240, 320), np.uint8)))),
                    "16-bit"),
    "non-finite pose": (lambda s: zipped(_replaced(s, "frame-000001.pose.txt", pose_text(np.full((4, 4), np.nan)))),
                        "non-finite"),
    "scaled pose": (lambda s: zipped(_replaced(s, "frame-000001.pose.txt", pose_text(2 * np.eye(4)))), "rigid"),
    "path traversal": (lambda s: zipped({**s, "../../etc/evil.txt": b"x"}), "climbs out"),
    "absolute name": (lambda s: tarred({**s, "/etc/evil.txt": b"x"}), "absolute"),
    "link": (lambda s: tarred(s, {"frame-000099.pose.txt": "/etc/passwd"}), "link"),
    "bomb": (lambda s: zipped({**s, "frame-000000.depth.png": bytes(40 * 1024 * 1024)}, zipfile.ZIP_DEFLATED),
             "decompression bomb"),
    "not an archive": (lambda _s: b"this is not an archive at all", "neither a .zip nor"),
    "broken image": (lambda s: zipped(_replaced(s, "frame-000004.color.png", b"\x89PNG\r\n\x1a\nbroken")),
                     "not a readable image"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_archives_are_422_and_store_nothing(client, scan, case):
    make, contains = BAD[case]
    r = put(client, "bad", make(scan))
    assert r.status_code == 422, r.text
    assert contains.lower() in r.json()["detail"].lower(), r.json()["detail"]
    assert client.get("/scenes/bad").status_code == 404


def test_neither_mesh_nor_frames_is_422(client):
    r = client.put("/admin/scenes/x", headers=ADMIN, data={"up": "[0, 0, 1]"})
    assert r.status_code == 422 and "mesh" in r.json()["detail"] and "frames" in r.json()["detail"]
