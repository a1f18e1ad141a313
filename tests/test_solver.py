"""Oriented-particles solver: fixed points, touches and pins, health, kernels vs naive_sim."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import naive_sim
from msgs_py.model_file import DualModel
from dual_model_sim import kernels, threads
from dual_model_sim.params import SolverParams, validate
from dual_model_sim.solver import (Simulation, build_groups, particle_mass_and_moments,
                                   rigid_shape_error)
from sim_models import blob_mask, block_model, small_model

# Stated tolerances (metres).  The model is ~15 mm across.
REST_DRIFT_M = 1e-12       # rest pose over 10 000 steps: round-off only
RIGID_DRIFT_M = 1e-9       # a rigid motion of the rest pose over 200 steps
SHAPE_RETURN_M = 1e-6      # shape error 5 s after a release


@pytest.fixture(scope="module", params=["small_model", "block_model"])
def model(request) -> DualModel:
    """The shared small model, and the numpy-only block model (a different clustering)."""
    if request.param == "small_model":
        return small_model(0)
    return block_model(blob_mask(), np.full(3, 1e-3), np.array([0.0, 0.01, 0.0]), np.eye(3), seed=1)


def _extreme(model: DualModel, axis: int, sign: float) -> np.ndarray:
    return model.particles[np.argmax(sign * model.particles[:, axis])].copy()


def _material_point(sim: Simulation, touch_id: str) -> np.ndarray:
    """Where the touch's links currently hold the touched point (mean over its particles)."""
    state = {**sim.touches, **sim.pins}[touch_id]
    x = sim.positions[state.particles]
    rot = Rotation.from_quat(sim.orientations[state.particles])
    return np.mean(x + rot.apply(state.offsets), axis=0)


# ---------------------------------------------------------------------- fixed points


@pytest.mark.slow
def test_rest_pose_does_not_move_over_10000_steps(model):
    sim = Simulation(model)
    for _ in range(10_000):
        report = sim.step()
        assert not report.diverged
    assert np.max(np.abs(sim.positions - model.particles)) < REST_DRIFT_M
    assert np.max(np.abs(sim.orientations - [0, 0, 0, 1])) < 1e-12


def test_rigid_motion_of_rest_pose_is_a_fixed_point(model):
    rot = Rotation.from_rotvec([0.7, -0.2, 1.1])
    t = np.array([0.02, 0.01, -0.03])
    positions = rot.apply(model.particles) + t
    quats = np.tile(rot.as_quat(), (model.n_particles, 1))
    sim = Simulation(model, SolverParams(tether=False))
    sim.set_state(positions, quats)
    for _ in range(200):
        sim.step()
    assert np.max(np.abs(sim.positions - positions)) < RIGID_DRIFT_M
    # orientation of every particle = its group's rotation = the rigid rotation (q or -q)
    dots = np.abs(np.einsum("ij,ij->i", sim.orientations, quats))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)


# ---------------------------------------------------------------------- touches and pins


def test_pull_moves_region_toward_target_and_shape_returns_after_release(model):
    # solver units: a shape compliance soft enough, against the tether, for the pull to deform
    sim = Simulation(model, SolverParams(tether=True, tether_compliance=1e-2, use_compliances=True))
    start = _extreme(model, 0, +1.0)
    target = start + np.array([4e-3, 1e-3, 0.0])
    sim.touch_begin("finger", start)
    for i in range(90):
        sim.touch_move("finger", start + min(1.0, (i + 1) / 30) * (target - start))
        assert not sim.step().diverged
    assert np.linalg.norm(_material_point(sim, "finger") - target) < 0.2 * np.linalg.norm(target - start)
    assert sim.shape_error() > 1e-4  # tethered: the pull deforms the model
    sim.touch_end("finger")
    assert sim.touches == {} and sim.pins == {}
    for _ in range(300):
        sim.step()
    assert sim.shape_error() < SHAPE_RETURN_M
    assert np.max(np.linalg.norm(sim.positions - model.particles, axis=1)) < 1e-5


def test_pinned_point_stays_while_another_touch_drags(model):
    sim = Simulation(model, SolverParams(touch_compliance=0.0))
    pin_point = _extreme(model, 0, -1.0)
    sim.touch_begin("pin", pin_point)
    sim.pin("pin")
    sim.touch_end("pin")
    assert list(sim.pins) == ["pin"] and sim.touches == {}
    np.testing.assert_allclose(sim.pins["pin"].anchor_rest, pin_point, atol=1e-12)
    np.testing.assert_allclose(sim.pins["pin"].target, pin_point)
    grab = _extreme(model, 0, +1.0)
    sim.touch_begin("drag", grab)
    for i in range(120):
        sim.touch_move("drag", grab + min(1.0, (i + 1) / 40) * np.array([3e-3, 2e-3, 0.0]))
        assert not sim.step().diverged
    assert np.linalg.norm(_material_point(sim, "pin") - pin_point) < 1e-6
    assert np.linalg.norm(_material_point(sim, "drag") - grab) > 2e-3
    assert sim.shape_error() > 1e-4
    sim.unpin("pin")
    assert sim.pins == {}


def test_twelve_simultaneous_touches(model):
    sim = Simulation(model, SolverParams(tether=True))
    centre = model.particles.mean(axis=0)
    directions = Rotation.from_rotvec(np.random.default_rng(3).normal(size=(12, 3))).apply([1.0, 0, 0])
    starts, targets = [], []
    for n, d in enumerate(directions):
        start = model.particles[np.argmax((model.particles - centre) @ d)]
        starts.append(start)
        targets.append(start + 2e-3 * d)
        sim.touch_begin(f"t{n}", start)
    assert len(sim.touches) == 12
    for i in range(60):
        for n in range(12):
            sim.touch_move(f"t{n}", starts[n] + min(1.0, (i + 1) / 20) * (targets[n] - starts[n]))
        report = sim.step()
        assert not report.diverged and report.touches == 12
    for n in range(12):
        before = np.linalg.norm(targets[n] - starts[n])
        assert np.linalg.norm(_material_point(sim, f"t{n}") - targets[n]) < 0.5 * before
    for n in range(12):
        sim.touch_end(f"t{n}")
    assert sim.touches == {}


def test_touch_ties_the_nearest_particles(model):
    sim = Simulation(model, SolverParams(touch_particles=5))
    point = model.particles[17] + np.array([2e-4, 0.0, 0.0])
    state = sim.touch_begin("a", point)
    d = np.linalg.norm(model.particles - point, axis=1)
    np.testing.assert_array_equal(np.sort(state.particles), np.sort(np.argsort(d, kind="stable")[:5]))
    np.testing.assert_allclose(state.anchor_rest, point, atol=1e-15)
    assert sim.nearest_particle_distance(point) == pytest.approx(2e-4, rel=1e-9)
    assert sim.nearest_particle_distance(model.particles[3]) == 0.0


def test_regrab_of_ended_pin_moves_it(model):
    sim = Simulation(model, SolverParams(tether=True))
    p = _extreme(model, 2, +1.0)
    sim.touch_begin("a", p)
    sim.pin("a")
    sim.touch_end("a")
    sim.touch_begin("a", p + 1.0)  # grabs the pin again; the point is ignored
    sim.touch_move("a", p + [0.0, 0.0, 2e-3])
    sim.touch_end("a")
    assert list(sim.pins) == ["a"]
    np.testing.assert_allclose(sim.pins["a"].target, p + [0.0, 0.0, 2e-3])
    assert sim.clear_pins() == 1 and sim.pins == {}


# ---------------------------------------------------------------------- energy, health, determinism


def test_damping_makes_kinetic_energy_decay(model):
    rng = np.random.default_rng(7)
    sim = Simulation(model, SolverParams(damping=3.0))
    sim.set_state(model.particles, np.tile([0.0, 0, 0, 1], (model.n_particles, 1)),
                  velocities=rng.normal(scale=0.05, size=(model.n_particles, 3)))
    initial = sim.kinetic_energy()
    energies = [sim.step().kinetic_energy for _ in range(180)]
    assert max(energies) <= initial
    assert energies[-1] < 1e-6 * initial
    assert energies[-1] < energies[60] < energies[0]


def test_same_inputs_give_identical_results(model):
    def run() -> tuple[np.ndarray, np.ndarray]:
        sim = Simulation(model)
        sim.touch_begin("a", _extreme(model, 1, +1.0))
        sim.touch_begin("b", _extreme(model, 1, -1.0))
        for i in range(40):
            sim.touch_move("a", _extreme(model, 1, +1.0) + [0.0, 1e-4 * i, 0.0])
            sim.step()
        sim.touch_end("a")
        for _ in range(20):
            sim.step()
        return sim.positions, sim.orientations

    x1, q1 = run()
    x2, q2 = run()
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(q1, q2)


def test_stiffness_means_the_same_at_any_rate(model):
    """Compliance form: the equilibrium of a stretch does not depend on dt, sub-steps, iterations."""
    widths = []
    for params in (SolverParams(), SolverParams(time_step=1 / 240), SolverParams(substeps=3, iterations=8)):
        sim = Simulation(model, params.replace(touch_compliance=1e-3))
        a, b = _extreme(model, 0, +1.0), _extreme(model, 0, -1.0)
        sim.touch_begin("a", a)
        sim.touch_begin("b", b)
        sim.touch_move("a", a + [3e-3, 0.0, 0.0])
        sim.touch_move("b", b - [3e-3, 0.0, 0.0])
        for _ in range(int(round(3.0 / params.time_step))):
            sim.step()
        widths.append(_material_point(sim, "a")[0] - _material_point(sim, "b")[0])
    assert widths[0] - (a[0] - b[0]) > 5e-4
    np.testing.assert_allclose(widths, widths[0], rtol=2e-3)


def test_speed_is_bounded(model):
    sim = Simulation(model, SolverParams(max_speed=0.5, touch_compliance=0.0))
    p = _extreme(model, 0, +1.0)
    sim.touch_begin("a", p)
    sim.touch_move("a", p + [0.05, 0.0, 0.0])  # 5 cm in one frame
    for _ in range(5):
        report = sim.step()
        assert report.max_speed <= 0.5 + 1e-12
        assert np.all(np.linalg.norm(sim.velocities, axis=1) <= 0.5 + 1e-12)


def test_diverging_step_is_undone_and_reported(model):
    sim = Simulation(model, SolverParams(divergence_factor=1.05, max_speed=100.0, touch_compliance=0.0))
    for _ in range(3):
        sim.step()
    before = sim.positions
    p = _extreme(model, 0, +1.0)
    sim.touch_begin("a", p)
    sim.touch_move("a", p + [0.05, 0.0, 0.0])
    report = sim.step()
    assert report.diverged and "restored" in report.message
    np.testing.assert_array_equal(sim.positions, before)
    assert np.all(sim.velocities == 0.0)
    assert np.all(np.isfinite(sim.positions)) and sim.diverged_steps == 1


def test_reset_returns_to_rest_and_releases_everything(model):
    sim = Simulation(model)
    p = _extreme(model, 0, +1.0)
    sim.touch_begin("a", p)
    sim.pin("a")
    sim.touch_move("a", p + [2e-3, 0, 0])
    for _ in range(10):
        sim.step()
    sim.reset()
    np.testing.assert_array_equal(sim.positions, model.particles)
    np.testing.assert_array_equal(sim.orientations, np.tile([0.0, 0, 0, 1], (model.n_particles, 1)))
    assert sim.touches == {} and sim.pins == {} and sim.kinetic_energy() == 0.0


# ---------------------------------------------------------------------- model preparation


def _block_model() -> DualModel:
    """Two particles, each a 2x2x2 block of 1 mm voxels, side by side."""
    voxels = np.argwhere(np.ones((4, 2, 2), dtype=bool)).astype(np.int32)
    voxel_particle = (voxels[:, 0] >= 2).astype(np.int32)
    spacing = np.array([1e-3, 1e-3, 1e-3])
    centres = np.array([[0.5e-3, 0.5e-3, 0.5e-3], [2.5e-3, 0.5e-3, 0.5e-3]])
    vertices = np.array([[0.0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0]])
    return DualModel(
        particles=centres, edges=np.array([[0, 1]], dtype=np.int32), vertices=vertices,
        faces=np.array([[0, 1, 2]], dtype=np.int32), weights_indptr=np.array([0, 1, 2, 3]),
        weights_indices=np.array([0, 0, 0]), weights_data=np.ones(3, np.float32), voxels=voxels,
        voxel_particle=voxel_particle, vertex_voxel=np.zeros(3, np.int32),
        reduced_vertex_indptr=np.array([0, 1, 2, 3]), reduced_vertex_indices=np.array([0, 1, 2]),
        spacing=spacing, origin=np.zeros(3), direction=np.eye(3), shape=np.array([4, 2, 2]))


def test_ellipsoid_moments_are_the_voxels_second_moments():
    mass, moments = particle_mass_and_moments(_block_model())
    # a solid 2 mm cube: second moment (2 mm)² / 12 per axis, no cross terms
    np.testing.assert_allclose(moments, np.broadcast_to(np.eye(3) * (2e-3) ** 2 / 12, (2, 3, 3)), atol=1e-20)
    np.testing.assert_allclose(mass, 8 * 1e-9 * 1060.0)


def test_moments_of_real_clusters_are_symmetric_positive(model):
    _, moments = particle_mass_and_moments(model)
    np.testing.assert_array_equal(moments, np.swapaxes(moments, 1, 2))
    assert np.all(np.linalg.eigvalsh(moments) >= (0.5e-3) ** 2 / 5 * (1 - 1e-9))


def test_groups_are_particle_plus_neighbours(model):
    ptr, members, transpose = build_groups(model.edges, model.n_particles)
    for i in (0, 5, model.n_particles - 1):
        neighbours = np.concatenate([model.edges[model.edges[:, 0] == i, 1],
                                     model.edges[model.edges[:, 1] == i, 0], [i]])
        np.testing.assert_array_equal(members[ptr[i]:ptr[i + 1]], np.sort(neighbours))
    rows = np.repeat(np.arange(model.n_particles), np.diff(ptr))
    np.testing.assert_array_equal(rows[transpose], members)
    np.testing.assert_array_equal(members[transpose], rows)


def test_rigid_shape_error_ignores_rigid_motions(model):
    rot = Rotation.from_rotvec([0.3, 0.2, -0.5])
    mass = np.ones(model.n_particles)
    assert rigid_shape_error(rot.apply(model.particles) + 1.0, model.particles, mass) < 1e-12
    bent = model.particles.copy()
    bent[:, 0] *= 1.1
    assert rigid_shape_error(bent, model.particles, mass) > 1e-4


# ---------------------------------------------------------------------- kernels vs naive_sim


@pytest.fixture(scope="module")
def prepared(model):
    # the kernels see the solver's internal numbering (particle_order): use its arrays
    sim = Simulation(model)
    mass, moments = sim._mass, sim._moments
    ptr, idx = sim._group_ptr, sim._group_idx
    _, _, transpose = build_groups(model.edges, model.n_particles)
    return sim, mass, moments, ptr, idx, transpose


def test_group_rest_matches_naive(model, prepared):
    sim, mass, _, ptr, idx, _ = prepared
    n = model.n_particles
    centroid, offsets, group_mass = np.empty((n, 3)), np.empty((idx.shape[0], 3)), np.empty(n)
    centre = np.array([0.01, -0.02, 0.03])  # any shift: the rest centroids do not depend on it
    kernels._group_rest(sim._rest, mass, centre, ptr, idx, centroid, offsets, group_mass)
    ref = naive_sim.group_rest(sim._rest, mass, ptr, idx)
    np.testing.assert_allclose(centroid, ref[0], atol=1e-15)
    np.testing.assert_allclose(offsets, ref[1], atol=1e-15)
    np.testing.assert_allclose(group_mass, ref[2], rtol=1e-14)


def test_predict_and_quaternions_match_naive(rng):
    n = 50
    x, v, w = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    q = Rotation.random(n, random_state=1).as_quat()
    gravity = np.array([0.0, -9.81, 0.0])
    x_pred, q_pred = np.empty((n, 3)), np.empty((n, 4))
    # h |ω| spans the series branch (< 0.05 rad) and the sin/cos branch
    w[: n // 2] *= 1e-3
    w[n // 2:] *= 20.0
    kernels._predict(x, v, q, w, gravity, 0.01, x_pred, q_pred)
    ref_x, ref_q = naive_sim.predict(x, v, q, w, gravity, 0.01)
    np.testing.assert_allclose(x_pred, ref_x, atol=1e-14)
    np.testing.assert_allclose(q_pred, ref_q * np.sign(np.einsum("ij,ij->i", q_pred, ref_q))[:, None],
                               atol=1e-15)
    mats = np.empty((n, 3, 3))
    kernels._quats_to_matrices(q, mats)
    np.testing.assert_allclose(mats, naive_sim.quats_to_matrices(q), atol=1e-14)


def test_ellipsoid_and_match_groups_match_naive(model, prepared, rng):
    sim, mass, moments, ptr, idx, _ = prepared
    n = model.n_particles
    x = sim._rest + rng.normal(scale=3e-4, size=(n, 3))
    q = Rotation.from_rotvec(rng.normal(scale=0.2, size=(n, 3))).as_quat()
    centre = sim._centre
    terms = np.empty((n, 12))
    kernels._member_terms(q, x, mass, moments, centre, terms)
    ell = naive_sim.ellipsoid_terms(q, mass, moments)
    np.testing.assert_allclose(terms[:, :9].reshape(n, 3, 3), ell, rtol=1e-12, atol=1e-30)
    np.testing.assert_allclose(terms[:, 9:], mass[:, None] * (x - centre), rtol=1e-15, atol=1e-30)
    for have_rot in (False, True):
        q_out, rot, centroid = np.empty((n, 4)), np.empty((n, 3, 3)), np.empty((n, 3))
        if have_rot:  # rot on entry = the matrices of q: the same result as rebuilding them
            kernels._quats_to_matrices(q, rot)
        terms_out, goal_sum = np.full((n, 12), np.nan), np.full((n + 1, 3), np.nan)
        kernels._match_groups(terms, mass, moments, centre, ptr, idx, sim._offsets, sim._group_mass,
                              q, 60, have_rot, q_out, rot, centroid, terms_out, goal_sum,
                              threads.partition(ptr, idx, n, 1), np.empty((0, 12)))
        goal_sum = goal_sum[:n]
        ref_rot, ref_centroid = naive_sim.match_groups(x, mass, ell, ptr, idx, sim._offsets,
                                                       sim._group_mass)
        np.testing.assert_allclose(centroid, ref_centroid, atol=1e-15)
        np.testing.assert_allclose(rot, ref_rot, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(q_out, axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(rot, naive_sim.quats_to_matrices(q_out), atol=1e-12)
        np.testing.assert_allclose(terms_out[:, :9].reshape(n, 3, 3),
                                   naive_sim.ellipsoid_terms(q_out, mass, moments), rtol=1e-9,
                                   atol=1e-30)
        assert np.all(np.isnan(terms_out[:, 9:]))  # left to the particle update
        np.testing.assert_allclose(goal_sum, naive_sim.goal_sums(rot, centroid, ptr, idx, sim._offsets,
                                                                 n), atol=1e-15)


def test_project_particles_and_touch_terms_match_naive(model, prepared, rng):
    sim, _, _, ptr, idx, _ = prepared
    n = model.n_particles
    x_pred = sim._rest + rng.normal(scale=3e-4, size=(n, 3))
    rot = Rotation.random(n, random_state=2).as_matrix()
    centroid = sim._rest + rng.normal(scale=1e-4, size=(n, 3))
    q = Rotation.random(n, random_state=4).as_quat()
    links = rng.integers(0, n, size=30).astype(np.int32)
    offsets = rng.normal(scale=1e-3, size=(30, 3))
    targets = rng.normal(scale=1e-2, size=(30, 3))
    weights = rng.uniform(1.0, 10.0, size=30)
    tw, tt = np.empty(n), np.empty((n, 3))
    kernels._touch_terms(q, links, offsets, targets, weights, tw, tt)
    ref_tw, ref_tt = naive_sim.touch_terms(q, links, offsets, targets, weights, n)
    np.testing.assert_allclose(tw, ref_tw, rtol=1e-14)
    np.testing.assert_allclose(tt, ref_tt, atol=1e-13)
    goal_sum = naive_sim.goal_sums(rot, centroid, ptr, idx, sim._offsets, n)
    count = np.diff(ptr).astype(np.float64)
    out, terms = np.empty((n, 3)), np.full((n, 12), np.nan)
    mass, centre = sim._mass, sim._centre
    kernels._project_particles(x_pred, goal_sum, count, sim._rest, 3600.0, 5000.0, 2.0, tw, tt,
                               mass, centre, out, terms)
    ref = naive_sim.project_particles(x_pred, ptr, idx, sim._offsets, rot, centroid,
                                      sim._rest, 3600.0, 5000.0, 2.0, tw, tt)
    np.testing.assert_allclose(out, ref, atol=1e-14)
    np.testing.assert_array_equal(terms[:, 9:], mass[:, None] * (out - centre))
    assert np.all(np.isnan(terms[:, :9]))


def test_update_velocities_matches_naive(rng):
    n = 40
    h = 0.01
    x_start = rng.normal(size=(n, 3))
    x = x_start + rng.normal(scale=0.02, size=(n, 3))
    q_start = Rotation.random(n, random_state=5).as_quat()
    # rotations from 1e-4 to 0.5 rad: the series and the arctan2 branch
    rotvec = rng.normal(size=(n, 3)) * np.geomspace(1e-4, 0.5, n)[:, None]
    q = (Rotation.from_rotvec(rotvec) * Rotation.from_quat(q_start)).as_quat()
    ref = naive_sim.update_velocities(x_start, x, q_start, q, h, 0.97, 2.0, 4.0)
    x_out = x.copy()
    v, w, speed, rate = np.empty((n, 3)), np.empty((n, 3)), np.empty(n), np.empty(n)
    kernels._update_velocities(x_start, x_out, q_start, q, h, 0.97, 2.0, 4.0, v, w, speed, rate)
    for got, expected in zip((x_out, v, w, speed, rate), ref):
        np.testing.assert_allclose(got, expected, atol=1e-9)


# ---------------------------------------------------------------------- bad inputs


def test_bad_inputs_raise_value_error(model):
    sim = Simulation(model)
    p = model.particles[0]
    with pytest.raises(ValueError, match="has not begun"):
        sim.touch_move("nobody", p)
    with pytest.raises(ValueError, match="unknown touch"):
        sim.touch_end("nobody")
    with pytest.raises(ValueError, match="unknown touch"):
        sim.pin("nobody")
    with pytest.raises(ValueError, match="not pinned"):
        sim.unpin("nobody")
    with pytest.raises(ValueError, match="NaN"):
        sim.touch_begin("a", [np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="shape"):
        sim.touch_begin("a", [0.0, 0.0])
    with pytest.raises(ValueError, match="non-empty string"):
        sim.touch_begin("", p)
    sim.touch_begin("a", p)
    with pytest.raises(ValueError, match="already begun"):
        sim.touch_begin("a", p)
    with pytest.raises(ValueError, match="inf"):
        sim.touch_move("a", [np.inf, 0.0, 0.0])
    with pytest.raises(ValueError, match="iterations"):
        sim.set_params(SolverParams(iterations=0))
    with pytest.raises(ValueError, match="time_step"):
        Simulation(model, SolverParams(time_step=-1.0))
    with pytest.raises(ValueError, match="positions"):
        sim.set_state(np.zeros((2, 3)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="NaN"):
        sim.nearest_particle_distance([np.nan, 0, 0])
    assert sim.step().diverged is False


def test_params_validate_and_describe_every_field():
    assert validate(SolverParams()) == []
    problems = validate(SolverParams(substeps=2.5, damping=-1.0, tether="yes", gravity=(0.0, 1.0),
                                     max_speed=float("nan"), time_step=0.0))
    text = "; ".join(problems)
    for name in ("substeps", "damping", "tether", "gravity", "max_speed", "time_step"):
        assert name in text
    assert validate("not params") == ["expected SolverParams, got str"]
    for f in dataclasses.fields(SolverParams):
        assert f.metadata["description"] and f.metadata["unit"]


def test_internal_numbering_is_invisible(model, rng):
    sim = Simulation(model)
    order = sim._order
    assert sorted(order.tolist()) == list(range(model.n_particles))
    np.testing.assert_array_equal(sim.rest_positions, model.particles)
    np.testing.assert_array_equal(sim.positions, model.particles)
    ptr, idx, _ = build_groups(model.edges, model.n_particles)
    np.testing.assert_array_equal(sim.groups[0], ptr)
    np.testing.assert_array_equal(sim.groups[1], idx)
    x = model.particles + rng.normal(scale=1e-4, size=(model.n_particles, 3))
    q = Rotation.from_rotvec(rng.normal(scale=0.1, size=(model.n_particles, 3))).as_quat()
    v = rng.normal(scale=1e-3, size=(model.n_particles, 3))
    sim.set_state(x, q, velocities=v, angular_velocities=2 * v)
    np.testing.assert_array_equal(sim.positions, x)
    np.testing.assert_allclose(sim.orientations, q, atol=1e-15)
    np.testing.assert_array_equal(sim.velocities, v)
    np.testing.assert_array_equal(sim.angular_velocities, 2 * v)
    # a touch names model particles and pulls the model particle nearest its point
    j = int(np.argmax(model.particles[:, 2]))
    state = sim.touch_begin("t", x[j])
    assert state.particles[0] == j
    sim.touch_move("t", x[j] + [0.0, 0.0, 2e-3])
    before = sim.positions[j, 2]
    for _ in range(5):
        sim.step()
    assert sim.positions[j, 2] > before


def test_health_kernel_matches_numpy(rng):
    n = 30
    x, v, w = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    q = Rotation.random(n, random_state=6).as_quat()
    mass, speed, rate = rng.uniform(0.1, 1.0, n), rng.uniform(0, 3, n), rng.uniform(0, 9, n)
    centre = np.zeros(3)
    code, energy, top, top_rate = kernels._health(x, q, v, w, mass, centre, 10.0, speed, rate)
    assert code == 0
    assert energy == pytest.approx(0.5 * np.sum(mass * np.sum(v * v, axis=1)), rel=1e-12)
    assert (top, top_rate) == (speed.max(), rate.max())
    assert kernels._health(x, q, v, w, mass, centre, 0.1, speed, rate)[0] == 2
    x[3, 1] = np.nan
    assert kernels._health(x, q, v, w, mass, centre, 10.0, speed, rate)[0] == 1
