"""The solver's complete state, as one value and as named arrays (keyframes, restores).

:meth:`dual_model_sim.solver.Simulation.snapshot` returns a :class:`Snapshot`: everything
the next step reads, so a :meth:`~dual_model_sim.solver.Simulation.restore` of it on a
simulation of the same model makes the following steps bitwise the same as the original's
(tested).  Work arrays are not state: every step rebuilds them from what is here.

:func:`snapshot_to_arrays` / :func:`snapshot_from_arrays` turn a snapshot into a flat
``{name: ndarray}`` (numbers only, no pickles: ``numpy.savez`` holds it, and so does any
byte payload on the wire) and back, refusing with a ``ValueError`` anything malformed.
Parameters travel as JSON text (one uint8 array), exactly: Python's float repr round-trips.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from typing import Mapping

import numpy as np

from .params import SolverParams
from .virtual import ProbeState, TouchState

__all__ = ["SNAPSHOT_FORMAT", "Snapshot", "snapshot_from_arrays", "snapshot_to_arrays"]

#: Version of the array layout of :func:`snapshot_to_arrays`.
SNAPSHOT_FORMAT = 2


@dataclass(frozen=True, eq=False)
class Snapshot:
    """A simulation's state, model order (see the module docstring).

    Attributes
    ----------
    positions, velocities, angular_velocities : (P, 3) float64
    orientations : (P, 4) float64, xyzw
    pressures : (P,) float64
        Each group's Poisson multiplier π_i, J (its volumetric stress times its volume).
    strains : (P,) float64
        Each group's volumetric strain at the last iteration (the multiplier's damping).
    touches : tuple of TouchState
        Touches and pins, in the solver's link order (copies).
    probes : tuple of ProbeState
        Probes, in the solver's order (copies).
    params : SolverParams
    steps, diverged_steps : int
    time_s : float
    """

    positions: np.ndarray
    orientations: np.ndarray
    velocities: np.ndarray
    angular_velocities: np.ndarray
    pressures: np.ndarray
    strains: np.ndarray
    touches: tuple[TouchState, ...]
    probes: tuple[ProbeState, ...]
    params: SolverParams
    steps: int
    time_s: float
    diverged_steps: int

    @property
    def n_particles(self) -> int:
        return int(self.positions.shape[0])


_STATE = ("positions", "orientations", "velocities", "angular_velocities", "pressures", "strains")


def _params_json(params: SolverParams) -> str:
    values = {f.name: getattr(params, f.name) for f in fields(params)}
    values["gravity"] = [float(g) for g in values["gravity"]]
    values["materials"] = [[key, float(value)] for key, value in values["materials"]]
    return json.dumps(values, sort_keys=True)


def _params_from_json(text: str) -> SolverParams:
    values = json.loads(text)
    if not isinstance(values, dict):
        raise ValueError("snapshot parameters must be a JSON object")
    known = {f.name for f in fields(SolverParams)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"snapshot parameters name unknown fields {unknown}")
    if "gravity" in values:
        values["gravity"] = tuple(values["gravity"])
    if "materials" in values:
        values["materials"] = tuple((str(k), v) for k, v in values["materials"])
    return SolverParams(**values)


def _text(value: str) -> np.ndarray:
    return np.frombuffer(value.encode("utf-8"), dtype=np.uint8).copy()


def _ragged(items, name: str, width: int | None, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    parts = [np.asarray(getattr(item, name), dtype=dtype) for item in items]
    counts = np.array([len(p) for p in parts], dtype=np.int64)
    shape = (0,) if width is None else (0, width)
    return (np.concatenate(parts) if parts else np.zeros(shape, dtype=dtype)), counts


def snapshot_to_arrays(snapshot: Snapshot) -> dict[str, np.ndarray]:
    """``{name: ndarray}`` of ``snapshot`` (float64 state exactly; see the module docstring)."""
    out: dict[str, np.ndarray] = {"snapshot_format": np.array([SNAPSHOT_FORMAT], dtype=np.int64)}
    for name in _STATE:
        out[name] = np.ascontiguousarray(getattr(snapshot, name), dtype=np.float64)
    out["counters"] = np.array([snapshot.steps, snapshot.diverged_steps], dtype=np.int64)
    out["time_s"] = np.array([snapshot.time_s], dtype=np.float64)
    out["params_json"] = _text(_params_json(snapshot.params))
    touches = snapshot.touches
    out["touch_ids_json"] = _text(json.dumps([t.touch_id for t in touches]))
    out["touch_flags"] = np.array([[t.active, t.pinned] for t in touches], dtype=np.uint8).reshape(-1, 2)
    out["touch_anchor_rest"] = np.array([t.anchor_rest for t in touches], dtype=np.float64).reshape(-1, 3)
    out["touch_target"] = np.array([t.target for t in touches], dtype=np.float64).reshape(-1, 3)
    out["touch_particles"] = (np.concatenate([t.particles for t in touches]).astype(np.int64)
                              if touches else np.zeros(0, dtype=np.int64))
    out["touch_offsets"], out["touch_counts"] = _ragged(touches, "offsets", 3)
    out["touch_goals"], _ = _ragged(touches, "goals", 3)
    out["touch_shares"], _ = _ragged(touches, "shares", None)
    probes = snapshot.probes
    out["probe_json"] = _text(json.dumps([p.to_json() for p in probes]))
    for name, width, dtype in ProbeState.ARRAYS:
        out[f"probe_{name}"], out[f"probe_{name}_counts"] = _ragged(probes, name, width, dtype)
    return out


def _get(arrays: Mapping[str, np.ndarray], name: str, dtype, shape: tuple) -> np.ndarray:
    if name not in arrays:
        raise ValueError(f"snapshot lacks {name!r}")
    array = np.asarray(arrays[name])
    if array.dtype != np.dtype(dtype):
        raise ValueError(f"snapshot {name!r} must be {np.dtype(dtype)}, got {array.dtype}")
    if len(shape) != array.ndim or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        raise ValueError(f"snapshot {name!r} must have shape {shape}, got {array.shape}")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError(f"snapshot {name!r} contains NaN or inf")
    return array


def _split(values: np.ndarray, counts: np.ndarray, name: str) -> list[np.ndarray]:
    if np.any(counts < 0) or int(counts.sum()) != len(values):
        raise ValueError(f"snapshot {name!r}: counts {counts.tolist()} do not add up to {len(values)} rows")
    return np.split(values, np.cumsum(counts)[:-1]) if len(counts) else []


def snapshot_from_arrays(arrays: Mapping[str, np.ndarray]) -> Snapshot:
    """The :class:`Snapshot` of :func:`snapshot_to_arrays` (``ValueError`` naming what is wrong)."""
    version = _get(arrays, "snapshot_format", np.int64, (1,))[0]
    if version != SNAPSHOT_FORMAT:
        raise ValueError(f"snapshot format {version} is not {SNAPSHOT_FORMAT}")
    x = _get(arrays, "positions", np.float64, (None, 3))
    n = x.shape[0]
    state = {"positions": x,
             "orientations": _get(arrays, "orientations", np.float64, (n, 4)),
             "velocities": _get(arrays, "velocities", np.float64, (n, 3)),
             "angular_velocities": _get(arrays, "angular_velocities", np.float64, (n, 3)),
             "pressures": _get(arrays, "pressures", np.float64, (n,)),
             "strains": _get(arrays, "strains", np.float64, (n,))}
    steps, diverged = (int(c) for c in _get(arrays, "counters", np.int64, (2,)))
    time_s = float(_get(arrays, "time_s", np.float64, (1,))[0])
    try:
        params = _params_from_json(bytes(_get(arrays, "params_json", np.uint8, (None,))).decode("utf-8"))
        ids = json.loads(bytes(_get(arrays, "touch_ids_json", np.uint8, (None,))).decode("utf-8"))
        probe_json = json.loads(bytes(_get(arrays, "probe_json", np.uint8, (None,))).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, TypeError) as error:
        raise ValueError(f"snapshot text is malformed: {error}") from None
    if not isinstance(ids, list) or not all(isinstance(i, str) and i for i in ids):
        raise ValueError("snapshot touch ids must be a list of non-empty strings")
    k = len(ids)
    flags = _get(arrays, "touch_flags", np.uint8, (k, 2))
    anchors = _get(arrays, "touch_anchor_rest", np.float64, (k, 3))
    targets = _get(arrays, "touch_target", np.float64, (k, 3))
    counts = _get(arrays, "touch_counts", np.int64, (k,))
    particles = _split(_get(arrays, "touch_particles", np.int64, (None,)), counts, "touch_particles")
    if any(p.size and (p.min() < 0 or p.max() >= n) for p in particles):
        raise ValueError(f"snapshot touches name particles outside 0..{n - 1}")
    offsets = _split(_get(arrays, "touch_offsets", np.float64, (None, 3)), counts, "touch_offsets")
    goals = _split(_get(arrays, "touch_goals", np.float64, (None, 3)), counts, "touch_goals")
    shares = _split(_get(arrays, "touch_shares", np.float64, (None,)), counts, "touch_shares")
    touches = tuple(
        TouchState(touch_id=ids[i], particles=particles[i].astype(np.int32), offsets=offsets[i],
                   anchor_rest=anchors[i], target=targets[i], active=bool(flags[i, 0]),
                   pinned=bool(flags[i, 1]), goals=goals[i], shares=shares[i])
        for i in range(k))
    if not isinstance(probe_json, list):
        raise ValueError("snapshot probes must be a JSON list")
    ragged = {}
    for name, width, dtype in ProbeState.ARRAYS:
        shape = (None,) if width is None else (None, width)
        pcounts = _get(arrays, f"probe_{name}_counts", np.int64, (len(probe_json),))
        ragged[name] = _split(_get(arrays, f"probe_{name}", dtype, shape), pcounts, f"probe_{name}")
    probes = tuple(ProbeState.from_json(item, {name: parts[i] for name, parts in ragged.items()})
                   for i, item in enumerate(probe_json))
    return Snapshot(**state, touches=touches, probes=probes, params=params, steps=steps,
                    time_s=time_s, diverged_steps=diverged)
