"""Where a replay of a recording can start, and which start ``--from`` / ``--from-step`` pick.

A replay starts at a *start point*: a keyframe (``/palpate_sim/keyframe``: the sim's whole
state after step N, see :mod:`dual_model_sim.keyframes`) or the sim's first step (the
first applied record makes the model: step 0 of a sim, or the step that began a model
version the recorder was started before).  :func:`index_recording` finds them without
reading the poses: the keyframes' layout labels name their step and model version, the
models are listed by version, and only the first and the last applied records are read
(an indexed file reads only the chunks that hold them, so a 10-minute recording is indexed
in a fraction of its size).

Times are seconds from the recording's first message (log time), as ``palpate info``
prints them next to each keyframe.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.serialization import deserialize_message
from std_msgs.msg import String, UInt8MultiArray

from dual_model_sim.keyframes import Keyframe, KeyframeFormatError, keyframe_from_arrays
from dual_model_sim.solver import Simulation
from msgs_py import codecs, names
from msgs_py.model_file import DualModel

from .recording import Message, Recording, read_info

__all__ = ["APPLIED_TOPIC", "KEYFRAME_TOPIC", "RecordingIndex", "ReplayPlan", "StartPoint", "applied_record", "decode",
           "index_recording", "plan_replay"]

APPLIED_TOPIC = f"/{names.SIM_NODE}/{names.APPLIED[2:]}"
KEYFRAME_TOPIC = f"/{names.SIM_NODE}/{names.KEYFRAME[2:]}"
#: How far before a start point the applied records and poses are read [ns]: the recorder may
#: log the small records of step N+1 before the large keyframe of step N.
LEAD_NS = 2_000_000_000
_TAIL_NS = 5_000_000_000


def decode(message: Message, msg_type: type) -> Any:
    """The message of ``message``'s CDR bytes; ``ValueError`` when they do not deserialize."""
    try:
        return deserialize_message(message.data, msg_type)
    except RuntimeError as error:  # rclpy's RMWError: truncated or malformed CDR
        raise ValueError(f"a {message.topic} message at {message.log_time} ns does not deserialize: "
                         f"{str(error).splitlines()[0]}") from None


def applied_record(message: Message) -> dict[str, Any]:
    """One ``/palpate_sim/applied`` record: ``{"step", "model_version", "stamp", "calls"}``."""
    try:
        record = json.loads(decode(message, String).data)
    except json.JSONDecodeError as error:
        raise ValueError(f"an applied record is not JSON: {error}") from None
    if not (isinstance(record, dict) and isinstance(record.get("step"), int) and isinstance(record.get("calls"), list)
            and isinstance(record.get("stamp"), list)):
        raise ValueError(f"an applied record lacks its step, stamp or calls: {str(record)[:120]}")
    return record


@dataclass(frozen=True)
class StartPoint:
    """Where a replay can start: after ``step`` (a keyframe) or at it (``keyframe`` False:
    the first applied record makes the model)."""

    step: int
    model_version: int
    log_time: int
    keyframe: bool
    size: int = 0  # bytes of the keyframe message


@dataclass
class RecordingIndex:
    """A recording's start points and models (see the module docstring), and the recording,
    open (:meth:`close`, or use it as a context manager)."""

    recording: Recording
    path: Path
    start_ns: int
    end_ns: int
    truncated: bool
    keyframes: list[StartPoint]
    first_step: StartPoint | None       # the first applied record, when it makes the model
    first_applied_step: int | None
    last_step: int | None
    model_times: dict[int, int] = field(default_factory=dict)  # version -> log time of its /dual_model
    _models: dict[int, DualModel] = field(default_factory=dict, repr=False)

    def close(self) -> None:
        self.recording.close()

    def __enter__(self) -> "RecordingIndex":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def seconds(self, log_time: int) -> float:
        """Seconds of ``log_time`` from the recording's first message."""
        return (log_time - self.start_ns) * 1e-9

    @property
    def duration_s(self) -> float:
        return self.seconds(self.end_ns)

    def starts(self) -> list[StartPoint]:
        """Every start point the recording can replay from, in log-time order: the first step,
        and each keyframe whose next applied record is in the file (a recorder may have matched
        the keyframes a few steps before the applied records, and a cut may split them)."""
        first = self.first_applied_step
        points = [point for point in self.keyframes if first is not None and point.step + 1 >= first]
        points += [self.first_step] if self.first_step is not None else []
        return sorted(points, key=lambda point: (point.log_time, point.step))

    def choose(self, *, from_s: float | None = None, from_step: int | None = None) -> StartPoint:
        """The first start point, or the last one at or before ``from_s`` seconds / step
        ``from_step``; ``ValueError`` naming the problem when there is none."""
        starts = self.starts()
        if not starts:
            raise ValueError(
                f"recording {self.path} has no keyframe ({KEYFRAME_TOPIC}) and does not begin at the sim's "
                f"first step (its applied records start at step {self.first_applied_step}): replay starts at a "
                f"keyframe; record while the sim publishes them (its keyframe_period_s > 0)")
        if from_s is not None:
            if not from_s >= 0:
                raise ValueError(f"--from {from_s:g} s: seconds from the recording's start must be >= 0")
            if from_s > self.duration_s:
                raise ValueError(f"--from {from_s:g} s is beyond the end of {self.path} "
                                 f"({self.duration_s:.2f} s long)")
            target = self.start_ns + int(round(from_s * 1e9))
            before = [point for point in starts if point.log_time <= target]
            if not before:
                raise ValueError(f"--from {from_s:g} s: recording {self.path} has no keyframe at or before it; "
                                 f"the first start is at {self.seconds(starts[0].log_time):.2f} s")
            return before[-1]
        if from_step is not None:
            if from_step < 0:
                raise ValueError(f"--from-step {from_step}: a step must be >= 0")
            if self.last_step is not None and from_step > self.last_step:
                raise ValueError(f"--from-step {from_step} is beyond the end of {self.path} "
                                 f"(its last step is {self.last_step})")
            before = [point for point in starts if point.step <= from_step]
            if not before:
                raise ValueError(f"--from-step {from_step}: recording {self.path} has no keyframe at or before "
                                 f"that step; the first start is at step {min(p.step for p in starts)}")
            return max(before, key=lambda point: (point.step, point.log_time))
        return starts[0]

    def model_message(self, version: int) -> Message:
        """The recorded ``/dual_model`` message of ``version`` (raw); ``ValueError`` if the
        recording does not hold it."""
        if version not in self.model_times:
            held = ", ".join(str(v) for v in sorted(self.model_times)) or "none"
            raise ValueError(f"model version {version} is not in recording {self.path} (it holds: {held})")
        log_time = self.model_times[version]
        for message in self.recording.messages(topics={names.DUAL_MODEL}, starting_at=log_time,
                                               ending_before=log_time + 1):
            if codecs.model_version_from_msg(decode(message, UInt8MultiArray)) == version:
                return message
        raise ValueError(f"recording {self.path}: the /dual_model message of version {version} went missing")

    def model(self, version: int) -> DualModel:
        """Model ``version`` as recorded (decoded once); ``ValueError`` if the recording does not
        hold it or its payload fails validation."""
        if version not in self._models:
            msg = decode(self.model_message(version), UInt8MultiArray)
            try:
                self._models[version] = codecs.model_from_msg(msg)
            except ValueError as error:
                raise ValueError(f"recording {self.path}: a /dual_model payload fails validation: {error}") from None
        return self._models[version]

    def keyframe(self, point: StartPoint) -> Keyframe:
        """The keyframe of ``point``, decoded and checked against its model; ``ValueError``
        naming it and the problem (corrupt, truncated, another model or particle count)."""
        where = f"keyframe of step {point.step} ({self.seconds(point.log_time):.2f} s into {self.path})"
        for message in self.recording.messages(topics={KEYFRAME_TOPIC}, starting_at=point.log_time,
                                               ending_before=point.log_time + 1):
            try:
                payload = codecs.keyframe_from_msg(decode(message, UInt8MultiArray))
            except ValueError as error:
                raise ValueError(f"{where} is corrupt: {error}") from None
            if payload.step != point.step:
                continue
            try:
                keyframe = keyframe_from_arrays(payload.arrays)
            except KeyframeFormatError as error:
                raise ValueError(f"{where} was written by another palpate: {error}") from None
            except ValueError as error:
                raise ValueError(f"{where} is corrupt: {error}") from None
            if (keyframe.step, keyframe.model_version) != (payload.step, payload.model_version):
                raise ValueError(f"{where} is corrupt: its label says step {payload.step} of model version "
                                 f"{payload.model_version}, its state step {keyframe.step} of {keyframe.model_version}")
            try:
                model = self.model(keyframe.model_version)
            except ValueError as error:
                raise ValueError(f"{where}: {error}") from None
            if keyframe.n_particles != model.n_particles:
                raise ValueError(f"{where} has {keyframe.n_particles} particles, model version "
                                 f"{model.version} {model.n_particles}: it is not a state of that model")
            return keyframe
        raise ValueError(f"{where} went missing")


def index_recording(path: str | Path) -> RecordingIndex:
    """The start points, models and time span of a recording, which it keeps open
    (``ValueError``: not a recording)."""
    recording = Recording(path)
    try:
        return _index(recording)
    except BaseException:
        recording.close()
        raise


def _index(recording: Recording) -> RecordingIndex:
    path = recording.path
    info = read_info(recording)
    missing = [topic for topic in (names.DUAL_MODEL, APPLIED_TOPIC, names.PARTICLE_POSES) if topic not in info.topics]
    if missing:
        raise ValueError(f"recording {path} has no messages on {missing}; replay needs the model, the sim's "
                         f"applied events and the poses (record with `palpate record` while the sim runs)")
    model_times: dict[int, int] = {}
    for message in recording.messages(topics={names.DUAL_MODEL}):
        version = codecs.model_version_from_msg(decode(message, UInt8MultiArray))
        if version is not None:
            model_times.setdefault(version, message.log_time)
    keyframes = []
    for message in recording.messages(topics={KEYFRAME_TOPIC}):
        try:
            version, step = codecs.keyframe_label_from_msg(decode(message, UInt8MultiArray))
        except ValueError as error:
            seconds = (message.log_time - info.start_ns) * 1e-9
            raise ValueError(f"recording {path}: the keyframe at {seconds:.2f} s is corrupt: {error}") from None
        keyframes.append(StartPoint(step, version, message.log_time, True, len(message.data)))
    with closing(_applied(recording)) as records:
        first = next(records, None)
    first_step = None
    if first is not None:
        message, record = first
        makes = [call for call in record["calls"] if call and call[0] == "model"]
        if makes:
            first_step = StartPoint(record["step"], int(makes[0][1]), message.log_time, False)
    last = None
    for starting_at in (max(info.start_ns, info.end_ns - _TAIL_NS), None):  # the tail, else all of it
        for _, record in _applied(recording, starting_at=starting_at):
            last = record["step"]
        if last is not None or first is None:
            break
    return RecordingIndex(recording, path, info.start_ns, info.end_ns, info.truncated, keyframes, first_step,
                          None if first is None else first[1]["step"], last, model_times)


def _applied(recording: Recording, *, starting_at: int | None = None) -> Iterator[tuple[Message, dict[str, Any]]]:
    for message in recording.messages(topics={APPLIED_TOPIC}, starting_at=starting_at):
        yield message, applied_record(message)


@dataclass
class ReplayPlan:
    """A replay ready to run: the recording's index, its start and, for a keyframe start,
    the keyframe and the simulation restored from it (which the replay steps: run a plan once)."""

    index: RecordingIndex
    start: StartPoint
    keyframe: Keyframe | None
    simulation: Simulation | None
    began: float  # time.perf_counter() when planning began


def plan_replay(path: str | Path, *, from_s: float | None = None, from_step: int | None = None) -> ReplayPlan:
    """Index ``path`` and pick its start (the first, or the last at or before ``from_s`` seconds
    / step ``from_step``); ``ValueError`` naming the problem, before anything is replayed.
    The plan keeps the recording open: ``plan.index.close()`` (run_replay does, at its end)."""
    began = time.perf_counter()
    index = index_recording(path)
    try:
        return _plan(index, index.choose(from_s=from_s, from_step=from_step), began)
    except BaseException:
        index.close()
        raise


def _plan(index: RecordingIndex, start: StartPoint, began: float) -> ReplayPlan:
    if not start.keyframe:
        index.model(start.model_version)  # fails now, not mid-replay
        return ReplayPlan(index, start, None, None, began)
    keyframe = index.keyframe(start)
    snapshot = keyframe.snapshot
    try:
        simulation = Simulation(index.model(keyframe.model_version), snapshot.params,
                                threads=max(0, keyframe.session.threads))
        simulation.restore(snapshot)
    except ValueError as error:
        raise ValueError(f"keyframe of step {start.step} ({index.seconds(start.log_time):.2f} s into {index.path}) "
                         f"does not restore: {error}") from None
    return ReplayPlan(index, start, keyframe, simulation, began)
