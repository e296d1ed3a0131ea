"""Upload decoding: formats, bit depths, bombs, aspect, depth range, intrinsics."""
from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from service.decode import DecodeError, decode_color, decode_depth, decode_frame, resize_nearest


def png(array: np.ndarray, mode: str | None = None) -> bytes:
    buf = io.BytesIO()
    image = Image.fromarray(array, mode=mode) if mode else Image.fromarray(array)
    image.save(buf, format="PNG")
    return buf.getvalue()


def jpeg(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def bomb_png(width: int = 50000, height: int = 50000) -> bytes:
    """A tiny valid-looking PNG whose header claims width x height 8-bit RGB pixels."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
            + chunk(b"IEND", b""))


RGB = (np.arange(48 * 64 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
DEPTH = np.full((48, 64), 1500, np.uint16)


def test_color_png_and_jpeg():
    np.testing.assert_array_equal(decode_color(png(RGB)), RGB)
    out = decode_color(jpeg(RGB))
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8


@pytest.mark.parametrize("data, message", [
    (png(np.zeros((8, 8, 4), np.uint8)), "RGBA"),
    (png(np.zeros((8, 8), np.uint8)), "greyscale"),
    (jpeg(np.zeros((8, 8), np.uint8)), "mode L"),
    (png(RGB)[:60], "truncated"),
    (b"GIF89a" + b"\x00" * 40, "PNG or JPEG"),
    (b"", "empty"),
    (bomb_png(), "50000x50000"),
])
def test_color_rejects(data, message):
    with pytest.raises(DecodeError, match=message):
        decode_color(data)


def test_depth_decodes_metres_and_cuts_range():
    raw = DEPTH.copy()
    raw[0, 0], raw[0, 1], raw[0, 2] = 0, 65535, 10000
    out = decode_depth(png(raw), depth_scale=1000.0, max_depth_m=10.0)
    assert out.dtype == np.float32 and out[1, 1] == pytest.approx(1.5)
    assert out[0, 0] == 0 and out[0, 1] == 0 and out[0, 2] == pytest.approx(10.0)
    assert decode_depth(png(raw), depth_scale=5000.0)[1, 1] == pytest.approx(0.3)


@pytest.mark.parametrize("data, kwargs, message", [
    (png(np.full((8, 8), 100, np.uint8)), {}, "16-bit"),
    (png(np.zeros((8, 8, 3), np.uint8)), {}, "single-channel"),
    (jpeg(np.zeros((8, 8), np.uint8)), {}, "16-bit single-channel PNG"),
    (png(DEPTH), {"depth_scale": 0.0}, "depth_scale"),
    (png(DEPTH), {"depth_scale": float("nan")}, "depth_scale"),
    (png(DEPTH)[:70], {}, "truncated|readable"),
])
def test_depth_rejects(data, kwargs, message):
    with pytest.raises(DecodeError, match=message):
        decode_depth(data, **kwargs)


def test_frame_resizes_depth_to_rgb_by_nearest():
    small = np.arange(24 * 32, dtype=np.uint16).reshape(24, 32) + 1000
    f = decode_frame(png(RGB), png(small), 50, 50, 32, 24)
    assert f.depth.shape == (48, 64) and f.depth_size == (32, 24)
    assert f.depth[0, 0] == f.depth[1, 1] == pytest.approx(1.0)  # 2x2 blocks copy one pixel, no blending
    assert set(np.unique(f.depth)) <= set(np.unique(small.astype(np.float32) / 1000))


def test_resize_nearest_identity_and_values():
    a = np.arange(12).reshape(3, 4)
    assert resize_nearest(a, 4, 3) is a
    np.testing.assert_array_equal(resize_nearest(a, 2, 3), a[:, [1, 3]])


@pytest.mark.parametrize("fx, fy, cx, cy, message", [
    (0, 50, 32, 24, "positive"), (-5, 50, 32, 24, "positive"), (float("nan"), 50, 32, 24, "finite"),
    (50, float("inf"), 32, 24, "finite"), (50, 50, 100, 24, "inside"), (50, 50, 32, -1, "inside"),
])
def test_frame_rejects_intrinsics(fx, fy, cx, cy, message):
    with pytest.raises(DecodeError, match=message):
        decode_frame(png(RGB), png(DEPTH), fx, fy, cx, cy)


def test_frame_rejects_incompatible_aspect():
    with pytest.raises(DecodeError, match="aspect"):
        decode_frame(png(RGB), png(np.full((48, 48), 1000, np.uint16)), 50, 50, 32, 24)


@pytest.mark.parametrize("parallel", [False, True])
def test_frame_errors_come_in_one_order(parallel):
    """rgb's error before the intrinsics', the intrinsics' before depth's, with or without a
    second thread decoding rgb."""
    from concurrent.futures import ThreadPoolExecutor

    bad_depth = png(RGB)   # an 8-bit RGB PNG where 16-bit depth is expected
    with ThreadPoolExecutor(1) as pool:
        ex = pool if parallel else None
        with pytest.raises(DecodeError, match="rgb"):
            decode_frame(b"not an image", bad_depth, 50, 50, 32, 24, executor=ex)
        with pytest.raises(DecodeError, match="inside"):
            decode_frame(png(RGB), bad_depth, 50, 50, 100, 24, executor=ex)
        with pytest.raises(DecodeError, match="single-channel"):
            decode_frame(png(RGB), bad_depth, 50, 50, 32, 24, executor=ex)
        f = decode_frame(jpeg(RGB), png(DEPTH), 50, 50, 32, 24, executor=ex)
    g = decode_frame(jpeg(RGB), png(DEPTH), 50, 50, 32, 24)
    np.testing.assert_array_equal(f.color, g.color)
    np.testing.assert_array_equal(f.depth, g.depth)
    assert f.intrinsics == g.intrinsics and f.depth_size == g.depth_size == (64, 48)


def unfiltered(depth: np.ndarray, rows: bytes | None = None, crc_ok: bool = True) -> bytes:
    """A 16-bit greyscale PNG as reloc.client writes it (`depth_png`), or of the given filtered
    `rows` (filter byte + row each), optionally with a wrong IDAT CRC."""
    from reloc.client import depth_png

    if rows is None and crc_ok:
        return depth_png(depth)
    h, w = depth.shape
    if rows is None:
        rows = b"".join(b"\x00" + r.astype(">u2").tobytes() for r in depth)
    body = zlib.compress(rows)
    crc = zlib.crc32(b"IDAT" + body) ^ (0 if crc_ok else 1)
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    header = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return (b"\x89PNG\r\n\x1a\n" + header + struct.pack(">I", len(body)) + b"IDAT" + body + struct.pack(">I", crc)
            + struct.pack(">I", 0) + b"IEND" + struct.pack(">I", zlib.crc32(b"IEND")))


def test_unfiltered_depth_decodes_without_pillow_and_as_pillow_does(monkeypatch):
    rng = np.random.default_rng(5)
    depth = rng.integers(300, 12000, (30, 41)).astype(np.uint16)   # some past the 10 m range
    depth[3:7, 2:9] = 0
    expected = decode_depth(png(depth))
    assert (expected == 0).sum() > 28 and expected.max() <= 10.0
    fast = unfiltered(depth)
    import service.decode as decode_module

    def no_pillow(*_args, **_kwargs):
        raise AssertionError("an unfiltered PNG needs no Pillow")

    monkeypatch.setattr(decode_module.Image, "open", no_pillow)
    got = decode_depth(fast)
    assert got.dtype == np.float32 and got.shape == (30, 41)
    np.testing.assert_array_equal(got, expected)


def pillows_reading(data: bytes, monkeypatch, **kwargs) -> np.ndarray | str:
    """decode_depth of data with the unfiltered path off: the array, or the error's text."""
    import service.decode as decode_module

    with monkeypatch.context() as m:
        m.setattr(decode_module, "_unfiltered_rows", lambda *_: None)
        try:
            return decode_depth(data, **kwargs)
        except DecodeError as exc:
            return str(exc)


def test_filtered_damaged_or_overlong_png_rows_are_read_as_pillow_reads_them(monkeypatch):
    depth = np.arange(12 * 10, dtype=np.uint16).reshape(12, 10) * 37 + 500
    # row 0 unfiltered, a later row filtered ("Sub" of its left neighbour)
    be = [r.astype(">u2").view(np.uint8) for r in depth]
    sub = be[5].copy()
    sub[2:] = (be[5][2:].astype(np.int16) - be[5][:-2]).astype(np.uint8)
    rows = b"".join((b"\x01" + sub.tobytes()) if i == 5 else (b"\x00" + r.tobytes()) for i, r in enumerate(be))
    np.testing.assert_array_equal(decode_depth(unfiltered(depth, rows)), depth.astype(np.float32) / 1000)
    # a wrong CRC, a truncated stream, and twice the rows the header claims (the inflate stops
    # at the claimed size): each read exactly as Pillow reads it, or refused with its error
    overlong = unfiltered(np.concatenate([depth, depth]))
    header = overlong[12:16] + struct.pack(">II", 10, 12) + overlong[24:29]
    overlong = overlong[:12] + header + struct.pack(">I", zlib.crc32(header)) + overlong[33:]
    for data in (unfiltered(depth, crc_ok=False), unfiltered(depth)[:-40], overlong):
        want = pillows_reading(data, monkeypatch, max_pixels=120)
        try:
            got: np.ndarray | str = decode_depth(data, max_pixels=120)
        except DecodeError as exc:
            got = str(exc)
        if isinstance(want, str):
            assert got == want
        else:
            np.testing.assert_array_equal(got, want)
    assert isinstance(pillows_reading(unfiltered(depth)[:-40], monkeypatch), str)
