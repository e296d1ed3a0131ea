"""Minimal, fast PLY reading and writing for triangle meshes with vertex colours.

Writes binary little-endian PLY (x, y, z float32, optional nx, ny, nz float32, red, green,
blue uchar; faces as uchar-counted int lists). Reads binary (either endianness) and ASCII
PLY with any scalar vertex properties and triangle (or polygon, fan-split) faces, keeping
vertex order, which the semantic and appearance meshes of a scene share.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


@dataclass
class PlyMesh:
    """vertices (N, 3) float32; faces (M, 3) int32 (empty for point clouds); colors (N, 3)
    uint8 or None; normals (N, 3) float32 or None; properties: every vertex property by name."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    normals: np.ndarray | None
    properties: dict[str, np.ndarray]


def write_ply(path: str, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
              normals: np.ndarray | None = None, compact: bool = False) -> None:
    """`binary_ply` to a file."""
    with open(path, "wb") as fh:
        fh.write(binary_ply(vertices, faces, colors, normals, compact))


def binary_ply(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
               normals: np.ndarray | None = None, compact: bool = False) -> bytes:
    """The mesh as binary little-endian PLY. `compact` stores face indices as ushort when there
    are at most 65536 vertices (standard PLY that trimesh and open3d read; 7 instead of 13 bytes
    per face)."""
    n, m = len(vertices), len(faces)
    index_type = ("<u2", "ushort") if compact and n <= 65536 else ("<i4", "int")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(n, dtype=fields)
    vert["x"], vert["y"], vert["z"] = (np.asarray(vertices, dtype=np.float32)[:, k] for k in range(3))
    if normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = (np.asarray(normals, dtype=np.float32)[:, k] for k in range(3))
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = (np.asarray(colors, dtype=np.uint8)[:, k] for k in range(3))
    face = np.empty(m, dtype=[("n", "u1"), ("v", index_type[0], (3,))])
    face["n"] = 3
    face["v"] = faces
    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by scenes.plyio", f"element vertex {n}"]
    header += [f"property {names[t]} {name}" for name, t in fields]
    header += [f"element face {m}", f"property list uchar {index_type[1]} vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def read_ply(path: str) -> PlyMesh:
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    body_start = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = "ascii"
    elements: list[tuple[str, int, list]] = []
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append(("list", tok[4], _TYPES[tok[2]], _TYPES[tok[3]]))
            else:
                elements[-1][2].append(("scalar", tok[2], _TYPES[tok[1]], None))
    if fmt == "ascii":
        return _read_ascii(data[body_start:], elements)
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body_start
    props: dict[str, np.ndarray] = {}
    faces = np.zeros((0, 3), dtype=np.int32)
    for name, count, plist in elements:
        if all(kind == "scalar" for kind, *_ in plist):
            dt = np.dtype([(pname, order + t) for _, pname, t, _ in plist])
            arr = np.frombuffer(data, dtype=dt, count=count, offset=offset)
            offset += dt.itemsize * count
            if name == "vertex":
                props = {p: arr[p].copy() for p in arr.dtype.names}
            continue
        if len(plist) == 1 and plist[0][0] == "list":
            _, pname, ctype, itype = plist[0]
            cdt, idt = np.dtype(order + ctype), np.dtype(order + itype)
            # fast path: every face a triangle
            probe = np.frombuffer(data, dtype=cdt, count=1, offset=offset)[0] if count else 3
            rec = np.dtype([("n", cdt), ("v", idt, (int(probe),))])
            if count and offset + rec.itemsize * count <= len(data):
                arr = np.frombuffer(data, dtype=rec, count=count, offset=offset)
                if np.all(arr["n"] == probe):
                    offset += rec.itemsize * count
                    if name == "face":
                        faces = _fan(arr["v"].astype(np.int64))
                    continue
            polys = []
            for _ in range(count):
                k = int(np.frombuffer(data, dtype=cdt, count=1, offset=offset)[0])
                offset += cdt.itemsize
                polys.append(np.frombuffer(data, dtype=idt, count=k, offset=offset).astype(np.int64))
                offset += idt.itemsize * k
            if name == "face":
                faces = np.concatenate([_fan(p[None, :]) for p in polys]) if polys else faces
            continue
        raise ValueError(f"unsupported PLY element {name!r} mixing lists and scalars")
    return _mesh_from(props, faces)


def _fan(polys: np.ndarray) -> np.ndarray:
    """(F, k) polygons -> (F * (k - 2), 3) triangles."""
    k = polys.shape[1]
    tris = [np.stack([polys[:, 0], polys[:, i], polys[:, i + 1]], 1) for i in range(1, k - 1)]
    return np.concatenate(tris).astype(np.int32) if tris else np.zeros((0, 3), dtype=np.int32)


def _read_ascii(body: bytes, elements: list) -> PlyMesh:
    rows = iter(body.decode("ascii", errors="replace").splitlines())
    props: dict[str, np.ndarray] = {}
    faces = np.zeros((0, 3), dtype=np.int32)
    for name, count, plist in elements:
        chunk = [next(rows).split() for _ in range(count)]
        if all(kind == "scalar" for kind, *_ in plist):
            arr = np.array(chunk, dtype=np.float64).reshape(count, len(plist))
            if name == "vertex":
                props = {pname: arr[:, i].astype(t) for i, (_, pname, t, _) in enumerate(plist)}
        elif name == "face":
            tris = [_fan(np.array([[int(x) for x in r[1:1 + int(r[0])]]])) for r in chunk]
            faces = np.concatenate(tris) if tris else faces
    return _mesh_from(props, faces)


def _mesh_from(props: dict[str, np.ndarray], faces: np.ndarray) -> PlyMesh:
    if not {"x", "y", "z"} <= props.keys():
        raise ValueError("PLY has no vertex positions")
    vertices = np.stack([props["x"], props["y"], props["z"]], 1).astype(np.float32)
    colors = None
    for names in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if set(names) <= props.keys():
            c = np.stack([props[n] for n in names], 1)
            if c.dtype.kind == "f":
                c = np.clip(c * (255.0 if c.max() <= 1.0 else 1.0), 0, 255)
            colors = c.astype(np.uint8)
            break
    normals = None
    if {"nx", "ny", "nz"} <= props.keys():
        normals = np.stack([props["nx"], props["ny"], props["nz"]], 1).astype(np.float32)
    return PlyMesh(vertices, faces.astype(np.int32), colors, normals, props)
