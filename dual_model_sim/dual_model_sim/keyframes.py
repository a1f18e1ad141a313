"""Keyframes: the sim's complete state after one step, as flat arrays (``/palpate_sim/keyframe``).

A recording replays by making the recorded calls (``/palpate_sim/applied``) before the same
steps; from step 0 that needs nothing else.  A recording that begins later (a recorder
started late, a file cut out of a longer one) starts from a keyframe: the state after step
N, from which the applied records of steps N+1, N+2, ... continue bit for bit.

What the next frames depend on, and where a keyframe has it:

- the solver's state (positions, orientations, velocities, angular velocities, pressures,
  touches, pins and probes with their links and targets, the parameters and materials in
  force, the step counters): :meth:`dual_model_sim.solver.Simulation.snapshot`, carried
  whole by :func:`~dual_model_sim.snapshot.snapshot_to_arrays` (a field added there travels
  with no change here);
- which model it is a state of, the step index of the session (the applied records count
  it, not the solver, which restarts at each model) and the ``threads`` the simulation was
  made with: :class:`SessionState`;
- what the step owns beside the solver: each touch's rest point and target and the ids
  pinned, which the session reads when the next model version re-attaches the pins
  (:class:`SessionState`; a replay reads the re-attach calls from the applied records, a
  sim restarted from a keyframe would need them).

Left out on purpose: the handlers' side of the session (queued touch events, the time each
touch was last heard of, pending parameter, reset and clear requests).  Whatever of it
reaches the simulation does so as calls that the next step records in its applied record
(a timed-out touch as its ``end``), so a replay reads it there; the times themselves are
wall-clock and would not replay.

:class:`KeyframeClock` decides when the sim publishes one: every ``period_s`` and at once
after each new model.  Nothing here imports ROS (the node times and publishes;
``msgs_py.codecs.keyframe_to_msg`` packs the arrays).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .snapshot import SNAPSHOT_FORMAT, Snapshot, snapshot_from_arrays, snapshot_to_arrays

__all__ = ["KEYFRAME_FORMAT", "Keyframe", "KeyframeClock", "KeyframeFormatError", "SessionState",
           "keyframe_from_arrays", "keyframe_to_arrays", "makes_model"]

#: Version of the keyframe's own arrays (the snapshot's have theirs: ``snapshot_format``).
KEYFRAME_FORMAT = 1
_FORMAT, _SESSION = "keyframe_format", "keyframe_session_json"


class KeyframeFormatError(ValueError):
    """A keyframe in another layout than this code reads (written by an older or newer palpate)."""


@dataclass(frozen=True, eq=False)
class SessionState:
    """What the session's step owns beside the simulation, after step ``step``.

    Attributes
    ----------
    step : int
        The session's step index (``Frame.step``, the ``step`` of the applied records).
    model_version : int
    threads : int
        The ``threads`` the simulation was made with (0: auto); any gives the same bits.
    touch_points : dict of str -> ((3,) float64, (3,) float64)
        Each touch or pin of the current model: its rest point and target, metres.
    pins : tuple of str
        The ids pinned, sorted.
    """

    step: int
    model_version: int
    threads: int = 1
    touch_points: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    pins: tuple[str, ...] = ()

    def to_json(self) -> str:
        points = {tid: [[float(v) for v in rest], [float(v) for v in target]]
                  for tid, (rest, target) in sorted(self.touch_points.items())}
        return json.dumps({"step": int(self.step), "model_version": int(self.model_version),
                           "threads": int(self.threads), "touch_points": points, "pins": sorted(self.pins)})

    @classmethod
    def from_json(cls, text: str) -> "SessionState":
        try:
            values = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"keyframe session state is not JSON: {error}") from None
        if not isinstance(values, dict):
            raise ValueError("keyframe session state must be a JSON object")
        for name in ("step", "model_version", "threads"):
            value = values.get(name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"keyframe session state: {name} must be an integer >= 0, got {value!r}")
        points, pins = values.get("touch_points"), values.get("pins")
        if not isinstance(points, dict) or not isinstance(pins, list) or not all(isinstance(p, str) for p in pins):
            raise ValueError("keyframe session state: touch_points must be an object and pins a list of ids")
        touch_points = {}
        for touch_id, pair in points.items():
            array = np.asarray(pair, dtype=np.float64) if isinstance(pair, list) else np.zeros(0)
            if array.shape != (2, 3) or not np.all(np.isfinite(array)):
                raise ValueError(f"keyframe session state: touch {touch_id!r} needs a finite rest point and target")
            touch_points[touch_id] = (array[0], array[1])
        return cls(values["step"], values["model_version"], values["threads"], touch_points, tuple(sorted(pins)))


@dataclass(frozen=True, eq=False)
class Keyframe:
    """The sim's state after one step: the simulation's :class:`Snapshot` and the session's."""

    snapshot: Snapshot
    session: SessionState

    @property
    def step(self) -> int:
        return self.session.step

    @property
    def model_version(self) -> int:
        return self.session.model_version

    @property
    def n_particles(self) -> int:
        return self.snapshot.n_particles


def keyframe_to_arrays(keyframe: Keyframe) -> dict[str, np.ndarray]:
    """``{name: ndarray}`` of ``keyframe``: the snapshot's arrays and two of its own."""
    arrays = snapshot_to_arrays(keyframe.snapshot)
    arrays[_FORMAT] = np.array([KEYFRAME_FORMAT], dtype=np.int64)
    arrays[_SESSION] = np.frombuffer(keyframe.session.to_json().encode("utf-8"), dtype=np.uint8).copy()
    return arrays


def keyframe_from_arrays(arrays: Mapping[str, np.ndarray]) -> Keyframe:
    """The :class:`Keyframe` of :func:`keyframe_to_arrays`; ``ValueError`` naming what is wrong
    (:class:`KeyframeFormatError` for a keyframe of another format)."""
    for name, expected in ((_FORMAT, KEYFRAME_FORMAT), ("snapshot_format", SNAPSHOT_FORMAT)):
        version = np.asarray(arrays.get(name, np.zeros(0)))
        if version.shape != (1,) or version.dtype != np.int64:
            raise ValueError(f"keyframe {name} must be one int64, got {version.tolist()}")
        if version[0] != expected:
            raise KeyframeFormatError(f"its {name} is {version[0]}, this palpate reads {expected}")
    text = np.asarray(arrays.get(_SESSION, np.zeros(0, dtype=np.float64)))
    if text.dtype != np.uint8 or text.ndim != 1:
        raise ValueError("keyframe lacks its session state (uint8 JSON text)")
    try:
        session = SessionState.from_json(bytes(text).decode("utf-8"))
    except UnicodeDecodeError as error:
        raise ValueError(f"keyframe session state is not UTF-8: {error}") from None
    return Keyframe(snapshot_from_arrays(arrays), session)


def makes_model(applied: Sequence[Sequence[Any]]) -> bool:
    """Whether a step's applied calls (``Frame.applied``) begin a new model."""
    return any(call and call[0] == "model" for call in applied)


class KeyframeClock:
    """When the sim publishes a keyframe: every ``period_s`` seconds and after each new model.

    Parameters
    ----------
    period_s : float
        Seconds between keyframes, >= 0; 0: none at all (an attribute: may change).
    clock : callable() -> float
        Monotonic seconds.
    """

    def __init__(self, period_s: float, *, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._last = -math.inf
        self.period_s = period_s

    @property
    def period_s(self) -> float:
        return self._period

    @period_s.setter
    def period_s(self, value: float) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
            raise ValueError(f"keyframe period must be a finite number of seconds >= 0, got {value!r}")
        self._period = float(value)

    def due(self, *, new_model: bool) -> bool:
        """Whether the step that just ran gets a keyframe (and if so, the period restarts)."""
        if self._period == 0:
            return False
        now = self._clock()
        if not new_model and now - self._last < self._period:
            return False
        self._last = now
        return True
