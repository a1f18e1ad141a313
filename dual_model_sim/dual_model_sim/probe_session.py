"""The sim's probes without ROS: commands admitted by the handlers, applied by the step.

:class:`ProbeSession` stands beside :class:`dual_model_sim.session.SimSession`, which owns
one (``session.probes``) and calls it from its step.  Which method runs where:

- :meth:`ProbeSession.on_command` (the ``/probes`` handler, any thread) checks a decoded
  :class:`~msgs_py.values.ProbeCommand` against the probes admitted so far and queues it,
  or reports what is wrong (``report(kind, detail)``, the node's rate-limited
  ``BadInputLog``) and changes nothing.  A ``delete_all`` becomes a ``delete`` of each
  probe of its namespace.  Consecutive ADDs of one probe coalesce into the newest, so a
  device streaming its pose costs one queue slot.
- :meth:`ProbeSession.request_reset` (the reset service): the reset ends every probe.
- :meth:`ProbeSession.apply` (the step, after the touch events, before the solver steps):
  the one place probes are begun, moved and ended on the simulation.  Every call is
  recorded in the step's applied record (``["probe_begin", id, centre, radius, axis,
  length, friction]``, ``["probe_move", id, centre, axis]``, ``["probe_end", id]``).
- :meth:`ProbeSession.forces` (the step, after the solver stepped).

What the step decides, not the handler: an ADD of a probe the simulation does not hold
begins it; of one it holds with the same ``(radius, length, friction)`` moves it; with
another size or μ ends it and begins it again (a probe keeps its shape from its begin on).
So a handler and the step can never disagree about whether an ADD begins or moves.

An ADD with a ``lifetime`` (``ProbeCommand.lifetime_s`` > 0) ends its probe that long after
it arrived unless another ADD of it comes first (what RViz does with such a marker): a device
that streams its pose gives one, so that its probe does not stay pressing after the device
died (no other ADD of it comes).  Without one a probe stays until it is deleted.

A new model version (a cut) keeps the probes: each is begun again on the new simulation at
its commanded pose (a probe is a rigid body in the world, not a grip on material; the new
surface is pushed from wherever it lies, and a probe that begins inside it grows to its
size gradually, ``dual_model_sim.contact``).  One the new simulation refuses is dropped and
logged.  Commands that arrive before the first model wait for it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from msgs_py.names import DEFAULT_FRAME_ID
from msgs_py.values import PROBE_ADD, PROBE_DELETE, PROBE_DELETE_ALL, ProbeCommand

from .contact import MAX_PROBES

__all__ = ["ProbeSession"]


def _floats(vector: np.ndarray) -> list[float]:
    return [float(v) for v in vector]


def _split(probe: str) -> tuple[str, int]:
    """``(ns, marker id)`` of a probe id (``values.probe_id``'s inverse)."""
    ns, _, marker_id = probe.rpartition("/")
    return ns, int(marker_id)


class ProbeSession:
    """Admission and queue of probe commands, and the step's probes (see the module docstring).

    Parameters
    ----------
    frame_id : str
        Frame an ADD must be given in (empty: any).
    queue_size : int
        Most commands held between two steps; more are refused as ``probe_queue_full``.
    max_probes : int
        Most probes at once; an ADD of one more is refused as ``too_many_probes``.
    report : callable(kind, detail)
        Gets every refused command.
    log : logging.Logger-like, optional
    clock : callable() -> float
        Monotonic seconds (lifetimes).
    """

    def __init__(self, *, frame_id: str = DEFAULT_FRAME_ID, queue_size: int = 256, max_probes: int = MAX_PROBES,
                 report: Callable[[str, str], Any], log: Any = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.frame_id = frame_id
        self.queue_size = queue_size
        self.max_probes = max_probes
        self._report = report
        self._clock = clock
        self._log = log if log is not None else logging.getLogger("dual_model_sim.probe_session")
        # -- the handlers' side
        self._lock = threading.Lock()
        self._admitted: set[str] = set()   # probes begun and not ended, as the handlers see them
        self._queue: deque[ProbeCommand] = deque()
        self._expires: dict[str, float] = {}  # probe id -> clock time its lifetime ends
        # -- the step's side: probe id -> the command its simulation's probe was begun or moved with
        self._probes: dict[str, ProbeCommand] = {}
        #: Probes kept and dropped by the last new simulation.
        self.report_on_swap: dict[str, list[str]] = {"kept": [], "dropped": []}
        self._rejected = 0
        self._expired = 0

    # ------------------------------------------------------------------ handlers (any thread)

    def on_command(self, command: ProbeCommand) -> bool:
        """Admit a decoded, checked command (``msgs_py.probes``); False if refused (reported)."""
        with self._lock:
            problem = self._admit(command)
        if problem is not None:
            self._report(*problem)
        return problem is None

    def _admit(self, command: ProbeCommand) -> tuple[str, str] | None:
        probe = command.probe_id
        if command.kind == PROBE_DELETE_ALL:
            ending = sorted(p for p in self._admitted if not command.ns or p.startswith(command.ns + "/"))
            if len(self._queue) + len(ending) > self.queue_size:
                return "probe_queue_full", f"{self.queue_size} probe commands already wait for the next step"
            for name in ending:
                self._queue.append(ProbeCommand(PROBE_DELETE, *_split(name)))
                self._admitted.discard(name)
                self._expires.pop(name, None)
            return None
        if command.kind == PROBE_DELETE:
            if probe not in self._admitted:
                return "unknown_probe_id", f"DELETE of probe {probe!r}, which has not begun (or has ended)"
        elif self.frame_id and command.frame_id != self.frame_id:
            return "probe_wrong_frame", (f"probe {probe!r} in frame {command.frame_id!r}, "
                                         f"expected {self.frame_id!r}")
        elif probe not in self._admitted:
            if len(self._admitted) >= self.max_probes:
                return "too_many_probes", (f"probe {probe!r} would be probe {len(self._admitted) + 1}; "
                                           f"at most {self.max_probes} at once")
        else:
            for index in range(len(self._queue) - 1, -1, -1):
                if self._queue[index].probe_id == probe:
                    if self._queue[index].kind == PROBE_ADD:  # only the newest pose matters
                        self._queue[index] = command
                        self._heard(command)
                        return None
                    break
        if len(self._queue) >= self.queue_size:
            return "probe_queue_full", f"{self.queue_size} probe commands already wait for the next step"
        if command.kind == PROBE_ADD:
            self._admitted.add(probe)
        else:
            self._admitted.discard(probe)
        self._queue.append(command)
        self._heard(command)
        return None

    def _heard(self, command: ProbeCommand) -> None:
        """Start the lifetime of an admitted ADD again (lock held)."""
        if command.kind == PROBE_ADD and command.lifetime_s > 0.0:
            self._expires[command.probe_id] = self._clock() + command.lifetime_s
        else:
            self._expires.pop(command.probe_id, None)

    def request_reset(self) -> None:
        """The reset ends every probe: forget the admitted ones and the commands waiting."""
        with self._lock:
            self._admitted.clear()
            self._queue.clear()
            self._expires.clear()

    # ------------------------------------------------------------------ the step (owns the probes)

    def apply(self, sim: Any, calls: list[list[Any]], *, new_simulation: bool = False, reset: bool = False) -> None:
        """Make the queued commands' calls on ``sim``, recorded in ``calls`` (the step's thread).

        ``new_simulation``: ``sim`` was just made for a new model (the probes are begun on it
        again); ``reset``: the step reset ``sim`` (which ended its probes).
        """
        with self._lock:
            expired = self._expire(self._clock())
            commands = list(self._queue) + expired
            self._queue.clear()
        for command in expired:
            self._log.warning(f"probe {command.probe_id!r}: its lifetime passed without a new marker "
                              f"(its publisher is gone?), ended")
        if reset:
            self._probes.clear()
        elif new_simulation and self._probes:
            self._carry_over(sim, calls)
        for command in commands:
            self._apply(sim, calls, command)

    def _expire(self, now: float) -> list[ProbeCommand]:
        """A DELETE of each probe whose lifetime passed (lock held)."""
        ended = [probe for probe, end in self._expires.items() if now >= end]
        for probe in ended:
            del self._expires[probe]
            self._admitted.discard(probe)
        self._expired += len(ended)
        return [ProbeCommand(PROBE_DELETE, *_split(probe)) for probe in ended]

    def _apply(self, sim: Any, calls: list[list[Any]], command: ProbeCommand) -> None:
        probe = command.probe_id
        held = self._probes.get(probe)
        if command.kind == PROBE_DELETE:
            if held is not None:
                self._end(sim, calls, probe)
            return
        if held is not None and held.shape == command.shape:
            calls.append(["probe_move", probe, _floats(command.centre), _floats(command.axis)])
            try:
                sim.probe_move(probe, command.centre, command.axis)
            except (ValueError, KeyError) as error:
                self._refused(probe, "move", error)
                return
            self._probes[probe] = command
            return
        if held is not None:
            self._end(sim, calls, probe)
        self._begin(sim, calls, command)

    def _begin(self, sim: Any, calls: list[list[Any]], command: ProbeCommand) -> bool:
        probe = command.probe_id
        calls.append(["probe_begin", probe, _floats(command.centre), command.radius, _floats(command.axis),
                      command.length, command.friction])
        try:
            sim.probe_begin(probe, command.centre, command.radius, axis=command.axis, length=command.length,
                            friction=command.friction)
        except (ValueError, KeyError) as error:
            self._refused(probe, "begin", error)
            return False
        self._probes[probe] = command
        return True

    def _end(self, sim: Any, calls: list[list[Any]], probe: str) -> None:
        calls.append(["probe_end", probe])
        del self._probes[probe]
        try:
            sim.probe_end(probe)
        except KeyError as error:
            self._refused(probe, "end", error)

    def _refused(self, probe: str, what: str, error: Exception) -> None:
        """The simulation refused a call: the probe is gone from both sides (a later ADD begins it)."""
        self._rejected += 1
        self._probes.pop(probe, None)
        with self._lock:
            if not any(c.probe_id == probe for c in self._queue):
                self._admitted.discard(probe)
                self._expires.pop(probe, None)
        self._report("probe_rejected", f"{what} of probe {probe!r}: {error}")

    def _carry_over(self, sim: Any, calls: list[list[Any]]) -> None:
        held, self._probes = self._probes, {}
        kept = [probe for probe, command in sorted(held.items()) if self._begin(sim, calls, command)]
        dropped = sorted(set(held) - set(kept))
        self.report_on_swap = {"kept": kept, "dropped": dropped}
        self._log.info(f"new model: kept probe(s) {kept or 'none'}" + (f", dropped {dropped}" if dropped else ""))

    def forces(self, sim: Any) -> dict[str, np.ndarray]:
        """The force (N, model frame) each probe applied to the heart in the last step."""
        if sim is None:
            return {}
        return {probe: sim.probe_force(probe) for probe in self._probes}

    @property
    def probes(self) -> dict[str, ProbeCommand]:
        """The step's probes: id -> the command its pose and shape last came from."""
        return dict(self._probes)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            depth, admitted = len(self._queue), len(self._admitted)
        return {"probes": len(self._probes), "probes_admitted": admitted, "probe_queue_depth": depth,
                "probes_rejected_by_solver": self._rejected, "probes_expired": self._expired,
                "probes_kept_on_last_swap": len(self.report_on_swap["kept"]),
                "probes_dropped_on_last_swap": len(self.report_on_swap["dropped"])}
