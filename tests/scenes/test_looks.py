"""scenes.synth.looks: classic is the generator as it was (no draw more), another look swaps in
its own texture families, grades the colours and lights the rooms otherwise, and a dataset
folder holds one look."""
from __future__ import annotations

import json

import numpy as np
import pytest

from scenes.synth import looks, textures
from scenes.synth.configurations import random_lighting
from scenes.synth.rooms import generate_layout
from scenes.synth.writer import write_dataset

ROLES = ("wall", "floor", "ceiling", "wood", "fabric", "paint", "poster", "cardboard", "metal", "plastic")


def test_classic_draws_what_the_generator_always_drew():
    for i, role in enumerate(ROLES):
        a, b = np.random.default_rng(i), np.random.default_rng(i)
        with looks.using("classic"):
            made = textures.random_texture(a, role)
        plain = textures._classic_texture(b, role)
        assert made.kind == plain.kind and made.params == plain.params and made.seed == plain.seed
        assert np.array_equal(made.colors, plain.colors)
        assert a.random() == b.random()     # the same number of draws


def test_stark_swaps_in_its_own_families_that_render_as_textures():
    rng = np.random.default_rng(0)
    with looks.using("stark"):
        walls = [textures.random_texture(rng, "wall") for _ in range(200)]
        metals = [textures.random_texture(rng, "metal") for _ in range(20)]
    own = [t for t in walls if t.kind in looks.LOOKS["stark"].families]
    assert 0.35 < len(own) / len(walls) < 0.65
    assert {t.kind for t in own} == set(looks.LOOKS["stark"].families)
    assert all(t.kind in ("plain",) for t in metals)     # a role it does not swap keeps its family
    u, v = np.meshgrid(np.linspace(0, 1.5, 120), np.linspace(0, 1.5, 120))
    uv = np.column_stack([u.ravel(), v.ravel()])
    for kind in looks.LOOKS["stark"].families:
        t = next(t for t in own if t.kind == kind)
        albedo = t(uv)
        assert albedo.shape == (len(uv), 3) and np.isfinite(albedo).all()
        assert albedo.min() >= 0 and albedo.max() <= 1
        assert albedo.mean(axis=1).std() > 0.02, kind      # a pattern, not a flat colour


def test_stark_grades_colours_away_from_grey():
    look = looks.LOOKS["stark"]
    c = np.array([[0.6, 0.4, 0.4], [0.5, 0.5, 0.5]], np.float32)
    out = look.graded(c)
    assert np.ptp(out[0]) > np.ptp(c[0]) * 1.5          # more saturated, more contrast
    assert np.ptp(out[1]) < 1e-6                         # a grey stays grey
    assert np.array_equal(looks.LOOKS["classic"].graded(c), c)


def test_stark_lights_rooms_otherwise():
    layout = generate_layout(np.random.default_rng([3, 1]))
    counts = {}
    for name in ("classic", "stark"):
        with looks.using(name):
            lit = [random_lighting(np.random.default_rng(s), layout) for s in range(40)]
        counts[name] = max(sum(light.kind == "point" for light in x.lights) for x in lit)
        lo, hi = looks.LOOKS[name].ambient
        # the ambient level times a colour temperature within [0.6, 1.2]
        assert all(0.6 * lo - 1e-6 <= x.ambient.max() and x.ambient.min() <= 1.2 * hi + 1e-6 for x in lit)
    assert counts["classic"] <= 2 < counts["stark"]
    assert looks.current() is looks.LOOKS["classic"]      # `using` restores the look it found
    with pytest.raises(ValueError, match="unknown look"), looks.using("baroque"):
        pass


@pytest.mark.slow
def test_a_dataset_folder_holds_one_look(tmp_path):
    stark = write_dataset(str(tmp_path / "stark"), 1, 2, 2, 5, 160, 120, held_out=0, log=lambda _s: None,
                          look="stark")
    assert stark["look"] == "stark"
    assert json.loads((tmp_path / "stark" / "manifest.json").read_text())["look"] == "stark"
    with pytest.raises(ValueError, match="look 'stark'"):
        write_dataset(str(tmp_path / "stark"), 1, 2, 2, 5, 160, 120, held_out=0, log=lambda _s: None)
    write_dataset(str(tmp_path / "classic"), 1, 2, 2, 5, 160, 120, held_out=0, log=lambda _s: None)
    name = "seq01/seq01_02/frame-000001.color.png"
    assert (tmp_path / "stark" / name).read_bytes() != (tmp_path / "classic" / name).read_bytes()
