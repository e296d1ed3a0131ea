"""The /ui page: its files and the endpoints it reads, then the page itself in a real headless
browser (Debian's Chromium, driven by Playwright) against `reloc serve`: it lists the sample
scene, localises one of its frames and draws the mesh at the answered pose over the frame."""
from __future__ import annotations

import io

import numpy as np
import pytest

from scenes.plyio import read_ply
from service.settings import Settings


@pytest.fixture
def client(open_client):
    return open_client(Settings(sample_scene=True, admin_token="t", jobs="inline"))


def test_the_page_and_what_it_loads(client):
    r = client.get("/ui")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"] and "/ui/static/app.js" in r.text
    assert client.get("/ui/static/app.js").headers["content-type"].startswith("text/javascript")
    for name in ("three.module.min.js", "OrbitControls.js", "PLYLoader.js"):
        v = client.get(f"/ui/vendor/{name}")
        assert v.status_code == 200 and len(v.content) > 1000, name   # installed by make setup (npm ci)
    assert client.get("/ui/vendor/other.js").status_code == 404
    assert client.get("/ui/static/../../settings.py").status_code == 404
    samples = client.get("/ui/samples").json()
    assert samples["scene_id"] == "sample" and samples["intrinsics"]["fx"] > 0 and len(samples["frames"]) > 3
    one = samples["frames"][0]
    assert client.get(f"/ui/samples/{one}.color.jpg").headers["content-type"] == "image/jpeg"
    assert client.get("/ui/samples/..%2Fmesh.ply").status_code in (404, 422)


def test_mesh_endpoint_serves_the_registered_mesh(client, tmp_path):
    r = client.get("/scenes/sample/mesh")
    assert r.status_code == 200
    path = tmp_path / "m.ply"
    path.write_bytes(r.content)
    mesh = read_ply(str(path))
    info = client.get("/scenes/sample").json()
    assert len(mesh.vertices) == info["vertices"] and len(mesh.faces) == info["faces"]
    assert mesh.colors is not None and np.ptp(mesh.colors) > 0
    assert client.get("/scenes/nope/mesh").status_code == 404
    assert io.BytesIO(r.content).read(3) == b"ply"


@pytest.mark.slow
def test_the_page_localises_a_sample_frame_in_a_browser(tmp_path):
    from tools.ui import drive, served

    with served(str(tmp_path / "serve.log")) as server:
        result = drive(server.url, str(tmp_path / "ui.png"))
    assert "sample" in result.scenes
    assert result.status == "ok", result.text
    # the mesh drawn over the frame changes a good part of it, and the 3D view loaded the mesh
    assert result.overlay_share > 0.2
    assert "vertices" in result.view_status
    assert (tmp_path / "ui.png").stat().st_size > 10_000
