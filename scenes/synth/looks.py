"""How generated rooms look: the generator's own choices of palette, texture families and
light, named, so that a set can be made in another look than the one the models, confidence
fits and tuned constants were made on.

A model or a threshold fitted on one generator's rooms can key on that generator's look
rather than on what rooms have in common; a set in another look measures how much of a figure
survives the change. `classic` is the generator as every other set is made: it draws nothing
from the random generator that the other looks draw, so a classic set comes out as it did before
looks existed. `stark` is another hand: harder, more saturated colours, a share of the surfaces
in texture families `classic` never makes (marble, hexagonal tiles, concrete, wallpaper
motifs), dimmer ambient light, more and stronger lamps of more varied colour.

The look is set for one dataset at a time (`using`); the texture and light draws read it
(`current`).
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator
from contextvars import ContextVar
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from scenes.synth.textures import Texture


@dataclass(frozen=True)
class Look:
    """saturation, contrast, value: each albedo's distance from its own grey, its distance from
    mid-grey, and its level, scaled; swap: the share of the textures of the `swapped` roles
    replaced by one of `families` (the colours kept); ambient: the range of the ambient light's
    level; point_lights: the range of lamps (numpy's integers: high excluded); intensity: the
    range of a lamp's intensity; warmth: the spread of colour temperatures, times classic's."""

    name: str
    saturation: float = 1.0
    contrast: float = 1.0
    value: float = 1.0
    swap: float = 0.0
    families: tuple[str, ...] = ()
    swapped: tuple[str, ...] = ("wall", "floor", "fabric", "paint", "poster", "plastic")
    ambient: tuple[float, float] = (0.25, 0.5)
    point_lights: tuple[int, int] = (1, 3)
    intensity: tuple[float, float] = (0.5, 1.0)
    warmth: float = 1.0

    def restyle(self, texture: Texture, rng: np.random.Generator, role: str) -> Texture:
        """The texture in this look: another family for a `swap` share of the swapped roles,
        its colours graded. Classic (no swap, no grading) returns it as it is and draws
        nothing."""
        if self.swap > 0 and role in self.swapped and rng.random() < self.swap:
            kind = str(rng.choice(self.families))
            params = dict(texture.params)
            params["size"] = float(rng.uniform(*FAMILY_SIZES[kind]))
            texture = replace(texture, kind=kind, params=params)
        if (self.saturation, self.contrast, self.value) != (1.0, 1.0, 1.0):
            texture = replace(texture, colors=self.graded(texture.colors))
        return texture

    def graded(self, colors: np.ndarray) -> np.ndarray:
        """(K, 3) albedo in [0, 1] with this look's saturation, contrast and value."""
        c = np.asarray(colors, np.float32)
        grey = c.mean(axis=-1, keepdims=True)
        c = grey + (c - grey) * self.saturation
        c = 0.5 + (c - 0.5) * self.contrast
        out: np.ndarray = np.clip(c * self.value, 0.0, 1.0).astype(np.float32)
        return out


# the size range (metres) of each family a look may swap in: patterns well above the mesh's
# vertex spacing (a few centimetres), whose colours are what a registered mesh keeps
FAMILY_SIZES = {"marble": (0.3, 0.9), "hexagons": (0.1, 0.25), "concrete": (0.04, 0.1), "motif": (0.15, 0.35)}

LOOKS = {
    "classic": Look("classic"),
    "stark": Look("stark", saturation=1.5, contrast=1.35, value=0.9, swap=0.5,
                  families=("marble", "hexagons", "concrete", "motif"), ambient=(0.08, 0.3), point_lights=(1, 5),
                  intensity=(0.5, 1.6), warmth=2.0),
}

_current: ContextVar[Look] = ContextVar("look", default=LOOKS["classic"])


def current() -> Look:
    """The look of the dataset being made (classic outside `using`)."""
    return _current.get()


@contextlib.contextmanager
def using(name: str) -> Iterator[Look]:
    """Make what runs inside in the look `name`."""
    if name not in LOOKS:
        raise ValueError(f"unknown look {name!r}; looks: {', '.join(LOOKS)}")
    token = _current.set(LOOKS[name])
    try:
        yield LOOKS[name]
    finally:
        _current.reset(token)
