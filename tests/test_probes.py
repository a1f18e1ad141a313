"""Probes (dual_model_sim.contact): press, slide, let go; bad input; fast moves; Poisson's ratio.

The block is 40 × 40 × 20 mm of 1 mm voxels, its bottom layer pinned (the palpation
cases of issue 20); the probe presses the top face's centre.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from dual_model_builder.pipeline import build_dual_model
from dual_model_builder.volume import Volume
import contact_cases
from dual_model_sim.contact import MAX_PROBES
from dual_model_sim.params import SolverParams
from dual_model_sim.solver import Simulation

MM = 1e-3
TOP = np.array([19.5, 19.5, 19.5]) * MM  # the top face's centre (voxel centres 0..39, top z = 19.5 mm)
DOWN = np.array([0.0, 0.0, -1.0])


@lru_cache(maxsize=4)
def block(particles: int = 600, shape=(40, 40, 20)):
    volume = Volume(mask=np.ones(shape, dtype=bool), spacing=np.full(3, MM), origin=np.zeros(3),
                    direction=np.eye(3), source="test_probes.block", labels=(1,))
    return build_dual_model(volume, particles=particles, seed=0)


def held_block(particles: int = 600, **params) -> Simulation:
    model = block(particles)
    sim = Simulation(model, SolverParams(touch_particles=1, **params))
    for j in np.unique(model.voxel_particle[model.voxels[:, 2] == 0]):
        sim.touch_begin(f"pin{j}", model.particles[j])
        sim.pin(f"pin{j}")
        sim.touch_end(f"pin{j}")
    return sim


def press(sim: Simulation, radius: float, depth: float, *, frames: int = 120, friction: float = 0.0) -> np.ndarray:
    """Begin probe "p" touching the top face, press it ``depth`` over 30 frames, hold; its tip."""
    start = TOP + np.array([0.0, 0.0, radius])
    sim.probe_begin("p", start, radius, friction=friction)
    for frame in range(1, frames + 1):
        sim.probe_move("p", start + min(1.0, frame / 30) * depth * DOWN)
        assert not sim.step().diverged
    return start + depth * DOWN


def surface_gap(sim: Simulation, tip: np.ndarray, radius: float) -> np.ndarray:
    """Signed distance (m) of the top-face vertices near the probe from its surface (< 0 inside)."""
    model = sim.model
    near = np.flatnonzero((np.abs(model.vertices[:, 2] - TOP[2]) < 0.05 * MM)
                          & (np.linalg.norm(model.vertices[:, :2] - TOP[:2], axis=1) < 2.5 * radius))
    points = sim._probe_set.skinned(near, sim.positions, _rotations(sim))
    return np.linalg.norm(points - tip, axis=1) - radius


def sagitta(sim: Simulation, radius: float) -> float:
    """How far (m) a sphere of ``radius`` resting on a typical top-face triangle (circumradius
    edge / √3) reaches in past its corners: the most it sinks into the surface between vertices."""
    model = sim.model
    f = model.faces[np.all(np.abs(model.vertices[model.faces][:, :, 2] - TOP[2]) < 0.05 * MM, axis=1)]
    edge = float(np.mean(np.linalg.norm(model.vertices[f[:, [1, 2, 0]]] - model.vertices[f], axis=2)))
    return (edge / np.sqrt(3.0)) ** 2 / (2.0 * radius)


def _rotations(sim: Simulation) -> np.ndarray:
    q = sim.orientations
    x, y, z, w = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1).reshape(-1, 3, 3)


# ---------------------------------------------------------------------- press, slide, let go


def test_a_probe_pushes_into_the_surface_and_holds_it_there():
    sim = held_block()
    tip = press(sim, 5 * MM, 1 * MM)
    force = sim.probe_force("p")
    assert force[2] < -10e-3  # tens of millinewtons, into the block
    # the coarse surface tilts under the load: a lateral share of ~35 % at 600 particles
    assert abs(force[2]) > 2 * np.linalg.norm(force[:2])
    # the skinned surface stands off by the sub-particle depth (docs/simulation.md, "Probes")
    depth = sim.probes["p"].local_depth
    assert 0.0 <= depth < 0.8 * MM
    assert surface_gap(sim, tip, 5 * MM - depth).min() > -0.02 * MM  # no vertex inside it
    # the sampled surface (a third of the radius apart) reaches in far less than the sagitta of
    # the block's own ~4 mm triangles, the bound kept here
    distance = sim.probe_surface_distance("p")
    assert -depth - sagitta(sim, 5 * MM) < distance < -depth + 0.02 * MM


def test_a_retracting_probe_leaves_the_surface_without_pulling_it():
    sim = held_block()
    tip = press(sim, 5 * MM, 1 * MM)
    for frame in range(1, 121):
        sim.probe_move("p", tip + min(1.0, frame / 30) * 4 * MM * -DOWN)
        sim.step()
    assert np.all(sim.probe_force("p") == 0.0)
    assert sim.probe_surface_distance("p") > 2 * MM  # it has left the surface
    lifted = sim.positions[:, 2] - sim.rest_positions[:, 2]
    assert lifted.max() < 0.05 * MM  # nothing was pulled up (a grab would have)
    assert np.abs(sim.positions - sim.rest_positions).max() < 0.1 * MM  # back to rest


@pytest.mark.parametrize("friction", [0.0, 0.6])
def test_a_sideways_move_slides_unless_friction_holds(friction):
    sim = held_block()
    tip = press(sim, 5 * MM, 1 * MM, friction=friction)
    side = np.array([1.0, 0.0, 0.0])
    for frame in range(1, 91):
        sim.probe_move("p", tip + min(1.0, frame / 60) * 4 * MM * side)
        sim.step()
    force = sim.probe_force("p")
    lateral, normal = abs(force[0]), abs(force[2])
    assert normal > 5e-3
    if friction == 0.0:
        assert lateral < 0.15 * normal  # frictionless: it slides
        # the material first pressed is left behind, not dragged along
        under = np.argmin(np.linalg.norm(sim.rest_positions - TOP, axis=1))
        assert abs(sim.positions[under, 0] - sim.rest_positions[under, 0]) < 0.5 * MM
    else:
        assert lateral > 0.25 * normal  # Coulomb: the surface is dragged along


def test_probes_act_beside_touches_and_pins_and_each_other():
    sim = held_block()
    left, right = TOP + np.array([-8, 0, 3]) * MM, TOP + np.array([8, 0, 3]) * MM
    sim.probe_begin("a", left, 3 * MM)
    sim.probe_begin("b", right, 3 * MM, axis=[1.0, 0.0, 1.0], length=4 * MM)
    sim.touch_begin("grab", TOP + np.array([0, 12, 0]) * MM)
    for frame in range(1, 61):
        step = min(1.0, frame / 30) * 1 * MM * DOWN
        sim.probe_move("a", left + step)
        sim.probe_move("b", right + step)
        sim.touch_move("grab", TOP + np.array([0, 12, 0]) * MM + step)
        assert not sim.step().diverged
    assert sim.probe_force("a")[2] < 0 and sim.probe_force("b")[2] < 0
    assert sim.touch_force("grab")[2] < 0


# ---------------------------------------------------------------------- robustness


def test_a_probe_that_begins_overlapping_the_surface_grows_into_it_without_a_jump():
    sim = held_block()
    overlapping = TOP + np.array([0.0, 0.0, 1.0]) * MM  # a 5 mm sphere 4 mm into the block
    state = sim.probe_begin("p", overlapping, 5 * MM)
    assert state.current_radius < 2 * MM  # it starts with the radius that reaches the surface
    before = sim.positions
    sim.step()
    assert np.abs(sim.positions - before).max() < 4 * MM  # the radius grows half a radius per step
    for _ in range(120):
        assert not sim.step().diverged
    assert sim.probes["p"].current_radius == 5 * MM
    assert sim.probe_force("p")[2] < 0


def test_a_probe_that_begins_inside_the_tissue_waits_until_it_is_out():
    sim = held_block()
    inside = TOP + np.array([0.0, 0.0, -4.0]) * MM  # the tip 4 mm deep in the block
    state = sim.probe_begin("p", inside, 5 * MM)
    assert state.current_radius < 4.5 * MM  # it fits the nearest surface vertex
    for _ in range(60):
        assert not sim.step().diverged
    assert sim.probes["p"].current_radius == state.current_radius  # no growth inside
    assert np.abs(sim.positions - sim.rest_positions).max() < 0.5 * MM  # nothing blown up
    sim.probe_move("p", TOP + np.array([0.0, 0.0, 6.0]) * MM)  # out, above the surface
    for _ in range(60):
        assert not sim.step().diverged
    assert sim.probes["p"].current_radius == 5 * MM
    assert np.abs(sim.positions - sim.rest_positions).max() < 0.5 * MM


def test_a_fast_move_lags_behind_the_command_and_nothing_explodes():
    sim = held_block()
    start = TOP + np.array([0.0, 0.0, 5.0]) * MM
    sim.probe_begin("p", start, 5 * MM)
    # 3 mm into a 20 mm block in one frame: the contact follows at half a radius per step.
    # Known limit: pressed that deep at 600 particles the stretched surface slips around a
    # frictionless sphere between its vertices (docs/simulation.md, "Probes")
    sim.probe_move("p", start + 8 * MM * DOWN)
    sim.step()
    assert sim.probe_lag("p") > 5 * MM
    for _ in range(30):
        assert not sim.step().diverged
        assert np.abs(sim.positions - sim.rest_positions).max() < 16 * MM
    assert sim.probe_lag("p") == 0.0
    probe = sim.probes["p"]
    # not through the wall: no deeper than between the vertices of a flat triangle
    assert sim.probe_surface_distance("p") > -probe.local_depth - sagitta(sim, 5 * MM) - 0.05 * MM


# ---------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, match", [
    (dict(radius=0.0), "radius must be > 0"),
    (dict(radius=-1e-3), "radius must be > 0"),
    (dict(radius=float("nan")), "radius must be finite"),
    (dict(radius=1e-3, length=-1e-3), "length must be >= 0"),
    (dict(radius=1e-3, length=float("inf")), "length must be finite"),
    (dict(radius=1e-3, friction=-0.1), "friction must be >= 0"),
    (dict(radius=1e-3, axis=[0.0, 0.0, 0.0]), "axis must not be zero"),
    (dict(radius=1e-3, axis=[0.0, float("nan"), 1.0]), "NaN"),
    (dict(radius=1e-3, centre=[0.0, 0.0]), "3 numbers"),
    (dict(radius="big"), "must be a number"),
])
def test_bad_probes_are_refused_with_the_reason_and_nothing_changes(kwargs, match):
    sim = held_block()
    sim.probe_begin("ok", TOP + np.array([0, 0, 3]) * MM, 3 * MM)
    before = sim.snapshot()
    kwargs = dict(kwargs)
    centre = kwargs.pop("centre", TOP + np.array([0, 0, 5]) * MM)
    with pytest.raises(ValueError, match=match):
        sim.probe_begin("new", centre, **kwargs)
    assert sorted(sim.probes) == ["ok"]
    assert np.array_equal(sim.positions, before.positions)


def test_unknown_duplicate_and_too_many_probes_are_refused():
    sim = held_block()
    with pytest.raises(KeyError, match="no probe 'ghost'"):
        sim.probe_move("ghost", TOP)
    with pytest.raises(KeyError, match="no probe 'ghost'"):
        sim.probe_end("ghost")
    with pytest.raises(KeyError, match="no probe 'ghost'"):
        sim.probe_force("ghost")
    sim.probe_begin("p", TOP + np.array([0, 0, 5]) * MM, 1e-3)
    with pytest.raises(ValueError, match="already begun"):
        sim.probe_begin("p", TOP, 1e-3)
    with pytest.raises(ValueError, match="NaN"):
        sim.probe_move("p", [np.nan, 0.0, 0.0])
    assert np.array_equal(sim.probes["p"].centre, TOP + np.array([0, 0, 5]) * MM)
    for k in range(MAX_PROBES - 1):
        sim.probe_begin(f"q{k}", TOP + np.array([0, 0, 30 + k]) * MM, 1e-3)
    with pytest.raises(ValueError, match=f"at most {MAX_PROBES} probes"):
        sim.probe_begin("one-too-many", TOP + np.array([0, 0, 60]) * MM, 1e-3)
    assert len(sim.probes) == MAX_PROBES


def test_a_probe_survives_a_snapshot_and_continues_bitwise():
    sim = held_block()
    tip = press(sim, 5 * MM, 1 * MM, frames=40, friction=0.3)
    snap = sim.snapshot()
    fresh = held_block()
    fresh.restore(snap)
    for sim_ in (sim, fresh):
        for k in range(8):
            sim_.probe_move("p", tip + np.array([0.2 * k, 0.0, 0.0]) * MM)
            sim_.step()
    assert np.array_equal(sim.positions, fresh.positions)
    assert np.array_equal(sim.probe_force("p"), fresh.probe_force("p"))


# ---------------------------------------------------------------------- Poisson's ratio


def _stretched_ratio(poisson_ratio: float) -> float:
    """-(lateral strain) / (axial strain) in the middle of a 60 x 20 x 20 mm bar pulled at one end."""
    model = block(600, shape=(60, 20, 20))
    sim = Simulation(model, SolverParams(touch_particles=1, poisson_ratio=poisson_ratio))
    for j in np.unique(model.voxel_particle[model.voxels[:, 0] == 0]):
        sim.touch_begin(f"pin{j}", model.particles[j])
        sim.pin(f"pin{j}")
        sim.touch_end(f"pin{j}")
    sim.set_params(sim.params.replace(touch_radius=8 * MM))
    point = np.array([59.5, 9.5, 9.5]) * MM
    sim.touch_begin("pull", point)
    for frame in range(1, 301):
        sim.touch_move("pull", point + min(1.0, frame / 30) * np.array([0.3, 0.0, 0.0]) * MM)
        assert not sim.step().diverged
    rest, moved = sim.rest_positions, sim.positions - sim.rest_positions
    mid = np.abs(rest[:, 0] - 30 * MM) < 10 * MM
    lateral = np.polyfit(rest[mid, 1], moved[mid, 1], 1)[0]
    axial = np.polyfit(rest[mid, 0], moved[mid, 0], 1)[0]
    return -lateral / axial


@pytest.mark.parametrize("poisson_ratio", [0.0, 0.3, 0.45, 0.49])
def test_a_stretched_bar_narrows_by_poissons_ratio(poisson_ratio):
    # fails if the volumetric term is removed (the shape matching alone is Poisson-free)
    # (600 particles: within 0.07; 2 100 on the beam of tests/test_material.py: within 0.01)
    assert _stretched_ratio(poisson_ratio) == pytest.approx(poisson_ratio, abs=0.07)


# ---------------------------------------------------------------------- against FE contact


@pytest.mark.slow
@pytest.mark.parametrize("radius_mm, poisson_ratio", [(5, 0.45), (5, 0.49), (3, 0.45), (8, 0.45)])
def test_the_block_pressed_by_a_sphere_is_within_20_percent_of_fe_contact(radius_mm, poisson_ratio):
    # Fails without the fine contact surface (contact_surface.py: a 3 mm sphere read 0.43-0.56 x FE
    # on the reduced mesh's vertices alone) or without the sub-particle compliance (1.2-1.8 x FE);
    # the 8 mm sphere's counts were 21 % apart with a hard switch between particle and contact size.
    case = contact_cases.block()
    radius, depth = radius_mm * MM, 1 * MM
    reference = case.fem_force(radius, depth, poisson_ratio).force
    # mean spacing 2.5 and 1.75 mm, at most the radius (docs/simulation.md, "Probes")
    simulated = {}
    for particles in (2100, 6000):
        sim = held_block(particles, poisson_ratio=poisson_ratio)
        tip = press(sim, radius, depth, frames=300)
        assert np.allclose(tip, TOP + np.array([0, 0, radius - depth]))
        simulated[particles] = -sim.probe_force("p")[2]
        assert simulated[particles] == pytest.approx(reference, rel=0.2), (particles, simulated, reference)
    # and the two counts within 15 % of each other
    assert simulated[2100] == pytest.approx(simulated[6000], rel=0.15), simulated
