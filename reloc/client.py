"""A typed Python client of the relocalisation service's HTTP API (`shared/API.md`), on httpx.

    from reloc.client import Client

    c = Client("http://127.0.0.1:8000", admin_token="...")
    c.register("office", mesh="office.ply", up=(0, -1, 0))
    r = c.localize("office", rgb, depth, (fx, fy, cx, cy))      # arrays or files
    if r.status == "ok":
        world_from_camera = r.pose                             # (4, 4) numpy
    r = c.localize("office", rgb2, depth2, (fx, fy, cx, cy), prior=r.pose)   # tracking

Images go in as numpy arrays (colour (H, W, 3) uint8; depth (H, W) float metres, or uint16 in
units of `depth_scale`), as paths or as encoded bytes. A call the service answers 429 (its
queue is full) is retried after the `Retry-After` it sends, up to `retries` times; any other
4xx or 5xx raises ApiError with the service's `detail`. The client imports nothing of the
service: it is the contract, seen from outside.
"""
from __future__ import annotations

import io
import json
import os
import struct
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

Image = np.ndarray | bytes | str | os.PathLike[str]


class ApiError(RuntimeError):
    """A 4xx or 5xx answer: status_code and the service's detail."""

    def __init__(self, status_code: int, detail: str) -> None:
        super().__init__(f"{status_code}: {detail}")
        self.status_code = status_code
        self.detail = detail


@dataclass
class SceneInfo:
    scene_id: str
    version: int
    vertices: int
    faces: int
    methods: list[str]
    learning: dict[str, Any] | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def of(cls, body: dict[str, Any]) -> SceneInfo:
        return cls(body["scene_id"], int(body["version"]), int(body["vertices"]), int(body["faces"]),
                   list(body.get("methods") or []), body.get("learning"), body)


@dataclass
class Job:
    job_id: str
    kind: str
    scene_id: str
    status: str
    progress: float
    eta_s: float | None = None
    error: str | None = None
    result: SceneInfo | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def of(cls, body: dict[str, Any]) -> Job:
        result = body.get("result")
        return cls(body["job_id"], body["kind"], body["scene_id"], body["status"], float(body.get("progress") or 0.0),
                   body.get("eta_s"), body.get("error"), SceneInfo.of(result) if result else None, body)

    @property
    def finished(self) -> bool:
        return self.status in ("done", "failed", "cancelled")


@dataclass
class LocalizeResult:
    """pose: (4, 4) float64 camera-to-world, or None when the service found none (status
    'failed'); status 'ok' | 'limited' | 'failed'; from_prior: found near the request's prior."""

    scene_id: str
    scene_version: int
    pose: np.ndarray | None
    status: str
    reason: str | None
    confidence: float
    inliers: int
    method: str | None
    from_prior: bool
    timing_ms: dict[str, float]
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def of(cls, body: dict[str, Any]) -> LocalizeResult:
        pose = None if body.get("pose") is None else np.asarray(body["pose"], np.float64)
        return cls(body["scene_id"], int(body["scene_version"]), pose, body["status"], body.get("reason"),
                   float(body["confidence"]), int(body["inliers"]), body.get("method"),
                   bool(body.get("from_prior", False)), dict(body.get("timing_ms") or {}), body)


class Client:
    """base_url: where the service listens; admin_token: for registration, deletion and jobs;
    api_key: sent as X-API-Key when the service asks for one; retries: how often a 429 is
    retried (after its Retry-After, at most max_wait_s each); http: an httpx.Client of your own
    (its base URL and transport; a test passes the app's TestClient)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", admin_token: str | None = None,
                 api_key: str | None = None, timeout: float = 60.0, retries: int = 5, max_wait_s: float = 30.0,
                 http: httpx.Client | None = None) -> None:
        self.http = http or httpx.Client(base_url=base_url, timeout=timeout)
        self.admin_token, self.api_key = admin_token, api_key
        self.retries, self.max_wait_s = retries, max_wait_s

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ scenes
    def scenes(self) -> list[SceneInfo]:
        return [SceneInfo.of(s) for s in self._call("GET", "/scenes").json()["scenes"]]

    def scene(self, scene_id: str) -> SceneInfo:
        return SceneInfo.of(self._call("GET", f"/scenes/{scene_id}").json())

    def register(self, scene_id: str, mesh: Image | None = None, *, semantic_mesh: Image | None = None,
                 dynamic_classes: Sequence[Sequence[int]] | None = None, up: Sequence[float] | None = None,
                 model: str | None = None, frames: Image | None = None, wait: bool = True) -> SceneInfo | Job:
        """Register or replace a scene from a mesh file (.ply, .obj, ...) and/or an RGB-D scan
        archive (`frames`, .zip or .tar). wait: the SceneInfo once it can be localised against
        (the service waits for the registration job); else the queued Job at once."""
        files: dict[str, tuple[str, bytes]] = {}
        if mesh is not None:
            files["mesh"] = _named_file(mesh, "mesh.ply")
        if semantic_mesh is not None:
            files["semantic_mesh"] = _named_file(semantic_mesh, "semantic.ply")
        if frames is not None:
            files["frames"] = _named_file(frames, "frames.zip")
        data: dict[str, str] = {"wait": "true" if wait else "false"}
        if dynamic_classes is not None:
            data["dynamic_classes"] = json.dumps([[int(x) for x in c] for c in dynamic_classes])
        if up is not None:
            data["up"] = json.dumps([float(x) for x in up])
        if model is not None:
            data["model"] = model
        r = self._call("PUT", f"/admin/scenes/{scene_id}", files=files, data=data, admin=True)
        body = r.json()
        return SceneInfo.of(body) if r.status_code in (200, 201) else self.job(body["job_id"])

    def delete(self, scene_id: str) -> None:
        self._call("DELETE", f"/admin/scenes/{scene_id}", admin=True)

    # ------------------------------------------------------------------ jobs
    def job(self, job_id: str) -> Job:
        return Job.of(self._call("GET", f"/admin/jobs/{job_id}", admin=True).json())

    def cancel(self, job_id: str) -> None:
        self._call("DELETE", f"/admin/jobs/{job_id}", admin=True)

    def wait(self, job_id: str, timeout_s: float = 600.0, poll_s: float = 0.5) -> Job:
        """The job once it has finished (done, failed or cancelled); TimeoutError past timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if job.finished:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job.status} after {timeout_s} s")
            time.sleep(poll_s)

    # ------------------------------------------------------------------ localisation
    def localize(self, scene_id: str, rgb: Image, depth: Image | None, intrinsics: Sequence[float] | np.ndarray, *,
                 depth_scale: float = 1000.0, method: str | None = None, prior: np.ndarray | None = None,
                 prior_radius_m: float | None = None, prior_angle_deg: float | None = None,
                 prior_only: bool = False, gravity: Sequence[float] | None = None) -> LocalizeResult:
        """One frame's pose. intrinsics: (fx, fy, cx, cy) or a 3x3 K of the rgb image; depth
        arrays of floats are metres (sent in millimetres), of integers units of depth_scale;
        prior: the (4, 4) camera-to-world pose the camera is probably near (the last answer)."""
        fx, fy, cx, cy = _intrinsics(intrinsics)
        files = {"rgb": _image_file(rgb, "rgb")}
        data: dict[str, str] = {"fx": repr(fx), "fy": repr(fy), "cx": repr(cx), "cy": repr(cy)}
        if depth is not None:
            if isinstance(depth, np.ndarray) and np.issubdtype(depth.dtype, np.floating):
                depth, depth_scale = _metres_to_mm(depth), 1000.0
            files["depth"] = _image_file(depth, "depth")
        data["depth_scale"] = repr(float(depth_scale))
        if method is not None:
            data["method"] = method
        if prior is not None:
            data["prior"] = json.dumps(np.asarray(prior, np.float64).reshape(4, 4).tolist())
            if prior_radius_m is not None:
                data["prior_radius_m"] = repr(float(prior_radius_m))
            if prior_angle_deg is not None:
                data["prior_angle_deg"] = repr(float(prior_angle_deg))
            if prior_only:
                data["prior_only"] = "true"
        if gravity is not None:
            data["gravity"] = json.dumps([float(g) for g in gravity])
        return LocalizeResult.of(self._call("POST", f"/scenes/{scene_id}/localize", files=files, data=data).json())

    def render(self, scene_id: str, pose: np.ndarray, intrinsics: Sequence[float] | np.ndarray, width: int,
               height: int) -> np.ndarray:
        """(height, width, 3) uint8: the scene's mesh seen from pose (4, 4 camera-to-world)."""
        from PIL import Image as PILImage

        fx, fy, cx, cy = _intrinsics(intrinsics)
        params = {"pose": json.dumps(np.asarray(pose, np.float64).reshape(4, 4).tolist()), "fx": fx, "fy": fy,
                  "cx": cx, "cy": cy, "width": int(width), "height": int(height)}
        r = self._call("GET", f"/scenes/{scene_id}/render", params=params)
        return np.asarray(PILImage.open(io.BytesIO(r.content)).convert("RGB"))

    # ------------------------------------------------------------------ transport
    def _call(self, method: str, path: str, admin: bool = False, **kw: Any) -> httpx.Response:
        headers: dict[str, str] = {}
        if admin and self.admin_token:
            headers["Authorization"] = f"Bearer {self.admin_token}"
        if self.api_key:
            headers["X-API-Key"] = self.api_key
        for attempt in range(self.retries + 1):
            r = self.http.request(method, path, headers=headers, **kw)
            if r.status_code != 429 or attempt == self.retries:
                break
            time.sleep(min(_retry_after(r), self.max_wait_s))
        if r.status_code >= 400:
            try:
                detail = str(r.json().get("detail", r.text))
            except ValueError:
                detail = r.text
            raise ApiError(r.status_code, detail)
        return r


def _retry_after(r: httpx.Response) -> float:
    try:
        return max(float(r.headers.get("Retry-After", "1")), 0.0)
    except ValueError:
        return 1.0


def _intrinsics(k: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
    a = np.asarray(k, np.float64)
    if a.shape == (3, 3):
        return float(a[0, 0]), float(a[1, 1]), float(a[0, 2]), float(a[1, 2])
    if a.shape == (4,):
        return float(a[0]), float(a[1]), float(a[2]), float(a[3])
    raise ValueError(f"intrinsics must be (fx, fy, cx, cy) or a 3x3 K, got shape {a.shape}")


def _metres_to_mm(depth: np.ndarray) -> np.ndarray:
    d = np.nan_to_num(np.asarray(depth, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(d * 1000.0), 0, 65535).astype(np.uint16)


def depth_png(depth: np.ndarray, level: int = 3) -> bytes:
    """A 16-bit greyscale PNG of (H, W) uint16 depth, its rows unfiltered and deflated at
    `level`. PNG's row filters predict smooth images; sensor depth is noisy and full of holes,
    so unfiltered rows deflate about as small as Pillow's adaptive filters make them, encode
    several times faster, and decode in about half the time (the unfiltering is most of a
    decoder's work on filtered 16-bit rows)."""
    a = np.asarray(depth)
    if a.ndim != 2 or a.dtype != np.uint16:
        raise ValueError(f"depth_png takes (H, W) uint16, got {a.dtype} of shape {a.shape}")
    h, w = a.shape
    rows = np.zeros((h, 1 + 2 * w), np.uint8)   # a filter-type byte of 0 (none), then the big-endian row
    rows[:, 1:] = a.astype(">u2").view(np.uint8).reshape(h, 2 * w)

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)   # 16-bit greyscale, no interlace
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.tobytes(), level))
            + chunk(b"IEND", b""))


def _image_file(image: Image, name: str) -> tuple[str, bytes, str]:
    """A multipart file of an array (PNG; `depth_png` for a 2-D uint16 one), a path or encoded
    bytes."""
    if isinstance(image, np.ndarray):
        if image.ndim == 2 and image.dtype == np.uint16:
            return f"{name}.png", depth_png(image), "image/png"
        from PIL import Image as PILImage

        buf = io.BytesIO()
        PILImage.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
        return f"{name}.png", buf.getvalue(), "image/png"
    filename, content = _named_file(image, f"{name}.png")
    kind = "image/jpeg" if content[:3] == b"\xff\xd8\xff" else "image/png"
    return filename, content, kind


def _named_file(source: Image, default_name: str) -> tuple[str, bytes]:
    if isinstance(source, bytes):
        return default_name, source
    if isinstance(source, np.ndarray):
        raise TypeError(f"{default_name}: an array is not a file; pass a path or bytes")
    with open(source, "rb") as fh:
        return os.path.basename(os.fspath(source)), fh.read()
