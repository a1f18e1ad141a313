"""Snapshots of the solver's state: a restore makes the following steps bitwise the same."""

from __future__ import annotations

import numpy as np
import pytest

from dual_model_sim.params import SolverParams
from dual_model_sim.snapshot import snapshot_from_arrays, snapshot_to_arrays
from dual_model_sim.solver import Simulation
from sim_models import small_model


def _busy(sim: Simulation) -> None:
    """Touches, a pin and a radius grab, stepped into motion."""
    x = sim.positions
    sim.touch_begin("pin", x[0])
    sim.pin("pin")
    sim.touch_end("pin")
    sim.touch_begin("pull", x[-1])
    for k in range(12):
        sim.touch_move("pull", x[-1] + np.array([0.0, 0.0, 2e-4 * k]))
        sim.step()


def _run(sim: Simulation, target: np.ndarray, steps: int = 10) -> np.ndarray:
    out = []
    for k in range(steps):
        sim.touch_move("pull", target + np.array([1e-4 * k, 0.0, 0.0]))
        sim.step()
        out.append(np.concatenate([sim.positions.ravel(), sim.orientations.ravel(), sim.velocities.ravel()]))
    return np.array(out)


@pytest.mark.parametrize("through_arrays", [False, True])
def test_a_restored_snapshot_continues_bitwise(through_arrays):
    model = small_model(0)
    sim = Simulation(model, SolverParams(touch_radius=2e-3, damping=1.0))
    _busy(sim)
    snap = sim.snapshot()
    if through_arrays:
        snap = snapshot_from_arrays({k: v.copy() for k, v in snapshot_to_arrays(snap).items()})
    target = sim.touches["pull"].target.copy()
    expected = _run(sim, target)
    fresh = Simulation(model, SolverParams())
    fresh.restore(snap)
    assert fresh.steps == snap.steps and fresh.params == snap.params
    assert sorted(fresh.pins) == ["pin"] and sorted(fresh.touches) == ["pull"]
    got = _run(fresh, target)
    assert np.array_equal(got, expected)


def test_a_snapshot_of_another_model_is_refused_and_nothing_changes():
    sim = Simulation(small_model(0), SolverParams())
    _busy(sim)
    other = Simulation(small_model(0, particles=200), SolverParams())
    before = other.snapshot()
    with pytest.raises(ValueError, match="particles"):
        other.restore(sim.snapshot())
    assert np.array_equal(other.positions, before.positions) and other.steps == before.steps


@pytest.mark.parametrize("name, value, match", [
    ("positions", lambda a: a[:-1], "shape"),
    ("orientations", lambda a: np.full_like(a, np.nan), "NaN"),
    ("touch_counts", lambda a: a + 1, "add up"),
    ("params_json", lambda a: a[:-3], "malformed"),
    ("snapshot_format", lambda a: a + 1, "format"),
    ("touch_particles", lambda a: a + 10_000, "outside"),
])
def test_malformed_snapshot_arrays_are_refused_with_the_reason(name, value, match):
    sim = Simulation(small_model(0), SolverParams())
    _busy(sim)
    arrays = snapshot_to_arrays(sim.snapshot())
    arrays[name] = value(arrays[name])
    with pytest.raises(ValueError, match=match):
        snapshot_from_arrays(arrays)
