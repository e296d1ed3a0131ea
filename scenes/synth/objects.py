"""Furniture and clutter: procedural builders for static and movable object classes.

Each builder returns an `ObjectModel` in its own frame: origin at the centre of the footprint
on the floor, z up, front towards +y (the back, at -y, goes against a wall). Shapes and
proportions are drawn at random per instance so that no two chairs are alike.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.synth.primitives import Part, box, ellipsoid, frustum, merge
from scenes.synth.textures import Texture, random_color, random_texture

# name -> (semantic colour, movable). Colours are distinct so that a semantic mesh can be
# decoded back into classes; the movable ones are listed in each scene file.
CLASSES: dict[str, tuple[tuple[int, int, int], bool]] = {
    "floor": ((152, 223, 138), False),
    "wall": ((174, 199, 232), False),
    "ceiling": ((78, 71, 183), False),
    "door": ((214, 39, 40), False),
    "window": ((197, 176, 213), False),
    "poster": ((23, 190, 207), False),
    "rug": ((255, 127, 14), False),
    "cabinet": ((31, 119, 180), False),
    "wardrobe": ((140, 86, 75), False),
    "table": ((255, 152, 150), False),
    "desk": ((247, 182, 210), False),
    "shelf": ((148, 103, 189), False),
    "bed": ((255, 187, 120), False),
    "sofa": ((44, 160, 44), False),
    "sideboard": ((196, 156, 148), False),
    "chair": ((188, 189, 34), True),
    "stool": ((219, 219, 141), True),
    "box": ((227, 119, 194), True),
    "bin": ((112, 128, 144), True),
    "bag": ((82, 84, 163), True),
    "lamp": ((250, 250, 110), True),
    "plant": ((57, 59, 121), True),
    "suitcase": ((158, 218, 229), True),
    "cushion": ((173, 73, 74), True),
}
STATIC_FURNITURE = ("cabinet", "wardrobe", "table", "desk", "shelf", "bed", "sofa", "sideboard")
MOVABLE = tuple(k for k, (_, m) in CLASSES.items() if m)
# Small movables that may sit on top of furniture instead of the floor.
SMALL_MOVABLE = ("box", "bag", "cushion", "plant", "bin")


def class_color(name: str) -> np.ndarray:
    return np.array(CLASSES[name][0], dtype=np.uint8)


def dynamic_colors() -> np.ndarray:
    """(K, 3) uint8 semantic colours of the movable classes."""
    return np.array([c for c, m in CLASSES.values() if m], dtype=np.uint8)


@dataclass
class ObjectModel:
    """One object instance in its own frame. `part` holds vertices (N, 3), faces, albedo;
    half_extent (2,) of the footprint along local x and y; height; top: z of a flat top a
    small object can stand on (None if there is none)."""

    cls: str
    part: Part
    half_extent: np.ndarray
    height: float
    top: float | None = None

    @property
    def movable(self) -> bool:
        return CLASSES[self.cls][1]


def _tex(parts: list[Part], texture: Texture) -> list[Part]:
    return [p.textured(texture) for p in parts]


def _legs(hx: float, hy: float, z_top: float, s: float, texture: Texture,
          inset: float, thick: float, round_legs: bool) -> list[Part]:
    out: list[Part] = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (hx - inset), sy * (hy - inset)
            if round_legs:
                out += frustum(np.array([cx, cy]), thick / 2, thick / 2, 0.0, z_top, s, caps=(False, False))
            else:
                out += box(np.array([cx - thick / 2, cy - thick / 2, 0.0]),
                           np.array([cx + thick / 2, cy + thick / 2, z_top]), s, skip=("-z", "+z"))
    return _tex(out, texture)


def build(cls: str, rng: np.random.Generator, s: float) -> ObjectModel:
    """A random instance of class `cls` tessellated at edge length `s` metres."""
    return _BUILDERS[cls](rng, s)


def _cabinet(rng, s, tall=False, cls="cabinet"):
    w = rng.uniform(0.8, 1.6) if tall else rng.uniform(0.4, 1.2)
    d = rng.uniform(0.5, 0.65) if tall else rng.uniform(0.35, 0.6)
    h = rng.uniform(1.8, 2.2) if tall else rng.uniform(0.6, 1.2)
    body = random_texture(rng, "wood" if rng.random() < 0.6 else "paint")
    parts = _tex(box(np.array([-w / 2, -d / 2, 0]), np.array([w / 2, d / 2, h]), s, skip=("-z",)), body)
    n_doors = max(1, int(round(w / rng.uniform(0.35, 0.6))))
    handle = random_texture(rng, "metal")
    for k in range(n_doors):
        x = -w / 2 + (k + 0.5) * w / n_doors + (0.35 if k % 2 == 0 else -0.35) * w / n_doors
        parts += _tex(box(np.array([x - 0.012, d / 2, h * 0.45]), np.array([x + 0.012, d / 2 + 0.025, h * 0.45 + 0.12]),
                          s, skip=("-y",)), handle)
    return ObjectModel(cls, merge(parts), np.array([w / 2, d / 2 + 0.025]), h, top=None if tall else h)


def _wardrobe(rng, s):
    return _cabinet(rng, s, tall=True, cls="wardrobe")


def _sideboard(rng, s):
    w, d, h = rng.uniform(1.2, 2.0), rng.uniform(0.4, 0.5), rng.uniform(0.7, 0.9)
    leg_h = rng.uniform(0.08, 0.2)
    body = random_texture(rng, "wood" if rng.random() < 0.5 else "paint")
    legs = _legs(w / 2, d / 2, leg_h, s, random_texture(rng, "metal"), 0.05, 0.03, rng.random() < 0.5)
    parts = legs + _tex(box(np.array([-w / 2, -d / 2, leg_h]), np.array([w / 2, d / 2, h]), s), body)
    return ObjectModel("sideboard", merge(parts), np.array([w / 2, d / 2]), h, top=h)


def _table(rng, s, cls="table"):
    w = rng.uniform(0.8, 1.8) if cls == "table" else rng.uniform(1.0, 1.6)
    d = rng.uniform(0.6, 1.0) if cls == "table" else rng.uniform(0.55, 0.8)
    h, t = rng.uniform(0.7, 0.78), rng.uniform(0.025, 0.05)
    top_tex = random_texture(rng, "wood" if rng.random() < 0.7 else "paint")
    leg_tex = top_tex if rng.random() < 0.5 else random_texture(rng, "metal")
    parts = _tex(box(np.array([-w / 2, -d / 2, h - t]), np.array([w / 2, d / 2, h]), s), top_tex)
    parts += _legs(w / 2, d / 2, h - t, s, leg_tex, rng.uniform(0.03, 0.08), rng.uniform(0.035, 0.07),
                   rng.random() < 0.4)
    if cls == "desk" and rng.random() < 0.8:
        dw = rng.uniform(0.35, 0.5)
        x0 = w / 2 - dw - 0.02 if rng.random() < 0.5 else -w / 2 + 0.02
        parts += _tex(box(np.array([x0, -d / 2 + 0.03, 0.0]), np.array([x0 + dw, d / 2 - 0.03, h - t]), s,
                          skip=("-z", "+z")), random_texture(rng, "paint"))
    return ObjectModel(cls, merge(parts), np.array([w / 2, d / 2]), h, top=h)


def _desk(rng, s):
    return _table(rng, s, cls="desk")


def _shelf(rng, s):
    w, d, h = rng.uniform(0.6, 1.4), rng.uniform(0.25, 0.4), rng.uniform(1.0, 2.0)
    t = rng.uniform(0.018, 0.03)
    tex = random_texture(rng, "wood" if rng.random() < 0.7 else "paint")
    parts = []
    parts += box(np.array([-w / 2, -d / 2, 0]), np.array([-w / 2 + t, d / 2, h]), s, skip=("-z",))
    parts += box(np.array([w / 2 - t, -d / 2, 0]), np.array([w / 2, d / 2, h]), s, skip=("-z",))
    parts += box(np.array([-w / 2 + t, -d / 2, 0]), np.array([w / 2 - t, -d / 2 + t, h]), s, skip=("-z",))
    n_boards = int(rng.integers(3, 6))
    zs = np.linspace(0.05, h - t, n_boards)
    for z in zs:
        parts += box(np.array([-w / 2 + t, -d / 2 + t, z]), np.array([w / 2 - t, d / 2, z + t]), s)
    parts = _tex(parts, tex)
    # books and small items fill some of the boards (part of the shelf: static)
    for z0, z1 in zip(zs[:-1], zs[1:], strict=True):
        x = -w / 2 + t + 0.01
        while x < w / 2 - t - 0.05 and rng.random() < 0.93:
            bw = rng.uniform(0.02, 0.06)
            bh = min(rng.uniform(0.15, 0.3), z1 - z0 - t - 0.02)
            if rng.random() < 0.25 or bh < 0.05:
                x += rng.uniform(0.05, 0.2)
                continue
            bd = rng.uniform(0.6, 0.95) * (d - t)
            col = random_color(rng, (0.2, 0.9), (0.15, 0.9))
            parts += [p.tinted(col) for p in box(np.array([x, d / 2 - bd, z0 + t]),
                                                 np.array([min(x + bw, w / 2 - t), d / 2 - 0.005, z0 + t + bh]), s,
                                                 skip=("-z",))]
            x += bw + 0.002
    return ObjectModel("shelf", merge(parts), np.array([w / 2, d / 2]), h, top=h)


def _bed(rng, s):
    w, length = rng.uniform(0.9, 1.8), rng.uniform(1.9, 2.1)
    fh, mh = rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.25)
    frame = random_texture(rng, "wood")
    sheet = random_texture(rng, "fabric")
    parts = _tex(box(np.array([-w / 2, -length / 2, 0]), np.array([w / 2, length / 2, fh]), s, skip=("-z",)), frame)
    parts += _tex(box(np.array([-w / 2 + 0.02, -length / 2 + 0.02, fh]),
                      np.array([w / 2 - 0.02, length / 2 - 0.02, fh + mh]), s, skip=("-z",)), sheet)
    hb = rng.uniform(0.8, 1.2)
    parts += _tex(box(np.array([-w / 2, -length / 2 - 0.06, 0]), np.array([w / 2, -length / 2, hb]), s,
                      skip=("-z",)), frame)
    pillow = random_texture(rng, "fabric")
    n_p = 1 if w < 1.2 else 2
    for k in range(n_p):
        cx = -w / 2 + (k + 0.5) * w / n_p
        parts.append(ellipsoid(np.array([cx, -length / 2 + 0.25, fh + mh + 0.05]),
                               np.array([w / n_p * 0.38, 0.17, 0.07]), s, rng, 0.05).textured(pillow))
    return ObjectModel("bed", merge(parts), np.array([w / 2, length / 2 + 0.06]), hb, top=fh + mh)


def _sofa(rng, s):
    w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
    sh, bh, aw = rng.uniform(0.38, 0.48), rng.uniform(0.75, 0.95), rng.uniform(0.12, 0.25)
    tex = random_texture(rng, "fabric")
    parts = box(np.array([-w / 2, -d / 2, 0.0]), np.array([w / 2, d / 2, sh]), s, skip=("-z",))
    parts += box(np.array([-w / 2, -d / 2, sh]), np.array([w / 2, -d / 2 + 0.22, bh]), s)
    for sx in (-1, 1):
        x0, x1 = (w / 2 - aw, w / 2) if sx > 0 else (-w / 2, -w / 2 + aw)
        parts += box(np.array([x0, -d / 2 + 0.22, sh]), np.array([x1, d / 2, sh + rng.uniform(0.15, 0.25)]), s)
    return ObjectModel("sofa", merge(_tex(parts, tex)), np.array([w / 2, d / 2]), bh, top=sh)


def _chair(rng, s):
    w = rng.uniform(0.4, 0.55)
    sh, bh = rng.uniform(0.42, 0.5), rng.uniform(0.35, 0.5)
    tex = random_texture(rng, "wood" if rng.random() < 0.5 else "plastic")
    seat = random_texture(rng, "fabric") if rng.random() < 0.5 else tex
    t = rng.uniform(0.03, 0.06)
    parts = _tex(box(np.array([-w / 2, -w / 2, sh - t]), np.array([w / 2, w / 2, sh]), s), seat)
    parts += _legs(w / 2, w / 2, sh - t, s, tex, 0.03, rng.uniform(0.025, 0.045), rng.random() < 0.5)
    parts += _tex(box(np.array([-w / 2, -w / 2, sh]), np.array([w / 2, -w / 2 + 0.035, sh + bh]), s), tex)
    return ObjectModel("chair", merge(parts), np.array([w / 2, w / 2]), sh + bh)


def _stool(rng, s):
    r, h = rng.uniform(0.15, 0.22), rng.uniform(0.45, 0.75)
    tex = random_texture(rng, "wood" if rng.random() < 0.5 else "plastic")
    parts = _tex(frustum(np.zeros(2), r, r, h - 0.04, h, s), tex)
    parts += _legs(r * 0.7, r * 0.7, h - 0.04, s, random_texture(rng, "metal"), 0.0, 0.03, True)
    return ObjectModel("stool", merge(parts), np.array([r, r]), h, top=h)


def _box(rng, s):
    w, d, h = rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.5), rng.uniform(0.15, 0.5)
    tex = random_texture(rng, "cardboard" if rng.random() < 0.7 else "plastic")
    parts = _tex(box(np.array([-w / 2, -d / 2, 0]), np.array([w / 2, d / 2, h]), s, skip=("-z",)), tex)
    tape = np.array([0.8, 0.75, 0.6]) if rng.random() < 0.5 else random_color(rng)
    parts += [p.tinted(tape) for p in box(np.array([-0.03, -d / 2 - 0.003, h - 0.001]),
                                          np.array([0.03, d / 2 + 0.003, h + 0.003]), s, skip=("-z",))]
    return ObjectModel("box", merge(parts), np.array([w / 2, d / 2]), h, top=h)


def _bin(rng, s):
    r0, h = rng.uniform(0.12, 0.2), rng.uniform(0.3, 0.6)
    r1 = r0 * rng.uniform(1.0, 1.25)
    tex = random_texture(rng, "plastic" if rng.random() < 0.6 else "metal")
    parts = _tex(frustum(np.zeros(2), r0, r1, 0.0, h, s, caps=(False, True)), tex)
    return ObjectModel("bin", merge(parts), np.array([r1, r1]), h)


def _bag(rng, s):
    w, d, h = rng.uniform(0.3, 0.55), rng.uniform(0.15, 0.3), rng.uniform(0.25, 0.45)
    tex = random_texture(rng, "fabric")
    parts = [ellipsoid(np.array([0, 0, h / 2]), np.array([w / 2, d / 2, h / 2]), s, rng, 0.08).textured(tex)]
    parts += _tex(frustum(np.array([0.0, 0.0]), 0.01, 0.01, h * 0.9, h * 1.15, s, caps=(False, True)), tex)
    return ObjectModel("bag", merge(parts), np.array([w / 2, d / 2]), h * 1.15)


def _lamp(rng, s):
    h = rng.uniform(1.2, 1.8)
    metal = random_texture(rng, "metal")
    shade = random_texture(rng, "fabric" if rng.random() < 0.6 else "paint")
    rb, rs = rng.uniform(0.12, 0.2), rng.uniform(0.15, 0.25)
    parts = _tex(frustum(np.zeros(2), rb, rb * 0.9, 0.0, 0.03, s, caps=(False, True)), metal)
    parts += _tex(frustum(np.zeros(2), 0.015, 0.015, 0.03, h - 0.2, s, caps=(False, False)), metal)
    parts += _tex(frustum(np.zeros(2), rs, rs * rng.uniform(0.5, 0.8), h - 0.3, h, s, caps=(False, False)), shade)
    return ObjectModel("lamp", merge(parts), np.array([max(rb, rs), max(rb, rs)]), h)


def _plant(rng, s):
    r, h = rng.uniform(0.1, 0.2), rng.uniform(0.15, 0.35)
    pot = random_texture(rng, "plastic")
    parts = _tex(frustum(np.zeros(2), r * 0.8, r, 0.0, h, s, caps=(False, True)), pot)
    fr = r * rng.uniform(1.3, 2.2)
    leaves = Texture("fabric", np.stack([np.array([0.15, 0.45, 0.15]) * rng.uniform(0.6, 1.2),
                                         np.array([0.1, 0.25, 0.08])]), {"size": 0.05}, int(rng.integers(1 << 30)))
    parts.append(ellipsoid(np.array([0, 0, h + fr * 0.8]), np.array([fr, fr, fr * rng.uniform(0.8, 1.5)]), s,
                           rng, 0.2).textured(leaves))
    return ObjectModel("plant", merge(parts), np.array([fr, fr]), h + 2 * fr)


def _suitcase(rng, s):
    w, d, h = rng.uniform(0.35, 0.5), rng.uniform(0.2, 0.3), rng.uniform(0.5, 0.75)
    tex = random_texture(rng, "plastic")
    parts = _tex(box(np.array([-w / 2, -d / 2, 0.0]), np.array([w / 2, d / 2, h]), s, skip=("-z",)), tex)
    parts += _tex(box(np.array([-0.1, -0.02, h]), np.array([0.1, 0.02, h + 0.04]), s, skip=("-z",)),
                  random_texture(rng, "metal"))
    return ObjectModel("suitcase", merge(parts), np.array([w / 2, d / 2]), h + 0.04)


def _cushion(rng, s):
    w, h = rng.uniform(0.3, 0.5), rng.uniform(0.1, 0.16)
    tex = random_texture(rng, "fabric")
    part = ellipsoid(np.array([0, 0, h / 2]), np.array([w / 2, w / 2, h / 2]), s, rng, 0.05).textured(tex)
    return ObjectModel("cushion", part, np.array([w / 2, w / 2]), h)


_BUILDERS = {
    "cabinet": _cabinet, "wardrobe": _wardrobe, "sideboard": _sideboard, "table": _table, "desk": _desk,
    "shelf": _shelf, "bed": _bed, "sofa": _sofa, "chair": _chair, "stool": _stool, "box": _box, "bin": _bin,
    "bag": _bag, "lamp": _lamp, "plant": _plant, "suitcase": _suitcase, "cushion": _cushion,
}
