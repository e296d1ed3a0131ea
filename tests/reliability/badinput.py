"""Builders of malformed uploads: crafted PNG/JPEG headers, broken meshes.

Every builder returns bytes; nothing here talks to the service.
"""
from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image


def png(array: np.ndarray, **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", **save)
    return buf.getvalue()


def pil_bytes(img: Image.Image, fmt: str, **save) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **save)
    return buf.getvalue()


def jpeg(array: np.ndarray, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _chunk(kind: bytes, data: bytes, crc: int | None = None) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF if crc is None else crc
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def crafted_png(width: int, height: int, bit_depth: int = 8, colour_type: int = 2, idat: bytes | None = None,
                ihdr_crc: int | None = None) -> bytes:
    """A PNG whose IHDR claims width x height; the pixel data is `idat` (default: one tiny
    compressed row), so a decoder that trusted the header would allocate the claimed size."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    data = zlib.compress(b"\x00" * 64) if idat is None else idat
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr, ihdr_crc) + _chunk(b"IDAT", data)
            + _chunk(b"IEND", b""))


def jpeg_claiming(width: int, height: int, base: bytes) -> bytes:
    """`base` (a baseline JPEG) with its SOF0 frame size patched to width x height."""
    i = base.find(b"\xff\xc0")
    assert i > 0, "no SOF0 marker"
    out = bytearray(base)
    out[i + 5:i + 9] = struct.pack(">HH", height, width)
    return bytes(out)


def flip_png_chunk(data: bytes, kind: bytes) -> bytes:
    """Corrupt the first data bytes of the named chunk without fixing its CRC."""
    i = data.find(kind)
    assert i > 0
    out = bytearray(data)
    for j in range(i + 4, min(i + 24, len(out) - 12)):
        out[j] ^= 0x5A
    return bytes(out)


def replace_idat_with_garbage(data: bytes) -> bytes:
    """Valid chunk framing and CRCs, but IDAT is not a zlib stream."""
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", data[16:26])
    return crafted_png(width, height, bit_depth, colour_type, idat=b"this is no zlib stream" * 8)


# ---------------------------------------------------------------------- meshes


def ply_ascii(vertices, faces, colors=None, declared_vertices: int | None = None) -> bytes:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n_vertices = declared_vertices if declared_vertices is not None else len(vertices)
    head = ["ply", "format ascii 1.0", f"element vertex {n_vertices}",
            "property float x", "property float y", "property float z"]
    if colors is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    rows = []
    for i, v in enumerate(vertices):
        row = " ".join(repr(float(x)) if np.isfinite(x) else str(x) for x in v)
        if colors is not None:
            row += " " + " ".join(str(int(c)) for c in colors[i])
        rows.append(row)
    rows += [f"3 {a} {b} {c}" for a, b, c in faces]
    return ("\n".join(head + rows) + "\n").encode()


def ply_binary(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> bytes:
    """Little-endian binary PLY (vertex x y z [r g b], faces as uchar-count int lists)."""
    n, m = len(vertices), len(faces)
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
            "property float x", "property float y", "property float z"]
    fields = [("xyz", "<f4", (3,))]
    if colors is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
        fields.append(("rgb", "u1", (3,)))
    head += [f"element face {m}", "property list uchar int vertex_indices", "end_header"]
    vert = np.zeros(n, dtype=fields)
    vert["xyz"] = vertices
    if colors is not None:
        vert["rgb"] = colors
    face = np.zeros(m, dtype=[("k", "u1"), ("idx", "<i4", (3,))])
    face["k"] = 3
    face["idx"] = faces
    return ("\n".join(head) + "\n").encode() + vert.tobytes() + face.tobytes()


def obj_text(vertices, faces, colors=None) -> bytes:
    lines = []
    for i, v in enumerate(np.asarray(vertices, dtype=np.float64)):
        c = "" if colors is None else " " + " ".join(f"{x / 255:.4f}" for x in colors[i])
        lines.append("v " + " ".join(str(x) for x in v) + c)
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces)]
    return ("\n".join(lines) + "\n").encode()


def off_text(vertices, faces, colors=None) -> bytes:
    head = "COFF" if colors is not None else "OFF"
    lines = [head, f"{len(vertices)} {len(faces)} 0"]
    for i, v in enumerate(np.asarray(vertices, dtype=np.float64)):
        c = "" if colors is None else " " + " ".join(str(int(x)) for x in colors[i])
        lines.append(" ".join(str(x) for x in v) + c)
    lines += [f"3 {a} {b} {c}" for a, b, c in np.asarray(faces)]
    return ("\n".join(lines) + "\n").encode()


def tetra() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    c = np.array([[200, 10, 10], [10, 200, 10], [10, 10, 200], [200, 200, 10]], dtype=np.uint8)
    return v, f, c


def grid_mesh(n_side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat n_side x n_side vertex grid, two triangles per cell, random colours."""
    xs, ys = np.meshgrid(np.arange(n_side, dtype=np.float32), np.arange(n_side, dtype=np.float32))
    v = np.c_[xs.ravel() * 0.01, ys.ravel() * 0.01, np.zeros(n_side * n_side, np.float32)]
    i = np.arange(n_side * n_side).reshape(n_side, n_side)[:-1, :-1].ravel()
    f = np.r_[np.c_[i, i + 1, i + n_side], np.c_[i + 1, i + n_side + 1, i + n_side]]
    c = np.random.default_rng(0).integers(0, 255, (len(v), 3), dtype=np.uint8)
    return v, f, c


def glb(vertices, faces, colors=None) -> bytes:
    import trimesh

    kw = {} if colors is None else {"vertex_colors": np.c_[colors, np.full(len(colors), 255)]}
    return trimesh.Trimesh(vertices, faces, process=False, **kw).export(file_type="glb")
