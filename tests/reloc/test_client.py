"""reloc.client against the app (FastAPI's TestClient as its transport): registration, scenes,
localisation from arrays and from files, tracking with the answer as prior, rendering, errors,
and retries of 429 after Retry-After."""
from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from PIL import Image

from reloc import client as reloc_client
from reloc.client import ApiError, Client, LocalizeResult
from service.settings import Settings

TOKEN = "client-test-token"
pytestmark = pytest.mark.usefixtures("fast_registration")


@pytest.fixture
def client(open_client):
    app = open_client(Settings(sample_scene=False, admin_token=TOKEN, jobs="inline"))
    return Client(admin_token=TOKEN, http=app, retries=2, max_wait_s=0.01)


def arrays(frame):
    color = np.asarray(Image.open(io.BytesIO(frame.color_png)).convert("RGB"))
    depth_mm = np.asarray(Image.open(io.BytesIO(frame.depth_png)))
    return color, depth_mm


def test_register_localize_track_render(client, room, frame, tmp_path):
    mesh = tmp_path / "room.ply"
    mesh.write_bytes(room.mesh_ply)
    info = client.register("room", mesh)
    assert info.scene_id == "room" and info.version == 1 and "views" in info.methods
    assert [s.scene_id for s in client.scenes()] == ["room"] and client.scene("room").vertices == info.vertices
    color, depth_mm = arrays(frame)
    i = frame.intrinsics
    # arrays: colour uint8, depth in metres (float) and in millimetres (uint16)
    r = client.localize("room", color, depth_mm.astype(np.float32) / 1000.0, (i.fx, i.fy, i.cx, i.cy))
    assert isinstance(r, LocalizeResult) and r.status == "ok" and r.pose.shape == (4, 4)
    assert np.linalg.norm(r.pose[:3, 3] - frame.world_from_camera[:3, 3]) < 0.05 and not r.from_prior
    k = np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1]])
    again = client.localize("room", color, depth_mm, k)
    np.testing.assert_allclose(again.pose, r.pose, atol=1e-6)
    # files, and the answer as the next frame's prior
    (tmp_path / "c.png").write_bytes(frame.color_png)
    (tmp_path / "d.png").write_bytes(frame.depth_png)
    tracked = client.localize("room", tmp_path / "c.png", tmp_path / "d.png", k, prior=r.pose)
    assert tracked.from_prior and tracked.status == "ok" and "track" in tracked.timing_ms
    drawn = client.render("room", r.pose, k, i.width, i.height)
    assert drawn.shape == (i.height, i.width, 3) and drawn.mean() > 10


def test_errors_carry_the_services_detail(client, frame):
    color, depth_mm = arrays(frame)
    with pytest.raises(ApiError) as err:
        client.localize("nope", color, depth_mm, (1, 1, 1, 1))
    assert err.value.status_code == 404 and "nope" in err.value.detail
    unauthorised = Client(http=client.http)
    with pytest.raises(ApiError) as err:
        unauthorised.delete("room")
    assert err.value.status_code == 401


def test_429_is_retried_after_retry_after():
    calls: list[float] = []

    def handler(_request: httpx.Request) -> httpx.Response:
        calls.append(0.0)
        if len(calls) < 3:
            return httpx.Response(429, headers={"Retry-After": "0"}, json={"detail": "queue full, retry"})
        return httpx.Response(200, json={"scenes": []})

    c = Client(http=httpx.Client(base_url="http://x", transport=httpx.MockTransport(handler)), retries=5)
    assert c.scenes() == [] and len(calls) == 3
    calls.clear()
    c = Client(http=httpx.Client(base_url="http://x", transport=httpx.MockTransport(
        lambda _r: httpx.Response(429, headers={"Retry-After": "0"}, json={"detail": "queue full, retry"}))),
        retries=2)
    with pytest.raises(ApiError) as err:
        c.scenes()
    assert err.value.status_code == 429


def test_depth_png_decodes_to_the_same_depth_as_pillows_png():
    from service.decode import decode_depth

    rng = np.random.default_rng(3)
    depth = rng.integers(400, 4000, (48, 64)).astype(np.uint16)
    depth[5:9, 10:30] = 0          # holes
    depth[0, 0] = 65535            # past the range: no measurement, as any sensor's PNG
    encoded = reloc_client.depth_png(depth)
    assert encoded[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(encoded))), depth)
    pillow = io.BytesIO()
    Image.fromarray(depth).save(pillow, format="PNG")
    np.testing.assert_array_equal(decode_depth(encoded), decode_depth(pillow.getvalue()))
    metres = decode_depth(encoded)
    assert metres[0, 0] == 0.0 and metres[1, 1] == np.float32(depth[1, 1]) / np.float32(1000.0)
    with pytest.raises(ValueError, match="uint16"):
        reloc_client.depth_png(depth.astype(np.float32))
