from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.mesh import vertex_normals
from methods.paper.features import mesh_edges, neighbour_lists, normalisation, vertex_features


def test_normalisation_maps_into_unit_cube():
    v = np.array([[0.0, 0.0, 0.0], [4.0, 2.0, 1.0], [1.0, 1.0, 0.5]])
    center, scale = normalisation(v)
    np.testing.assert_allclose(center, [2.0, 1.0, 0.5])
    assert scale == 2.0
    n = (v - center) / scale
    assert n.min() >= -1 and n.max() <= 1 and np.isclose(np.abs(n).max(), 1.0)
    with pytest.raises(ValueError):
        normalisation(np.zeros((0, 3)))


def test_vertex_features_layout():
    v = np.array([[0.0, 0.0, 0.0], [2.0, 2.0, 2.0]])
    nrm = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], np.float32)
    col = np.array([[255, 0, 0], [0, 51, 255]], np.uint8)
    f = vertex_features(v, nrm, col, None, np.array([1.0, 1.0, 1.0]), 1.0)
    assert f.shape == (2, 12) and f.dtype == np.float32
    np.testing.assert_allclose(f[1], [1, 1, 1, 1, 0, 0, 0, 0.2, 1, 0, 0, 0], atol=1e-6)
    with pytest.raises(ValueError):
        vertex_features(v, nrm[:1], col, None, np.zeros(3), 1.0)


def test_neighbour_lists_of_a_tetrahedron_and_padding():
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    nb = neighbour_lists(faces, 5, k=4)
    assert nb.shape == (5, 4) and nb.dtype == np.int32
    for i in range(4):
        assert set(nb[i][nb[i] >= 0]) == set(range(4)) - {i}
        assert nb[i, 3] == -1
    assert np.all(nb[4] == -1)  # isolated vertex


def test_neighbour_lists_truncate_high_valence_evenly():
    # a fan: vertex 0 joined to 1..12
    faces = np.array([[0, i, i + 1] for i in range(1, 12)])
    nb = neighbour_lists(faces, 13, k=4)
    assert np.all(nb[0] >= 0) and len(set(nb[0])) == 4
    assert nb[0].max() - nb[0].min() >= 6  # spread over the ring, not the first four
    edges = mesh_edges(faces, 13)
    assert len(edges) == 2 * (12 + 11)  # 12 spokes and 11 rim edges, both directions


def test_vertex_normals_of_a_box_point_outwards():
    box = trimesh.creation.box(extents=[1, 1, 1])
    n = vertex_normals(box.vertices, box.faces)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.all(np.sum(n * box.vertices, axis=1) > 0)
