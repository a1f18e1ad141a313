"""Materials in pascals, forces in newtons: the solver's calibration law against finite elements.

The beam is the 100 x 20 x 20 mm bar of 1 mm voxels of bench/material.py: the particles
with a voxel in the x = 0 layer pinned (FE: the x = 0 face clamped), a touch grabbing the
material within 8 mm of a tip point (FE: the nodes within 8 mm moved rigidly, all three
components) and pulled a small distance.  Its stiffness is the touch's reaction force
along the pull over the pull's length, once settled.  The FE reference runs on the grid
coarsened x2 (18 k dofs, seconds; it agrees with the 1 mm grid within 1 %, see the bench).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest

import fem_reference as fem
from dual_model_builder.pipeline import build_dual_model
from dual_model_builder.volume import Volume
from dual_model_sim import kernels
from dual_model_sim.params import MYOCARDIUM_YOUNGS_MODULUS, SolverParams, validate
from dual_model_sim.solver import (SHAPE_CALIBRATION, Simulation, build_groups, group_extents,
                                   shape_stiffness)
from sim_models import small_model

MM = 1e-3
FEM_BAND = 0.20         # simulated stiffness within ±20 % of the FE reference
RESOLUTION_BAND = 0.15  # max/min over particle counts at most 1.15
TOUCH_RADIUS = 8 * MM
POISSON_RATIO = 0.45    # of the FE reference (near-incompressible tissue)
BEAM_SHAPE = (100, 20, 20)
#: name -> (touched point, pull), metres
PULLS = {
    "bending": (np.array([99.5, 9.5, 19.5]) * MM, np.array([0.0, 0.0, 1.0]) * MM),
    "stretch": (np.array([99.5, 9.5, 9.5]) * MM, np.array([0.2, 0.0, 0.0]) * MM),
}


@lru_cache(maxsize=8)
def beam(particles: int, spacing: float = MM):
    volume = Volume(mask=np.ones(BEAM_SHAPE, dtype=bool), spacing=np.full(3, spacing), origin=np.zeros(3),
                    direction=np.eye(3), source="test_material.beam", labels=(1,))
    return build_dual_model(volume, particles=particles, seed=0)


def fem_beam(pull: str) -> float:
    """FE stiffness (N/m) of the beam on the grid coarsened x2, the same boundary conditions."""
    return fem_beam_solution(pull).stiffness


@lru_cache(maxsize=4)
def fem_beam_solution(pull: str, youngs_modulus: float = MYOCARDIUM_YOUNGS_MODULUS) -> fem.FemSolution:
    point, d = PULLS[pull]
    mask, spacing, shift = fem.coarsen(np.ones(BEAM_SHAPE, dtype=bool), MM)
    mesh = fem.voxel_mesh(mask, spacing, origin=shift)
    clamped = mesh.nodes[:, 0] <= -0.5 * MM + 1e-9  # the fine grid's x = 0 face
    prescribed = np.linalg.norm(mesh.nodes - point, axis=1) <= TOUCH_RADIUS + 1e-9
    return fem.solve(mesh, youngs_modulus=youngs_modulus, poisson_ratio=POISSON_RATIO,
                     clamped=clamped & ~prescribed, prescribed=prescribed, displacement=d)


def pinned_beam(model, params: SolverParams, *, scale: float = 1.0) -> Simulation:
    """A simulation of ``model`` with a pin at every particle that has a voxel in the x = 0 layer."""
    sim = Simulation(model, params.replace(touch_particles=1, touch_radius=0.0))
    for j in np.unique(model.voxel_particle[model.voxels[:, 0] == 0]):
        sim.touch_begin(f"pin{j}", model.particles[j])
        sim.pin(f"pin{j}")
        sim.touch_end(f"pin{j}")
    sim.set_params(params.replace(touch_radius=TOUCH_RADIUS * scale))
    return sim


def settle(sim: Simulation, touch_id: str, start: np.ndarray, d: np.ndarray, *, ramp: int = 30,
           rtol: float = 1e-5, max_frames: int = 6000) -> float:
    """Pull ``touch_id`` from ``start`` by ``d`` over ``ramp`` frames, then step until the
    reaction along ``d`` changes by less than ``rtol`` over 50 frames; its stiffness, N/m."""
    previous = None
    for frame in range(1, max_frames + 1):
        sim.touch_move(touch_id, start + min(1.0, frame / ramp) * d)
        assert not sim.step().diverged
        if frame >= ramp and (frame - ramp) % 50 == 0:
            stiffness = float(sim.touch_force(touch_id) @ d / (d @ d))
            if previous is not None and abs(stiffness - previous) <= rtol * abs(stiffness):
                return stiffness
            previous = stiffness
    raise AssertionError(f"the pull did not settle in {max_frames} frames (last {previous} N/m)")


@lru_cache(maxsize=16)
def beam_stiffness(pull: str, particles: int, iterations: int = 4, use_compliances: bool = False,
                   youngs_modulus: float = MYOCARDIUM_YOUNGS_MODULUS, spacing: float = MM) -> float:
    params = SolverParams(iterations=iterations, use_compliances=use_compliances,
                          youngs_modulus=youngs_modulus)
    scale = spacing / MM
    sim = pinned_beam(beam(particles, spacing), params, scale=scale)
    point, d = PULLS[pull]
    sim.touch_begin("pull", point * scale)
    return settle(sim, "pull", point * scale, d * scale)


# ---------------------------------------------------------------------- against finite elements


@pytest.mark.parametrize("pull", sorted(PULLS))
@pytest.mark.parametrize("particles", [600, 2100, 6000])
def test_beam_stiffness_is_within_20_percent_of_finite_elements(pull, particles):
    reference = fem_beam(pull)
    simulated = beam_stiffness(pull, particles)
    assert abs(simulated / reference - 1.0) <= FEM_BAND, (pull, particles, simulated, reference)


@pytest.mark.parametrize("pull", sorted(PULLS))
def test_beam_stiffness_is_the_same_from_600_to_6000_particles(pull):
    values = [beam_stiffness(pull, particles) for particles in (600, 2100, 6000)]
    assert max(values) / min(values) - 1.0 <= RESOLUTION_BAND, values


def test_beam_stiffness_is_the_same_at_every_iteration_count_once_settled():
    four, sixteen = beam_stiffness("bending", 2100, 4), beam_stiffness("bending", 2100, 16)
    assert sixteen == pytest.approx(four, rel=1e-3)


def test_solver_unit_compliances_miss_the_bands():
    """Without the calibration law (the expert path at its defaults) the same beams miss:
    the test above can fail."""
    values = [beam_stiffness("bending", particles, use_compliances=True) for particles in (600, 2100)]
    assert all(abs(v / fem_beam("bending") - 1.0) > FEM_BAND for v in values), values
    assert max(values) / min(values) - 1.0 > RESOLUTION_BAND, values


# ---------------------------------------------------------------------- physical truths


def test_force_is_proportional_to_youngs_modulus():
    soft = beam_stiffness("bending", 600)
    stiff = beam_stiffness("bending", 600, youngs_modulus=2 * MYOCARDIUM_YOUNGS_MODULUS)
    assert stiff == pytest.approx(2 * soft, rel=1e-3)


def test_stiffness_scales_with_the_size_of_the_body():
    """The same beam twice as large (2 mm voxels) pulled twice as far: the force is four
    times larger, the stiffness (force / displacement) twice: E L, as elasticity says."""
    small = beam_stiffness("bending", 600)
    large = beam_stiffness("bending", 600, spacing=2 * MM)
    assert large == pytest.approx(2 * small, rel=1e-3)


def test_forces_of_the_touch_and_the_pins_balance_once_settled():
    model = beam(600)
    sim = pinned_beam(model, SolverParams())
    point, d = PULLS["bending"]
    sim.touch_begin("pull", point)
    stiffness = settle(sim, "pull", point, d)
    forces = sim.forces()
    pins = [key for key in forces if key.startswith("pin")]
    assert set(forces) == {"pull", *pins} and len(pins) == len(np.unique(model.voxel_particle[model.voxels[:, 0] == 0]))
    pull = forces["pull"]
    assert pull @ d / (d @ d) == pytest.approx(stiffness)
    # the whole reaction, not only its part along the pull: the grabbed patch does not turn,
    # so bending the beam also pulls it along its axis, as in the FE model (clamped patch)
    reaction = fem_beam_solution("bending").reaction
    assert np.linalg.norm(pull - reaction) <= FEM_BAND * np.linalg.norm(reaction), (pull, reaction)
    total = pull + sum(forces[key] for key in pins)
    assert np.linalg.norm(total) < 1e-3 * np.linalg.norm(pull)  # nothing else pushes on the beam
    for key, force in forces.items():
        assert force.shape == (3,) and force.dtype == np.float64
        np.testing.assert_array_equal(sim.touch_force(key), force)


def test_touch_force_of_a_free_body_at_rest_is_zero_and_unknown_ids_raise():
    sim = Simulation(small_model(0))
    p = sim.rest_positions[0]
    sim.touch_begin("a", p)
    sim.step()
    np.testing.assert_allclose(sim.touch_force("a"), 0.0, atol=1e-9)  # a nanonewton: round-off
    sim.pin("a")
    sim.touch_end("a")
    assert set(sim.forces()) == {"a"}  # pins report theirs too
    with pytest.raises(KeyError, match="'nobody'"):
        sim.touch_force("nobody")
    sim.unpin("a")
    assert sim.forces() == {}
    with pytest.raises(KeyError, match="'a'"):
        sim.touch_force("a")


def test_thirty_percent_stretch_does_not_invert_explode_or_stick():
    model = beam(600)
    sim = pinned_beam(model, SolverParams())
    point = PULLS["stretch"][0]
    sim.touch_begin("pull", point)
    pull = np.array([0.3 * BEAM_SHAPE[0] * MM, 0.0, 0.0])
    for frame in range(1, 121):  # 1 s to stretch by 30 mm, 1 s held
        sim.touch_move("pull", point + min(1.0, frame / 60) * pull)
        report = sim.step()
        assert not report.diverged and report.max_speed < 1.0
    stretched = sim.positions
    assert stretched[:, 0].max() - model.particles[:, 0].max() > 0.2 * pull[0]
    ptr, idx, _ = build_groups(model.edges, model.n_particles)
    mass = sim.masses
    for i in range(model.n_particles):  # every group's best linear fit keeps its orientation
        members = idx[ptr[i]:ptr[i + 1]]
        w = mass[members][:, None]
        rest = model.particles[members] - (w * model.particles[members]).sum(0) / w.sum()
        now = stretched[members] - (w * stretched[members]).sum(0) / w.sum()
        if np.linalg.matrix_rank(rest, tol=1e-9) == 3:
            assert np.linalg.det((w * now).T @ rest @ np.linalg.inv((w * rest).T @ rest)) > 0.0
    pulled_error = sim.shape_error()
    assert pulled_error > 1e-3
    sim.touch_end("pull")
    for _ in range(300):  # 5 s
        assert not sim.step().diverged
    assert sim.shape_error() < 0.05 * pulled_error


# ---------------------------------------------------------------------- the law and the grab


def test_calibration_law_on_two_particles():
    mass = np.array([2.0, 3.0])
    offsets = np.array([[-0.6, 0.0, 0.0], [0.4, 0.0, 0.0], [-0.6, 0.0, 0.0], [0.4, 0.0, 0.0]]) * MM
    ptr, idx = np.array([0, 2, 4]), np.array([0, 1, 0, 1])
    extent = group_extents(mass, offsets, ptr, idx)
    np.testing.assert_allclose(extent, (2.0 * 0.36 + 3.0 * 0.16) * MM**2)
    k = shape_stiffness(np.array([1e-9, 2e-9]), extent, 1e4)
    np.testing.assert_allclose(k, SHAPE_CALIBRATION * 1e4 * np.array([1e-9, 2e-9]) / extent)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="youngs_modulus"):
            shape_stiffness(np.ones(2), extent, bad)


def test_group_stiffness_follows_the_parameters():
    model = small_model(0)
    sim = Simulation(model)
    physical = sim.group_stiffness
    assert np.all(physical > 0) and np.all(np.isfinite(physical))
    sim.set_params(sim.params.replace(youngs_modulus=3 * MYOCARDIUM_YOUNGS_MODULUS))
    np.testing.assert_allclose(sim.group_stiffness, 3 * physical, rtol=1e-12)
    sim.set_params(sim.params.replace(use_compliances=True, shape_compliance=1e-3))
    np.testing.assert_allclose(sim.group_stiffness, 1e3)


@pytest.mark.parametrize("value", [0.0, -5.0, math.nan, math.inf, "soft", True])
def test_bad_youngs_modulus_is_refused_and_the_old_value_kept(value):
    problems = validate(SolverParams(youngs_modulus=value))
    assert problems and all("youngs_modulus" in p for p in problems)
    sim = Simulation(small_model(0))
    before = sim.group_stiffness
    with pytest.raises(ValueError, match="youngs_modulus"):
        sim.set_params(sim.params.replace(youngs_modulus=value))
    assert sim.params.youngs_modulus == MYOCARDIUM_YOUNGS_MODULUS
    np.testing.assert_array_equal(sim.group_stiffness, before)
    with pytest.raises(ValueError, match="youngs_modulus"):
        Simulation(small_model(0), SolverParams(youngs_modulus=value))


@pytest.mark.parametrize("field, value", [("touch_radius", -1e-3), ("touch_radius", math.nan),
                                          ("use_compliances", 1)])
def test_bad_touch_radius_and_switch_are_refused(field, value):
    assert any(field in p for p in validate(SolverParams(**{field: value})))


def test_radius_grab_takes_the_material_in_the_ball():
    model = small_model(0)
    radius = 2.5 * MM
    sim = Simulation(model, SolverParams(touch_radius=radius))
    point = model.voxel_positions()[0] + np.array([0.3, -0.2, 0.1]) * MM
    state = sim.touch_begin("a", point)
    inside = np.linalg.norm(model.voxel_positions() - point, axis=1) <= radius
    expected = np.unique(model.voxel_particle[inside])
    np.testing.assert_array_equal(np.sort(state.particles), expected)
    counts = np.bincount(model.voxel_particle, minlength=model.n_particles)
    for particle, share, offset, goal in zip(state.particles, state.shares, state.offsets, state.goals):
        mine = inside & (model.voxel_particle == particle)
        assert share == pytest.approx(mine.sum() / counts[particle])
        centre = model.voxel_positions()[mine].mean(axis=0)  # at rest: the grabbed voxels' centre
        np.testing.assert_allclose(model.particles[particle] + offset, centre, atol=1e-15)
        np.testing.assert_allclose(point + goal, centre, atol=1e-15)
    np.testing.assert_allclose(state.anchor_rest, point, atol=1e-15)
    # the grabbed patch translates with the virtual particle without turning: a free body follows
    d = np.array([1.0, 0.5, -0.2]) * MM
    sim.touch_move("a", point + d)
    for _ in range(300):
        sim.step()
    np.testing.assert_allclose(sim.positions - model.particles, np.broadcast_to(d, model.particles.shape),
                               atol=1e-3 * np.linalg.norm(d))
    np.testing.assert_allclose(np.abs(sim.orientations[:, 3]), 1.0, atol=1e-6)
    # with no voxel inside the ball (a point off the model), the touch_particles nearest ones
    far = Simulation(model, SolverParams(touch_radius=radius, touch_particles=3)).touch_begin("b", point + 1.0)
    assert len(far.particles) == 3 and np.all(far.shares == 1.0) and np.all(far.goals == 0.0)


def test_weighted_group_matching_matches_numpy(rng):
    model = small_model(0)
    sim = Simulation(model)
    n = model.n_particles
    ptr, idx = sim._group_ptr, sim._group_idx  # the kernels see the internal numbering
    x = sim._rest + rng.normal(scale=3e-4, size=(n, 3))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    terms = np.empty((n, 12))
    kernels._member_terms(q, x, sim._mass, sim._moments, sim._centre, terms)
    weight = rng.uniform(0.5, 2.0, n)
    outputs = []
    for group_weight in (None, weight):
        q_out, rot, centroid = np.empty((n, 4)), np.empty((n, 3, 3)), np.empty((n, 3))
        t_out, goal_sum = np.empty((n, 12)), np.empty((n + 1, 3))
        args = (terms, sim._mass, sim._moments, sim._centre, ptr, idx, sim._offsets,
                sim._group_mass, q, 20, False, q_out, rot, centroid, t_out, goal_sum,
                sim._splits[1], np.empty((0, 12)))
        if group_weight is None:
            kernels._match_groups(*args)
        else:
            kernels._match_groups(*args, group_weight)
        outputs.append((rot.copy(), centroid.copy(), goal_sum[:n].copy()))
    (rot, centroid, plain), (rot_w, centroid_w, weighted) = outputs
    np.testing.assert_array_equal(rot, rot_w)
    np.testing.assert_array_equal(centroid, centroid_w)
    expected_plain, expected = np.zeros((n, 3)), np.zeros((n, 3))
    for i in range(n):
        for e in range(ptr[i], ptr[i + 1]):
            goal = centroid[i] + rot[i] @ sim._offsets[e]
            expected_plain[idx[e]] += goal
            expected[idx[e]] += weight[i] * goal
    np.testing.assert_allclose(plain, expected_plain, rtol=1e-13)
    np.testing.assert_allclose(weighted, expected, rtol=1e-13)


def test_a_weak_tether_brings_a_stiff_body_home():
    """The tether is a weak spring on every particle; the physical groups are ~1000x stiffer
    than the inertia term, which must not stop the tether from moving the body as a whole."""
    model = small_model(0)
    sim = Simulation(model, SolverParams(tether=True, tether_compliance=1e-3))
    assert sim.group_stiffness.min() > 100 / 1e-3  # the groups are far stiffer than the tether
    shift = np.array([4.0, -2.0, 1.0]) * MM
    sim.set_state(model.particles + shift, np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))
    for _ in range(300):  # 5 s
        assert not sim.step().diverged
    assert np.max(np.linalg.norm(sim.positions - model.particles, axis=1)) < 1e-3 * np.linalg.norm(shift)
