"""Uploaded RGB-D frame -> validated arrays: colour (H, W, 3) uint8, depth (H, W) float32 metres.

Every defect of the upload raises DecodeError (answered 422) with a sentence for a person:
unreadable or truncated files, wrong formats and bit depths, images whose header claims more
pixels than allowed (decompression bombs; checked before any pixel is decoded), depth whose
aspect differs from the colour image, unusable intrinsics.
"""
from __future__ import annotations

import io
import json
import struct
import warnings
import zlib
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np
from isal.isal_zlib import IsalError, decompressobj
from PIL import Image

from core.geometry import Intrinsics, resize_nearest, rigid_pose
from methods.base import Prior

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"
# PNG colour types (IHDR byte 25)
_PNG_GREY, _PNG_RGB, _PNG_PALETTE, _PNG_GREY_ALPHA, _PNG_RGBA = 0, 2, 3, 4, 6
ASPECT_TOLERANCE = 0.02


class DecodeError(ValueError):
    """The upload is not a usable RGB-D frame; the message is for the client."""


@dataclass
class DecodedFrame:
    """color: (H, W, 3) uint8; depth: (H, W) float32 metric z-depth registered to color, 0 = none;
    intrinsics: of color; depth_size: (width, height) of the depth image as uploaded."""

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    depth_size: tuple[int, int]


def _png_header(data: bytes, what: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk."""
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise DecodeError(f"{what} is not a readable PNG (no IHDR header)")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", data[16:26])
    return width, height, bit_depth, colour_type


def _check_pixels(width: int, height: int, max_pixels: int, what: str) -> None:
    if width <= 0 or height <= 0:
        raise DecodeError(f"{what} has an empty size {width}x{height}")
    if width * height > max_pixels:
        raise DecodeError(f"{what} claims {width}x{height} pixels, more than the {max_pixels} allowed")


def _open(data: bytes, what: str, max_pixels: int) -> Image.Image:
    """Open lazily (header only) and refuse oversized images before decoding any pixel."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise DecodeError(f"{what} is too large to decode") from None
    except Exception:
        raise DecodeError(f"{what} is not a readable PNG or JPEG image") from None
    _check_pixels(img.width, img.height, max_pixels, what)
    return img


def _load(img: Image.Image, what: str) -> np.ndarray:
    try:
        img.load()
        return np.asarray(img)
    except Exception:
        raise DecodeError(f"{what} is truncated or corrupt") from None


def decode_color(data: bytes, max_pixels: int = 40_000_000) -> np.ndarray:
    """PNG or JPEG bytes, 8-bit RGB -> (H, W, 3) uint8."""
    if not data:
        raise DecodeError("rgb is empty")
    if data.startswith(PNG_SIGNATURE):
        width, height, bit_depth, colour_type = _png_header(data, "rgb")
        _check_pixels(width, height, max_pixels, "rgb")
        if colour_type != _PNG_RGB:
            kinds = {_PNG_GREY: "greyscale", _PNG_PALETTE: "palette", _PNG_GREY_ALPHA: "greyscale with alpha",
                     _PNG_RGBA: "RGBA (with alpha)"}
            raise DecodeError(f"rgb must be an 8-bit RGB colour image, got a {kinds.get(colour_type, 'unknown')} PNG")
        if bit_depth != 8:
            raise DecodeError(f"rgb must have 8 bits per channel, got {bit_depth}")
    elif not data.startswith(JPEG_SIGNATURE):
        raise DecodeError("rgb must be a PNG or JPEG image")
    img = _open(data, "rgb", max_pixels)
    if img.mode != "RGB":
        raise DecodeError(f"rgb must be an 8-bit RGB colour image, got mode {img.mode}")
    arr = _load(img, "rgb")
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise DecodeError("rgb must be an 8-bit RGB colour image")
    return np.ascontiguousarray(arr)


def _unfiltered_rows(data: bytes, height: int, row_bytes: int) -> np.ndarray | None:
    """(height, row_bytes) uint8: the rows of a PNG whose header checks passed, when it is not
    interlaced and every row is unfiltered (filter type 0, as `reloc.client.depth_png` writes
    depth): its chunks walked, their CRCs checked, the image data inflated once by ISA-L, the
    filter bytes dropped. None for any other PNG, and for a damaged one: Pillow decodes those,
    and its errors are the answers. The inflate stops at the image's size (no bomb gets
    further), and after the first row when that row is filtered (Pillow's adaptive filters
    filter most rows, so such a PNG costs little here before Pillow decodes it)."""
    if data[28] != 0:   # interlaced
        return None
    idat, pos = [], 8
    while pos + 12 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data) or zlib.crc32(data[pos + 4:end - 4]) != struct.unpack(">I", data[end - 4:end])[0]:
            return None
        if kind == b"IDAT":
            idat.append(data[pos + 8:end - 4])
        elif kind == b"IEND":
            break
        pos = end
    else:
        return None
    line = 1 + row_bytes
    inflate = decompressobj()
    try:
        stream = b"".join(idat)
        first = inflate.decompress(stream, line)
        if len(first) != line or first[0] != 0:
            return None
        raw = first + inflate.decompress(inflate.unconsumed_tail, line * (height - 1) + 1)
    # isal's stub declares IsalError an Exception instance, not the class it is
    except IsalError:  # type: ignore[misc]
        return None
    if len(raw) != line * height or inflate.unconsumed_tail:
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(height, line)
    return None if rows[:, 0].any() else rows[:, 1:]


def decode_depth(data: bytes, depth_scale: float = 1000.0, max_depth_m: float = 10.0,
                 max_pixels: int = 40_000_000) -> np.ndarray:
    """16-bit single-channel PNG in `depth_scale` units per metre -> (H, W) float32 metres.

    0 means no measurement, and so does anything beyond max_depth_m (such as 65535).
    """
    if not data:
        raise DecodeError("depth is empty")
    if not data.startswith(PNG_SIGNATURE):
        raise DecodeError("depth must be a 16-bit single-channel PNG")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise DecodeError("depth_scale must be a positive finite number (depth units per metre)")
    width, height, bit_depth, colour_type = _png_header(data, "depth")
    _check_pixels(width, height, max_pixels, "depth")
    if colour_type != _PNG_GREY:
        raise DecodeError("depth must be a single-channel (greyscale) PNG")
    if bit_depth != 16:
        raise DecodeError(f"depth must be a 16-bit PNG, got {bit_depth}-bit")
    rows = _unfiltered_rows(data, height, 2 * width)
    if rows is not None:
        raw = rows.view(">u2")
    else:
        img = _open(data, "depth", max_pixels)
        raw = _load(img, "depth")
        if raw.ndim != 2:
            raise DecodeError("depth must be a single-channel PNG")
    # a tiny depth_scale overflows to inf, or is 0 in float32 (inf, and nan for raw 0): the next
    # line drops both
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        depth = raw.astype(np.float32) / np.float32(depth_scale)
    np.copyto(depth, np.float32(0.0), where=~(depth <= max_depth_m))
    return depth


def decode_frame(rgb: bytes, depth: bytes | None, fx: float, fy: float, cx: float, cy: float,
                 depth_scale: float = 1000.0, max_depth_m: float = 10.0,
                 max_pixels: int = 40_000_000, executor: Executor | None = None) -> DecodedFrame:
    """Both images and the intrinsics of `rgb` -> a DecodedFrame with depth on rgb's pixel grid.
    depth None (a colour-only frame): a depth of no measurements, depth_size (0, 0).

    executor: when given, rgb is decoded on it while this thread decodes depth (Pillow lets go
    of the GIL while it decodes, so the two decodes overlap). The errors are
    the same either way and come in the same order: rgb's, the intrinsics', depth's.
    """
    if depth is None:
        color = decode_color(rgb, max_pixels)
        intr = _color_intrinsics(color, fx, fy, cx, cy)
        return DecodedFrame(color, np.zeros(color.shape[:2], np.float32), intr, (0, 0))
    pending = executor.submit(decode_color, rgb, max_pixels) if executor is not None else None
    if pending is None:
        color = decode_color(rgb, max_pixels)
        intr = _color_intrinsics(color, fx, fy, cx, cy)
    try:
        depth_m, depth_error = decode_depth(depth, depth_scale, max_depth_m, max_pixels), None
    except DecodeError as exc:
        depth_m, depth_error = None, exc
    if pending is not None:
        color = pending.result()
        intr = _color_intrinsics(color, fx, fy, cx, cy)
    if depth_error is not None:
        raise depth_error
    h, w = color.shape[:2]
    dh, dw = depth_m.shape
    if abs((dw / dh) / (w / h) - 1.0) > ASPECT_TOLERANCE:
        raise DecodeError(f"depth ({dw}x{dh}) and rgb ({w}x{h}) have different aspect ratios; "
                          "depth must be registered to rgb with the same field of view")
    return DecodedFrame(color, resize_nearest(depth_m, w, h), intr, (dw, dh))


def _color_intrinsics(color: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> Intrinsics:
    h, w = color.shape[:2]
    intr = Intrinsics(float(fx), float(fy), float(cx), float(cy), w, h)
    try:
        intr.validate()
    except ValueError as exc:
        raise DecodeError(f"{exc} (rgb is {w}x{h})") from None
    return intr


# how far from a rigid motion a prior's 4x4 may be (its rotation's columns orthonormal within
# this, its last row [0, 0, 0, 1]): a float32 round trip passes, a scaled or sheared matrix fails
RIGID_TOLERANCE = 1e-3


def parse_prior(text: str | None, radius_m: float | None = None, angle_deg: float | None = None,
                only: bool = False) -> Prior | None:
    """The `prior` fields of a localisation -> a Prior, or None without `prior`. A prior that is
    not a finite rigid 4x4, or a radius or angle that is not a positive finite number, is a
    DecodeError; so are the radius, angle or `prior_only` without a prior."""
    if text is None or not text.strip():
        if radius_m is not None or angle_deg is not None or only:
            raise DecodeError("prior_radius_m, prior_angle_deg and prior_only need a prior")
        return None
    pose = parse_pose(text, "prior")
    radius = Prior.radius_m if radius_m is None else float(radius_m)
    angle = Prior.angle_deg if angle_deg is None else float(angle_deg)
    if not (np.isfinite(radius) and radius > 0):
        raise DecodeError("prior_radius_m must be a positive number of metres")
    if not (np.isfinite(angle) and 0 < angle <= 180):
        raise DecodeError("prior_angle_deg must be a number of degrees in (0, 180]")
    return Prior(pose, radius, angle, bool(only))


def parse_gravity(text: str | None) -> np.ndarray | None:
    """The `gravity` field: JSON [x, y, z] in camera coordinates, any non-zero length -> (3,)
    float64 unit vector, or None without it; DecodeError for anything else."""
    if text is None or not text.strip():
        return None
    try:
        value = np.array(json.loads(text), dtype=np.float64)
    except (json.JSONDecodeError, ValueError, TypeError):
        raise DecodeError("gravity must be a JSON array [x, y, z] of numbers (camera coordinates)") from None
    if value.shape != (3,) or not np.all(np.isfinite(value)):
        raise DecodeError("gravity must be a JSON array [x, y, z] of three finite numbers (camera coordinates)")
    norm = float(np.linalg.norm(value))
    if not norm > 1e-6:
        raise DecodeError("gravity must not be the zero vector")
    unit: np.ndarray = value / norm
    return unit


def parse_pose(text: str, what: str) -> np.ndarray:
    """JSON 4x4 camera-to-world -> (4, 4) float64, its rotation re-orthonormalised (what the
    methods start from is exactly rigid); DecodeError unless a finite rigid motion in metres."""
    try:
        value = np.array(json.loads(text), dtype=np.float64)
    except (json.JSONDecodeError, ValueError, TypeError):
        raise DecodeError(f"{what} must be a JSON 4x4 array of numbers (camera-to-world)") from None
    pose, problem = rigid_pose(value, RIGID_TOLERANCE)
    if pose is None:
        raise DecodeError(f"{what} {problem}")
    return pose


# the largest image GET /scenes/{id}/render draws
MAX_RENDER_SIZE = (1920, 1080)


def render_request(pose: str, fx: float, fy: float, cx: float, cy: float, width: int,
                   height: int) -> tuple[np.ndarray, Intrinsics]:
    """The query of a render -> (world_from_camera, intrinsics); DecodeError for a pose that is
    not rigid, intrinsics that are not finite and positive, a principal point outside the
    image, or a size past MAX_RENDER_SIZE."""
    world_from_camera = parse_pose(pose, "pose")
    if not (1 <= width <= MAX_RENDER_SIZE[0] and 1 <= height <= MAX_RENDER_SIZE[1]):
        raise DecodeError(f"width x height must be within 1..{MAX_RENDER_SIZE[0]} x 1..{MAX_RENDER_SIZE[1]}, "
                          f"got {width} x {height}")
    if not all(np.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise DecodeError("fx and fy must be positive and fx, fy, cx, cy finite")
    if not (0 <= cx < width and 0 <= cy < height):
        raise DecodeError(f"the principal point ({cx}, {cy}) is outside the {width} x {height} image")
    return world_from_camera, Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height))
