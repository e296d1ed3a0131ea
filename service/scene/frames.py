"""An RGB-D scan uploaded as a `.zip` or `.tar` (`frames` of a registration, shared/API.md):
read and checked member by member, before anything is decoded or stored.

Layout (one top folder around it is allowed): `camera.json` with `fx, fy, cx, cy, width,
height, depth_scale`, and per frame `frame-NNNNNN.color.{png,jpg}`, `frame-NNNNNN.depth.png`
(16-bit, units of depth_scale, 0 = none) and `frame-NNNNNN.pose.txt` (4x4 camera-to-world).
An archive is refused (ArchiveError, a 422) for: a member name that is absolute or climbs out
(`..`), a link or device member, more members or more bytes unpacked than the limits (a
decompression bomb), a member that unpacks past its declared size, a missing camera.json or a
camera that is not finite and positive, a frame without its colour, depth or pose, images of
another size than the camera's, and poses that are not finite rigid motions.
"""
from __future__ import annotations

import io
import json
import os
import posixpath
import re
import tarfile
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from PIL import Image

from core.geometry import Intrinsics, rigid_pose
from service.scene.load import MeshError

FRAME_RE = re.compile(r"^frame-(\d{1,9})\.(color\.png|color\.jpg|color\.jpeg|depth\.png|pose\.txt)$")
# a pose's rotation may be this far from orthonormal (7-Scenes' are up to 4e-4 off)
POSE_TOLERANCE = 1e-3


class ArchiveError(MeshError):
    """The frames archive cannot be used; the message is for the client."""


@dataclass
class ArchiveLimits:
    """members: files at most; unpacked_bytes: all members unpacked, at most; member_bytes:
    one member unpacked, at most; ratio: unpacked over packed size of a member, at most."""

    members: int = 20_000
    unpacked_bytes: int = 2 * 1024 ** 3
    member_bytes: int = 64 * 1024 ** 2
    ratio: float = 200.0


@dataclass
class ScanFrame:
    """color: (H, W, 3) uint8; depth: (H, W) float32 metres (0 = none); world_from_camera:
    (4, 4) float64, rigid."""

    name: str
    color: np.ndarray
    depth: np.ndarray
    world_from_camera: np.ndarray


@dataclass
class Scan:
    intrinsics: Intrinsics
    depth_scale: float
    frames: list[ScanFrame]

    def keyframes(self) -> list[tuple[np.ndarray | None, np.ndarray, Intrinsics, np.ndarray]]:
        """The frames as a Registration's keyframes."""
        return [(f.color, f.depth, self.intrinsics, f.world_from_camera) for f in self.frames]


class _Members:
    """name -> bytes of an archive's regular files, read within the limits."""

    def __init__(self, data: bytes, limits: ArchiveLimits) -> None:
        self.limits = limits
        self.files: dict[str, bytes] = {}
        total = 0
        for name, size, packed, read in self._entries(data):
            clean = _safe_name(name)
            if clean is None:
                continue
            if len(self.files) >= limits.members:
                raise ArchiveError(f"the archive has more than {limits.members} files")
            if size > limits.member_bytes:
                raise ArchiveError(f"{name} unpacks to {size} bytes, more than the {limits.member_bytes} allowed")
            if packed and size / packed > limits.ratio:
                raise ArchiveError(f"{name} unpacks {size / packed:.0f} times its packed size: a decompression bomb")
            total += size
            if total > limits.unpacked_bytes:
                raise ArchiveError(f"the archive unpacks to more than {limits.unpacked_bytes} bytes")
            if total > limits.ratio * len(data) + limits.member_bytes:
                raise ArchiveError(f"the archive unpacks to more than {limits.ratio:.0f} times its size: a "
                                   "decompression bomb")
            content = read(size + 1)
            if len(content) > size:
                raise ArchiveError(f"{name} unpacks past the size its header declares")
            self.files[clean] = content

    def _entries(self, data: bytes) -> Iterator[tuple[str, int, int, Callable[[int], bytes]]]:
        """(name, unpacked size, packed size or 0, read(at most n)) of each regular file, its
        name and kind checked: no absolute or climbing names, no links or devices."""
        for name, size, packed, plain, read in (_zip_members(data) if data[:4] == b"PK\x03\x04"
                                                 else _tar_members(data)):
            _check_name(name)
            if not plain:
                raise ArchiveError(f"{name} is a link or device; the archive must hold plain files")
            yield name, size, packed, read


Member = tuple[str, int, int, bool, Callable[[int], bytes]]


def _zip_members(data: bytes) -> Iterator[Member]:
    """(name, unpacked size, packed size, plain file, read) of a .zip's files."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise ArchiveError(f"frames is not a readable .zip: {exc}") from None
    for info in infos:
        if info.is_dir():
            continue

        def read(n: int, info: zipfile.ZipInfo = info) -> bytes:
            try:
                with zf.open(info) as fh:
                    return fh.read(n)
            except (zipfile.BadZipFile, OSError, EOFError, RuntimeError) as exc:  # CRC, truncation, crypto
                raise ArchiveError(f"{info.filename} cannot be read: {exc}") from None
        plain = (info.external_attr >> 16) & 0o170000 != 0o120000
        yield info.filename, info.file_size, info.compress_size, plain, read


def _tar_members(data: bytes) -> Iterator[Member]:
    """(name, unpacked size, 0, plain file, read) of a .tar's (or .tar.gz's) files: their
    members have no packed size of their own, the whole archive's ratio stands for them."""
    try:
        tf = tarfile.open(fileobj=io.BytesIO(data), mode="r:*")
        members = tf.getmembers()
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise ArchiveError(f"frames is neither a .zip nor a readable .tar: {exc}") from None
    for m in members:
        if m.isdir():
            continue

        def read(n: int, m: tarfile.TarInfo = m) -> bytes:
            fh = tf.extractfile(m)
            if fh is None:
                raise ArchiveError(f"{m.name} cannot be read")
            try:
                return fh.read(n)
            except (tarfile.TarError, OSError, EOFError) as exc:
                raise ArchiveError(f"{m.name} cannot be read: {exc}") from None
        yield m.name, m.size, 0, m.isfile(), read


def _check_name(name: str) -> None:
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name) or "\\" in name:
        raise ArchiveError(f"member name {name!r} is absolute or not a relative POSIX path")
    if ".." in name.split("/"):
        raise ArchiveError(f"member name {name!r} climbs out of the archive")


def _safe_name(name: str) -> str | None:
    """A member's normalised relative name, or None for what a scan ignores (hidden files)."""
    clean = posixpath.normpath(name)
    if clean in (".", "") or any(part.startswith(".") for part in clean.split("/")):
        return None
    return clean


def read_scan(data: bytes, limits: ArchiveLimits | None = None, decode: bool = True,
              progress: Callable[[float], None] | None = None) -> Scan:
    """The scan in a frames archive (module docstring); decode=False checks the layout, the
    image headers and the poses only (what the API does before it queues the registration)."""
    return scan_of(_Members(data, limits or ArchiveLimits()).files, decode, progress)


def read_scan_folder(folder: str, progress: Callable[[float], None] | None = None) -> Scan:
    """The scan in a folder laid out as an archive is (`reloc fuse`)."""
    files: dict[str, bytes] = {}
    for name in sorted(os.listdir(folder)):
        if name == "camera.json" or FRAME_RE.match(name):
            with open(os.path.join(folder, name), "rb") as fh:
                files[name] = fh.read()
    return scan_of(files, True, progress)


def scan_of(files: dict[str, bytes], decode: bool = True, progress: Callable[[float], None] | None = None) -> Scan:
    """The scan of an archive's members (name -> bytes)."""
    prefix = _common_folder(files)
    files = {k[len(prefix):]: v for k, v in files.items()}
    if "camera.json" not in files:
        raise ArchiveError("the archive has no camera.json (fx, fy, cx, cy, width, height, depth_scale)")
    intr, depth_scale = _camera(files["camera.json"])
    frames: dict[str, dict[str, bytes]] = {}
    for name, content in files.items():
        m = FRAME_RE.match(name)
        if m:
            frames.setdefault(m.group(1), {})[m.group(2).split(".")[0]] = content
    if not frames:
        raise ArchiveError("the archive has no frame-NNNNNN.color.png / .depth.png / .pose.txt files")
    for key, parts in sorted(frames.items()):
        missing = [k for k in ("color", "depth", "pose") if k not in parts]
        if missing:
            raise ArchiveError(f"frame-{key} has no {' or '.join(missing)}")
    poses = {key: _pose(f"frame-{key}.pose.txt", parts["pose"]) for key, parts in frames.items()}
    out: list[ScanFrame] = []
    keys = sorted(frames)
    for i, key in enumerate(keys):
        parts = frames[key]
        color = _image(f"frame-{key}.color", parts["color"], intr, ("RGB", "RGBA", "L", "P"))
        depth = _image(f"frame-{key}.depth.png", parts["depth"], intr, ("I;16", "I;16B", "I;16L", "I"))
        if decode:
            out.append(ScanFrame(f"frame-{key}", np.asarray(_loaded(color, f"frame-{key}.color").convert("RGB")),
                                 np.asarray(_loaded(depth, f"frame-{key}.depth.png")).astype(np.float32) / depth_scale,
                                 poses[key]))
        if progress is not None and i % 16 == 0:
            progress(i / len(keys))
    return Scan(intr, depth_scale, out)


def _common_folder(files: dict[str, bytes]) -> str:
    """'folder/' when every member lies in that one folder, else ''."""
    tops = {name.split("/", 1)[0] for name in files}
    if len(tops) == 1 and all("/" in name for name in files):
        return next(iter(tops)) + "/"
    return ""


def _camera(content: bytes) -> tuple[Intrinsics, float]:
    try:
        cam = json.loads(content)
        fx, fy, cx, cy = (float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
        width, height = int(cam["width"]), int(cam["height"])
        depth_scale = float(cam.get("depth_scale", 1000.0))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, UnicodeDecodeError):
        raise ArchiveError("camera.json must hold numbers fx, fy, cx, cy, width, height (and depth_scale)") from None
    if not all(np.isfinite(v) and v > 0 for v in (fx, fy, depth_scale)) or not (0 < width <= 8192
                                                                                and 0 < height <= 8192):
        raise ArchiveError("camera.json: fx, fy and depth_scale must be positive, width and height 1..8192")
    if not (np.isfinite(cx) and np.isfinite(cy) and 0 <= cx < width and 0 <= cy < height):
        raise ArchiveError("camera.json: the principal point must lie inside the image")
    return Intrinsics(fx, fy, cx, cy, width, height), depth_scale


def _pose(name: str, content: bytes) -> np.ndarray:
    try:
        value = np.array([[float(x) for x in line.split()] for line in content.decode().strip().splitlines()])
    except (ValueError, UnicodeDecodeError):
        raise ArchiveError(f"{name} must hold a 4x4 matrix of numbers") from None
    pose, problem = rigid_pose(value, POSE_TOLERANCE)
    if pose is None:
        raise ArchiveError(f"{name} {problem}")
    return pose


def _image(name: str, content: bytes, intr: Intrinsics, modes: tuple[str, ...]) -> Image.Image:
    """The image, its header checked (nothing decoded yet): readable, the camera's size, one of
    `modes` (8-bit colour, or 16-bit depth)."""
    try:
        img = Image.open(io.BytesIO(content))
    except Exception as exc:  # PIL raises many kinds for broken files
        raise ArchiveError(f"{name} is not a readable image ({type(exc).__name__})") from None
    if (img.width, img.height) != (intr.width, intr.height):
        raise ArchiveError(f"{name} is {img.width} x {img.height}; camera.json says {intr.width} x {intr.height}")
    if img.mode not in modes:
        raise ArchiveError(f"{name} has pixel mode {img.mode}; it must be "
                           f"{'16-bit single-channel' if 'I;16' in modes else '8-bit colour'}")
    return img


def _loaded(img: Image.Image, name: str) -> Image.Image:
    """The image's pixels decoded; ArchiveError when they cannot be."""
    try:
        img.load()
    except Exception as exc:  # PIL raises many kinds for broken files
        raise ArchiveError(f"{name} is not a readable image ({type(exc).__name__})") from None
    return img
