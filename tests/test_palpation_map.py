"""Palpation maps (issue 20, item 4): the presses, the raster, the table, the verb, and the lump found.

The geometry is checked exactly on a block (a sphere's first touch on a face, an edge and a
vertex; the raster's rays); a press restores the simulation bitwise, so presses are
independent.  The slow tests press the phantom's LV free wall with its stiff inclusion
(``tests/palpation_map.py``): the map's peak lies within 3 mm of the inclusion's projection,
its contrast is FE contact's within +-20 %, and without the inclusion's material the lump
is not felt.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import palpation_map as case
from dual_model_builder.pipeline import build_dual_model
from dual_model_builder.volume import Volume
from dual_model_sim import palpation
from dual_model_sim.params import SolverParams
from dual_model_sim.solver import Simulation
from msgs_py import model_file
from palpate import cli

MM = 1e-3


@pytest.fixture(scope="module")
def block():
    """20 x 20 x 10 mm of 1 mm voxels, occupying [0, 20] x [0, 20] x [0, 10] mm; 300 particles."""
    volume = Volume(mask=np.ones((20, 20, 10), dtype=bool), spacing=np.full(3, MM), origin=np.full(3, 0.5 * MM),
                    direction=np.eye(3), source="block", labels=(1,))
    return build_dual_model(volume, particles=300, seed=0)


def _square(z: float = 0.0):
    """Two triangles: the square [-1, 1]^2 at height z, facing +z."""
    vertices = np.array([[-1, -1, z], [1, -1, z], [1, 1, z], [-1, 1, z]], dtype=np.float64)
    return vertices, np.array([[0, 1, 2], [0, 2, 3]])


# ---------------------------------------------------------------------- geometry, exact


def test_a_sphere_first_touches_a_face_an_edge_or_a_vertex_where_geometry_says():
    vertices, faces = _square()
    down = np.array([0.0, 0.0, -1.0])
    # a face: the centre one radius above the plane
    centre = palpation.touching_centre(vertices, faces, np.array([0.2, 0.3, 0.0]), down, 0.5)
    np.testing.assert_allclose(centre, [0.2, 0.3, 0.5], atol=1e-12)
    # an edge (x = 1), the sphere coming down beside it: at radius from the edge's line
    centre = palpation.touching_centre(vertices, faces, np.array([1.3, 0.0, 0.0]), down, 0.5)
    np.testing.assert_allclose(centre, [1.3, 0.0, np.sqrt(0.5**2 - 0.3**2)], atol=1e-12)
    # a vertex (1, 1), the sphere coming down beyond both edges
    centre = palpation.touching_centre(vertices, faces, np.array([1.2, 1.2, 0.0]), down, 0.5)
    np.testing.assert_allclose(centre, [1.2, 1.2, np.sqrt(0.5**2 - 0.08)], atol=1e-12)
    # along a slant: the sphere comes along (1, 0, -1)/sqrt2 and meets the face
    slant = np.array([1.0, 0.0, -1.0]) / np.sqrt(2)
    centre = palpation.touching_centre(vertices, faces, np.array([0.0, 0.0, 0.0]), slant, 0.5)
    assert centre[2] == pytest.approx(0.5, abs=1e-12)
    with pytest.raises(ValueError, match="nothing to press"):
        palpation.touching_centre(vertices, faces, np.array([5.0, 5.0, 0.0]), down, 0.5)


def test_the_raster_is_a_grid_on_the_surface_that_its_rays_meet(block):
    centre = np.array([10.0, 10.0, 30.0]) * MM
    points = palpation.surface_raster(block, centre, [0, 0, -1], half_width=4 * MM, pitch=2 * MM)
    assert points.shape == (25, 3)
    lateral = np.sort(np.unique(np.round(points[:, 0] / MM, 9)))
    np.testing.assert_allclose(lateral, [6, 8, 10, 12, 14], atol=1e-9)
    top = block.vertices[:, 2].max()
    np.testing.assert_allclose(points[:, 2], top, atol=1e-9)  # the flat top face
    # from the side, along +x: on the face x = min (the reduced mesh's rows stand in by < 0.1 mm), the
    # grid's lateral coordinates kept exactly
    side = palpation.surface_raster(block, [-5 * MM, 10 * MM, 5 * MM], [1, 0, 0], half_width=2 * MM, pitch=2 * MM)
    assert np.all((side[:, 0] >= block.vertices[:, 0].min()) & (side[:, 0] < block.vertices[:, 0].min() + 0.1 * MM))
    assert sorted(set(np.round(side[:, 2] / MM, 9))) == [3, 5, 7]


def test_press_normals_are_the_faces_normal_at_the_probes_scale(block):
    points = np.array([[10.0, 10.0, 10.0], [0.0, 10.0, 5.0]]) * MM
    points[:, 2] = [block.vertices[:, 2].max(), 5 * MM]
    points[1, 0] = block.vertices[:, 0].min()
    normals = palpation.press_normals(block.vertices, block.faces.astype(np.int64), points, 2 * MM)
    np.testing.assert_allclose(normals[0], [0, 0, -1], atol=1e-6)  # the flat top
    assert normals[1] @ [1, 0, 0] > np.cos(np.radians(3))  # the side's reduced rows stand in by < 0.1 mm


def test_boundary_particles_own_the_voxels_on_the_grids_end_slices(block):
    held = palpation.boundary_particles(block, (0,))
    voxels = block.voxels
    on = (voxels[:, 0] == 0) | (voxels[:, 0] == block.shape[0] - 1)
    assert set(held.tolist()) == set(np.unique(block.voxel_particle[on]).tolist())
    assert len(palpation.boundary_particles(block, (0, 1))) > len(held)
    with pytest.raises(ValueError, match="axes"):
        palpation.boundary_particles(block, (3,))


def test_vertex_values_are_the_weighted_mean_within_reach_and_nan_beyond():
    points = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    vertices = np.array([[0.0, 0, 0], [0.5, 0, 0], [5.0, 0, 0]])
    values = palpation.vertex_values(vertices, points, np.array([10.0, 20.0]), reach=1.0)
    assert values[1] == pytest.approx(15.0)  # halfway: equal weights
    assert 10.0 < values[0] < 15.0
    assert np.isnan(values[2])


# ---------------------------------------------------------------------- a press


def _top_centre(block):
    return np.array([10 * MM, 10 * MM, block.vertices[:, 2].max()])


def test_a_press_restores_the_simulation_bitwise_so_presses_are_independent(block):
    sim = Simulation(block, SolverParams(damping=palpation.PRESS_DAMPING, touch_particles=1))
    for j in palpation.boundary_particles(block, (0, 1)):
        sim.touch_begin(f"pin{j}", block.particles[j])
        sim.pin(f"pin{j}")
        sim.touch_end(f"pin{j}")
    before = sim.snapshot()
    first = palpation.press(sim, _top_centre(block), [0, 0, -1], radius=3 * MM, depth=1 * MM)
    after = sim.snapshot()
    np.testing.assert_array_equal(after.positions, before.positions)
    np.testing.assert_array_equal(after.orientations, before.orientations)
    assert after.steps == before.steps and not sim.probes
    second = palpation.press(sim, _top_centre(block), [0, 0, -1], radius=3 * MM, depth=1 * MM)
    assert second.stiffness == first.stiffness
    assert first.settled and first.stiffness > 0
    assert first.stiffness == pytest.approx(-first.force[2] / (1 * MM))


def test_a_map_presses_each_point_and_writes_its_table(block, tmp_path):
    points = palpation.surface_raster(block, [10 * MM, 10 * MM, 0.03], [0, 0, -1], half_width=3 * MM, pitch=3 * MM)
    result = palpation.stiffness_map(block, points, radius=3 * MM, depth=1 * MM,
                                     pins=palpation.boundary_particles(block, (0, 1)))
    assert len(result) == 9 and result.settled.all() and np.all(result.stiffness > 0)
    np.testing.assert_allclose(result.normals, np.tile([0, 0, -1], (9, 1)), atol=1e-6)
    assert result.contrast >= 1.0 and result.peak in range(9)
    path = result.write_csv(tmp_path / "map.csv")
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == list(palpation.CSV_COLUMNS) and len(rows) == 9
    np.testing.assert_allclose([float(r["stiffness_n_per_m"]) for r in rows], result.stiffness, rtol=1e-8)
    np.testing.assert_allclose([float(r["x_mm"]) for r in rows], points[:, 0] / MM, rtol=1e-8)


@pytest.mark.parametrize("kwargs, message", [
    ({"radius": 0.0}, "radius must be finite and > 0"),
    ({"radius": -1e-3}, "radius must be finite and > 0"),
    ({"radius": float("nan")}, "radius must be finite and > 0"),
    ({"depth": 0.0}, "depth must be finite and > 0"),
    ({"depth": -1e-3}, "depth must be finite and > 0"),
    ({"points": np.zeros((0, 3))}, "no points to press"),
    ({"points": np.zeros((2, 2))}, r"points must be \(n, 3\)"),
    ({"normals": np.zeros((1, 3))}, "zero vector"),
    ({"pins": np.array([10**6])}, "pins name particles outside"),
])
def test_bad_map_input_is_refused_with_the_reason(block, kwargs, message):
    options = {"points": _top_centre(block)[None], "pins": np.array([0])} | kwargs
    with pytest.raises(ValueError, match=message):
        palpation.stiffness_map(block, **options)


@pytest.mark.parametrize("kwargs, message", [
    ({"half_width": 0.0}, "half_width must be finite and > 0"),
    ({"pitch": -1.0}, "pitch must be finite and > 0"),
    ({"direction": [0, 0, 0]}, "zero vector"),
    ({"centre": [1e3, 1e3, 1e3]}, "the region is empty"),
    ({"labels": [1]}, "no structure labels"),
])
def test_bad_raster_input_and_an_empty_region_are_refused(block, kwargs, message):
    options = {"centre": [10 * MM, 10 * MM, 0.03], "direction": [0, 0, -1], "half_width": 3 * MM,
               "pitch": 3 * MM} | kwargs
    with pytest.raises(ValueError, match=message):
        palpation.surface_raster(block, **options)


# ---------------------------------------------------------------------- the verb


def test_the_verb_writes_the_table_and_a_rerun_recording_of_the_coloured_surface(block, tmp_path, capsys):
    from rerun.chunk import RrdReader

    model = model_file.save(block, tmp_path / "block.npz")
    out, rrd = tmp_path / "map.csv", tmp_path / "map.rrd"
    code = cli.main(["palpate", str(model), "--centre", "10,10,30", "--direction", "0,0,-1", "--hold-axes", "0,1",
                     "--half-width", "3", "--pitch", "3", "--depth", "1", "-o", str(out), "--rrd", str(rrd)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "press 9/9" in captured.err
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["presses"] == 9 and summary["contrast"] >= 1.0
    with out.open() as handle:
        assert len(list(csv.DictReader(handle))) == 9
    store = RrdReader(rrd).stream().collect()
    schema = str(store.schema())
    for column in ("/map/surface:Mesh3D:vertex_colors", "/map/presses:Points3D:positions",
                   "/map/summary:TextDocument:text"):
        assert column in schema, column


@pytest.mark.parametrize("args, message", [
    (["--radius", "0"], "radius must be finite and > 0"),
    (["--depth", "-1"], "depth must be finite and > 0"),
    (["--centre", "1000,1000,1000"], "the region is empty"),
    (["--hold-axes", ""], "grid axes"),
])
def test_the_verb_refuses_bad_input_with_the_reason(block, tmp_path, capsys, args, message):
    model = model_file.save(block, tmp_path / "block.npz")
    base = {"--centre": "10,10,30", "--direction": "0,0,-1", "--hold-axes": "0,1"}
    for flag, value in zip(args[::2], args[1::2]):
        base[flag] = value
    line = ["palpate", str(model), "-o", str(tmp_path / "map.csv")] + [x for kv in base.items() for x in kv]
    if args[0] not in base:
        line += args
    try:
        code = cli.main(line)
    except SystemExit as exit_:  # argparse's usage errors
        code = exit_.code
    assert code != 0
    assert message in capsys.readouterr().err
    assert not (tmp_path / "map.csv").exists()


def test_a_model_file_needs_a_raster_and_a_hold(block, tmp_path, capsys):
    model = model_file.save(block, tmp_path / "block.npz")
    assert cli.main(["palpate", str(model), "-o", str(tmp_path / "m.csv")]) == 1
    assert "--centre" in capsys.readouterr().err
    assert cli.main(["palpate", str(model), "--centre", "10,10,30", "--direction", "0,0,-1",
                     "-o", str(tmp_path / "m.csv")]) == 1
    assert "--hold-axes" in capsys.readouterr().err


# ---------------------------------------------------------------------- the lump (slow)


@pytest.fixture(scope="module")
def lump_map():
    return case.sim_map(inclusion=True)


@pytest.fixture(scope="module")
def rows(lump_map):  # FE at 4 points (~1-3 min each when not cached) and 4 presses without the material
    return case.lump_rows(lump_map)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_the_maps_peak_lies_over_the_inclusion(lump_map):
    peak = lump_map.points[lump_map.peak]
    offset = float(np.linalg.norm(peak - case.inclusion_projection()))
    nearest = float(np.min(np.linalg.norm(lump_map.points - case.inclusion_projection(), axis=1)))
    assert nearest < 2.5 * MM  # the raster has points near the projection, none on it
    assert offset <= 3 * MM, (f"peak {lump_map.stiffness[lump_map.peak]:.1f} N/m at {offset / MM:.2f} mm from the "
                              f"inclusion's projection; map {np.round(lump_map.stiffness, 1).tolist()}")
    assert lump_map.settled.all()


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_maps_contrast_is_fe_contacts_within_20_percent(rows):
    # FE feels the lump on this raster (its points 2-3 mm off the inclusion: 1.12-1.29 measured,
    # at whichever points the map's peak and median fall on)...
    assert rows["fe_contrast"] > 1.08, f"the FE lump is too faint to test ({rows['fe_contrast']:.3f})"
    assert abs(rows["sim_contrast"] / rows["fe_contrast"] - 1.0) <= 0.20, rows
    # ...and what the inclusion's material adds to the map's contrast (the same points pressed
    # without it) is most of FE's lump, not a band that a uniform map's 1.0 could fall into
    added = rows["sim_contrast"] - rows["sim_contrast_fe_points_without_material"]
    assert added >= 0.5 * (rows["fe_contrast"] - 1.0), rows


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_without_the_inclusions_material_the_lump_is_not_felt(rows):
    plain = rows["sim_contrast_fe_points_without_material"]
    assert abs(plain - 1.0) < 0.5 * (rows["fe_contrast"] - 1.0), rows
