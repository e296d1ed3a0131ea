"""RGB-D frames of a configuration: shaded colour and Kinect-like depth.

On top of `service.render.MeshRenderer` (exact z-depth, albedo, normals) this adds Lambert +
ambient shading from the configuration's lights, a fine procedural detail fixed to the world
(so it is consistent between views), camera effects (exposure, white balance, vignetting,
gamma, blur, noise) and a depth sensor model: depth-dependent Gaussian noise, disparity
quantisation, dropouts at depth edges and grazing angles, random holes and speckles, and no
measurement outside [min_range, max_range].
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from scenes.synth.configurations import Lighting, SceneArrays, shade
from service.geometry import Intrinsics, pixel_rays
from service.render import MeshRenderer, Render


@dataclass
class SensorModel:
    """Per-sequence sensor parameters (metres unless stated). sigma(z) = sigma0 + sigma2 * (z - 0.4)^2
    is the axial noise std; depth is quantised in disparity with step `disparity_step` (1/m),
    i.e. a depth step of about disparity_step * z^2."""

    sigma0: float = 0.0015
    sigma2: float = 0.0019
    disparity_step: float = 0.0015
    min_range: float = 0.4
    max_range: float = 7.0
    edge_dropout: float = 0.6
    grazing_dropout: float = 0.7
    max_holes: int = 4
    speckle: float = 0.002
    color_noise: float = 2.0  # std in 8-bit levels
    blur_sigma: float = 0.0  # pixels, 0 = sharp
    exposure: float = 0.45  # target mean intensity of the image
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignetting: float = 0.2
    shadow_baseline: float = 0.0  # metres from the IR projector (to the left) to the camera; 0 = off
    dark_dropout: float = 0.0  # chance that a pixel of a very dark surface returns nothing

    @classmethod
    def random(cls, rng: np.random.Generator) -> "SensorModel":
        return cls(
            sigma0=float(rng.uniform(0.001, 0.002)), sigma2=float(rng.uniform(0.0012, 0.0025)),
            disparity_step=float(rng.uniform(0.0008, 0.0025)), min_range=float(rng.uniform(0.35, 0.5)),
            max_range=float(rng.uniform(6.0, 8.0)), edge_dropout=float(rng.uniform(0.3, 0.8)),
            grazing_dropout=float(rng.uniform(0.4, 0.9)), max_holes=int(rng.integers(0, 7)),
            speckle=float(rng.uniform(0.0, 0.004)), color_noise=float(rng.uniform(1.0, 4.0)),
            blur_sigma=float(rng.uniform(0.4, 1.2)) if rng.random() < 0.35 else 0.0,
            exposure=float(rng.uniform(0.35, 0.55)), gamma=float(rng.uniform(0.85, 1.15)),
            white_balance=tuple(float(x) for x in np.clip(1 + rng.normal(0, 0.05, 3), 0.85, 1.15)),
            vignetting=float(rng.uniform(0.0, 0.35)),
            shadow_baseline=float(rng.uniform(0.04, 0.08)) if rng.random() < 0.6 else 0.0,
            dark_dropout=float(rng.uniform(0.0, 0.5)),
        )

    def sigma(self, z: np.ndarray) -> np.ndarray:
        return self.sigma0 + self.sigma2 * (z - 0.4) ** 2

    def step(self, z: np.ndarray) -> np.ndarray:
        return self.disparity_step * z ** 2

    def tolerance(self, z: np.ndarray) -> np.ndarray:
        """How far a measured depth may lie from the surface: 3 sigma + half a quantisation step + 1 mm."""
        return 3.0 * self.sigma(z) + 0.5 * self.step(z) + 0.001

    def to_json(self) -> dict:
        d = asdict(self)
        d["white_balance"] = list(self.white_balance)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "SensorModel":
        d = dict(d)
        d["white_balance"] = tuple(d.get("white_balance", (1.0, 1.0, 1.0)))
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


@dataclass
class RGBD:
    """color (H, W, 3) uint8; depth (H, W) float32 metres, sensor-like (0 = no measurement);
    clean: the exact render it came from."""

    color: np.ndarray
    depth: np.ndarray
    clean: Render


class FrameRenderer:
    """Renders frames of one configuration (its mesh and lighting)."""

    def __init__(self, arrays: SceneArrays, lighting: Lighting, detail_seed: int = 0) -> None:
        albedo8 = (np.clip(arrays.albedo, 0, 1) * 255 + 0.5).astype(np.uint8)
        self.mesh = MeshRenderer(arrays.vertices, arrays.faces, albedo8)
        self.lighting = lighting
        rng = np.random.default_rng(detail_seed)
        # a small periodic 3D noise volume: world-fixed fine texture at ~1 cm and ~4 cm
        self._detail = (ndimage.gaussian_filter(rng.normal(0, 1, (32, 32, 32)), 0.7, mode="wrap")).astype(np.float32)
        self._detail /= self._detail.std()
        self._rays: tuple[Intrinsics, np.ndarray] | None = None
        self._vig: tuple[tuple, np.ndarray] | None = None

    def render(self, world_from_camera: np.ndarray, intr: Intrinsics, sensor: SensorModel,
               rng: np.random.Generator) -> RGBD:
        clean = self.mesh.render(world_from_camera, intr, with_vertex=False)
        if self._rays is None or self._rays[0] != intr:
            self._rays = (intr, pixel_rays(intr).reshape(-1, 3))
            self._ray_norm = np.linalg.norm(self._rays[1], axis=1)
            self._rays_fx = intr.fx
        rays_world = np.einsum("pi,ji->pj", self._rays[1], world_from_camera[:3, :3].astype(np.float32))
        # cosine between each pixel's ray and its surface normal, used by shading and dropouts
        ray_dot_normal = np.einsum("ij,ij->i", clean.normal.reshape(-1, 3), rays_world)
        color = self._shade(clean, rays_world, ray_dot_normal, world_from_camera[:3, 3].astype(np.float32), intr,
                            sensor, rng)
        cos = np.abs(ray_dot_normal) / self._ray_norm
        depth = self._sensor_depth(clean, cos.reshape(clean.depth.shape), sensor, rng)
        return RGBD(color, depth, clean)

    # ------------------------------------------------------------------ colour
    def _shade(self, clean: Render, rays_world: np.ndarray, ray_dot_normal: np.ndarray, origin: np.ndarray, intr: Intrinsics,
               sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
        # flat (P, .) arrays over all pixels: rooms are closed, so masking would cost more than it saves
        h, w = clean.depth.shape
        hit = (clean.triangle >= 0).reshape(-1)
        points = origin + rays_world * clean.depth.reshape(-1, 1)
        normals = clean.normal.reshape(-1, 3)
        normals = normals * np.where(ray_dot_normal > 0, np.float32(-1.0), np.float32(1.0))[:, None]
        irr = shade(points, normals, self.lighting, self._visibility(points, normals, hit, h, w))
        flat = self._detail.reshape(-1)
        idx1 = np.floor(points * np.float32(1 / 0.011)).astype(np.int32) & 31
        idx2 = np.floor(points * np.float32(1 / 0.043)).astype(np.int32) & 31
        detail = np.take(flat, (idx1[:, 0] << 10) | (idx1[:, 1] << 5) | idx1[:, 2]) * np.float32(0.035)
        detail += np.take(flat, (idx2[:, 1] << 10) | (idx2[:, 2] << 5) | idx2[:, 0]) * np.float32(0.025)
        detail += np.float32(1.0)
        lin = clean.color.reshape(-1, 3).astype(np.float32)
        lin *= irr
        lin *= (detail * (1.0 / 255.0))[:, None]
        # auto-exposure on the mean brightness, then white balance
        n_hit = max(int(np.count_nonzero(hit)), 1)
        mean = float(lin.sum(dtype=np.float64)) / (3 * n_hit)
        gain = sensor.exposure / max(mean, 1e-3) * float(rng.uniform(0.9, 1.1))
        lin *= (np.float32(gain) * np.asarray(sensor.white_balance, dtype=np.float32))
        if sensor.vignetting > 0:
            lin *= self._vignette(intr, sensor.vignetting)[:, None]
        out = np.clip(lin, 0.0, 1.0).reshape(h, w, 3)
        if sensor.gamma != 1.0:
            out **= np.float32(sensor.gamma)
        if sensor.blur_sigma > 0:
            out = ndimage.gaussian_filter(out, (sensor.blur_sigma, sensor.blur_sigma, 0))
        out *= 255.0
        out += rng.standard_normal((h, w, 1), dtype=np.float32) * np.float32(sensor.color_noise)
        out += rng.standard_normal((h, w, 3), dtype=np.float32) * np.float32(sensor.color_noise * 0.5)
        out += 0.5
        return np.clip(out, 0, 255).astype(np.uint8)

    def _visibility(self, points: np.ndarray, normals: np.ndarray, hit: np.ndarray, h: int, w: int,
                    step: int = 4) -> list[np.ndarray]:
        """Per light, (P,) float32 in [0, 1]: soft shadows from shadow rays cast on a grid of
        every `step`-th pixel and interpolated (indoor light is diffuse, edges are soft)."""
        grid = np.zeros((h, w), dtype=bool)
        grid[step // 2::step, step // 2::step] = True
        sel = grid.reshape(-1) & hit
        gh, gw = len(range(step // 2, h, step)), len(range(step // 2, w, step))
        p = points[grid.reshape(-1)]
        n = normals[grid.reshape(-1)]
        origin = p + n * np.float32(0.02)
        out = []
        for light in self.lighting.lights:
            if light.kind == "point":
                direction = light.vector.astype(np.float32) - origin
                blocked = self.mesh.first_hit(origin, direction) < 0.98
            else:
                direction = np.broadcast_to(-light.vector.astype(np.float32) * 30.0, origin.shape)
                blocked = self.mesh.first_hit(origin, direction) < 1.0
            coarse = np.where(blocked & sel[grid.reshape(-1)], np.float32(0.15), np.float32(1.0)).reshape(gh, gw)
            fine = ndimage.zoom(coarse, (h / gh, w / gw), order=1, mode="nearest", grid_mode=True)[:h, :w]
            out.append(fine.reshape(-1).astype(np.float32))
        return out

    def _vignette(self, intr: Intrinsics, strength: float) -> np.ndarray:
        key = (intr.width, intr.height, strength)
        if self._vig is None or self._vig[0] != key:
            yy, xx = np.mgrid[:intr.height, :intr.width].astype(np.float32)
            r2 = ((xx - intr.cx) / (intr.width / 2)) ** 2 + ((yy - intr.cy) / (intr.height / 2)) ** 2
            self._vig = (key, (1.0 - strength * 0.5 * r2).reshape(-1).astype(np.float32))
        return self._vig[1]

    # ------------------------------------------------------------------ depth
    def _projector_shadow(self, z: np.ndarray, hit: np.ndarray, baseline: float) -> np.ndarray:
        """(H, W) bool pixels the IR projector (offset `baseline` to the camera's left) cannot
        light. A pixel at column x and depth z sits at q = x + fx * b / z in the projector's
        image row (approximated with the camera's fx); it is hidden when a pixel to its left
        lands further right there, a one-pass running maximum along each row."""
        h, w = z.shape
        q = np.arange(w, dtype=np.float32)[None, :] + np.float32(self._rays_fx * baseline) / np.where(hit, z, np.float32(100.0))
        seen = np.maximum.accumulate(q, axis=1)
        out = np.zeros((h, w), dtype=bool)
        out[:, 1:] = seen[:, :-1] > q[:, 1:] + 0.5
        return out & hit

    def _sensor_depth(self, clean: Render, cos: np.ndarray, sensor: SensorModel,
                      rng: np.random.Generator) -> np.ndarray:
        h, w = clean.depth.shape
        z = clean.depth
        hit = clean.triangle >= 0
        valid = hit & (z >= sensor.min_range) & (z <= sensor.max_range)
        # depth edges: a neighbour more than max(4 cm, 3 %) away (misses count as far)
        zz = np.where(hit, z, np.float32(100.0))
        thr = np.maximum(np.float32(0.04), np.float32(0.03) * zz)
        dx = np.abs(np.diff(zz, axis=1))
        dy = np.abs(np.diff(zz, axis=0))
        jump = np.zeros((h, w), dtype=bool)
        jump[:, 1:] |= dx > thr[:, 1:]
        jump[:, :-1] |= dx > thr[:, :-1]
        jump[1:, :] |= dy > thr[1:, :]
        jump[:-1, :] |= dy > thr[:-1, :]
        if rng.random() < 0.5:
            jump = ndimage.binary_dilation(jump)
        u = rng.random((h, w), dtype=np.float32)
        drop = jump & (u < sensor.edge_dropout)
        # grazing angles return no signal
        drop |= (cos < 0.12) & (u < sensor.grazing_dropout)
        drop |= rng.random((h, w), dtype=np.float32) < sensor.speckle
        if sensor.dark_dropout > 0:
            dark = clean.color.max(axis=-1) < 25
            drop |= dark & (u < sensor.dark_dropout)
        if sensor.shadow_baseline > 0:
            drop |= self._projector_shadow(zz, hit, sensor.shadow_baseline)
        for _ in range(int(rng.integers(0, sensor.max_holes + 1))):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            ry, rx = rng.uniform(2, 0.06 * h), rng.uniform(2, 0.06 * w)
            y0, y1 = int(max(0, cy - ry)), int(min(h, cy + ry + 1))
            x0, x1 = int(max(0, cx - rx)), int(min(w, cx + rx + 1))
            yy, xx = np.ogrid[y0:y1, x0:x1]
            drop[y0:y1, x0:x1] |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
        valid &= ~drop
        noisy = z + rng.standard_normal((h, w), dtype=np.float32) * sensor.sigma(z).astype(np.float32)
        step = np.float32(sensor.disparity_step)
        disparity = np.maximum(np.round(1.0 / (np.maximum(noisy, 0.05) * step)), 1.0)
        return np.where(valid, 1.0 / (disparity * step), 0.0).astype(np.float32)
