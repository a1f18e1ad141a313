"""The probes' fine contact surface (dual_model_sim.contact_surface): split triangles, ids by place."""

from __future__ import annotations

import numpy as np
import pytest

from dual_model_sim.contact_surface import ContactSurface

# two triangles sharing the edge 1-2 (a unit square's halves), each vertex with its own bones
VERTICES = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0], [4.0, 4.0, 0.0]]) * 1e-3
FACES = np.array([[0, 1, 2], [1, 3, 2]])
BONES = np.array([[0, 1], [1, 2], [3, 0], [2, 3]])
WEIGHTS = np.array([[0.75, 0.25], [0.5, 0.5], [1.0, 0.0], [0.6, 0.4]])


def surface() -> ContactSurface:
    return ContactSurface(VERTICES, FACES, BONES, WEIGHTS)


def test_a_coarse_triangle_is_split_to_the_spacing_and_keeps_its_orientation():
    ids, faces = surface().patch(np.array([0]), 1e-3)  # longest edge 5.66 mm -> n = 6
    assert faces.shape == (36, 3) and ids.size == 28  # n^2 triangles, (n+1)(n+2)/2 points
    assert np.array_equal(ids, np.unique(faces))
    points, _, _ = surface().samples(ids, 2)
    where = {int(i): p for i, p in zip(ids, points)}
    normals = [np.cross(where[b] - where[a], where[c] - where[a]) for a, b, c in faces]
    assert all(n[2] > 0 for n in normals)  # as the parent (0, 1, 2): +z
    area = sum(0.5 * np.linalg.norm(n) for n in normals)
    assert area == pytest.approx(8e-6)  # they tile it


def test_a_fine_triangle_is_left_as_it_is():
    ids, faces = surface().patch(np.array([0, 1]), 10e-3)
    assert np.array_equal(ids, [0, 1, 2, 3]) and np.array_equal(faces, FACES)


def test_points_on_a_shared_edge_have_one_id_from_either_side_and_across_splits():
    s = surface()
    left, _ = s.patch(np.array([0]), 1e-3)
    right, _ = s.patch(np.array([1]), 1e-3)
    shared = np.intersect1d(left, right)
    assert shared.size == 7  # the edge 1-2's n + 1 points, corners included
    coarse, _ = s.patch(np.array([1]), 3e-3)  # n = 2: its midpoint is the n = 6 split's 3/6
    assert np.intersect1d(coarse, left).size == 3
    points, _, _ = s.samples(shared, 2)
    assert np.allclose(points[:, 0] + points[:, 1], 4e-3)  # on the edge x + y = 4 mm


def test_a_point_is_skinned_by_its_corners_blended_bones():
    s = surface()
    points, bones, weights = s.samples(np.arange(4), 4)
    for v in range(4):  # a vertex keeps its own weights
        mine = {int(b): w for b, w in zip(bones[v], weights[v]) if w > 0}
        assert mine == {int(b): pytest.approx(w) for b, w in zip(BONES[v], WEIGHTS[v]) if w > 0}
    ids, _ = s.patch(np.array([0]), 1e-3)
    points, bones, weights = s.samples(ids, 4)
    assert np.allclose(weights.sum(axis=1), 1.0)
    centre = int(ids[np.argmin(np.linalg.norm(points - VERTICES[[0, 1, 2]].mean(axis=0), axis=1))])
    point, bone, weight = (a[0] for a in s.samples(np.array([centre]), 4))
    corners = np.vstack([VERTICES[[0, 1, 2], :2].T, np.ones(3)])
    bary = np.linalg.solve(corners, [point[0], point[1], 1.0])
    assert np.allclose(bary, 1 / 3)  # the split by 6 has the centroid
    expected = {}
    for corner, b in zip(FACES[0], bary):
        for j, w in zip(BONES[corner], WEIGHTS[corner]):
            expected[int(j)] = expected.get(int(j), 0.0) + b * w
    got = {int(j): w for j, w in zip(bone, weight) if w > 0}
    assert got == {j: pytest.approx(w) for j, w in expected.items() if w > 0}


def test_nothing_to_sample_gives_empty_arrays():
    ids, faces = surface().patch(np.zeros(0, dtype=np.int64), 1e-3)
    points, bones, weights = surface().samples(ids, 8)
    assert ids.shape == (0,) and faces.shape == (0, 3)
    assert points.shape == (0, 3) and bones.shape == (0, 8) and weights.shape == (0, 8)
