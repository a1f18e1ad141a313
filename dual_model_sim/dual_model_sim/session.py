"""The sim without ROS: touch admission, time-outs, model swaps with pins, the pins file.

:class:`SimSession` stands between the sim node's handlers and the solver.  The
handlers (any thread) only check and queue: :meth:`SimSession.on_touch` admits a
touch event or names what is wrong with it, :meth:`SimSession.offer_model` hands a
new model message to the preparer, :meth:`SimSession.request_clear_pins` /
:meth:`SimSession.request_reset` set flags.  :meth:`SimSession.step` is the one place
that mutates the simulation: it ends the touches that timed out, swaps a prepared
model in (carrying the pins over), applies the queued events and the probes'
(:mod:`dual_model_sim.probe_session`) and steps.

The preparer (:meth:`SimSession.start`, thread ``sim-prepare``) decodes each new
model and builds its simulation off the step, so that a cut's new version (tens of
ms at 2 100 particles) does not hold up the frames of the current one.  Touches
that name the version being decoded wait for it, and are refused if it fails.

:class:`PinsFile` keeps the pins of the current model version on disk so that a
sim that crashed gets them back; :class:`StepPacer` steps at absolute deadlines on a
thread of its own.  Nothing here imports ROS: the node passes a decoder for its
model messages, a bad-input reporter and its logger.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from msgs_py.model_file import DualModel, NewerFormatError, atomic_write_bytes
from msgs_py.names import DEFAULT_FRAME_ID
from msgs_py.values import BEGIN, CLICK, END, KEEP_ALIVE, MOVE, PIN, UNPIN, TouchEvent

from . import materials
from .keyframes import Keyframe, SessionState
from .params import SolverParams
from .probe_session import ProbeSession
from .solver import TouchState

__all__ = ["MAX_PINS_FILE_BYTES", "PINS_FORMAT", "PIN_WRITE_INTERVAL_S", "Frame", "PinsFile", "SimSession",
           "SimulationLike", "StepPacer", "pins_from_json", "pins_to_json"]

#: Least time between two writes of the pins file [s] (a drag of a pinned touch moves its target).
PIN_WRITE_INTERVAL_S = 0.5
#: Largest pins file read back [bytes] (a pin is ~150 bytes of JSON).
MAX_PINS_FILE_BYTES = 4 * 2**20
PINS_FORMAT = 1
_RATE_WINDOW_S = 2.0

#: touch id -> ((3,) rest point, (3,) target), metres, model frame.
Pins = dict[str, tuple[np.ndarray, np.ndarray]]


class Log(Protocol):
    """What the session logs to: an rclpy node's logger or a ``logging.Logger``."""

    def debug(self, message: str) -> Any: ...
    def info(self, message: str) -> Any: ...
    def warning(self, message: str) -> Any: ...
    def error(self, message: str) -> Any: ...


class SimulationLike(Protocol):
    """The part of :class:`dual_model_sim.solver.Simulation` the session drives."""

    positions: np.ndarray
    orientations: np.ndarray

    @property
    def touches(self) -> Mapping[str, Any]: ...
    @property
    def pins(self) -> Mapping[str, Any]: ...
    def touch_begin(self, touch_id: str, point: np.ndarray) -> Any: ...
    def touch_move(self, touch_id: str, target: np.ndarray) -> None: ...
    def touch_end(self, touch_id: str) -> None: ...
    def pin(self, touch_id: str) -> None: ...
    def unpin(self, touch_id: str) -> None: ...
    def clear_pins(self) -> Any: ...
    def reset(self) -> None: ...
    def set_params(self, params: SolverParams) -> None: ...
    def step(self) -> Any: ...
    def forces(self) -> Mapping[str, np.ndarray]: ...
    def snapshot(self) -> Any: ...  # dual_model_sim.snapshot.Snapshot


class Frame(NamedTuple):
    """What one :meth:`SimSession.step` produced: poses of model ``version``, the step's
    index (counted from the session's first step) and what it applied before stepping."""

    version: int
    positions: np.ndarray     # (P, 3) float64, metres
    orientations: np.ndarray  # (P, 4) float64, xyzw
    step: int = 0
    applied: tuple = ()       # the calls on the simulation, in order (see AppliedLog)


class AppliedLog:
    """Records every call a step makes on the simulation, in order, then makes it.

    The entries are JSON-ready lists: ``["model", version, params, threads]`` (a new
    simulation of that model), ``["params", {...}]``, ``["reset"]``, ``["clear_pins"]``,
    ``["begin" | "move", id, [x, y, z]]``, ``["end" | "pin" | "unpin", id]``.  Replaying
    them before the same steps reproduces the run (``palpate replay``).
    """

    def __init__(self, sim: SimulationLike, calls: list[list[Any]]) -> None:
        self.sim, self.calls = sim, calls

    def set_params(self, params: SolverParams) -> None:
        self.calls.append(["params", params_json(params)])
        self.sim.set_params(params)

    def reset(self) -> None:
        self.calls.append(["reset"])
        self.sim.reset()

    def clear_pins(self) -> Any:
        self.calls.append(["clear_pins"])
        return self.sim.clear_pins()

    def touch_begin(self, touch_id: str, point: np.ndarray) -> Any:
        self.calls.append(["begin", touch_id, [float(v) for v in np.asarray(point).reshape(-1)]])
        return self.sim.touch_begin(touch_id, point)

    def touch_move(self, touch_id: str, target: np.ndarray) -> None:
        self.calls.append(["move", touch_id, [float(v) for v in np.asarray(target).reshape(-1)]])
        self.sim.touch_move(touch_id, target)

    def touch_end(self, touch_id: str) -> None:
        self.calls.append(["end", touch_id])
        self.sim.touch_end(touch_id)

    def pin(self, touch_id: str) -> None:
        self.calls.append(["pin", touch_id])
        self.sim.pin(touch_id)

    def unpin(self, touch_id: str) -> None:
        self.calls.append(["unpin", touch_id])
        self.sim.unpin(touch_id)

    @property
    def touches(self) -> Mapping[str, Any]:
        return self.sim.touches


def params_json(params: SolverParams) -> dict[str, Any]:
    """``params`` as JSON-ready values (tuples as lists); ``SolverParams(**...)`` reads them back
    with the tuples restored (``params_from_json``)."""
    values = {f.name: list(v) if isinstance(v, tuple) else v
              for f in dataclasses.fields(params) for v in [getattr(params, f.name)]}
    values["materials"] = dict(params.materials)  # {key: E}
    return values


def params_from_json(values: Mapping[str, Any]) -> SolverParams:
    return SolverParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


# --------------------------------------------------------------------------- the pins file


def pins_to_json(version: int, pins: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> bytes:
    """The pins file: ``{"format", "model_version", "pins": [{"id", "anchor_rest", "target"}]}``."""
    records = [{"id": touch_id, "anchor_rest": [float(v) for v in rest], "target": [float(v) for v in target]}
               for touch_id, (rest, target) in sorted(pins.items())]
    return json.dumps({"format": PINS_FORMAT, "model_version": int(version), "pins": records},
                      indent=1).encode()


def pins_from_json(data: bytes, version: int) -> Pins:
    """Parse a pins file written for model ``version``; ``ValueError`` naming what is wrong."""
    try:
        document = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"pins file is not JSON: {error}") from None
    if not isinstance(document, dict) or document.get("format") != PINS_FORMAT:
        raise ValueError(f"pins file is not format {PINS_FORMAT}")
    if document.get("model_version") != version:
        raise ValueError(f"pins file is for model version {document.get('model_version')!r}, not {version}")
    records = document.get("pins")
    if not isinstance(records, list):
        raise ValueError("pins file: 'pins' must be a list")
    pins = {}
    for record in records:
        if not isinstance(record, dict) or not isinstance(record.get("id"), str) or not record["id"]:
            raise ValueError("pins file: each pin needs a non-empty string 'id'")
        points = []
        for key in ("anchor_rest", "target"):
            try:
                point = np.asarray(record.get(key), dtype=np.float64)
            except (TypeError, ValueError):
                point = np.zeros(0)
            if point.shape != (3,) or not np.all(np.isfinite(point)):
                raise ValueError(f"pins file: pin {record['id']!r} {key} must be 3 finite numbers")
            points.append(point)
        pins[record["id"]] = (points[0], points[1])
    return pins


class PinsFile:
    """The pins of one model version on disk: ``<folder>/<stem>-pins-<version>.json``.

    Written atomically (a crash leaves the old file or the new one), at most every
    ``interval_s``; the file of the previous model version goes once the pins moved on.

    Parameters
    ----------
    folder : Path
        Where the file goes (made on the first write); must not be a file.
    stem : str
        The owning node's name, file-name safe (``msgs_py.state.file_stem``).
    interval_s : float
        Least time between two writes that are not forced [s].
    clock : callable() -> float
        Monotonic seconds.
    """

    def __init__(self, folder: str | Path, stem: str, *, interval_s: float = PIN_WRITE_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"pins folder (state_dir) {str(folder)!r} exists and is not a folder")
        if not stem:
            raise ValueError("pins file: the stem must not be empty")
        if not (math.isfinite(interval_s) and interval_s >= 0):
            raise ValueError(f"pins file: interval_s must be a finite number >= 0, got {interval_s!r}")
        self.folder, self.stem, self.interval_s = folder, stem, float(interval_s)
        self._clock = clock
        self._written_at = -math.inf
        #: The file last written or read (for the current model version), or None.
        self.current: Path | None = None

    def path(self, version: int) -> Path:
        return self.folder / f"{self.stem}-pins-{int(version)}.json"

    def due(self) -> bool:
        """Whether ``interval_s`` has passed since the last write."""
        return self._clock() - self._written_at >= self.interval_s

    def write(self, version: int, pins: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> Path:
        """Write ``pins`` for model ``version`` (``OSError`` if that fails); the path."""
        path = self.path(version)
        self._written_at = self._clock()
        atomic_write_bytes(path, pins_to_json(version, pins))
        if self.current is not None and self.current != path:
            self.current.unlink(missing_ok=True)  # the pins moved on to this model version
        self.current = path
        return path

    def read(self, version: int) -> Pins:
        """The pins saved for model ``version`` ({} if there is no file); ``ValueError``
        for a file that is not a regular file, too large, unreadable or malformed."""
        path = self.path(version)
        if not path.exists():
            return {}
        try:
            if not path.is_file():
                raise ValueError("not a regular file")
            size = path.stat().st_size
            if size > MAX_PINS_FILE_BYTES:
                raise ValueError(f"{size} bytes, more than the cap of {MAX_PINS_FILE_BYTES}")
            pins = pins_from_json(path.read_bytes(), version)
        except (OSError, ValueError) as error:
            raise ValueError(f"pins file {path} ignored: {error}") from None
        self.current = path
        return pins

    def remove(self) -> None:
        """Delete the current file, if any (``OSError`` if that fails)."""
        if self.current is not None:
            self.current.unlink(missing_ok=True)


# --------------------------------------------------------------------------- the session


class SimSession:
    """Admission, queue, time-outs, model swaps and pins of one sim (see the module docstring).

    Parameters
    ----------
    make_simulation : callable(DualModel, SolverParams) -> SimulationLike
        Builds the simulation of a model (``ValueError``: the model is refused).
    params : SolverParams
        The solver parameters new simulations are built with.
    decode_model : callable(message) -> DualModel
        Decodes what :meth:`offer_model` was given; ``ValueError`` if malformed
        (``msgs_py.model_file.NewerFormatError`` if from a newer format).
    frame_id : str
        Frame touches must be in (empty: any).
    queue_size : int
        Most touch events held between two steps (and waiting for a model); more
        are refused as ``queue_full``.
    touch_timeout_s : float
        An unpinned touch not heard of for this long is ended [s]; 0 = never.
    pin_reattach_factor : float
        On a model swap a pin is kept when a new particle lies within this many
        median graph edge lengths of its rest point (an attribute: may change).
    pins_file : PinsFile, optional
        Where pins are kept for a restart after a crash; None: not kept.
    report : callable(kind, detail), optional
        Gets every refused input (``BadInputLog.report``); default: logged.
    log : Log, optional
        Default: the ``dual_model_sim.session`` logger.
    clock : callable() -> float
        Monotonic seconds (touch time-outs, pins file rate).
    """

    def __init__(self, make_simulation: Callable[[DualModel, SolverParams], SimulationLike], params: SolverParams,
                 *, decode_model: Callable[[Any], DualModel], frame_id: str = DEFAULT_FRAME_ID,
                 queue_size: int = 256, touch_timeout_s: float = 3.0, pin_reattach_factor: float = 1.5,
                 pins_file: PinsFile | None = None, report: Callable[[str, str], Any] | None = None,
                 log: Log | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
            raise ValueError(f"sim session: queue_size must be an integer >= 1, got {queue_size!r}")
        for name, value in (("touch_timeout_s", touch_timeout_s), ("pin_reattach_factor", pin_reattach_factor)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"sim session: {name} must be a finite number >= 0, got {value!r}")
        self._make_simulation = make_simulation
        self._decode_model = decode_model
        self.frame_id = frame_id
        self.queue_size = queue_size
        self.touch_timeout_s = float(touch_timeout_s)
        self.pin_reattach_factor = float(pin_reattach_factor)
        self.pins_file = pins_file
        self._log: Log = log if log is not None else logging.getLogger("dual_model_sim.session")
        self._report = report if report is not None else (
            lambda kind, detail: self._log.warning(f"ignored bad input [{kind}]: {detail}"))
        self._clock = clock
        #: The probes (``/probes``): admitted by the handlers, applied by :meth:`step`.
        self.probes = ProbeSession(frame_id=frame_id, queue_size=queue_size, report=self._report, log=self._log,
                                   clock=clock)

        # -- shared between the handlers (any thread), the preparer and the step
        self._lock = threading.Lock()
        self._params = params
        self._queue: deque[TouchEvent] = deque()
        self._queue_high_water = 0
        self._active: set[str] = set()   # touches begun and not ended, as the handlers see them
        self._pinned: set[str] = set()
        self._heard: dict[str, float] = {}  # active touch id -> clock time of its last event
        self._accept_version: int | None = None  # newest model accepted (maybe not yet swapped in)
        self._pending_model: tuple[DualModel, SimulationLike, SolverParams] | None = None
        # A model message waiting for the preparer, and the version its label announces:
        # touches for that version wait in ``_early`` until it is decoded.
        self._to_prepare: Any = None
        self._decoding: int | None = None
        self._early: list[TouchEvent] = []
        self._prepare = threading.Condition(self._lock)
        self._stopping = False
        self._preparer: threading.Thread | None = None
        self._pending_params: SolverParams | None = None
        self._clear_requested = False
        self._reset_requested = False
        self._timed_out = 0

        # -- owned by the step
        self._sim: SimulationLike | None = None
        self._model: DualModel | None = None
        self._version: int | None = None
        # touch id -> [rest point, target] of touches begun on the current model (for pins)
        self._touch_points: dict[str, list[np.ndarray]] = {}
        self._sim_pins: set[str] = set()
        self._pins_dirty = False
        self._pins_restored = 0
        self._pins_write_failures = 0
        #: Pins kept and dropped by the last model swap.
        self.pin_report: dict[str, list[str]] = {"kept": [], "dropped": []}
        self._step_index = 0
        self._applied: list[list[Any]] = []
        #: The ``threads`` the simulations are made with (0: auto), recorded with each new
        #: model; the results are bitwise the same on any count.
        self.threads = 1
        self._step_seconds: deque[float] = deque(maxlen=600)
        #: CPU seconds of the solver's own steps (this thread's; its pool's threads too
        #: ran meanwhile when the step ran on several).
        self._solver_cpu: deque[float] = deque(maxlen=600)
        self._frame_times: deque[float] = deque(maxlen=2000)
        self._frames = 0

    # ------------------------------------------------------------------ what the step owns

    @property
    def simulation(self) -> SimulationLike | None:
        """The simulation of the current model (None before the first); the step mutates it."""
        return self._sim

    @property
    def model(self) -> DualModel | None:
        return self._model

    @property
    def version(self) -> int | None:
        """Version of the model being stepped (None before the first)."""
        return self._version

    @property
    def params(self) -> SolverParams:
        with self._lock:
            return self._params

    def set_params(self, params: SolverParams) -> None:
        """Use ``params`` from the next step on (and for the simulations built after)."""
        with self._lock:
            self._params = params
            self._pending_params = params

    # ------------------------------------------------------------------ models (any thread)

    def offer_model(self, message: Any, version: int | None) -> bool:
        """Hand a model message, whose label announces ``version`` (None: unknown), to the
        preparer; False (and nothing done) when that version is the one accepted already."""
        with self._lock:
            if version is not None and version == self._accept_version:
                return False
            self._to_prepare = message  # a newer message supersedes one not yet decoded
            self._decoding = version
            self._prepare.notify()
        return True

    def start(self, *, name: str = "sim-prepare", warm_up: Callable[[], Any] | None = None) -> None:
        """Start the preparer thread (see the module docstring); it first runs ``warm_up``
        (e.g. ``solver.warm_up``: load the kernels while no model has arrived yet)."""
        if self._preparer is not None:
            raise ValueError("sim session: already started")
        self._preparer = threading.Thread(target=self._prepare_loop, args=(warm_up,), name=name, daemon=True)
        self._preparer.start()

    def prepare_once(self) -> bool:
        """Prepare the model message waiting, if any, in the calling thread (for a session
        without :meth:`start`); whether there was one."""
        with self._lock:
            message, self._to_prepare = self._to_prepare, None
        if message is None:
            return False
        self._prepare_model(message)
        return True

    def _prepare_loop(self, warm_up: Callable[[], Any] | None = None) -> None:
        if warm_up is not None:
            try:
                warm_up()
            except Exception as error:  # noqa: BLE001 - a failed warm-up only costs the first model time
                self._log.warning(f"warm-up failed ({type(error).__name__}: {error}); the first model loads the kernels")
        while True:
            with self._lock:
                while self._to_prepare is None and not self._stopping:
                    self._prepare.wait()
                if self._stopping:
                    return
                message, self._to_prepare = self._to_prepare, None
            self._prepare_model(message)

    def _prepare_model(self, message: Any) -> None:
        model = self._accept_model(message)
        if model is None:
            return
        with self._lock:
            params = self._params
        params = self._fit_materials(params, model)
        try:
            sim = self._make_simulation(model, params)
        except ValueError as error:
            self._report("model_rejected", f"the solver refused model version {model.version}: {error}")
            with self._lock:
                if self._accept_version == model.version:
                    self._accept_version = self._version  # keep running the old model
            return
        with self._lock:
            if self._accept_version == model.version:  # not superseded meanwhile
                self._pending_model = (model, sim, params)

    def _accept_model(self, message: Any) -> DualModel | None:
        """Decode ``message`` and make it the model the touches refer to; ``None`` if refused
        (the old model and its touches stay)."""
        try:
            model = self._decode_model(message)
        except ValueError as error:
            self._report("model_newer_format" if isinstance(error, NewerFormatError) else "malformed_model",
                         str(error))
            model = None
        with self._lock:
            if self._to_prepare is not None:  # superseded while decoding: the newer one decides
                return None
            early, self._early = self._early, []
            self._decoding = None
            previous = self._accept_version
            accepted = model is not None and model.version != previous
            if not accepted:
                problems = [("stale_model_version", f"touch {e.touch_id!r} refers to model version "
                                                    f"{e.model_version}, which was not accepted") for e in early]
            else:
                self._accept_version = model.version
                self._pending_model = None  # a model still waiting for its swap is superseded
                # Touches belong to the old model and end with it; pins are carried over (or
                # dropped) by the step that swaps the model in.  Touches for the new version
                # wait in the queue until the swap.
                self._queue.clear()
                self._active.clear()
                self._heard.clear()
                problems = [p for p in map(self._admit, early) if p is not None]
        for problem in problems:
            self._report(*problem)
        if not accepted:
            return None
        self._log.info(f"model version {model.version} ({model.n_particles} particles, "
                       f"{model.n_vertices} vertices) replaces {previous}")
        return model

    # ------------------------------------------------------------------ touches and services (any thread)

    def on_touch(self, event: TouchEvent) -> bool:
        """Admit a decoded touch event (queued for the next step); False if refused (reported)."""
        if event.kind in (KEEP_ALIVE, CLICK):
            with self._lock:  # RViz sends these for any marker: only a known touch is refreshed
                if event.touch_id in self._heard:
                    self._heard[event.touch_id] = self._clock()
            return True
        if self.frame_id and event.frame_id and event.frame_id != self.frame_id:
            self._report("wrong_frame", f"touch {event.touch_id!r} in frame {event.frame_id!r}, "
                                        f"expected {self.frame_id!r}")
            return False
        with self._lock:
            problem = self._admit(event)
        if problem is not None:
            self._report(*problem)
        return problem is None

    def _admit(self, event: TouchEvent) -> tuple[str, str] | None:
        """Check ``event`` against the touches so far and queue it; the problem if refused (lock held)."""
        touch_id, kind = event.touch_id, event.kind
        if event.model_version is not None and event.model_version != self._accept_version \
                and event.model_version == self._decoding:  # its model is being decoded: wait for it
            if len(self._early) >= self.queue_size:
                return "queue_full", (f"{self.queue_size} touch events already wait for model version "
                                      f"{event.model_version}")
            self._early.append(event)
            return None
        if self._accept_version is None:
            return "touch_before_model", f"touch {touch_id!r} arrived before any model"
        if event.model_version is not None and event.model_version != self._accept_version:
            return ("stale_model_version", f"touch {touch_id!r} refers to model version {event.model_version}, "
                                           f"the current one is {self._accept_version}")
        if kind == MOVE:
            if touch_id not in self._active:
                return "move_before_begin", f"move of touch {touch_id!r} that has not begun"
            self._heard[touch_id] = self._clock()
            for index in range(len(self._queue) - 1, -1, -1):
                queued = self._queue[index]
                if queued.touch_id == touch_id:
                    if queued.kind == MOVE:  # only the newest target of a drag matters
                        self._queue[index] = event
                        return None
                    break
        elif kind == BEGIN and touch_id in self._active:
            return "duplicate_begin", f"touch {touch_id!r} began twice"
        elif kind == END and touch_id not in self._active:
            return "unknown_touch_id", f"end of unknown touch {touch_id!r}"
        elif kind == PIN and touch_id not in self._active:
            if touch_id in self._pinned:
                return None  # already pinned: nothing to do
            return "unknown_touch_id", f"pin of unknown touch {touch_id!r}"
        elif kind == UNPIN and touch_id not in self._pinned:
            return "unknown_touch_id", f"unpin of touch {touch_id!r} that is not pinned"
        if len(self._queue) >= self.queue_size:
            return "queue_full", f"{self.queue_size} touch events already wait for the next step"
        if kind == BEGIN:
            self._active.add(touch_id)
        elif kind == END:
            self._active.discard(touch_id)
            self._heard.pop(touch_id, None)
        elif kind == PIN:
            self._pinned.add(touch_id)
        elif kind == UNPIN:
            self._pinned.discard(touch_id)
        if touch_id in self._active:
            self._heard[touch_id] = self._clock()
        self._queue.append(event)
        self._queue_high_water = max(self._queue_high_water, len(self._queue))
        return None

    def request_clear_pins(self) -> int:
        """Release every pin at the next step; how many there were."""
        with self._lock:
            count = len(self._pinned)
            self._pinned.clear()
            self._clear_requested = True
        return count

    def request_reset(self) -> bool:
        """Back to the rest pose at the next step, every touch and pin released; False
        when there is no model yet."""
        with self._lock:
            has_model = self._accept_version is not None
            self._queue.clear()
            self._early.clear()
            self._active.clear()
            self._heard.clear()
            self._pinned.clear()
            self._reset_requested = True
        self.probes.request_reset()
        return has_model

    def _expire_touches(self, now: float) -> None:
        """Queue END for every unpinned touch not heard of for ``touch_timeout_s`` (lock held)."""
        if self.touch_timeout_s <= 0:
            return
        expired = [tid for tid, heard in self._heard.items()
                   if now - heard > self.touch_timeout_s and tid not in self._pinned]
        for touch_id in expired:
            del self._heard[touch_id]
            self._active.discard(touch_id)
            self._queue.append(TouchEvent(kind=END, touch_id=touch_id, frame_id=self.frame_id))
            self._timed_out += 1
            self._log.warning(f"touch {touch_id!r}: nothing heard for {self.touch_timeout_s:g} s "
                              f"(its publisher is gone?), ended")

    # ------------------------------------------------------------------ the step (owns the simulation)

    def step(self) -> Frame | None:
        """Swap in a prepared model, apply the requests and queued events, step; the poses
        (None while there is no model).  Call from one thread only."""
        with self._lock:
            self._expire_touches(self._clock())
            pending, self._pending_model = self._pending_model, None
            params, self._pending_params = self._pending_params, None
            reset, self._reset_requested = self._reset_requested, False
            clear, self._clear_requested = self._clear_requested, False
            if pending is None and self._accept_version != self._version:
                events = []  # the queued touches are for the model being prepared: keep them
            else:
                events = list(self._queue)
                self._queue.clear()
        self._applied = []
        if pending is not None:
            # The old simulation is dropped whole: nothing of it is stepped again.
            built_with = pending[2]
            self._swap_in(*pending)
            if params == built_with:
                params = None  # the new simulation was built with them
        if self._sim is None:
            return None
        sim = AppliedLog(self._sim, self._applied)
        if params is not None:
            sim.set_params(self._fit_materials(params, self._model))
        if reset:
            sim.reset()
            self._touch_points.clear()
            self._pins_dirty = self._pins_dirty or bool(self._sim_pins)
            self._sim_pins.clear()
        if clear:
            self._pins_dirty = self._pins_dirty or bool(self._sim_pins)
            sim.clear_pins()
            for touch_id in self._sim_pins:
                if touch_id not in sim.touches:
                    self._touch_points.pop(touch_id, None)
            self._sim_pins.clear()
        for event in events:
            self._apply(sim, event)
        self.probes.apply(self._sim, self._applied, new_simulation=pending is not None, reset=reset)
        self._write_pins()
        cpu = time.thread_time()
        self._sim.step()
        self._solver_cpu.append(time.thread_time() - cpu)
        self._step_index += 1
        return Frame(self._version, self._sim.positions, self._sim.orientations, self._step_index - 1,
                     tuple(self._applied))

    def forces(self) -> dict[str, np.ndarray]:
        """The reaction force (N, model frame) of every touch and pin of the current model."""
        return {} if self._sim is None else dict(self._sim.forces())

    def _apply(self, sim: SimulationLike, event: TouchEvent) -> None:
        touch_id = event.touch_id
        try:
            if event.kind == BEGIN:
                sim.touch_begin(touch_id, event.point)
                self._touch_points[touch_id] = [event.point.copy(), event.point.copy()]
            elif event.kind == MOVE:
                sim.touch_move(touch_id, event.point)
                if touch_id in self._touch_points:
                    self._touch_points[touch_id][1] = event.point.copy()
                if touch_id in self._sim_pins:
                    self._pins_dirty = True
            elif event.kind == END:
                sim.touch_end(touch_id)
                if touch_id not in self._sim_pins:
                    self._touch_points.pop(touch_id, None)
            elif event.kind == PIN:
                sim.pin(touch_id)
                self._sim_pins.add(touch_id)
                self._pins_dirty = True
            elif event.kind == UNPIN:
                sim.unpin(touch_id)
                self._sim_pins.discard(touch_id)
                self._pins_dirty = True
                if touch_id not in sim.touches:
                    self._touch_points.pop(touch_id, None)
        except (ValueError, KeyError) as error:
            self._report("touch_rejected", f"{event.kind} of touch {touch_id!r}: {error}")

    def _fit_materials(self, params: SolverParams, model: DualModel) -> SolverParams:
        """``params`` without the material entries ``model`` has no structure for (each
        left out is reported: a table accepted for one model, then a model without it)."""
        fitted, left_out = materials.fit(params, model)
        for problem in left_out:
            self._report("material_not_applied", f"model version {model.version}: {problem}; "
                         f"left out, the rest of the table applies")
        return fitted

    def _swap_in(self, model: DualModel, sim: SimulationLike, built_with: SolverParams) -> None:
        """Make ``model`` current; carry pins over to it where their particles still exist.

        A pin is re-attached (begun at its rest point, moved to its target, pinned) when
        the new model has a particle within ``pin_reattach_factor`` median graph edge
        lengths of the pin's rest point; otherwise it is dropped.  Both are reported.
        """
        pins = {tid: self._touch_points[tid] for tid in self._sim_pins if tid in self._touch_points}
        old = self._sim
        restored = False
        if old is None and self._version is None and not pins:
            # The first model since this session started: pins an earlier run (that crashed)
            # saved for this version come back through the same re-attach as after a cut.
            pins = {tid: [rest, target] for tid, (rest, target) in self._read_pins(model.version).items()}
            restored = bool(pins)
        # Where the solver keeps the touched material point in the rest frame, use it
        # (a stand-in simulation may keep states of its own kind: then the begin point).
        states = {} if old is None else {**old.touches, **old.pins}
        for touch_id, record in pins.items():
            state = states.get(touch_id)
            if isinstance(state, TouchState):
                record[0] = np.asarray(state.anchor_rest, dtype=np.float64)
        previous = self._version
        self._model, self._sim, self._version = model, sim, model.version
        self._applied.append(["model", model.version, params_json(built_with), self.threads])
        sim = AppliedLog(sim, self._applied)
        self._step_seconds.clear()
        self._solver_cpu.clear()
        self._touch_points = {}
        self._sim_pins = set()
        kept, dropped = [], []
        if pins:
            particles = np.asarray(model.particles, dtype=np.float64)
            edges = np.asarray(model.edges)
            if edges.size:
                lengths = np.linalg.norm(particles[edges[:, 0]] - particles[edges[:, 1]], axis=1)
                scale = float(np.median(lengths))
            else:
                scale = 0.0
            limit = self.pin_reattach_factor * scale
            for touch_id, (rest, target) in sorted(pins.items()):
                nearest = float(np.min(np.linalg.norm(particles - rest, axis=1)))
                if nearest > limit:
                    dropped.append(touch_id)
                    continue
                try:
                    sim.touch_begin(touch_id, rest)
                    sim.touch_move(touch_id, target)
                    sim.pin(touch_id)
                    sim.touch_end(touch_id)
                except (ValueError, KeyError) as error:
                    self._log.warning(f"pin {touch_id!r} could not be re-attached: {error}")
                    dropped.append(touch_id)
                    continue
                self._touch_points[touch_id] = [rest, target]
                self._sim_pins.add(touch_id)
                kept.append(touch_id)
        with self._lock:
            self._pinned = set(self._sim_pins) | {tid for tid in self._pinned if tid not in pins}
        self.pin_report = {"kept": kept, "dropped": dropped}
        if restored:
            self._pins_restored = len(kept)
            self._log.info(f"restored pin(s) {kept or 'none'} of model version {model.version} from "
                           f"{self.pins_file.current}" + (f"; dropped {dropped}" if dropped else ""))
            self._pins_dirty = bool(dropped)
            return
        if pins:
            self._pins_dirty = True
            self._log.info(f"model version {model.version} replaced {previous}: "
                           f"kept pin(s) {kept or 'none'}, dropped pin(s) {dropped or 'none'} "
                           f"(their particles are gone)")

    def keyframe(self) -> Keyframe:
        """The state after the last step (:mod:`dual_model_sim.keyframes`; the step's thread)."""
        if self._sim is None or self._step_index == 0:
            raise ValueError("sim session: no step yet, so no keyframe")
        points = {tid: tuple(pair) for tid, pair in self._touch_points.items()}  # its arrays are never written to
        return Keyframe(self._sim.snapshot(), SessionState(self._step_index - 1, self._version, self.threads,
                                                           points, tuple(sorted(self._sim_pins))))

    # ------------------------------------------------------------------ persisted pins

    def pin_records(self) -> Pins:
        """The pins of the current model: id -> (rest point, target), as the pins file holds them."""
        states = self._sim.pins if self._sim is not None else {}
        records = {}
        for touch_id in self._sim_pins:
            state = states.get(touch_id)
            if isinstance(state, TouchState):
                records[touch_id] = (np.asarray(state.anchor_rest), np.asarray(state.target))
            elif touch_id in self._touch_points:
                rest, target = self._touch_points[touch_id]
                records[touch_id] = (rest, target)
        return records

    def _write_pins(self, *, force: bool = False) -> None:
        """Write the pins of the current model when they changed (at most every ``interval_s``)."""
        store = self.pins_file
        if self._version is None or store is None or not (self._pins_dirty or force):
            return
        if not force and not store.due():
            return
        self._pins_dirty = False
        try:
            store.write(self._version, self.pin_records())
        except OSError as error:
            self._pins_write_failures += 1
            if self._pins_write_failures == 1:
                self._log.error(f"could not write the pins file {store.path(self._version)}: {error}")

    def _read_pins(self, version: int) -> Pins:
        if self.pins_file is None:
            return {}
        try:
            return self.pins_file.read(version)
        except ValueError as error:
            self._report("pins_file", str(error))
            return {}

    def close(self, *, keep_pins: bool = False) -> None:
        """Stop the preparer; write the pins file once more (``keep_pins``: the next start
        with this model version restores them) or remove it (a clean stop: it is for crashes)."""
        with self._lock:
            self._stopping = True
            self._prepare.notify_all()
        if self.pins_file is None or self.pins_file.current is None:
            return
        try:
            if keep_pins:
                self._write_pins(force=True)
            else:
                self.pins_file.remove()
        except OSError as error:
            self._log.warning(f"pins file {self.pins_file.current}: {error}")

    # ------------------------------------------------------------------ frame times and counters

    def record_frame(self, start: float, end: float) -> None:
        """One frame went out: its step began at ``start`` and its publishing ended at
        ``end`` (``time.perf_counter`` seconds)."""
        self._step_seconds.append(end - start)
        self._frame_times.append(end)
        self._frames += 1

    def achieved_rate_hz(self) -> float:
        """Frames per second over the last two seconds (0 when fewer than two frames)."""
        times = self._frame_times
        if len(times) < 2:
            return 0.0
        newest = times[-1]
        recent = [t for t in times if newest - t <= _RATE_WINDOW_S]
        if len(recent) < 2 or time.perf_counter() - newest > _RATE_WINDOW_S:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0])

    def stats(self) -> dict[str, Any]:
        """Counters for diagnostics and tests."""
        steps, solver = list(self._step_seconds), list(self._solver_cpu)
        with self._lock:
            queue_depth, high_water = len(self._queue), self._queue_high_water
            waiting = len(self._early)
            touches, pins = len(self._active), len(self._pinned)
        current = self.pins_file.current if self.pins_file is not None else None
        return {
            "model_version": self._version if self._version is not None else "none",
            "particles": self._model.n_particles if self._model is not None else 0,
            "achieved_rate_hz": self.achieved_rate_hz(),
            "step_ms_mean": 1e3 * sum(steps) / len(steps) if steps else 0.0,
            "step_ms_max": 1e3 * max(steps) if steps else 0.0,
            "solver_cpu_ms_mean": 1e3 * sum(solver) / len(solver) if solver else 0.0,
            "solver_threads": getattr(self._sim, "threads", 1) if self._sim is not None else 0,
            "frames": self._frames,
            "touches": touches,
            "pins": pins,
            "queue_depth": queue_depth,
            "queue_high_water": high_water,
            "touches_waiting_for_model": waiting,
            "queue_size": self.queue_size,
            "pins_kept_on_last_swap": len(self.pin_report["kept"]),
            "pins_dropped_on_last_swap": len(self.pin_report["dropped"]),
            "pins_restored": self._pins_restored,
            "pins_file": str(current) if current is not None else "",
            "pins_write_failures": self._pins_write_failures,
            "touch_timeout_s": self.touch_timeout_s,
            "touches_timed_out": self._timed_out,
            **self.probes.stats(),
        }


# --------------------------------------------------------------------------- the step thread


class StepPacer:
    """Calls ``step`` at absolute deadlines ``t0 + n / rate_hz`` on a thread of its own.

    A late wake steps the missed frames back to back (at most ``max_catch_up``), so the
    rate holds through a scheduling hiccup; beyond that the schedule restarts from now
    and the frames skipped are counted (:attr:`skipped`).  A step that raises is logged
    (the first of a run of failures) and the loop goes on.

    Parameters
    ----------
    step : callable()
    rate_hz : float
        Steps per second, > 0 (:meth:`set_rate` changes it).
    max_catch_up : int
        Frames stepped back to back after a late wake, >= 0.
    ok : callable() -> bool
        Checked before each step; False ends the loop (the node's context shut down).
    log : Log, optional
    name : str
        The thread's name.
    """

    def __init__(self, step: Callable[[], Any], rate_hz: float, *, max_catch_up: int = 3,
                 ok: Callable[[], bool] = lambda: True, log: Log | None = None, name: str = "sim-step") -> None:
        _check_rate(rate_hz)
        if isinstance(max_catch_up, bool) or not isinstance(max_catch_up, int) or max_catch_up < 0:
            raise ValueError(f"step pacer: max_catch_up must be an integer >= 0, got {max_catch_up!r}")
        self._step = step
        self._period = 1.0 / float(rate_hz)
        self._catch_up = max_catch_up
        self._ok = ok
        self._log: Log = log if log is not None else logging.getLogger("dual_model_sim.session")
        self._stop = threading.Event()
        self._period_changed = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        #: Frames skipped because a wake came later than ``max_catch_up`` periods.
        self.skipped = 0

    @property
    def period_s(self) -> float:
        return self._period

    def set_rate(self, rate_hz: float) -> None:
        """Step at ``rate_hz`` from the next wake on (the schedule restarts then)."""
        _check_rate(rate_hz)
        self._period = 1.0 / float(rate_hz)
        self._period_changed.set()

    def start(self) -> "StepPacer":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loop and wait for the step under way (not when called from a step)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=timeout_s)

    def _loop(self) -> None:
        period = self._period
        deadline = time.monotonic() + period
        failures = 0
        while not self._stop.is_set():
            delay = deadline - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            if self._period_changed.is_set():
                self._period_changed.clear()
                period = self._period
                deadline = time.monotonic()
            if not self._ok():
                break
            try:
                self._step()
                failures = 0
            except Exception as error:  # noqa: BLE001 - the loop must outlive one bad step
                if not self._ok():
                    break
                failures += 1
                if failures == 1:
                    self._log.error(f"step failed: {type(error).__name__}: {error}")
            deadline += period
            behind = time.monotonic() - deadline
            if behind > self._catch_up * period:
                skipped = int(behind // period)
                self.skipped += skipped
                deadline += skipped * period


def _check_rate(rate_hz: float) -> None:
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, (int, float)) or not (
            math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"step pacer: rate_hz must be a finite number > 0, got {rate_hz!r}")
