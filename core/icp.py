"""Point-to-plane ICP of a frame's back-projected depth against the mesh (its static surfaces,
or all of it).

The target (the vertices, their normals, a nearest-point grid and a k-d tree over them) is
built once per scene and reused for every frame: open3d's `registration_icp` rebuilds its k-d
tree on every call, which alone would take most of a frame's time, so the iterations are
written out below (Gauss-Newton on point-to-plane residuals with Huber weights). Nearest
vertices come from the grid's table (`NearestGrid`), or from scipy's cKDTree for exact
queries (`IcpConfig.exact`) and targets without a grid.

A refinement is kept only when it lowers the truncated point-to-plane cost of the same source
points (an MSAC-style fit: more points near the surface and smaller residuals both lower it),
so ICP never replaces a pose by one that fits the depth worse; and, when the correspondences
the pose came from are given, only when it keeps (almost) all of their inliers, so that a view
of a few planes cannot slide along them.
"""
from __future__ import annotations

import threading
import zlib
from dataclasses import dataclass
from typing import Any, overload

import numpy as np

# Intel's ISA-L inflates the zlib blobs of the packed nearest-point tables faster than zlib
from isal.isal_zlib import IsalError, decompressobj
from scipy.spatial import cKDTree

from core.geometry import Intrinsics, backproject_depth, surface_samples, transform_points


@dataclass
class IcpConfig:
    """Distances in metres."""

    voxel: float = 0.025              # source down-sampling
    max_points: int = 1200            # source points used at most
    max_distances: tuple[float, ...] = (0.10, 0.05, 0.03, 0.02, 0.02, 0.02)  # |residual| gate per iteration
    search_radius: float = 0.12       # nearest-vertex search; wider than the residual gate so
                                      # that a coarse mesh's vertex spacing does not matter
    huber: float = 0.01               # robust weight scale on point-to-plane residuals
    fit_threshold: float = 0.03       # truncation of the acceptance cost and the fitness
    min_points: int = 30              # fewer matched source points: keep the input pose
    anchor_threshold: float = 0.05    # see refine_icp: correspondences the refined pose must keep
    anchor_keep: float = 0.95
    converge_translation: float = 2e-4
    converge_rotation_deg: float = 0.02
    exact: bool = False               # nearest vertices from the k-d tree even when a grid exists
    damping: float = 1e-9             # Gauss-Newton damping: refinement starts near the answer


# Metres. The ICP target's points are the static vertices plus, on faces larger than this
# squared, points inside them at about this spacing (`target_arrays`). A decimated mesh keeps
# its walls as a few long triangles whose vertices are metres apart: without the points inside,
# ICP finds no surface within reach there. The synthetic rooms' and the 7-Scenes mesh's faces
# are all smaller (their edges are at most 5.9 and 3.5 cm), so they get none.
SURFACE_SPACING = 0.05


def target_arrays(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, colors: np.ndarray | None,
                  static: np.ndarray | None, spacing: float | None = SURFACE_SPACING
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """An ICP target's points (K, 3) float64, normals (K, 3) float64 and colours (K, 3) float32
    (None without colors): the static vertices ((N,) bool, None = all), then the surface
    samples (`core.geometry.surface_samples`, none when spacing is None) of the faces whose
    three vertices are static. Deterministic: registration builds the nearest-point grid over
    these points and every worker derives the same arrays from the stored record."""
    vertices = np.asarray(vertices)
    static = np.ones(len(vertices), bool) if static is None else np.asarray(static, dtype=bool)
    points = np.asarray(vertices[static], np.float64)
    out_normals = np.asarray(np.asarray(normals)[static], np.float64)
    out_colors = None if colors is None else np.asarray(np.asarray(colors)[static], np.float32)
    if spacing:
        faces = np.asarray(faces).reshape(-1, 3)
        pts, nrm, col = surface_samples(vertices, faces[static[faces].all(axis=1)], colors, spacing)
        points, out_normals = np.concatenate([points, pts]), np.concatenate([out_normals, nrm])
        if out_colors is not None:
            out_colors = np.concatenate([out_colors, col])
    return points, out_normals, out_colors


# From a coarse initial pose (a retrieved render, a global registration): a wide capture
# range first, narrowing down to the fine gate.
COARSE_ICP = IcpConfig(max_distances=(0.5, 0.4, 0.3, 0.25, 0.2, 0.15, 0.12, 0.1, 0.08, 0.06, 0.05, 0.04, 0.03,
                                      0.03, 0.02, 0.02), max_points=1500)


@dataclass
class IcpResult:
    """world_from_camera: (4, 4) float64, the refined pose when `improved`, else the input.
    fitness: fraction of source points within `fit_threshold` of the target surface;
    rmse: point-to-plane RMS residual of those points (metres); cost_before/cost_after: the
    truncated cost of the input and of the ICP pose; iterations run."""

    world_from_camera: np.ndarray
    fitness: float
    rmse: float
    improved: bool
    cost_before: float
    cost_after: float
    iterations: int = 0


def luminance(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) colours -> (...,) Rec. 601 luma, same units."""
    return np.asarray(rgb @ np.array([0.299, 0.587, 0.114], np.float32))


def photometric_agreement(world_from_camera: np.ndarray, camera_points: np.ndarray, point_luma: np.ndarray,
                          target: IcpTarget, threshold: float) -> float:
    """Correlation in [-1, 1] between the luminance of the frame's points (M,) and of the mesh
    vertices they land on, over the points within `threshold` of the surface; 0 when the
    target has no colours or fewer than 20 points fit. A pose of a near-symmetric room can fit
    the depth as well as the true one, but not the posters and textures. The answer's own
    agreement, in the luminance's precision over the points that fit; `luminance_correlation`
    is the same quantity for many poses at once, masked rather than gathered."""
    if target.luminance is None or len(camera_points) == 0:
        return 0.0
    world = transform_points(world_from_camera, camera_points)
    idx, res, _ = surface_matches(target, world, threshold * 2)
    return matched_photometric(idx, res, point_luma, target, threshold)


def matched_photometric(idx: np.ndarray, res: np.ndarray, point_luma: np.ndarray, target: IcpTarget,
                        threshold: float) -> float:
    """`photometric_agreement` of matches already found (`surface_matches` within twice the
    threshold)."""
    if target.luminance is None or len(res) == 0:
        return 0.0
    ok = np.abs(res) < threshold
    if ok.sum() < 20:
        return 0.0
    a, b = point_luma[ok], target.luminance[idx[ok]]
    a, b = a - a.mean(), b - b.mean()
    denom = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / denom) if denom > 1e-9 else 0.0


class NearestGrid:
    """Nearest target vertex by table look-up: a voxel grid over the target (plus a margin)
    whose every cell holds the index of the vertex nearest to it (exact to the voxel size, via
    a Euclidean distance transform). The look-up costs a small fraction of a k-d tree query,
    which is what lets ICP run from many candidate poses per frame. Point-to-plane residuals
    are computed against the vertex found, so the voxel size mostly moves the match along the
    surface, where it matters least."""

    def __init__(self, points: np.ndarray, voxel: float = 0.03, margin: float = 0.6) -> None:
        from scipy import ndimage

        origin, shape = self._frame(points, voxel, margin)
        keys = np.floor((points - origin) / voxel).astype(np.int64)
        flat = np.ravel_multi_index(keys.T, shape)
        centre_dist = np.einsum("nd,nd->n", *(2 * [points - (origin + (keys + 0.5) * voxel)]))
        order = np.lexsort((centre_dist, flat))
        cells, first = np.unique(flat[order], return_index=True)
        occupied = np.ones(shape, dtype=bool)
        occupied.flat[cells] = False           # distance_transform_edt measures to the zeros
        rep = np.full(int(np.prod(shape)), -1, dtype=np.int32)
        rep[cells] = order[first]
        nearest = ndimage.distance_transform_edt(occupied, return_distances=False, return_indices=True)
        self._set(voxel, margin, origin, shape, rep[np.ravel_multi_index(tuple(nearest), shape)].reshape(-1),
                  len(points))

    def _set(self, voxel: float, margin: float, origin: np.ndarray, shape: tuple[int, ...], table: np.ndarray,
             n_points: int) -> None:
        self.voxel, self.margin, self.origin, self.shape = float(voxel), float(margin), origin, shape
        self.table, self.n_points = table, int(n_points)
        self._shape = np.asarray(self.shape, np.int64)
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], np.int64)

    @staticmethod
    def _frame(points: np.ndarray, voxel: float, margin: float) -> tuple[np.ndarray, tuple[int, ...]]:
        origin = points.min(axis=0) - margin
        shape = tuple(int(x) for x in np.ceil((points.max(axis=0) + margin - origin) / voxel) + 1)
        return origin, shape

    def pack(self) -> tuple[np.ndarray, dict[str, Any]]:
        """(blob, meta) for the store: the table zlib-compressed and what `unpack` checks it
        against. Level 1: neighbouring cells mostly share their nearest vertex, so the fastest
        level already packs the table small, and unpacking it costs far less than the distance
        transform."""
        blob = np.frombuffer(zlib.compress(self.table.astype("<i4", copy=False).tobytes(), 1), np.uint8)
        return blob, {"voxel": self.voxel, "margin": self.margin, "shape": list(self.shape), "points": self.n_points,
                      "origin": [float(x) for x in self.origin], "format": "zlib-int32-le"}

    @classmethod
    def unpack(cls, blob: np.ndarray, meta: dict[str, Any] | None, points: np.ndarray,
               voxel: float | None = None) -> NearestGrid | None:
        """The grid `pack` wrote for these `points` (N, 3) float64 (and, when given, this voxel
        size), or None when the blob does not belong to them (another point set, another layout,
        a damaged record): the caller then builds it again, so a bad blob costs time, never a
        wrong match."""
        try:
            if not meta or meta.get("format") != "zlib-int32-le" or int(meta["points"]) != len(points) \
                    or len(points) == 0:
                return None
            if voxel is not None and abs(float(meta["voxel"]) - voxel) > 1e-12:
                return None
            voxel, margin = float(meta["voxel"]), float(meta["margin"])
            origin, shape = cls._frame(points, voxel, margin)
            if (tuple(int(x) for x in meta["shape"]) != shape
                    or not np.allclose(origin, meta["origin"], rtol=0, atol=1e-9)):
                return None
            expected = 4 * int(np.prod(shape))
            inflate = decompressobj()   # bounded: a damaged blob cannot inflate past the table
            raw = inflate.decompress(np.ascontiguousarray(blob, np.uint8).tobytes(), expected + 1)
            if len(raw) != expected or inflate.unconsumed_tail or not inflate.eof:
                return None
            table = np.frombuffer(raw, "<i4").astype(np.int32, copy=False)
            if table.view(np.uint32).max() >= len(points):  # one pass: a negative index reads as >= 2**31
                return None
        # isal's stub declares IsalError an Exception instance, not the class it is
        except (KeyError, TypeError, ValueError, IsalError):  # type: ignore[misc]
            return None
        grid = cls.__new__(cls)
        grid._set(voxel, margin, origin, shape, table, len(points))
        return grid

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes)

    @classmethod
    def for_points(cls, points: np.ndarray, voxel: float | None) -> NearestGrid | None:
        """The grid of `points` (N, 3) float64 at `voxel` (coarsened by `voxel_for`); None when
        there is none to build (no voxel asked for, no points, a room too large)."""
        v = cls.voxel_for(points, voxel) if voxel else None
        return cls(points, v) if v else None

    @staticmethod
    def voxel_for(points: np.ndarray, voxel: float, margin: float = 0.6, max_cells: int = 12_000_000,
                  max_voxel: float = 0.06) -> float | None:
        """The voxel size to use for `points`: `voxel`, coarsened so that the grid has at most
        max_cells cells; None (use the k-d tree) when that would need more than max_voxel."""
        if len(points) == 0:
            return None
        extent = points.max(axis=0) - points.min(axis=0) + 2 * margin
        v = max(voxel, float(np.prod(extent) / max_cells) ** (1.0 / 3.0))
        return v if v <= max_voxel else None

    def lookup(self, world: np.ndarray) -> np.ndarray:
        """(M,) int64 vertex index of each (M, 3) point, -1 outside the grid."""
        rel = (world - self.origin) * (1.0 / self.voxel)
        keys = rel.astype(np.int64)                      # truncation: exact floor where rel >= 0
        ok = (rel >= 0) & (keys < self._shape)
        inside = ok[:, 0] & ok[:, 1] & ok[:, 2]          # cheaper than ok.all(axis=1) on (M, 3)
        flat = keys @ self._strides
        return np.where(inside, self.table[np.where(inside, flat, 0)], -1)

    def cells(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """int64 vertex index of the cell of each point given by its coordinates (float64
        arrays of one shape, views such as world[:, 0] will do), a point outside the grid
        taking the border cell nearest to it. Such a point is at least `margin` from every
        vertex, so for any search radius below the margin it matches nothing, as with `lookup`.
        One coordinate at a time: numpy runs an (M, 3) op (3,) broadcast with an inner loop of
        3, which costs more than the table reads."""
        flat = None
        for axis, coord in enumerate((x, y, z)):
            key = ((coord - self.origin[axis]) * (1.0 / self.voxel)).astype(np.int64)   # exact floor where >= 0
            np.maximum(key, 0, out=key)    # the ufuncs: np.clip's wrapper costs more than the clipping
            np.minimum(key, self.shape[axis] - 1, out=key)
            if flat is None:
                flat = key * self._strides[0]
            else:
                if self._strides[axis] != 1:
                    key *= self._strides[axis]
                flat += key
        return self.table[flat].astype(np.int64)


class IcpTarget:
    """Mesh vertices (and surface samples) with unit normals, a k-d tree and optionally a
    NearestGrid, built once per scene. The k-d tree is built on first use: with a grid only
    exact queries read it, so a worker loading a scene does not build it for a target that
    never gets one (the whole mesh's, in the views method)."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, grid_voxel: float | None = None,
                 colors: np.ndarray | None = None, grid: NearestGrid | None = None) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        # (N,) float32 luminance of each vertex, for the photometric check of candidate poses
        self.luminance = None if colors is None else luminance(np.asarray(colors, np.float32))
        nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        self.normals = np.where(length > 1e-12, nrm / np.maximum(length, 1e-12), 0.0)
        self._tree: cKDTree | None = None
        self._tree_lock = threading.Lock()   # localisation threads of one worker share the target
        self.grid = grid if grid is not None else NearestGrid.for_points(self.points, grid_voxel)

    @property
    def empty(self) -> bool:
        return len(self.points) == 0

    @property
    def tree(self) -> cKDTree | None:
        """The k-d tree of the points (None for an empty target), built on first use."""
        if self._tree is None and len(self.points):
            with self._tree_lock:
                if self._tree is None:
                    self._tree = cKDTree(self.points)
        return self._tree

    @classmethod
    def from_arrays(cls, points: np.ndarray, normals: np.ndarray, grid_voxel: float | None = None,
                    colors: np.ndarray | None = None, grid: NearestGrid | None = None) -> IcpTarget:
        """points, normals: (N, 3) world frame (normals need not be unit length); grid_voxel:
        metres, build a NearestGrid of that voxel size for fast matching, unless `grid` (built
        for these points, e.g. unpacked from the store) is given; colors: (N, 3) vertex
        colours 0-255."""
        return cls(points, normals, grid_voxel, colors, grid)

    def nearest(self, world: np.ndarray, radius: float, exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Nearest target vertex of each (M, 3) point within radius: (M,) index and (M,)
        distance, inf (index undefined, within range) where there is none. The grid answers
        unless `exact` (then the k-d tree)."""
        if self.grid is not None and not exact:
            idx, _, found, dsq = self._grid_match(self.grid, world, radius)
            return idx, np.where(found, np.sqrt(dsq), np.inf)
        tree = self.tree
        assert tree is not None, "an empty target has no nearest vertex"
        dist, idx = tree.query(world, k=1, distance_upper_bound=radius)
        return np.where(np.isfinite(dist), idx, 0), dist

    def match(self, world: np.ndarray, radius: float, exact: bool = False,
              axis: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`nearest`, with what point-to-plane ICP needs of each match: index (within range,
        undefined where none), world minus the target point, its normal, and found within
        radius (bool). world: points with their coordinates along `axis`: (M, 3) by default,
        (K, 3, M) with axis=-2 (the batched ICP's layout); the point and normal come back in
        the same layout, index and found without that axis."""
        if self.grid is not None and not exact:
            idx, diff, found, _ = self._grid_match(self.grid, world, radius, axis)
            return idx, diff, _coordinates_at(np.take(self.normals, idx, axis=0), axis), found
        rows = np.moveaxis(world, axis, -1)
        flat = rows.reshape(-1, 3)
        idx, dist = self.nearest(flat, radius, exact)

        def back(a: np.ndarray) -> np.ndarray:
            return np.moveaxis(a.reshape(rows.shape), -1, axis)

        return (idx.reshape(rows.shape[:-1]), back(flat - np.take(self.points, idx, axis=0)),
                back(np.take(self.normals, idx, axis=0)), np.isfinite(dist).reshape(rows.shape[:-1]))

    def _grid_match(self, grid: NearestGrid, world: np.ndarray, radius: float,
                    axis: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The grid's answer for points with coordinates along `axis` (see `match`): index
        (within range), world minus the target point, found within radius, squared distance.
        np.take, not fancy indexing: faster for these gathers of rows from (N, 3)."""
        x, y, z = _coordinates_first(world, axis)
        if radius < grid.margin:
            idx, outside = grid.cells(x, y, z), None
        else:   # a point outside the grid could be within radius of a vertex: look it up as such
            idx = grid.lookup(np.stack([x.reshape(-1), y.reshape(-1), z.reshape(-1)], axis=1)).reshape(x.shape)
            outside = idx < 0
            idx = np.maximum(idx, 0)
        diff = world - _coordinates_at(np.take(self.points, idx, axis=0), axis)
        dsq = coordinate_dot(diff, diff, axis)
        found = dsq <= radius * radius
        if outside is not None:
            found &= ~outside
        return idx, diff, found, dsq

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, static: np.ndarray | None = None,
                  grid_voxel: float | None = None, colors: np.ndarray | None = None,
                  spacing: float | None = SURFACE_SPACING) -> IcpTarget:
        """Target from a triangle mesh: vertex normals from the faces, only `static` vertices
        ((N,) bool, default all) kept, and the static faces' surface samples (`target_arrays`)."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
                                         o3d.utility.Vector3iVector(np.asarray(faces, dtype=np.int32)))
        mesh.compute_vertex_normals()
        points, normals, point_colors = target_arrays(vertices, faces, np.asarray(mesh.vertex_normals), colors, static,
                                                      spacing)
        return cls(points, normals, grid_voxel, point_colors)

    def __len__(self) -> int:
        return len(self.points)


def _coordinates_first(a: np.ndarray, axis: int) -> np.ndarray:
    """View of `a` with its coordinate axis first. A call of np.moveaxis costs more than the
    arithmetic of a small ICP step, so the two layouts in use are transposed directly."""
    if axis == -1 and a.ndim == 2:
        return a.T
    if axis == -2 and a.ndim == 3:
        return a.transpose(1, 0, 2)
    return np.moveaxis(a, axis, 0)


def _coordinates_at(rows: np.ndarray, axis: int) -> np.ndarray:
    """(..., M, 3) rows (a gather from the target) as a view with the coordinates along `axis`."""
    if axis == -1:
        return rows
    if axis == -2 and rows.ndim == 3:
        return rows.transpose(0, 2, 1)
    return np.moveaxis(rows, -1, axis)


def coordinate_dot(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    """a . b over the coordinate axis of two arrays of one layout (see `IcpTarget.match`), one
    coordinate at a time (an einsum or a sum over an axis of 3 runs an inner loop of 3)."""
    (ax, ay, az), (bx, by, bz) = _coordinates_first(a, axis), _coordinates_first(b, axis)
    out: np.ndarray = ax * bx
    out += ay * by
    out += az * bz
    return out


def coordinate_cross(out: np.ndarray, a: np.ndarray, b: np.ndarray, axis: int = -1) -> None:
    """out = a x b over the coordinate axis, written in place (`out` may be a view into a
    Jacobian), one coordinate at a time: np.cross's axis handling costs more than its arithmetic."""
    (ox, oy, oz), (ax, ay, az), (bx, by, bz) = (_coordinates_first(v, axis) for v in (out, a, b))
    np.multiply(ay, bz, out=ox)
    ox -= az * by
    np.multiply(az, bx, out=oy)
    oy -= ax * bz
    np.multiply(ax, by, out=oz)
    oz -= ay * bx


@overload
def icp_source_points(depth: np.ndarray, intr: Intrinsics, config: IcpConfig | None = None,
                      rng: np.random.Generator | None = None, color: None = None) -> np.ndarray: ...


@overload
def icp_source_points(depth: np.ndarray, intr: Intrinsics, config: IcpConfig | None, rng: np.random.Generator | None,
                      color: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def icp_source_points(depth: np.ndarray, intr: Intrinsics, config: IcpConfig | None = None,
                      rng: np.random.Generator | None = None,
                      color: np.ndarray | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Down-sampled camera-frame points of a (H, W) metric depth map (0 = invalid).

    Returns (M, 3) float64, M <= config.max_points, voxel-filtered at config.voxel; with
    `color` ((H, W, 3) uint8 registered to depth) also the (M, 3) float32 colour of each point.
    """
    cfg = config or IcpConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    # A pixel stride first: voxel-filtering all 300k points of a VGA frame costs more than the ICP.
    step = max(1, int(np.sqrt(depth.size / (6 * cfg.max_points))))
    sub = depth[::step, ::step]
    sub_intr = Intrinsics(intr.fx / step, intr.fy / step, intr.cx / step, intr.cy / step, sub.shape[1], sub.shape[0])
    pts, valid = backproject_depth(sub, sub_intr)
    keep = voxel_downsample(pts.astype(np.float64), cfg.voxel, cfg.max_points, rng)
    points: np.ndarray = pts[keep].astype(np.float64)
    if color is None:
        return points
    return points, np.asarray(color)[::step, ::step][valid][keep].astype(np.float32)


def voxel_downsample(points: np.ndarray, voxel: float, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) -> sorted indices of the points kept: one (the first) per voxel, then a random
    subset of max_points. The voxel keys are built one coordinate at a time (see
    `coordinate_dot`)."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    flat = np.zeros(len(points), np.int64)
    for axis in range(3):
        key = np.floor(points[:, axis] / voxel).astype(np.int64)
        key -= key.min()
        flat *= int(key.max()) + 1
        flat += key
    _, first = np.unique(flat, return_index=True)
    keep = np.sort(first)
    if len(keep) > max_points:
        keep = keep[np.sort(rng.choice(len(keep), size=max_points, replace=False))]
    return keep


def as_columns(points: np.ndarray) -> np.ndarray:
    """(M, 3) -> (3, M) float64, contiguous: the layout of the batched ICP and scores, where
    every elementwise step runs over M points at a time rather than over 3 coordinates."""
    return np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)


def transform_columns(poses: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(K, 4, 4) poses applied to one cloud given as columns (3, M) -> (K, 3, M)."""
    moved: np.ndarray = poses[:, :3, :3] @ columns + poses[:, :3, 3:]
    return moved


def huber_weights(abs_residuals: np.ndarray, gate: float, huber: float) -> np.ndarray:
    """Robust weights of point-to-plane residuals under a residual gate (metres): 1 near the
    surface, falling as 1/|r| beyond max(huber, 0.2 gate), so that points on moved objects
    pull linearly rather than quadratically."""
    scale = max(huber, 0.2 * gate)
    out: np.ndarray = np.minimum(1.0, scale / np.maximum(abs_residuals, 1e-12))
    return out


def gauss_newton_steps(world: np.ndarray, normals: np.ndarray, residuals: np.ndarray, weights: np.ndarray,
                       damping: float) -> np.ndarray:
    """One weighted point-to-plane Gauss-Newton step for each of K poses: world, normals
    (K, 3, M) matched points and their surface normals as columns; residuals, weights (K, M)
    (weight 0 leaves a point out). Returns (K, 6): the rotation vector and translation that
    `apply_steps` composes onto the poses. damping is added to the normal equations' diagonal:
    a pose seen against one plane has directions the points do not constrain."""
    kk, m = residuals.shape
    jac = np.empty((kk, 6, m))                 # d r / d (omega, delta) per point
    coordinate_cross(jac[:, :3], world, normals, axis=-2)
    jac[:, 3:] = normals
    jw = jac * weights[:, None, :]
    hess = np.matmul(jw, jac.transpose(0, 2, 1)) + damping * np.eye(6)[None]
    grad = np.matmul(jw, residuals[..., None])
    steps: np.ndarray = -np.linalg.solve(hess, grad)[..., 0]
    return steps


def apply_steps(poses: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(K, 4, 4) poses updated by (K, 6) Gauss-Newton steps (rotation vector, translation)."""
    update = np.tile(np.eye(4), (len(steps), 1, 1))
    update[:, :3, :3] = rotations_from_vectors(steps[:, :3])
    update[:, :3, 3] = steps[:, 3:]
    out: np.ndarray = update @ poses
    return out


def truncated_cost(residuals: np.ndarray, threshold: float) -> np.ndarray:
    """mean(min(r^2, threshold^2)) / threshold^2 over the last axis, in [0, 1]: how badly a
    pose fits, with every point that misses the surface (r = inf) costing the same."""
    cost: np.ndarray = np.minimum(residuals * residuals, threshold ** 2).mean(axis=-1) / threshold ** 2
    return cost


def luminance_correlation(point_luma: np.ndarray, mesh_luma: np.ndarray, ok: np.ndarray,
                          min_points: int = 20) -> np.ndarray:
    """(K,) correlation in [-1, 1] of the frame's point luminance (M,) or (K, M) with the mesh's
    at the points they land on (K, M), over the points `ok` (K, M) bool; 0 where fewer than
    min_points are ok or either side is flat. A pose of a near-symmetric room can fit the depth
    as well as the true one, but not the posters and textures."""
    kk, m = ok.shape
    w = ok.astype(np.float64)
    n = np.maximum(w.sum(axis=1), 1.0)
    a = np.broadcast_to(np.asarray(point_luma, np.float64), (kk, m))
    b = np.asarray(mesh_luma, np.float64)
    ma, mb = (a * w).sum(axis=1) / n, (b * w).sum(axis=1) / n
    da, db = (a - ma[:, None]) * w, (b - mb[:, None]) * w
    denom = np.sqrt((da * da).sum(axis=1) * (db * db).sum(axis=1))
    r: np.ndarray = np.where((denom > 1e-9) & (w.sum(axis=1) >= min_points),
                             (da * db).sum(axis=1) / np.maximum(denom, 1e-12), 0.0)
    return r


def batch_score(poses: np.ndarray, source: np.ndarray, luma: np.ndarray | None, target: IcpTarget, threshold: float,
                radius: float, photometric: float) -> np.ndarray:
    """(K,) score of K poses (K, 4, 4) for one source cloud (M, 3), lower is better, with one
    nearest-point query for all: the truncated point-to-plane cost plus photometric * (1 - r)
    / 2, r the luminance correlation of the points (M,) that fit."""
    safe, diff, nrm, found = target.match(transform_columns(np.asarray(poses, np.float64), as_columns(source)),
                                          radius, axis=-2)
    res = np.where(found, coordinate_dot(diff, nrm, axis=-2), np.inf)
    score = truncated_cost(res, threshold)
    if luma is None or target.luminance is None or photometric <= 0:
        return score
    r = luminance_correlation(luma, target.luminance[safe], np.abs(res) < threshold)
    out: np.ndarray = score + photometric * (1.0 - r) / 2.0
    return out


def rotations_from_vectors(omega: np.ndarray) -> np.ndarray:
    """(K, 3) rotation vectors -> (K, 3, 3) rotation matrices (Rodrigues); the Gauss-Newton
    update of `refine_icp` (K = 1) and of the batched ICP in methods.views.retrieve."""
    angle = np.linalg.norm(omega, axis=1)
    k = omega / np.maximum(angle, 1e-12)[:, None]
    kx = np.zeros((len(omega), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(angle)[:, None, None], (1.0 - np.cos(angle))[:, None, None]
    rot: np.ndarray = np.eye(3)[None] + s * kx + c * (kx @ kx)
    return rot


def surface_matches(target: IcpTarget, world: np.ndarray, radius: float,
                    exact: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest target vertex within `radius` of each (M, 3) world point.
    Returns (M,) int64 index (len(target) where none), (M,) point-to-plane residuals (inf
    where none) and (M, 3) the matched normals (meaningless where none)."""
    safe, diff, nrm, found = target.match(world, radius, exact)
    res = coordinate_dot(diff, nrm)
    return np.where(found, safe, len(target)), np.where(found, res, np.inf), nrm


def fit_cost(world_from_camera: np.ndarray, camera_points: np.ndarray, target: IcpTarget,
             threshold: float, radius: float = 0.12, exact: bool = False) -> tuple[float, float, float]:
    """Truncated point-to-plane fit of camera points (M, 3) placed by world_from_camera.

    Returns (cost = mean(min(r^2, threshold^2)) / threshold^2 in [0, 1], fitness = fraction
    of points with |r| < threshold to a vertex within `radius`, rmse of those).
    """
    if len(camera_points) == 0 or target.empty:
        return 1.0, 0.0, float("nan")
    world = transform_points(world_from_camera, camera_points)
    _, res, _ = surface_matches(target, world, radius, exact)
    return _fit_of_residuals(res, threshold)


def _fit_of_residuals(res: np.ndarray, threshold: float) -> tuple[float, float, float]:
    good = np.abs(res) < threshold
    cost = float(truncated_cost(res, threshold))
    rmse = float(np.sqrt(np.mean(res[good] ** 2))) if good.any() else float("nan")
    return cost, float(good.mean()), rmse


def anchor_inliers(world_from_camera: np.ndarray, anchor_camera: np.ndarray, anchor_world: np.ndarray,
                   threshold: float) -> int:
    """How many 3D-3D pairs (camera (K, 3), world (K, 3)) the pose maps within threshold."""
    diff = transform_points(world_from_camera, anchor_camera) - anchor_world
    return int((np.einsum("kd,kd->k", diff, diff) < threshold ** 2).sum())


def refine_icp(world_from_camera: np.ndarray, camera_points: np.ndarray, target: IcpTarget,
               config: IcpConfig | None = None, anchor_camera: np.ndarray | None = None,
               anchor_world: np.ndarray | None = None) -> IcpResult:
    """Refine a pose by point-to-plane ICP.

    world_from_camera: (4, 4) initial pose; camera_points: (M, 3) float camera-frame points
    (use `icp_source_points`); target: the scene's IcpTarget. Never raises on empty input:
    the input pose comes back with improved=False.

    anchor_camera, anchor_world: (K, 3) the correspondences the pose came from (RANSAC's
    inliers). When given, the refined pose must also keep `anchor_keep` of them within
    `anchor_threshold`: depth alone lets a view dominated by a few planes slide along them
    (and, in a changed room, towards moved furniture), and the correspondences pin it.
    """
    cfg = config or IcpConfig()
    init = np.asarray(world_from_camera, dtype=np.float64)
    src = np.asarray(camera_points, dtype=np.float64).reshape(-1, 3)
    src = src[np.isfinite(src).all(axis=1)]
    if len(src) < cfg.min_points or target.empty or not np.isfinite(init).all():
        cost0, fit0, rmse0 = fit_cost(init, src, target, cfg.fit_threshold, cfg.search_radius)
        return IcpResult(init, fit0, rmse0, False, cost0, cost0, 0)
    # The first iteration's nearest neighbours also give the input pose's fit when the radii agree.
    first_radius = max(cfg.search_radius, cfg.max_distances[0])
    first = surface_matches(target, transform_points(init, src), first_radius, cfg.exact)
    if first_radius == cfg.search_radius:
        cost0, fit0, rmse0 = _fit_of_residuals(first[1], cfg.fit_threshold)
    else:
        cost0, fit0, rmse0 = fit_cost(init, src, target, cfg.fit_threshold, cfg.search_radius, cfg.exact)

    pose = init.copy()
    it = 0
    for it, max_d in enumerate(cfg.max_distances, start=1):
        world = transform_points(pose, src)
        _, res, nrm = first if it == 1 else surface_matches(target, world, max(cfg.search_radius, max_d), cfg.exact)
        ok = np.abs(res) < max_d
        if ok.sum() < cfg.min_points:
            break
        q, n, r = world[ok], nrm[ok], res[ok]
        w = huber_weights(np.abs(r), max_d, cfg.huber)
        step = gauss_newton_steps(as_columns(q)[None], as_columns(n)[None], r[None], w[None], cfg.damping)
        pose = apply_steps(pose[None], step)[0]
        step = step[0]
        if (np.linalg.norm(step[3:]) < cfg.converge_translation
                and np.degrees(np.linalg.norm(step[:3])) < cfg.converge_rotation_deg
                and max_d <= min(cfg.max_distances)):
            break
    cost1, fit1, rmse1 = fit_cost(pose, src, target, cfg.fit_threshold, cfg.search_radius, cfg.exact)
    consistent = True
    if anchor_camera is not None and anchor_world is not None and len(anchor_camera):
        a_cam = np.asarray(anchor_camera, dtype=np.float64).reshape(-1, 3)
        a_world = np.asarray(anchor_world, dtype=np.float64).reshape(-1, 3)
        before = anchor_inliers(init, a_cam, a_world, cfg.anchor_threshold)
        after = anchor_inliers(pose, a_cam, a_world, cfg.anchor_threshold)
        consistent = after >= cfg.anchor_keep * before
    if cost1 < cost0 and consistent:
        return IcpResult(pose, fit1, rmse1, True, cost0, cost1, it)
    return IcpResult(init, fit0, rmse0, False, cost0, cost1, it)


GRID_VOXEL = 0.03  # metres: the cell of a scene's nearest-point tables
NO_GRID = np.zeros(0, np.uint8)  # no packed table stored


def packed_grid(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                static: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any] | None]:
    """The packed nearest-point table of the ICP target over `static` (None = every vertex):
    its distance transform is most of what preparing a scene costs, so registration stores it."""
    points, _, _ = target_arrays(vertices, faces, normals, None, static)
    grid = NearestGrid.for_points(points, GRID_VOXEL)
    return grid.pack() if grid is not None else (NO_GRID, None)


def target_with_grid(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, colors: np.ndarray,
                     static: np.ndarray | None, blob: np.ndarray, meta: dict[str, Any] | None) -> IcpTarget:
    """The ICP target over `static` (None = every vertex), with the stored table `blob` when it
    is the one this code would build (`NearestGrid.unpack` checks), else a new one."""
    points, point_normals, point_colors = target_arrays(vertices, faces, normals, colors, static)
    grid, voxel = None, NearestGrid.voxel_for(points, GRID_VOXEL)
    if blob.size and voxel:
        grid = NearestGrid.unpack(blob, meta, points, voxel)
    return IcpTarget.from_arrays(points, point_normals, grid_voxel=GRID_VOXEL, colors=point_colors, grid=grid)
