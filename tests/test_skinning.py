"""Linear blend skinning: exact rest pose, rigid motions, kernels against naive_sim."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import naive_sim
from dual_model_sim import kernels
from dual_model_sim.skinning import Skinner
from sim_models import small_model


@pytest.fixture(scope="module")
def model():
    return small_model(0)


def _identity(n: int) -> np.ndarray:
    q = np.zeros((n, 4))
    q[:, 3] = 1.0
    return q


def _random_pose(model, rng, *, angle=0.3, shift=2e-3):
    n = model.n_particles
    q = Rotation.from_rotvec(rng.normal(scale=angle, size=(n, 3))).as_quat()
    x = model.particles + rng.normal(scale=shift, size=(n, 3))
    return x, q


def test_identity_pose_returns_rest_mesh_exactly(model):
    skinner = Skinner(model, k=8)
    vertices, normals = skinner.skin(model.particles, _identity(model.n_particles))
    assert vertices.dtype == np.float32 and normals.dtype == np.float32
    np.testing.assert_array_equal(vertices, model.vertices.astype(np.float32))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)


def test_rigid_motion_moves_mesh_and_normals_rigidly(model, rng):
    rot = Rotation.from_rotvec([0.4, -0.9, 0.3])
    t = np.array([0.01, -0.02, 0.03])
    skinner = Skinner(model)
    rest_vertices, rest_normals = skinner.skin(model.particles, _identity(model.n_particles))
    q = np.tile(rot.as_quat(), (model.n_particles, 1))
    vertices, normals = skinner.skin(rot.apply(model.particles) + t, q)
    np.testing.assert_allclose(vertices, rot.apply(model.vertices) + t, atol=1e-7)
    np.testing.assert_allclose(normals, rot.apply(rest_normals), atol=1e-5)


def test_skinned_normals_exact_at_rest_and_rigid_close_under_bending(model, rng):
    mesh = Skinner(model)
    skinned = Skinner(model, normals="skinned")
    n = model.n_particles
    rest_v, rest_n = mesh.skin(model.particles, _identity(n))
    v, nrm = skinned.skin(model.particles, _identity(n))
    np.testing.assert_array_equal(v, rest_v)
    np.testing.assert_allclose(nrm, rest_n, atol=3e-7)  # renormalised in float32
    rot = Rotation.from_rotvec([0.2, 0.5, -0.4])
    q = np.tile(rot.as_quat(), (n, 1))
    v, nrm = skinned.skin(rot.apply(model.particles), q)
    np.testing.assert_allclose(nrm, rot.apply(rest_n), atol=1e-5)
    # the kernel against the naive formula on a random pose
    x, q = _random_pose(model, rng, angle=0.1, shift=2e-4)
    v, nrm = skinned.skin(x, q)
    rot_j = naive_sim.quats_to_matrices(q)
    expected = np.zeros((model.n_vertices, 3))
    for vert in range(model.n_vertices):
        for s in range(skinned.counts[vert]):
            j = skinned.indices[vert, s]
            expected[vert] += skinned.weights[vert, s] * rot_j[j] @ rest_n[vert]
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(nrm, expected, atol=1e-5)
    np.testing.assert_array_equal(v, mesh.skin(x, q)[0])


def test_normals_point_outward_on_average(model):
    vertices, normals = Skinner(model).skin(model.particles, _identity(model.n_particles))
    outward = np.einsum("ij,ij->i", normals, vertices - vertices.mean(axis=0))
    assert np.mean(outward > 0) > 0.9


def test_top_k_matches_naive(model):
    for k in (1, 3, 8):
        idx = np.zeros((model.n_vertices, k), dtype=np.int32)
        w = np.zeros((model.n_vertices, k), dtype=np.float32)
        count = np.zeros(model.n_vertices, dtype=np.int32)
        bad = kernels._top_k_weights(model.weights_indptr, model.weights_indices, model.weights_data,
                                     k, idx, w, count)
        assert bad == -1
        ref_idx, ref_w, ref_count = naive_sim.top_k_weights(
            model.weights_indptr, model.weights_indices, model.weights_data, k)
        np.testing.assert_array_equal(count, ref_count)
        np.testing.assert_array_equal(idx, ref_idx)
        np.testing.assert_allclose(w, ref_w, rtol=1e-6)
        np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)


def test_skin_kernels_match_naive(model, rng):
    skinner = Skinner(model, k=4)
    x, q = _random_pose(model, rng)
    bones = np.empty((model.n_particles, 3, 4), dtype=np.float32)
    kernels._bone_transforms(x, q, model.particles, bones)
    np.testing.assert_allclose(bones, naive_sim.bone_transforms(x, q, model.particles), atol=1e-7)
    vertices, normals = skinner.skin(x, q)
    reference = naive_sim.skin_vertices(model.vertices, skinner.indices, skinner.weights,
                                        skinner.counts, x, q, model.particles)
    np.testing.assert_allclose(vertices, reference, atol=2e-7)
    face = naive_sim.face_normals(vertices, model.faces)
    ref_normals = naive_sim.vertex_normals(face, model.faces, model.n_vertices)
    np.testing.assert_allclose(normals, ref_normals, atol=1e-5)
    # a vertex used by no face gets a zero normal
    lonely = np.zeros((4, 3), np.float32)
    lonely[:3] = np.eye(3, dtype=np.float32)
    out = np.empty((4, 3), np.float32)
    kernels._vertex_normals(lonely, np.array([[0, 1, 2]], np.int32), out)
    np.testing.assert_allclose(out[:3], np.tile(np.float32(1 / np.sqrt(3)), (3, 3)), rtol=1e-6)
    np.testing.assert_array_equal(out[3], 0.0)


def test_rigid_fans_are_the_vertices_whose_faces_all_follow_one_bone(model):
    skinner = Skinner(model, k=8)
    faces = model.faces
    single = skinner.counts == 1
    bone = skinner.indices[:, 0]
    for v in range(0, model.n_vertices, 7):
        around = faces[(faces == v).any(axis=1)]
        expected = (around.shape[0] > 0 and bool(single[around].all())
                    and bool((bone[around] == bone[v]).all()))
        assert (v in set(skinner._rigid_vertices.tolist())) == expected
    # the open faces are exactly those with a corner outside the rigid fans
    rigid = np.zeros(model.n_vertices, bool)
    rigid[skinner._rigid_vertices] = True
    assert skinner._open_faces.shape[0] == int((~rigid[faces].all(axis=1)).sum())
    np.testing.assert_array_equal(skinner._rigid_bone, bone[skinner._rigid_vertices])


@pytest.mark.parametrize("bones_used", ["weights", "two", "one"])
def test_mesh_normals_kernel_matches_naive(model, rng, bones_used):
    """Rigid-fan normals (rest normal turned) equal the face sums of the deformed mesh."""
    n = model.n_vertices
    if bones_used == "weights":
        weighted = model
    else:  # every vertex on one bone: left/right halves, or all on one (rigid fans appear)
        left = model.vertices[:, 0] < np.median(model.vertices[:, 0])
        bone = np.where(left, 0, model.n_particles - 1) if bones_used == "two" else np.zeros(n, int)
        weighted = model.replace(weights_indptr=np.arange(n + 1), weights_indices=bone,
                                 weights_data=np.ones(n))
    skinner = Skinner(weighted, k=8)
    if bones_used != "weights":
        assert skinner.rigid_vertices > n // 2
    x, q = _random_pose(model, rng)
    vertices, _ = skinner.skin(x, q)
    normals = np.full((n, 3), np.nan, np.float32)
    kernels._mesh_normals(vertices, skinner._open_faces, skinner._open_vertices,
                          skinner._rigid_vertices, skinner._rigid_bone, skinner._rest_normals,
                          skinner._bones, normals, *skinner._face_normals[1])
    reference = naive_sim.vertex_normals(naive_sim.face_normals(vertices, model.faces), model.faces, n)
    np.testing.assert_allclose(normals, reference, atol=1e-5)
    _, skinned = skinner.skin(x, q)  # whichever kernel the skinner chose
    np.testing.assert_allclose(skinned, reference, atol=1e-5)
    # at the identity pose the rigid fans keep their rest normals
    _, rest_normals = skinner.skin(model.particles, _identity(model.n_particles))
    np.testing.assert_allclose(rest_normals, skinner._rest_normals, atol=1e-6)


def test_split_skinning_kernel_matches_the_reference(model, rng):
    skinner = Skinner(model, k=3)
    assert 0 < skinner._single_vertex.shape[0] < model.n_vertices  # both lists in use
    x, q = _random_pose(model, rng)
    bones = np.empty((model.n_particles, 3, 4), dtype=np.float32)
    kernels._bone_transforms(x, q, model.particles, bones)
    split = np.full((model.n_vertices, 3), np.nan, np.float32)
    kernels._skin_vertices_split(skinner._rest_vertices, skinner._single_vertex,
                                 skinner._single_bone, skinner._multi_vertex, skinner._multi_ptr,
                                 skinner._multi_idx, skinner._multi_w, bones, split)
    reference = naive_sim.skin_vertices(model.vertices, skinner.indices, skinner.weights,
                                        skinner.counts, x, q, model.particles)
    np.testing.assert_allclose(split, reference, atol=2e-7)


def test_out_arrays_are_filled(model, rng):
    skinner = Skinner(model)
    x, q = _random_pose(model, rng)
    out = (np.empty((model.n_vertices, 3), np.float32), np.empty((model.n_vertices, 3), np.float32))
    vertices, normals = skinner.skin(x, q, out=out)
    assert vertices is out[0] and normals is out[1]
    fresh = skinner.skin(x, q)
    np.testing.assert_array_equal(vertices, fresh[0])
    np.testing.assert_array_equal(normals, fresh[1])


def test_bad_inputs(model):
    with pytest.raises(ValueError, match="k must"):
        Skinner(model, k=0)
    with pytest.raises(ValueError, match="k must"):
        Skinner(model, k=2.5)
    with pytest.raises(ValueError, match="normals must"):
        Skinner(model, normals="flat")
    skinner = Skinner(model)
    n = model.n_particles
    with pytest.raises(ValueError, match="positions"):
        skinner.skin(np.zeros((n + 1, 3)), _identity(n))
    with pytest.raises(ValueError, match="orientations"):
        skinner.skin(model.particles, np.zeros((n, 3)))
    with pytest.raises(ValueError, match="out vertices"):
        skinner.skin(model.particles, _identity(n), out=(np.empty((3, 3), np.float32),
                                                         np.empty((model.n_vertices, 3), np.float32)))
    empty_row = model.replace(weights_data=np.zeros_like(model.weights_data))
    with pytest.raises(ValueError, match="no positive skinning weight"):
        Skinner(empty_row)
