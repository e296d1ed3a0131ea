"""Mesh upload reading and validation: formats, textures, colours, limits, semantics."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from service.scene.load import MeshError, load_scene_mesh, parse_dynamic_classes, parse_up, read_mesh


def coloured(mesh: trimesh.Trimesh, rgb=(255, 0, 0)) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = np.tile([*rgb, 255], (len(mesh.vertices), 1))
    return mesh


def export(mesh: trimesh.Trimesh, ftype: str) -> bytes:
    data = mesh.export(file_type=ftype)
    return data if isinstance(data, bytes) else data.encode()


SPHERE = coloured(trimesh.creation.icosphere(subdivisions=2))


@pytest.mark.parametrize("ftype", ["ply", "obj", "glb"])
def test_formats_keep_vertices_in_order(ftype):
    v, f, c = read_mesh(export(SPHERE, ftype), f"m.{ftype}")
    np.testing.assert_allclose(v, SPHERE.vertices, atol=1e-6)
    np.testing.assert_array_equal(f, SPHERE.faces)
    assert v.dtype == np.float32 and f.dtype == np.int32 and c.dtype == np.uint8
    assert (c == [255, 0, 0]).all()


def test_type_sniffed_without_filename():
    v, _, _ = read_mesh(export(SPHERE, "ply"), None)
    assert len(v) == len(SPHERE.vertices)


def test_off_with_colours_and_quads():
    text = b"COFF\n4 1 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n1 1 0 0 0 255 255\n0 1 0 9 9 9 255\n4 0 1 2 3\n"
    v, f, c = read_mesh(text, "m.off")
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert c[1].tolist() == [0, 255, 0]


def test_textured_glb_sampled_to_vertex_colours():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    image = Image.fromarray(np.full((4, 4, 3), [10, 200, 30], np.uint8))
    mesh.visual = trimesh.visual.TextureVisuals(uv=np.full((len(mesh.vertices), 2), 0.5), image=image)
    _, _, c = read_mesh(export(mesh, "glb"), "m.glb")
    assert np.abs(c.astype(int) - [10, 200, 30]).max() <= 2


@pytest.mark.parametrize("data, name, message", [
    (b"", "m.ply", "empty"),
    (b"\x00\x01garbage", "m.bin", "not recognised"),
    (b"ply\nformat ascii 1.0\nelement vertex 2000000\nproperty float x\nend_header\n", "m.ply", "2000000 vertices"),
    (export(trimesh.creation.icosphere(subdivisions=1), "ply"), "m.ply", "no vertex colours"),
    (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "m.off", "out of range"),
    (b"OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n", "m.off", "non-finite"),
    (b"OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "m.off", "no triangle faces"),
    (b"OFF\n3 1 0\n0 0 0\n", "m.off", "truncated"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n", "m.ply", "could not be read|no "),
])
def test_bad_meshes(data, name, message):
    with pytest.raises(MeshError, match=message):
        read_mesh(data, name)


def test_vertex_limit():
    with pytest.raises(MeshError, match="more than the 100 allowed"):
        read_mesh(export(SPHERE, "glb"), "m.glb", max_vertices=100)


def test_semantics_make_movable(room):
    m = load_scene_mesh(room.mesh_ply, "m.ply", room.semantic_ply, "s.ply", "[[200, 30, 30]]", "[0, -2, 0]")
    np.testing.assert_array_equal(m.movable, room.movable)
    np.testing.assert_array_equal(m.semantic_colors, room.semantic)
    np.testing.assert_allclose(m.up, [0, -1, 0])


def test_without_semantics_all_static(room):
    m = load_scene_mesh(room.mesh_ply, "m.ply", dynamic_classes="[[200, 30, 30]]")
    assert not m.movable.any() and not m.semantic_colors.any()
    np.testing.assert_allclose(m.up, [0, 0, 1])


def test_semantic_vertex_count_must_match(room):
    with pytest.raises(MeshError, match="semantic_mesh has"):
        load_scene_mesh(room.mesh_ply, "m.ply", export(SPHERE, "ply"), "s.ply")


@pytest.mark.parametrize("text", ["[[1,2]]", "{", "[[1,2,300]]", "[[1.5,2,3]]", '"red"', "[[true,0,0]]"])
def test_bad_dynamic_classes(text):
    with pytest.raises(MeshError, match="dynamic_classes"):
        parse_dynamic_classes(text)


def test_dynamic_classes_parse():
    assert parse_dynamic_classes("[[1, 2, 3], [4, 5, 6]]").tolist() == [[1, 2, 3], [4, 5, 6]]
    assert parse_dynamic_classes(None).shape == (0, 3)


@pytest.mark.parametrize("text", ["[0,0]", "[0,0,0]", "x", "[1e400,0,0]", '["a",0,0]'])
def test_bad_up(text):
    with pytest.raises(MeshError, match="up"):
        parse_up(text)
