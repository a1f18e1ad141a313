"""The whole build on real volumes and on the phantom: the invariants of paper section 3."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from conftest import data_file
from dual_model_builder import phantom, pipeline, surface, volume
from msgs_py import model_file


def check_invariants(model: model_file.DualModel, target: int) -> None:
    model_file.validate(model)
    n = model.voxels.shape[0]
    p = model.n_particles
    assert p == target

    # f covers every kept voxel, and each particle is the mean of its voxels.
    counts = np.bincount(model.voxel_particle, minlength=p)
    assert counts.min() >= 1
    positions = model.voxel_positions()
    means = np.stack([np.bincount(model.voxel_particle, positions[:, a], minlength=p) for a in range(3)], 1)
    np.testing.assert_allclose(model.particles, means / counts[:, None], rtol=0, atol=1e-9)

    # Graph edges join particles whose voxels are 6-neighbours, and only those.
    lookup = {tuple(v): i for i, v in enumerate(model.voxels.tolist())} if n < 300_000 else None
    if lookup is not None:
        expected = set()
        for axis in range(3):
            step = np.zeros(3, dtype=np.int32)
            step[axis] = 1
            for row, neighbour in enumerate((model.voxels + step).tolist()):
                other = lookup.get(tuple(neighbour))
                if other is not None:
                    a, b = model.voxel_particle[row], model.voxel_particle[other]
                    if a != b:
                        expected.add((min(a, b), max(a, b)))
        assert set(map(tuple, model.edges.tolist())) == expected

    # g: each initial vertex sits midway between its voxel g(v), a kept foreground voxel,
    # and a 6-neighbour of it that is background.
    check_vertex_voxel(model)

    # h partitions the initial vertices.
    h = model.reduced_vertex_indices
    assert np.array_equal(np.sort(h), np.arange(model.vertex_voxel.shape[0]))
    assert np.all(np.diff(model.reduced_vertex_indptr) >= 1)

    # Weight rows sum to 1 and name only particles that the merged initial vertices reach.
    indptr, indices, data = model.weights_csr()
    sums = np.add.reduceat(data.astype(np.float64), indptr[:-1])
    np.testing.assert_allclose(sums, 1.0, atol=1e-5)
    vertex_particle = model.voxel_particle[model.vertex_voxel]
    rng = np.random.default_rng(0)
    for u in rng.choice(model.n_vertices, size=min(200, model.n_vertices), replace=False):
        merged = h[model.reduced_vertex_indptr[u]:model.reduced_vertex_indptr[u + 1]]
        reached = Counter(vertex_particle[merged].tolist())
        named = dict(zip(indices[indptr[u]:indptr[u + 1]].tolist(), data[indptr[u]:indptr[u + 1]].tolist()))
        assert set(named) == set(reached)
        for particle, weight in named.items():
            assert weight == pytest.approx(reached[particle] / merged.size, abs=1e-6)

    # The reduced surface is closed and 2-manifold, consistently wound.
    check_closed_manifold(model.faces)


def check_vertex_voxel(model: model_file.DualModel) -> None:
    shape = tuple(int(n) for n in model.shape)
    mask = np.zeros(shape, dtype=bool)
    mask[tuple(model.voxels.T)] = True
    mesh0 = surface.extract_surface(mask, model.spacing)  # the initial mesh, local frame
    assert mesh0.vertices.shape[0] == model.vertex_voxel.shape[0]
    ijk = model.voxels[model.vertex_voxel]
    np.testing.assert_array_equal(ijk, mesh0.vertex_voxel_ijk)
    offset = (mesh0.vertices - ijk * model.spacing) / model.spacing  # in voxels
    along = np.abs(offset) > 0.25
    assert np.all(along.sum(axis=1) == 1), "a vertex is not on exactly one voxel edge"
    np.testing.assert_allclose(np.abs(offset[along]), 0.5, atol=1e-6)
    np.testing.assert_allclose(offset[~along], 0.0, atol=1e-6)
    across = ijk + np.sign(offset).astype(np.int64) * along
    inside = np.all((across >= 0) & (across < np.array(shape)), axis=1)
    assert not mask[tuple(across[inside].T)].any(), "a vertex's far side is foreground"


def check_closed_manifold(faces: np.ndarray) -> None:
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert np.unique(directed, axis=0).shape[0] == directed.shape[0], "an edge is used twice in one direction"
    forward = {tuple(e) for e in directed.tolist()}
    assert all((b, a) in forward for a, b in directed.tolist()), "an edge has no opposite half-edge"


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_phantom_builds_a_valid_model():
    vol = phantom.make_phantom(scale=0.25)
    model = pipeline.build_dual_model(vol, particles=500)
    check_invariants(model, 500)
    assert signed_volume(model.vertices, model.faces) > 0  # outward winding in the model frame
    assert set(model.build_report["stages"]) == set(pipeline.STAGES)


def test_build_is_deterministic_for_a_seed():
    vol = phantom.make_phantom(scale=0.2)
    first = pipeline.build_dual_model(vol, particles=300, seed=3)
    again = pipeline.build_dual_model(vol, particles=300, seed=3)
    assert first.version == again.version


def test_mirrored_direction_keeps_outward_winding():
    vol = phantom.make_phantom(scale=0.2)
    mirrored = volume.Volume(mask=vol.mask, spacing=vol.spacing, origin=vol.origin,
                             direction=np.diag([-1.0, 1.0, 1.0]), source="mirrored", labels=(), report={})
    model = pipeline.build_dual_model(mirrored, particles=300)
    assert signed_volume(model.vertices, model.faces) > 0


def test_hvsmr_myocardium():
    vol = volume.load_volume(data_file("hvsmr2016/pat4-label.nii.gz"), labels=[1])
    model = pipeline.build_dual_model(vol, particles=400)
    check_invariants(model, 400)


@pytest.mark.slow
@pytest.mark.parametrize("relative, labels", [
    ("hvsmr2016/pat0-label.nii.gz", [1]),
    ("mmwhs/ct_train_1002_label.nii.gz", [205]),
    ("totalseg/heart.nii.gz", None),
])
def test_real_volumes_at_the_paper_target(relative, labels):
    vol = volume.load_volume(data_file(relative), labels=labels)
    model = pipeline.build_dual_model(vol)
    check_invariants(model, 2100)


def test_bad_targets_are_refused():
    vol = phantom.make_phantom(scale=0.2)
    with pytest.raises(ValueError, match="exceeds"):
        pipeline.build_dual_model(vol, particles=int(vol.mask.sum()) + 1)
    two = np.zeros((12, 6, 6), dtype=bool)
    two[1:4, 1:4, 1:4] = True
    two[7:10, 1:4, 1:4] = True
    pieces = volume.Volume(mask=two, spacing=np.full(3, 1e-3), origin=np.zeros(3), direction=np.eye(3),
                           source="two cubes", labels=(), report={})
    with pytest.raises(ValueError, match="below the 2 connected components"):
        pipeline.build_dual_model(pieces, particles=1)
    with pytest.raises(ValueError, match="reducer"):
        pipeline.build_dual_model(vol, reducer="nope")
    with pytest.raises(ValueError, match="graph_method"):
        pipeline.build_dual_model(vol, graph_method="nope")


@pytest.mark.parametrize("reducer", ["shortest", "quadric"])
def test_default_phantom_at_the_paper_target(reducer):
    vol = phantom.make_phantom()
    model = pipeline.build_dual_model(vol, reducer=reducer)
    check_invariants(model, 2100)
    assert signed_volume(model.vertices, model.faces) > 0
    assert model.build_params["reducer"] == reducer


@pytest.mark.slow
def test_phantom_at_the_paper_scale():
    vol = phantom.make_phantom(scale=phantom.PAPER_SCALE)
    model = pipeline.build_dual_model(vol)
    check_invariants(model, 2100)


def test_min_component_filter_in_the_pipeline():
    mask = np.zeros((20, 12, 12), dtype=bool)
    mask[1:9, 1:9, 1:9] = True      # 512 voxels
    mask[12:14, 2:4, 2:4] = True    # 8 voxels
    vol = volume.Volume(mask=mask, spacing=np.full(3, 1e-3), origin=np.zeros(3), direction=np.eye(3))
    kept = pipeline.build_dual_model(vol, particles=30)
    assert kept.voxels.shape[0] == 520 and kept.build_report["components"] == 2
    model = pipeline.build_dual_model(vol, particles=30, min_component_voxels=10)
    check_invariants(model, 30)
    assert model.voxels.shape[0] == 512
    assert model.build_report["dropped_components"] == [8]


@pytest.mark.parametrize("spacing_mm", [(1.0, 1.0, 1.0), (0.8, 0.8, 2.0)])
def test_spherical_shell_volume_and_area_survive_the_whole_build(spacing_mm):
    """The reduced surface of a voxelised shell (radii 12 and 8 mm) encloses the
    analytic volume and has the analytic area within 5 % (measured: ~2.7 % and ~2.5 %
    below; marching cubes on a binary volume cuts the voxel corners)."""
    spacing = np.asarray(spacing_mm)
    shape = np.ceil(30.0 / spacing).astype(int)
    grid = np.indices(shape).astype(np.float64)
    radius = np.sqrt(sum(((grid[a] - (shape[a] - 1) / 2) * spacing[a]) ** 2 for a in range(3)))
    outer, inner = 12.0, 8.0
    vol = volume.Volume(mask=(radius <= outer) & (radius >= inner), spacing=spacing * 1e-3,
                        origin=np.zeros(3), direction=np.eye(3))
    model = pipeline.build_dual_model(vol, particles=300)
    check_invariants(model, 300)
    vertices = model.vertices * 1e3
    a, b, c = (vertices[model.faces[:, i]] for i in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() / 2
    assert signed_volume(vertices, model.faces) == pytest.approx(4 / 3 * np.pi * (outer**3 - inner**3), rel=0.05)
    assert area == pytest.approx(4 * np.pi * (outer**2 + inner**2), rel=0.05)


def _initial_mean_edge(mask: np.ndarray, spacing: np.ndarray) -> float:
    mesh0 = surface.extract_surface(mask, spacing)
    edges = np.concatenate([mesh0.faces[:, [0, 1]], mesh0.faces[:, [1, 2]], mesh0.faces[:, [2, 0]]])
    return float(np.linalg.norm(mesh0.vertices[edges[:, 0]] - mesh0.vertices[edges[:, 1]], axis=1).mean())


@pytest.mark.parametrize("reducer", ["shortest", "quadric"])
def test_mesh_threshold_is_recorded_as_the_cut_recomputes_it(reducer):
    """edge_factor x the initial mean edge length, metres: what cut.mesh_threshold recomputes."""
    from dual_model_builder import cut

    mask = np.zeros((14, 12, 10), dtype=bool)
    mask[2:12, 2:10, 2:8] = True
    spacing = np.array([0.7e-3, 0.8e-3, 1.5e-3])
    vol = volume.Volume(mask=mask, spacing=spacing, origin=np.array([0.01, -0.02, 0.0]),
                        direction=np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    model = pipeline.build_dual_model(vol, particles=40, edge_factor=1.7, reducer=reducer)
    recorded = model.build_report["mesh_threshold"]
    assert recorded == pytest.approx(1.7 * _initial_mean_edge(mask, spacing), rel=1e-12)
    unrecorded = model.replace(build_report={k: v for k, v in model.build_report.items() if k != "mesh_threshold"})
    assert cut.mesh_threshold(unrecorded) == pytest.approx(recorded, rel=1e-12)
    again = model_file.from_bytes(model_file.to_bytes(model))  # survives the file (JSON)
    assert again.build_report["mesh_threshold"] == recorded


def test_min_component_voxels_records_the_threshold_the_pieces_were_dropped_by(tmp_path):
    mask = np.zeros((20, 12, 12), dtype=np.uint8)
    mask[1:9, 1:9, 1:9] = 1      # 512 voxels
    mask[12:14, 2:4, 2:4] = 1    # 8 voxels
    in_memory = volume.Volume(mask=mask.astype(bool), spacing=np.full(3, 1e-3), origin=np.zeros(3),
                              direction=np.eye(3))
    assert pipeline.build_dual_model(in_memory, particles=30).build_params["min_component_voxels"] is None
    assert pipeline.build_dual_model(in_memory, particles=30,
                                     min_component_voxels=5).build_params["min_component_voxels"] == 5
    path = tmp_path / "two.npy"
    np.save(path, mask)
    loaded = volume.load_volume(path, spacing=(1.0, 1.0, 1.0))  # default rule: max(64, 0.1 %) = 64
    assert loaded.mask.sum() == 512
    assert pipeline.build_dual_model(loaded, particles=30).build_params["min_component_voxels"] == 64
    # Both filtered: a piece below either threshold is gone, so the larger one is the rule.
    assert pipeline.build_dual_model(loaded, particles=30,
                                     min_component_voxels=100).build_params["min_component_voxels"] == 100
    assert pipeline.build_dual_model(loaded, particles=30,
                                     min_component_voxels=3).build_params["min_component_voxels"] == 64
    kept = volume.load_volume(path, spacing=(1.0, 1.0, 1.0), min_component_voxels=0)
    assert kept.mask.sum() == 520
    assert pipeline.build_dual_model(kept, particles=30).build_params["min_component_voxels"] == 0
    phantom_model = pipeline.build_dual_model(phantom.make_phantom(scale=0.2), particles=100)
    assert phantom_model.build_params["min_component_voxels"] is None


def test_surface_made_beside_the_graph_reports_in_order_and_raises_its_errors(monkeypatch):
    """Maps g and h run in a second thread: the stages are still reported in order, the
    overlap is not counted twice, and a failure there reaches the caller (no thread left)."""
    volume_ = phantom.make_phantom(scale=0.5)
    seen = []
    model = pipeline.build_dual_model(volume_, particles=300,
                                      progress=lambda stage, fraction, message: seen.append(stage))
    assert seen == list(pipeline.STAGES)
    report = model.build_report
    overlapped = sum(report["stages"][s] for s in ("graph", "marching_cubes", "mesh_reduction"))
    assert report["graph_and_surface_wall_seconds"] <= overlapped + 1e-3
    assert report["total_seconds"] <= sum(report["stages"].values()) + 1e-9

    def broken(mask, spacing):
        raise RuntimeError("marching cubes failed here")

    monkeypatch.setattr(surface, "extract_surface", broken)
    import threading

    with pytest.raises(RuntimeError, match="marching cubes failed here"):
        pipeline.build_dual_model(volume_, particles=300)
    assert not [t for t in threading.enumerate() if t.name.startswith("build-surface")]
