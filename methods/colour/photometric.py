"""Photometric alignment of a frame with renders of the mesh: the last refinement of 'colour'.

The render-match rounds place a pose to within a few centimetres, limited by the cell grid (a
cell is FINE_STRIDE pixels) and by the encoder's pull toward the render's own cells. This step
aligns the frame's pixels themselves: the mesh is rendered at the pose (colour and depth), its
textured pixels are lifted to 3D by the rendered depth, and the pose is moved until they land
where the frame shows the same texture (Gauss-Newton on the intensity residual, coarse to fine,
a fresh render at each level).

Both images are compared after local contrast normalisation (each pixel less the Gaussian mean
of its neighbourhood, over the neighbourhood's spread), so the generator's shading, a changed
light and the scan's baked-in exposure mostly cancel; a robust (Huber) weight lowers what moved
between the scan and the frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from core.geometry import Intrinsics, invert_rigid, rotation_error_deg
from core.icp import luminance
from core.render import MeshRenderer


@dataclass
class PhotometricConfig:
    """widths: the widths (pixels) the frame is shrunk to by block means, coarse to fine, one render
    and Gauss-Newton pass each (empty: no alignment); iterations: Gauss-Newton steps per level,
    fewer once a step moves the pose less than `settled` (metres and radians: well below what the
    alignment can tell apart); sigma_px: the Gaussian of the local normalisation, in the level's
    pixels; keep: the share of the render's pixels with a surface that enter at most, those of the
    strongest normalised gradient, and max_points the most of them; min_gradient: a pixel of a
    weaker gradient (normalised intensity per pixel) is no texture and does not enter; huber: where
    the robust weight starts to fall, in normalised intensity; max_move_m, max_move_deg: an
    alignment that moves the pose further is not taken (it has slid off the surface it started on);
    wider: coarser widths that make a second start toward the first level (empty: none)."""

    widths: tuple[int, ...] = (80, 160)
    # a start at 40 pixels wide reaches what render matching leaves 10-40 cm short (its matches
    # pull toward the render's camera, mostly along the optical axis), but also moves some
    # answers that were right; whichever start ends the first level better goes on
    wider: tuple[int, ...] = (40,)
    iterations: int = 10
    settled: float = 3e-4
    sigma_px: float = 3.0
    keep: float = 0.4
    max_points: int = 3000
    min_gradient: float = 0.05
    huber: float = 0.5
    max_move_m: float = 0.3
    max_move_deg: float = 10.0


@dataclass
class Aligned:
    world_from_camera: np.ndarray
    moved_m: float
    moved_deg: float
    residual: float     # robust mean absolute residual at the finest level, normalised units
    points: int         # template pixels that project into the frame at the end


def box_down(image: np.ndarray, k: int) -> np.ndarray:
    """The mean of each k x k block (the image cropped to a multiple of k)."""
    if k == 1:
        return image.astype(np.float32, copy=False)
    h, w = image.shape[0] // k * k, image.shape[1] // k * k
    out: np.ndarray = image[:h, :w].reshape(h // k, k, w // k, k).mean(axis=(1, 3), dtype=np.float32)
    return out


def level_intrinsics(intr: Intrinsics, k: int) -> Intrinsics:
    """The camera of an image k times smaller by block means (pixel centres at index + 0.5, as
    `core.geometry.pixel_axes` has them: continuous coordinates scale with the image)."""
    return Intrinsics(intr.fx / k, intr.fy / k, intr.cx / k, intr.cy / k, intr.width // k, intr.height // k)


def normalised(gray: np.ndarray, valid: np.ndarray | None, sigma: float) -> np.ndarray:
    """Local contrast normalisation: (I - mean) / spread over a Gaussian neighbourhood, the means
    taken over `valid` pixels only (normalised convolution; None: all)."""
    if valid is None:
        mean = gaussian_filter(gray, sigma)
        dev = gray - mean
        spread = np.sqrt(gaussian_filter(dev * dev, sigma))
    else:
        m = valid.astype(np.float32)
        weight = np.maximum(gaussian_filter(m, sigma), 1e-3)
        mean = gaussian_filter(gray * m, sigma) / weight
        dev = (gray - mean) * m
        spread = np.sqrt(gaussian_filter(dev * dev, sigma) / weight)
    out: np.ndarray = (dev / (spread + 4.0)).astype(np.float32)
    return out


def _exp(xi: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform of the twist (translation, rotation vector) (6,): a first-order
    translation and Rodrigues' rotation, which is all a Gauss-Newton step needs."""
    out = np.eye(4)
    w = xi[3:]
    a = float(np.linalg.norm(w))
    if a > 1e-12:
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / a
        out[:3, :3] = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)
    out[:3, 3] = xi[:3]
    return out


def _sample(stack: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, C) bilinear samples of an (H, W, C) image at continuous coordinates inside it (pixel
    centres at index + 0.5, at least half a pixel from the border)."""
    x, y = u - 0.5, v - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    w = stack.shape[1]
    flat = stack.reshape(-1, stack.shape[2])
    i = y0 * w + x0
    top = flat[i] * (1 - fx) + flat[i + 1] * fx
    bottom = flat[i + w] * (1 - fx) + flat[i + w + 1] * fx
    out: np.ndarray = top * (1 - fy) + bottom * fy
    return out


def _gauss_newton(points: np.ndarray, template: np.ndarray, frame: np.ndarray, intr: Intrinsics, iterations: int,
                  huber: float, settled: float) -> tuple[np.ndarray, float, int]:
    """camera_from_render (4, 4) that moves the template's points (N, 3, in the render's camera)
    to where the frame's normalised intensity matches theirs; `frame` (H, W, 3): the normalised
    intensity and its gradients along u and v. Returns also the robust mean absolute residual
    and the points inside the frame at the last step."""
    m = np.eye(4)
    h, w = frame.shape[:2]
    residual, inside = float("inf"), 0
    for _ in range(iterations):
        y = points @ m[:3, :3].T.astype(np.float32) + m[:3, 3].astype(np.float32)
        z = y[:, 2]
        front = z > 0.05
        u = np.where(front, intr.fx * y[:, 0] / np.where(front, z, 1) + intr.cx, -1.0)
        v = np.where(front, intr.fy * y[:, 1] / np.where(front, z, 1) + intr.cy, -1.0)
        inb = front & (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
        inside = int(inb.sum())
        if inside < 50:
            break
        yi, ui, vi, t = y[inb], u[inb], v[inb], template[inb]
        f, gx, gy = _sample(frame, ui, vi).T
        r = f - t
        a = np.abs(r)
        wt = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-9))
        residual = float(np.sum(wt * a) / np.sum(wt))
        zi = yi[:, 2]
        jp = np.stack([gx * intr.fx / zi, gy * intr.fy / zi,
                       -(gx * intr.fx * yi[:, 0] + gy * intr.fy * yi[:, 1]) / (zi * zi)], axis=1)
        # d(exp(xi) y)/d xi = [I | -[y]x], and jp . (w x y) = w . (y x jp)
        jac = np.concatenate([jp, np.cross(yi, jp)], axis=1)
        jw = jac * wt[:, None]
        hess = (jw.T @ jac).astype(np.float64)
        hess += np.eye(6) * (1e-6 * np.trace(hess) + 1e-9)
        step = np.linalg.solve(hess, -(jw.T @ r).astype(np.float64))
        m = _exp(step) @ m
        if np.linalg.norm(step[:3]) < settled and np.linalg.norm(step[3:]) < settled:
            break
    return m, residual, inside


def _level(gray: np.ndarray, intr: Intrinsics, pose: np.ndarray, renderer: MeshRenderer, width: int,
           cfg: PhotometricConfig) -> tuple[np.ndarray, float, int] | None:
    """One level: the frame shrunk to `width`, a render at `pose` in that camera, and
    Gauss-Newton from it. The moved pose, the level's robust residual and the points inside the
    frame; None when too little of the render has a surface or texture, too little of it lands
    in the frame, or it diverges."""
    k = max(1, round(intr.width / width))
    li = level_intrinsics(intr, k)
    frame = normalised(box_down(gray, k), None, cfg.sigma_px)
    gy, gx = np.gradient(frame)
    stacked = np.ascontiguousarray(np.stack([frame, gx, gy], axis=-1), np.float32)
    r = renderer.render(pose, li, with_vertex=False)
    valid = r.depth > 0
    if valid.sum() < 100:
        return None
    tmpl = normalised(luminance(r.color), valid, cfg.sigma_px)
    ty, tx = np.gradient(tmpl)
    mag = np.hypot(tx, ty)
    # away from the render's silhouette, where the normalisation sees no surface
    inner = valid & (gaussian_filter(valid.astype(np.float32), 1.0) > 0.99)
    textured = inner & (mag >= cfg.min_gradient)
    n = min(int(cfg.keep * inner.sum()), int(textured.sum()), cfg.max_points)
    if n < 50:
        return None
    score = np.where(textured, mag, -1.0)
    idx = np.argpartition(-score.ravel(), n - 1)[:n]
    rows, cols = np.unravel_index(idx, score.shape)
    z = r.depth[rows, cols].astype(np.float32)
    pts = np.stack([(cols + 0.5 - li.cx) / li.fx * z, (rows + 0.5 - li.cy) / li.fy * z, z], axis=1)
    m, residual, points = _gauss_newton(pts, tmpl[rows, cols], stacked, li, cfg.iterations, cfg.huber, cfg.settled)
    if not np.isfinite(m).all() or not np.isfinite(residual):   # diverged, or too little landed in the frame
        return None
    return pose @ invert_rigid(m), residual, points


def _levels(gray: np.ndarray, intr: Intrinsics, pose: np.ndarray, renderer: MeshRenderer,
            widths: tuple[int, ...], cfg: PhotometricConfig) -> tuple[np.ndarray, float, int] | None:
    residual, points = float("inf"), 0
    for width in widths:
        out = _level(gray, intr, pose, renderer, width, cfg)
        if out is None:
            return None
        pose, residual, points = out
    return pose, residual, points


def align(color: np.ndarray, intr: Intrinsics, world_from_camera: np.ndarray, renderer: MeshRenderer,
          cfg: PhotometricConfig) -> Aligned | None:
    """The pose of the frame (color (H, W, 3) uint8 in `intr`) aligned with renders of the mesh,
    from `world_from_camera`; None when the config has no level, when too little of the render
    has a surface or texture, or when the alignment moves further than the config allows (or
    diverges). With `wider` levels, the first level is also reached through them, and the
    alignment goes on from whichever of the two ends it with the lower residual."""
    if not cfg.widths:
        return None
    gray = luminance(color)
    first, rest = cfg.widths[:1], cfg.widths[1:]
    paths = [first, (*cfg.wider, *first)] if cfg.wider else [first]
    starts = [s for s in (_levels(gray, intr, world_from_camera, renderer, w, cfg) for w in paths) if s is not None]
    if not starts:
        return None
    pose, residual, points = min(starts, key=lambda s: s[1])
    if rest:
        out = _levels(gray, intr, pose, renderer, rest, cfg)
        if out is None:
            return None
        pose, residual, points = out
    moved_m = float(np.linalg.norm(pose[:3, 3] - world_from_camera[:3, 3]))
    moved_deg = rotation_error_deg(world_from_camera[:3, :3], pose[:3, :3])
    if moved_m > cfg.max_move_m or moved_deg > cfg.max_move_deg:
        return None
    return Aligned(pose, moved_m, moved_deg, residual, points)
