"""RGB-D frames of a configuration: shaded colour and Kinect-like depth.

On top of `core.render.MeshRenderer` (exact z-depth, albedo, normals) this adds Lambert +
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
from scipy.special import ndtri

from core.geometry import Intrinsics, pixel_rays
from core.render import MeshRenderer, Render
from scenes.synth.configurations import Lighting, SceneArrays, irradiance, light_terms

# standard normal quantiles of 65536 equally likely bins, for `_normal`
_GAUSS = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)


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
    def random(cls, rng: np.random.Generator) -> SensorModel:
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
    def from_json(cls, d: dict) -> SensorModel:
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


def _normal(rng: np.random.Generator, shape: tuple[int, ...], std: float = 1.0) -> np.ndarray:
    """float32 normal samples of standard deviation `std`, by inverse-CDF lookup of 16-bit
    uniform draws: about a fifth of the cost of `rng.standard_normal`, and the same
    distribution up to a probability resolution of 1/65536 (no tails beyond 4.3 sigma)."""
    return np.take(_GAUSS * np.float32(std), rng.integers(0, 65536, shape, dtype=np.uint16))


def _upsample2(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear 2x upsampling over the last two axes of samples taken at the even pixels
    (a = full[..., ::2, ::2]) back to (..., h, w) float32: even pixels copy their sample, odd
    ones average their two or four neighbours; the last odd row and column repeat."""
    gh, gw = a.shape[-2:]
    out = np.empty(a.shape[:-2] + (2 * gh, 2 * gw), dtype=np.float32)
    even, odd = out[..., 0::2, :], out[..., 1::2, :]
    even[..., 0::2] = a
    mid = even[..., 1:-1:2]
    np.add(a[..., :-1], a[..., 1:], out=mid)
    mid *= np.float32(0.5)
    even[..., -1] = a[..., -1]
    mid = odd[..., :-1, :]
    np.add(even[..., :-1, :], even[..., 1:, :], out=mid)
    mid *= np.float32(0.5)
    odd[..., -1, :] = even[..., -1, :]
    return out[..., :h, :w]


class FrameRenderer:
    """Renders frames of one configuration (its mesh and lighting).

    Per-pixel work runs on contiguous float32 planes (3, H, W) rather than (H, W, 3) pixels:
    numpy loops over the last axis, and a length-3 inner loop costs several times more."""

    def __init__(self, arrays: SceneArrays, lighting: Lighting, detail_seed: int = 0) -> None:
        albedo8 = (np.clip(arrays.albedo, 0, 1) * 255 + 0.5).astype(np.uint8)
        self.mesh = MeshRenderer(arrays.vertices, arrays.faces, albedo8)
        self.lighting = lighting
        # per face, (9, M + 1) uint8 planes: channel c of corner k in row 3 k + c; the last,
        # black face stands for rays that hit nothing
        self._face_color = np.zeros((9, len(self.mesh.faces) + 1), dtype=np.uint8)
        self._face_color[:, :-1] = np.take(albedo8, self.mesh.faces, axis=0).reshape(-1, 9).T
        rng = np.random.default_rng(detail_seed)
        # a small periodic 3D noise volume: world-fixed fine texture at ~1 cm and ~4 cm
        self._detail = (ndimage.gaussian_filter(rng.normal(0, 1, (32, 32, 32)), 0.7, mode="wrap")).astype(np.float32)
        self._detail /= self._detail.std()
        self._camera_cache: tuple[Intrinsics, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        self._vig: tuple[tuple, np.ndarray] | None = None

    def render(self, world_from_camera: np.ndarray, intr: Intrinsics, sensor: SensorModel,
               rng: np.random.Generator) -> RGBD:
        clean, albedo = self._clean(self.mesh.cast(world_from_camera, intr), intr)
        u, v, ray_length = self._camera(intr)
        rot = world_from_camera[:3, :3].astype(np.float32)
        # world-frame ray directions rot @ (u, v, 1) as (3, H, W) planes, z-depth units
        rays = rot[:, 0, None, None] * u + (rot[:, 1, None] * v + rot[:, 2, None])[:, :, None]
        # dot product of each pixel's ray and its surface normal, used by shading and dropouts
        ray_dot_normal = rays[0] * clean.normal[..., 0]
        ray_dot_normal += rays[1] * clean.normal[..., 1]
        ray_dot_normal += rays[2] * clean.normal[..., 2]
        color = self._shade(clean, albedo, rays, ray_dot_normal, world_from_camera[:3, 3].astype(np.float32), intr,
                            sensor, rng)
        cos = np.abs(ray_dot_normal, out=ray_dot_normal)
        cos /= ray_length
        depth = self._sensor_depth(clean, cos, sensor, intr.fx, rng)
        return RGBD(color, depth, clean)

    def _camera(self, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per intrinsics, cached: the camera rays (u, v, 1) of `pixel_rays` as their column
        slopes u (W,) and row slopes v (H,), and their lengths (H, W)."""
        if self._camera_cache is None or self._camera_cache[0] != intr:
            rays = pixel_rays(intr)
            self._camera_cache = (intr, (rays[0, :, 0].copy(), rays[:, 0, 1].copy(), np.linalg.norm(rays, axis=-1)))
        return self._camera_cache[1]

    def _clean(self, raw: dict[str, np.ndarray], intr: Intrinsics) -> tuple[Render, np.ndarray]:
        """The exact render, as `MeshRenderer.render(..., with_vertex=False)` makes it, from a
        raw cast, and its colour as (3, H, W) float32 planes in 0-255 (0 where no hit):
        the planes are what shading needs, and mixing them costs less than in (P, 3)."""
        h, w = intr.height, intr.width
        tri = raw["triangle"]
        hit = tri >= 0
        miss = ~hit
        face = np.where(hit, tri, self._face_color.shape[1] - 1)
        # open3d's primitive_uvs (u, v) weight corners 1 and 2; corner 0 gets 1 - u - v
        u, v = raw["uv"][:, 0].copy(), raw["uv"][:, 1].copy()
        weights = (np.float32(1.0) - u - v, u, v)
        bary = np.empty((len(tri), 3), dtype=np.float32)
        for k in range(3):
            bary[:, k] = weights[k]
        bary[miss] = 0.0
        normal = raw["normal"]
        normal[miss] = 0.0
        albedo = np.empty((3, len(tri)), dtype=np.float32)
        part = np.empty(len(tri), dtype=np.float32)
        corner = np.empty(len(tri), dtype=np.uint8)
        for c in range(3):
            np.take(self._face_color[c], face, out=corner)
            np.multiply(corner, weights[0], out=albedo[c])
            for k in (1, 2):
                np.take(self._face_color[3 * k + c], face, out=corner)
                np.multiply(corner, weights[k], out=part)
                albedo[c] += part
        # a convex mix of 8-bit colours stays within [0, 255], so + 0.5 and truncation round
        color = np.empty((len(tri), 3), dtype=np.uint8)
        for c in range(3):
            np.add(albedo[c], np.float32(0.5), out=color[:, c], casting="unsafe")
        clean = Render(depth=np.where(hit, raw["depth"], np.float32(0.0)).reshape(h, w), color=color.reshape(h, w, 3),
                       triangle=tri.reshape(h, w), normal=normal.reshape(h, w, 3),
                       vertex=np.full((h, w), -1, dtype=np.int64), barycentric=bary.reshape(h, w, 3))
        return clean, albedo.reshape(3, h, w)

    # ------------------------------------------------------------------ colour
    def _shade(self, clean: Render, albedo: np.ndarray, rays: np.ndarray, ray_dot_normal: np.ndarray,
               origin: np.ndarray, intr: Intrinsics, sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 colour. Lighting and shadows are smooth, so they are computed on
        the even pixels and interpolated; albedo and the fine detail stay per pixel. `albedo`
        (0-255) is consumed: the colour is built in place, in 0-255 units."""
        h, w = clean.depth.shape
        hit = clean.triangle[::2, ::2] >= 0
        points = rays[:, ::2, ::2] * clean.depth[::2, ::2]
        points += origin[:, None, None]
        facing = np.where(ray_dot_normal[::2, ::2] > 0, np.float32(-1.0), np.float32(1.0))
        normals = np.moveaxis(clean.normal[::2, ::2], -1, 0) * facing
        irr = self._irradiance(points, normals, hit)
        detail = self._detail_texture(rays, clean.depth, origin)
        # auto-exposure on the mean brightness (of the even pixels: a meter needs no more), then
        # white balance; both scale the coarse irradiance, the vignetting the detail factor
        sample = albedo[:, ::2, ::2] * irr
        sample *= detail[::2, ::2]
        mean = float(sample.sum()) / (3 * 255 * max(int(np.count_nonzero(hit)), 1))
        gain = sensor.exposure / max(mean, 1e-3) * float(rng.uniform(0.9, 1.1))
        irr *= (np.float32(gain) * np.asarray(sensor.white_balance, dtype=np.float32))[:, None, None]
        if sensor.vignetting > 0:
            detail *= self._vignette(intr, sensor.vignetting)
        lin = albedo
        lin *= _upsample2(irr, h, w)
        lin *= detail
        np.minimum(lin, np.float32(255.0), out=lin)  # saturation; nothing is negative
        if sensor.gamma != 1.0:
            # 255 (x / 255)^gamma
            np.power(lin, np.float32(sensor.gamma), out=lin)
            lin *= np.float32(255.0 ** (1.0 - sensor.gamma))
        if sensor.blur_sigma > 0:
            for c in range(3):
                lin[c] = ndimage.gaussian_filter(lin[c], sensor.blur_sigma)
        grey = _normal(rng, (h, w), sensor.color_noise)
        grey += np.float32(0.5)  # rounds in the uint8 conversion
        lin += grey
        lin += _normal(rng, (3, h, w), sensor.color_noise * 0.5)
        out = np.empty((h, w, 3), dtype=np.uint8)
        for c in range(3):
            np.clip(lin[c], 0, 255, out=out[..., c], casting="unsafe")
        return out

    def _irradiance(self, points: np.ndarray, normals: np.ndarray, hit: np.ndarray) -> np.ndarray:
        """(3, h, w) float32 irradiance at points (3, h, w) with normals (3, h, w) facing the
        viewer. Shadows are soft (indoor light is diffuse): shadow rays go out from every
        other sample, only where the light reaches the surface's front, and their
        visibility (blocked: 0.15) is interpolated."""
        gh, gw = hit.shape
        terms = light_terms(points.reshape(3, -1).T, normals.reshape(3, -1).T, self.lighting)
        sub_points = points[:, ::2, ::2].reshape(3, -1).T
        sub_normals = normals[:, ::2, ::2].reshape(3, -1).T
        sub_hit = hit[::2, ::2]
        for light, term in zip(self.lighting.lights, terms, strict=True):
            lit = np.flatnonzero(sub_hit & (term.reshape(gh, gw)[::2, ::2] > 0))
            start = sub_points[lit] + sub_normals[lit] * np.float32(0.02)
            if light.kind == "point":
                blocked = self.mesh.first_hit(start, light.vector.astype(np.float32) - start) < 0.98
            else:
                direction = np.broadcast_to(-light.vector.astype(np.float32) * np.float32(30.0), start.shape)
                blocked = self.mesh.first_hit(start, direction) < 1.0
            visible = np.ones(sub_hit.shape, dtype=np.float32)
            visible.reshape(-1)[lit[blocked]] = 0.15
            term *= _upsample2(visible, gh, gw).reshape(-1)
        return irradiance(self.lighting, terms, gh * gw).T.reshape(3, gh, gw)

    def _detail_texture(self, rays: np.ndarray, depth: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """(H, W) float32 factor 1 + fine world-fixed detail: two octaves (1.1 cm, 4.3 cm
        cells, axes permuted) of the periodic noise volume at each pixel's 3D point."""
        flat = self._detail.reshape(-1)
        out = np.ones(depth.shape, dtype=np.float32)
        offsets = [rays[k] * depth for k in range(3)]  # point - camera centre, per axis
        cell = np.empty(depth.shape, dtype=np.float32)
        part = np.empty(depth.shape, dtype=np.int32)
        for size, axes, weight in ((0.011, (0, 1, 2), 0.035), (0.043, (1, 2, 0), 0.025)):
            index = np.zeros(depth.shape, dtype=np.int32)
            for shift, k in zip((10, 5, 0), axes, strict=True):
                # floor(point / size): a shift of whole 32-cell periods keeps it positive, so truncation floors
                np.multiply(offsets[k], np.float32(1 / size), out=cell)
                np.add(cell, np.float32(origin[k] / size + 32 * 1024), out=part, casting="unsafe")
                part &= 31
                part <<= shift
                index |= part
            out += np.take(flat * np.float32(weight), index, out=cell)
        return out

    def _vignette(self, intr: Intrinsics, strength: float) -> np.ndarray:
        """(H, W) float32 radial fall-off, cached per intrinsics and strength."""
        key = (intr, strength)
        if self._vig is None or self._vig[0] != key:
            yy, xx = np.mgrid[:intr.height, :intr.width].astype(np.float32)
            r2 = ((xx - intr.cx) / (intr.width / 2)) ** 2 + ((yy - intr.cy) / (intr.height / 2)) ** 2
            self._vig = (key, (1.0 - strength * 0.5 * r2).astype(np.float32))
        return self._vig[1]

    # ------------------------------------------------------------------ depth
    def _projector_shadow(self, z: np.ndarray, hit: np.ndarray, fx: float, baseline: float) -> np.ndarray:
        """(H, W) bool pixels the IR projector (offset `baseline` to the camera's left) cannot
        light. A pixel at column x and depth z sits at q = x + fx * b / z in the projector's
        image row (approximated with the camera's fx); it is hidden when a pixel to its left
        lands further right there, a one-pass running maximum along each row."""
        h, w = z.shape
        q = np.float32(fx * baseline) / z
        q += np.arange(w, dtype=np.float32)
        seen = np.maximum.accumulate(q, axis=1)
        out = np.zeros((h, w), dtype=bool)
        np.greater(seen[:, :-1], q[:, 1:] + np.float32(0.5), out=out[:, 1:])
        return out & hit

    def _sensor_depth(self, clean: Render, cos: np.ndarray, sensor: SensorModel, fx: float,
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
            # grow by the 4-neighbourhood (ndimage.binary_dilation's default cross, 10x cheaper)
            grown = jump.copy()
            grown[:, 1:] |= jump[:, :-1]
            grown[:, :-1] |= jump[:, 1:]
            grown[1:, :] |= jump[:-1, :]
            grown[:-1, :] |= jump[1:, :]
            jump = grown
        u = rng.random((h, w), dtype=np.float32)
        drop = jump & (u < sensor.edge_dropout)
        # grazing angles return no signal
        drop |= (cos < 0.12) & (u < sensor.grazing_dropout)
        # speckles: each pixel with chance `speckle` (a binomial count at uniform places)
        drop.reshape(-1)[rng.integers(0, h * w, rng.binomial(h * w, sensor.speckle))] = True
        if sensor.dark_dropout > 0:
            color = clean.color
            dark = np.maximum(np.maximum(color[..., 0], color[..., 1]), color[..., 2]) < 25
            drop |= dark & (u < sensor.dark_dropout)
        if sensor.shadow_baseline > 0:
            drop |= self._projector_shadow(zz, hit, fx, sensor.shadow_baseline)
        for _ in range(int(rng.integers(0, sensor.max_holes + 1))):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            ry, rx = rng.uniform(2, 0.06 * h), rng.uniform(2, 0.06 * w)
            y0, y1 = int(max(0, cy - ry)), int(min(h, cy + ry + 1))
            x0, x1 = int(max(0, cx - rx)), int(min(w, cx + rx + 1))
            yy, xx = np.ogrid[y0:y1, x0:x1]
            drop[y0:y1, x0:x1] |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
        valid &= ~drop
        noisy = _normal(rng, (h, w))
        noisy *= sensor.sigma(z)
        noisy += z
        # quantised in disparity: d = 1 / (step * max(round(1 / (step * z)), 1))
        step = np.float32(sensor.disparity_step)
        np.maximum(noisy, np.float32(0.05), out=noisy)
        noisy *= step
        disparity = np.reciprocal(noisy, out=noisy)
        np.rint(disparity, out=disparity)
        np.maximum(disparity, np.float32(1.0), out=disparity)
        disparity *= step
        depth = np.reciprocal(disparity, out=disparity)
        depth[~valid] = 0.0
        return depth
