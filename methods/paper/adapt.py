"""Per-scene adaptation at registration, without torch: render views of the new mesh, run the
ONNX image encoder on them, and

- pull each vertex's embedding toward the cells it lands in (the mean, over the views that
  see it, of the view's cell embedding at every level >= 1), so that a mesh registered a minute
  ago is matched image-to-image rather than through a mesh encoder that never saw it;
- keep, per view, a coarse descriptor (the encoder's level 0-2 embeddings) and the vertices it
  sees: retrieving the nearest views of a query is a cheap level-0 gate.

Both are plain arrays. `methods.paper.routing.route` reads them: the adapted embeddings as its
`vertex_embeddings`, and the vertex ids `gate_vertices` picks for a frame as its `candidates`.
Nothing at runtime calls this module; `models.train.figure` measures routing with it (the
`adapt_gate` variant).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import NUM_LEVELS, Intrinsics, cell_of_pixel, in_image, invert_rigid, project, transform_points
from core.progress import Progress
from core.render import MeshRenderer
from methods.paper.encoders import ImageEmbedding, ModelBundle

# Renders mimic a 4:3 depth camera (~62 degrees horizontal field of view), squashed into the
# 16:9 network input exactly as a query from such a camera is.
VIEW_INTRINSICS = Intrinsics(420.0, 420.0, 256.0, 192.0, 512, 384)
DESCRIPTOR_LEVELS = (0, 1, 2)


@dataclass
class ViewConfig:
    views: int = 96
    yaws: int = 8
    pitches_deg: tuple[float, ...] = (-25.0, 0.0)
    height_range: tuple[float, float] = (1.0, 1.7)
    depth_tolerance: float = 0.03
    seed: int = 0


@dataclass
class SceneViews:
    """Rendered views of one scene.

    world_from_camera: (V, 4, 4); descriptor: (V, D) float32 unit rows; visible_ptr (V + 1,)
    int64 and visible_vertex (E,) int32: the vertices view i sees are
    visible_vertex[visible_ptr[i]:visible_ptr[i + 1]].
    """

    world_from_camera: np.ndarray
    descriptor: np.ndarray
    visible_ptr: np.ndarray
    visible_vertex: np.ndarray

    def visible(self, view: int) -> np.ndarray:
        return self.visible_vertex[self.visible_ptr[view]:self.visible_ptr[view + 1]]


def image_descriptor(image: ImageEmbedding) -> np.ndarray:
    """(D,) float32 unit vector from the coarse levels, each level normalised on its own."""
    parts = []
    for level in DESCRIPTOR_LEVELS:
        x = image.levels[level].reshape(-1).astype(np.float32)
        parts.append(x / (np.linalg.norm(x) + 1e-9))
    d = np.concatenate(parts)
    unit: np.ndarray = d / (np.linalg.norm(d) + 1e-9)
    return unit


def _view_poses(vertices: np.ndarray, up: np.ndarray, cfg: ViewConfig, renderer: MeshRenderer) -> np.ndarray:
    from methods.views.index import virtual_poses

    positions = max(1, cfg.views // (cfg.yaws * len(cfg.pitches_deg)))
    return virtual_poses(vertices, up, renderer, positions, cfg.yaws, cfg.pitches_deg, cfg.height_range,
                         seed=cfg.seed)


def adapt_scene(bundle: ModelBundle, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                up: np.ndarray, embeddings: np.ndarray, config: ViewConfig | None = None,
                progress: bool = False) -> tuple[np.ndarray, SceneViews]:
    """Adapted (N, 768) float16 embeddings and the scene's views.

    vertices (N, 3) world frame; faces (M, 3); colors (N, 3) uint8; up (3,); embeddings from
    ModelBundle.embed_mesh. Level 0 keeps the mesh encoder's embedding; at levels >= 1 a
    vertex seen by at least one view gets the mean of the cells it landed in.
    """
    cfg = config or ViewConfig()
    renderer = MeshRenderer(vertices, faces, colors)
    poses = _view_poses(vertices, up, cfg, renderer)
    n = len(vertices)
    slices = bundle.level_slices
    acc = np.zeros((n, slices[-1].stop - slices[1].start), np.float32)
    count = np.zeros(n, np.int32)
    descriptors, ptr, vis_all = [], [0], []
    prog = Progress(len(poses), "adapt views", every=10.0) if progress else None
    v64 = np.asarray(vertices, np.float64)
    height, width = bundle.input_size
    for pose in poses:
        r = renderer.render(pose, VIEW_INTRINSICS)
        nf = bundle.prepare(r.color, r.depth, VIEW_INTRINSICS)
        image = bundle.encode_image(nf)
        descriptors.append(image_descriptor(image))
        uv, z = project(transform_points(invert_rigid(pose @ nf.camera_from_net), v64), nf.intrinsics)
        inside = np.flatnonzero(in_image(uv, width, height) & (z > 0.05))
        col = np.floor(uv[inside, 0]).astype(np.int64)
        row = np.floor(uv[inside, 1]).astype(np.int64)
        d = nf.depth[row, col]
        seen = inside[(d > 0) & (np.abs(d - z[inside]) <= cfg.depth_tolerance + 0.02 * z[inside])]
        vis_all.append(seen.astype(np.int32))
        ptr.append(ptr[-1] + len(seen))
        if len(seen):
            off = 0
            for level in range(1, NUM_LEVELS):
                cells = cell_of_pixel(uv[seen], level, width, height)
                dim = slices[level].stop - slices[level].start
                _scatter_add(acc[:, off:off + dim], seen, image.levels[level][cells])
                off += dim
            count[seen] += 1
        if prog:
            prog.update()
    out = embeddings.astype(np.float32, copy=True)
    seen_any = count > 0
    out[seen_any, slices[1].start:] = acc[seen_any] / count[seen_any, None]
    views = SceneViews(poses, np.stack(descriptors).astype(np.float32), np.asarray(ptr, np.int64),
                       np.concatenate(vis_all) if vis_all else np.zeros(0, np.int32))
    return out.astype(np.float16), views


def _scatter_add(target: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
    # rows are unique within one view (each vertex projects once), so fancy-index += is exact.
    target[rows] += values


def gate_vertices(views: SceneViews, image: ImageEmbedding, k: int = 4) -> np.ndarray:
    """Sorted unique vertex ids seen by the k views whose descriptor is nearest the query's."""
    q = image_descriptor(image)
    sim = views.descriptor @ q
    best = np.argsort(-sim)[:k]
    if len(best) == 0:
        return np.zeros(0, np.int64)
    return np.unique(np.concatenate([views.visible(int(i)) for i in best])).astype(np.int64)
