"""The parallel kernels (issue 16, item 4): bitwise the serial results, the partition of a
scatter into blocks, and the timing choice of ``threads=0``."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from conftest import data_file
from dual_model_sim import kernels, threads
from dual_model_sim import skinning
from dual_model_sim.params import SolverParams
from dual_model_sim.skinning import Skinner
from dual_model_sim.solver import Simulation
from sim_models import small_model

two_cores = pytest.mark.skipif(threads.available_cores() < 2, reason="needs two cores for two threads")


@lru_cache(maxsize=1)
def _real_model():
    from dual_model_builder.pipeline import build_dual_model
    from dual_model_builder.volume import load_volume

    volume = load_volume(data_file("hvsmr2016/pat4-label.nii.gz"), labels=[1, 2])
    return build_dual_model(volume, particles=1500)


@pytest.fixture(params=["synthetic", "hvsmr-pat4"])
def model(request):
    return small_model(0, particles=400) if request.param == "synthetic" else _real_model()


# ------------------------------------------------------------------ the partition


def _random_scatter(rng, rows=60, columns=40):
    counts = rng.integers(0, 6, size=rows)
    ptr = np.concatenate([[0], np.cumsum(counts)])
    cols = np.concatenate([np.sort(rng.choice(columns, size=c, replace=False)) for c in counts]).astype(np.int64)
    return ptr, cols, columns


@pytest.mark.parametrize("blocks", [2, 3, 7])
def test_partition_leaves_out_exactly_the_columns_of_two_blocks(rng, blocks):
    ptr, cols, n_columns = _random_scatter(rng)
    split = threads.partition(ptr, cols, n_columns, blocks)
    bounds = split.blocks.astype(np.int64)
    assert bounds[0] == 0 and bounds[-1] == ptr.shape[0] - 1 and np.all(np.diff(bounds) > 0)
    row_of = np.repeat(np.arange(ptr.shape[0] - 1), np.diff(ptr))
    block_of = np.searchsorted(bounds, row_of, side="right") - 1
    for column in range(n_columns):
        mine = np.flatnonzero(cols == column)
        crossing = np.unique(block_of[mine]).shape[0] > 1
        assert bool(split.boundary[column]) == crossing
        # a boundary column's entries go to its block's spare column, the others to itself
        expected = n_columns + block_of[mine] if crossing else np.full(mine.shape[0], column)
        np.testing.assert_array_equal(split.targets[mine], expected)
    listed = np.flatnonzero(split.boundary)
    np.testing.assert_array_equal(split.columns, listed)
    for k, column in enumerate(listed):  # every entry of the column, in row order
        entries = split.entries[int(split.ptr[k]):int(split.ptr[k + 1])].astype(np.int64)
        np.testing.assert_array_equal(entries, np.flatnonzero(cols == column))
        np.testing.assert_array_equal(split.rows[int(split.ptr[k]):int(split.ptr[k + 1])], row_of[entries])
    np.testing.assert_array_equal(split.left_out.astype(bool),
                                  np.bincount(row_of[split.boundary[cols] == 1], minlength=ptr.shape[0] - 1) > 0)


def test_one_block_is_the_serial_scatter(rng):
    ptr, cols, n_columns = _random_scatter(rng)
    split = threads.partition(ptr, cols, n_columns, 1)
    np.testing.assert_array_equal(split.blocks, [0, ptr.shape[0] - 1])
    assert split.columns.shape[0] == 0 and not split.boundary.any() and not split.left_out.any()
    np.testing.assert_array_equal(split.targets, cols)


# ------------------------------------------------------------------ bitwise equal


def _drive(sim: Simulation, model, steps: int = 12) -> None:
    rng = np.random.default_rng(3)
    far = model.particles[int(np.argmax(model.particles[:, 0]))]
    near = model.particles[int(np.argmin(model.particles[:, 0]))]
    sim.touch_begin("pull", far)
    sim.touch_begin("pin", near)
    sim.pin("pin")
    for step in range(steps):
        sim.touch_move("pull", far + (step / steps) * np.array([6e-3, 2e-3, -1e-3]) + rng.normal(scale=1e-5, size=3))
        sim.step()


@two_cores
def test_two_threads_step_bitwise_like_one(model):
    labels = np.unique(model.particle_label) if getattr(model, "particle_label", None) is not None else []
    materials = {f"label_{int(label)}": 9e3 * (i + 1) for i, label in enumerate(labels) if label > 0}
    params = SolverParams(materials=materials) if len(materials) > 1 else SolverParams()
    one, two = Simulation(model, params, threads=1), Simulation(model, params, threads=2)
    assert (one.threads, two.threads) == (1, 2)
    assert two._splits[2].columns.shape[0] > 0  # the gather of boundary members runs
    _drive(one, model)
    _drive(two, model)
    np.testing.assert_array_equal(one.positions, two.positions)
    np.testing.assert_array_equal(one.orientations, two.orientations)
    np.testing.assert_array_equal(one.velocities, two.velocities)
    for touch_id, force in one.forces().items():
        np.testing.assert_array_equal(force, two.forces()[touch_id])


@two_cores
@pytest.mark.parametrize("normals", skinning.NORMALS)
@pytest.mark.parametrize("rigid_fans", [True, False])
def test_two_threads_skin_bitwise_like_one(model, normals, rigid_fans, monkeypatch):
    monkeypatch.setattr(skinning, "RIGID_FAN_MAX_OPEN", 1.0 if rigid_fans else 0.0)
    sim = Simulation(model)
    _drive(sim, model, steps=6)
    one, two = Skinner(model, normals=normals, threads=1), Skinner(model, normals=normals, threads=2)
    assert one._use_rigid_fans == rigid_fans
    a = one.skin(sim.positions, sim.orientations)
    b = two.skin(sim.positions, sim.orientations)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    if normals == "mesh":
        assert two._face_normals[2][0].columns.shape[0] > 0  # boundary corners gathered


@pytest.mark.parametrize("blocks", [3, 5])
def test_group_matching_in_more_blocks_than_threads_is_bitwise_serial(model, blocks, rng):
    """The twins' result does not depend on the blocks either (numba runs them on whatever
    threads it has): group matching and goal sums for 3 and 5 blocks equal the serial."""
    sim = Simulation(model)
    n = model.n_particles
    ptr, idx = sim._group_ptr, sim._group_idx
    x = sim._rest + rng.normal(scale=3e-4, size=(n, 3))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    terms = np.empty((n, 12))
    kernels._member_terms(q, x, sim._mass, sim._moments, sim._centre, terms)
    results = []
    for count, run in ((1, kernels), (blocks, kernels.parallel)):
        split = threads.partition(ptr, idx, n, count)
        goal_sum = np.full((n + count, 3), np.nan)
        frame = np.full((n, 12), np.nan)
        out = (np.zeros((n, 4)), np.zeros((n, 3, 3)), np.zeros((n, 3)), np.zeros((n, 12)))
        run._match_groups(terms, sim._mass, sim._moments, sim._centre, ptr.astype(np.uint64),
                          idx.astype(np.uint32), sim._offsets, sim._group_mass, q, 20, False, *out,
                          goal_sum, split, frame, sim._groups.weight)
        run._gather_goals(sim._offsets, split, frame, goal_sum)
        results.append((*out, goal_sum[:n]))
    for serial, parallel in zip(*results):
        np.testing.assert_array_equal(serial, parallel)


# ------------------------------------------------------------------ choosing


def test_adaptive_keeps_the_faster_and_follows_a_change():
    chooser = threads.Adaptive(2, period=20, trial=4, margin=0.9)
    cost = {1: 10.0, 2: 6.0}

    def run(calls: int) -> list[int]:
        seen = []
        for _ in range(calls):
            seen.append(chooser.threads)
            chooser.record(cost[chooser.threads])
        return seen

    first = run(5 + 5)  # 1 loading call + 4 timed, on each
    assert first == [2] * 5 + [1] * 5
    assert chooser.chosen == 2 and chooser.times == {2: 6.0, 1: 10.0}
    assert run(20) == [2] * 20
    cost[2] = 25.0  # the other core got busy: the next round sees it
    run(4 + 4)
    assert chooser.chosen == 1 and chooser.switches == 1
    assert run(20) == [1] * 20
    cost[2] = 9.5  # faster, but not by the margin: one thread stays
    run(8)
    assert chooser.chosen == 1


def test_adaptive_leaves_out_the_loading_call():
    chooser = threads.Adaptive(2, period=5, trial=2)
    for seconds in (5.0, 1.0, 1.0):  # 5 s: the first parallel call loaded its kernels
        chooser.record(seconds)
    assert chooser.times[2] == 1.0


@pytest.mark.parametrize("bad", [-1, 1.5, "2", True])
def test_bad_thread_counts_are_refused(bad):
    with pytest.raises(ValueError, match="threads must be an integer >= 0"):
        Simulation(small_model(0), threads=bad)
    with pytest.raises(ValueError, match="threads must be an integer >= 0"):
        Skinner(small_model(0), threads=bad)
    with pytest.raises(ValueError, match="Adaptive needs"):
        threads.Adaptive(1)


def test_auto_keeps_a_small_model_on_one_thread():
    sim, skinner = Simulation(small_model(0), threads=0), Skinner(small_model(0), threads=0)
    assert sim.threads == skinner.threads == 1
    assert sim.kernel_threads.adaptive is None and skinner.kernel_threads.adaptive is None


@two_cores
def test_auto_times_both_on_a_large_model(monkeypatch):
    monkeypatch.setattr(threads, "AUTO_MIN_PARTICLES", 100)
    sim = Simulation(small_model(0), threads=0)
    assert sim.kernel_threads.max_threads == 2 and sim.kernel_threads.adaptive is not None
    reference = Simulation(small_model(0), threads=1)
    for _ in range(2 * (sim.kernel_threads.adaptive.trial + 1)):
        sim.step()
        reference.step()
    assert set(sim.kernel_threads.adaptive.times) == {1, 2} and sim.kernel_threads.adaptive.chosen in (1, 2)
    np.testing.assert_array_equal(sim.positions, reference.positions)
