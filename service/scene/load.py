"""Uploaded mesh files -> a validated SceneMesh (scenes/dataset.py).

Reads `.ply`, `.obj`, `.glb` (and `.gltf`) with trimesh and `.off`/`.coff` with a small reader of
its own (trimesh drops OFF colours). Vertex order is kept exactly (process=False), since the
semantic mesh is matched to the appearance mesh vertex by vertex. Textures are sampled to vertex
colours; face colours are spread to vertices. Every defect raises MeshError (answered 422).
"""
from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np

from core.mesh import SceneMesh

MESH_TYPES = ("ply", "obj", "glb", "gltf", "off")
DEFAULT_UP = (0.0, 0.0, 1.0)


class MeshError(ValueError):
    """The uploaded mesh or its parameters are unusable; the message is for the client."""


def mesh_type(filename: str | None, data: bytes) -> str:
    """File type from the upload's name, else sniffed from the first bytes."""
    ext = Path(filename or "").suffix.lower().lstrip(".")
    if ext == "coff":
        ext = "off"
    if ext in MESH_TYPES:
        return ext
    head = data[:64].lstrip()
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith(b"glTF"):
        return "glb"
    if head[:4] in (b"OFF\n", b"OFF\r", b"OFF ", b"COFF", b"NOFF"):
        return "off"
    if re.match(rb"^(#[^\n]*\n\s*)*(v|o|g|mtllib|vn|vt|f)\s", head):
        return "obj"
    raise MeshError("mesh type not recognised: send a .ply, .obj, .glb or .off file")


def _declared_vertices(data: bytes, ftype: str) -> int | None:
    """Vertex count a file announces before its body is parsed (cheap guard against huge files)."""
    if ftype == "ply":
        m = re.search(rb"element\s+vertex\s+(\d+)", data[:8192])
        return int(m.group(1)) if m else None
    if ftype == "obj":
        return data.count(b"\nv ") + int(data.startswith(b"v "))
    return None


def read_off(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """OFF / COFF text -> vertices (N, 3) float64, faces (M, 3) int64 (polygons fanned),
    colours (N, 3) uint8 or None."""
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise MeshError("binary OFF is not supported; send ASCII OFF or PLY") from None
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    tokens = [ln for ln in lines if ln]
    if not tokens or not re.match(r"^C?N?OFF", tokens[0]):
        raise MeshError("OFF file must start with OFF")
    header = tokens[0].split()
    rest = header[1:] if len(header) > 1 else []
    i = 1
    if not rest:
        rest = tokens[1].split() if len(tokens) > 1 else []
        i = 2
    try:
        n_v, n_f = int(rest[0]), int(rest[1])
        rows = [list(map(float, t.split())) for t in tokens[i:i + n_v]]
        faces_rows = [list(map(int, t.split()[:int(t.split()[0]) + 1])) for t in tokens[i + n_v:i + n_v + n_f]]
    except (ValueError, IndexError):
        raise MeshError("OFF file is malformed") from None
    if len(rows) != n_v or len(faces_rows) != n_f or any(len(r) < 3 for r in rows):
        raise MeshError("OFF file is truncated")
    if not rows:
        raise MeshError("OFF file has no vertices")
    width = min(len(r) for r in rows)
    verts = np.array([r[:3] for r in rows], dtype=np.float64)
    colors = None
    if width >= 6:
        c = np.array([r[3:6] for r in rows], dtype=np.float64)
        colors = np.clip(np.rint(c * 255.0) if c.max(initial=0) <= 1.0 else c, 0, 255).astype(np.uint8)
    tris = []
    for fr in faces_rows:
        k, idx = fr[0], fr[1:]
        if k < 3 or len(idx) != k:
            raise MeshError("OFF face with fewer than 3 vertices")
        tris.extend([idx[0], idx[j], idx[j + 1]] for j in range(1, k - 1))
    return verts, np.array(tris, dtype=np.int64).reshape(-1, 3), colors


def _vertex_colors(mesh) -> np.ndarray | None:
    """(N, 3) uint8 colours of a trimesh mesh, textures sampled, or None when it has none."""
    visual = mesh.visual
    if visual is None or visual.kind is None:
        return None
    if visual.kind == "texture":
        try:
            visual = visual.to_color()
        except Exception:
            return None
        if visual.kind is None:
            return None
    colors = np.asarray(visual.vertex_colors)
    if colors.shape != (len(mesh.vertices), 4) and colors.shape[:1] != (len(mesh.vertices),):
        return None
    return np.ascontiguousarray(colors[:, :3], dtype=np.uint8)


def _read_trimesh(data: bytes, ftype: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    import trimesh

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=ftype, process=False, maintain_order=True)
    except Exception as exc:
        raise MeshError(f"mesh could not be read as {ftype}: {type(exc).__name__}") from None
    if isinstance(loaded, trimesh.Scene):
        parts = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            geom = loaded.geometry[name]
            if not isinstance(geom, trimesh.Trimesh):
                continue
            part = geom.copy()
            colors = _vertex_colors(part)
            part.apply_transform(transform)
            parts.append((np.asarray(part.vertices), np.asarray(part.faces), colors))
        if not parts:
            raise MeshError("mesh file contains no triangle mesh")
        offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        verts = np.concatenate([p[0] for p in parts])
        faces = np.concatenate([p[1] + o for p, o in zip(parts, offsets, strict=True)])
        colors = None if any(p[2] is None for p in parts) else np.concatenate([p[2] for p in parts])
        return verts, faces, colors
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError("mesh file contains no triangle mesh (a point cloud?)")
    return np.asarray(loaded.vertices), np.asarray(loaded.faces), _vertex_colors(loaded)


def check_header(data: bytes, filename: str | None = None, max_vertices: int = 500_000,
                 what: str = "mesh") -> str:
    """The checks of a mesh upload that read no more than its first bytes (the API makes them
    before it queues a registration): not empty, a known type, not announcing more than
    max_vertices vertices. Its type; MeshError."""
    if not data:
        raise MeshError(f"{what} is empty")
    try:
        ftype = mesh_type(filename, data)
    except MeshError as exc:
        raise MeshError(f"{what}: {exc}") from None
    declared = _declared_vertices(data, ftype)
    if declared is not None and declared > max_vertices:
        raise MeshError(f"{what} has {declared} vertices, more than the {max_vertices} allowed")
    return ftype


def check_upload(mesh: bytes, mesh_filename: str | None = None, semantic: bytes | None = None,
                 semantic_filename: str | None = None, dynamic_classes: str | None = None,
                 up: str | None = None, max_vertices: int = 500_000) -> None:
    """What can be told of a registration upload without parsing its meshes; MeshError."""
    parse_dynamic_classes(dynamic_classes)
    parse_up(up)
    check_header(mesh, mesh_filename, max_vertices, "mesh")
    if semantic is not None and len(semantic):
        check_header(semantic, semantic_filename, max_vertices, "semantic_mesh")


def read_mesh(data: bytes, filename: str | None = None, max_vertices: int = 500_000,
              what: str = "mesh") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mesh bytes -> vertices (N, 3) float32 metres, faces (M, 3) int32, colours (N, 3) uint8.

    Raises MeshError for unreadable files, no faces, no colours, non-finite vertices, faces out
    of range or more than max_vertices vertices.
    """
    ftype = check_header(data, filename, max_vertices, what)
    if ftype == "off":
        verts, faces, colors = read_off(data)
    else:
        verts, faces, colors = _read_trimesh(data, ftype)
    n = len(verts)
    if n == 0 or verts.ndim != 2 or verts.shape[1] != 3:
        raise MeshError(f"{what} has no vertices")
    if n > max_vertices:
        raise MeshError(f"{what} has {n} vertices, more than the {max_vertices} allowed")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshError(f"{what} has no triangle faces")
    if not np.all(np.isfinite(verts)):
        raise MeshError(f"{what} has non-finite (NaN or infinite) vertex coordinates")
    if np.abs(verts).max() > 1e5:
        raise MeshError(f"{what} has coordinates beyond 100 km; the mesh must be in metres")
    if faces.min() < 0 or faces.max() >= n:
        raise MeshError(f"{what} has faces that index vertices out of range (0..{n - 1})")
    if colors is None:
        raise MeshError(f"{what} has no vertex colours or texture; the appearance is needed")
    return verts.astype(np.float32), faces.astype(np.int32), colors


def parse_dynamic_classes(text: str | None) -> np.ndarray:
    """JSON `[[r, g, b], ...]` -> (K, 3) uint8; None or empty -> (0, 3)."""
    if text is None or not text.strip():
        return np.zeros((0, 3), np.uint8)
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        raise MeshError("dynamic_classes must be a JSON array of [r, g, b] colours") from None
    ok = isinstance(value, list) and all(
        isinstance(c, list) and len(c) == 3 and all(isinstance(x, int) and not isinstance(x, bool)
                                                    and 0 <= x <= 255 for x in c) for c in value)
    if not ok:
        raise MeshError("dynamic_classes must be a JSON array of [r, g, b] colours with integers 0..255")
    return np.array(value, dtype=np.uint8).reshape(-1, 3)


def parse_up(text: str | None) -> np.ndarray:
    """JSON `[x, y, z]` -> (3,) float64 unit vector; None -> [0, 0, 1]."""
    if text is None or not text.strip():
        return np.array(DEFAULT_UP)
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        raise MeshError("up must be a JSON array [x, y, z]") from None
    if not (isinstance(value, list) and len(value) == 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)):
        raise MeshError("up must be a JSON array of three numbers [x, y, z]")
    up = np.array(value, dtype=np.float64)
    norm = float(np.linalg.norm(up))
    if not np.all(np.isfinite(up)) or norm < 1e-9:
        raise MeshError("up must be a finite, non-zero direction")
    return up / norm


def load_scene_mesh(mesh: bytes, mesh_filename: str | None = None, semantic: bytes | None = None,
                    semantic_filename: str | None = None, dynamic_classes: str | None = None,
                    up: str | None = None, max_vertices: int = 500_000) -> SceneMesh:
    """The registration upload -> SceneMesh.

    Without a semantic mesh every vertex is static and the semantic colours are zero. With one,
    it must have as many vertices as the mesh (same order); vertices whose semantic colour is one
    of dynamic_classes are movable.
    """
    dyn = parse_dynamic_classes(dynamic_classes)
    up_vec = parse_up(up)
    verts, faces, colors = read_mesh(mesh, mesh_filename, max_vertices, "mesh")
    n = len(verts)
    if semantic is not None and len(semantic):
        sem_verts, _, sem_colors = read_mesh(semantic, semantic_filename, max_vertices, "semantic_mesh")
        if len(sem_verts) != n:
            raise MeshError(f"semantic_mesh has {len(sem_verts)} vertices, mesh has {n}; "
                            "they must be the same vertices in the same order")
    else:
        sem_colors = np.zeros((n, 3), np.uint8)
    movable = np.zeros(n, dtype=bool)
    if len(dyn) and semantic is not None:
        def key(c: np.ndarray) -> np.ndarray:
            return (c[:, 0].astype(np.int32) << 16) | (c[:, 1].astype(np.int32) << 8) | c[:, 2]

        movable = np.isin(key(sem_colors), key(dyn))
    return SceneMesh(vertices=verts, faces=faces, colors=colors, semantic_colors=sem_colors,
                     movable=movable, up=up_vec)
