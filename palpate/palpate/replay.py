"""``palpate replay IN.mcap`` and ``palpate info IN.mcap``: re-simulate a recording offline.

The sim publishes, for every step, what the step applied (``/palpate_sim/applied``,
``std_msgs/String`` JSON, see docs/ros.md): the step index, the model version, the stamp
of the pose frame the step produced, and the calls it made on the simulation, in order:
``["model", version, params, threads]`` (a new simulation of that model), ``["params", {...}]``,
``["reset"]``, ``["clear_pins"]``, ``["begin" | "move", id, [x, y, z]]``,
``["end" | "pin" | "unpin", id]``.  Replay starts from a keyframe (``/palpate_sim/keyframe``,
the sim's whole state after a step) or from the sim's first step (:mod:`palpate.seek`),
makes the same calls before the same steps, steps, and compares every pose frame of the
recording from there on (float32 on the wire) with the one it computes — no DDS timing is
involved.  The sim's floating point is deterministic on one thread, so the frames are
bit-identical there; with a numba thread pool the sums may be taken in another order.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt8MultiArray

from dual_model_sim.session import params_from_json
from dual_model_sim.skinning import Skinner
from dual_model_sim.solver import Simulation
from msgs_py import codecs, names
from msgs_py.model_file import DualModel

from .recording import Recording, read_info
from .seek import APPLIED_TOPIC, KEYFRAME_TOPIC, LEAD_NS, ReplayPlan, applied_record, decode, plan_replay

__all__ = ["APPLIED_TOPIC", "KEYFRAME_TOPIC", "ReplayPlan", "ReplayResult", "TOLERANCE_M", "info", "plan_replay",
           "replay", "replay_recording", "run_replay"]

#: Largest deviation a replay may show, metres.
TOLERANCE_M = 1e-6
#: Frames held while waiting for their partner (the recorded pose or the computed step), ~10 s.
_PENDING = 600

OnFrame = Callable[[int, DualModel, np.ndarray, np.ndarray], Any]


@dataclass
class ReplayResult:
    """What a replay found."""

    frames_compared: int = 0
    max_deviation_m: float = 0.0
    steps: int = 0
    frames_unmatched: int = 0
    truncated: bool = False
    seconds: float = 0.0
    deviations: list[float] = field(default_factory=list)
    start_step: int = 0
    from_keyframe: bool = False
    start_s: float = 0.0            # seconds into the recording
    first_compared_s: float = float("nan")  # from the start of the replay to its first compared frame

    @property
    def ok(self) -> bool:
        return self.frames_compared > 0 and self.max_deviation_m <= TOLERANCE_M


def _vector(value: Any) -> np.ndarray:
    return np.asarray(value, dtype=np.float64)


#: Each applied call but ``model``: what it does to the simulation.
_CALLS: dict[str, Callable[[Simulation, list[Any]], Any]] = {
    "params": lambda sim, call: sim.set_params(params_from_json(call[1])),
    "reset": lambda sim, call: sim.reset(),
    "clear_pins": lambda sim, call: sim.clear_pins(),
    "begin": lambda sim, call: sim.touch_begin(call[1], _vector(call[2])),
    "move": lambda sim, call: sim.touch_move(call[1], _vector(call[2])),
    "end": lambda sim, call: sim.touch_end(call[1]),
    "pin": lambda sim, call: sim.pin(call[1]),
    "unpin": lambda sim, call: sim.unpin(call[1]),
    "probe_begin": lambda sim, call: sim.probe_begin(call[1], _vector(call[2]), float(call[3]), axis=_vector(call[4]),
                                                     length=float(call[5]), friction=float(call[6])),
    "probe_move": lambda sim, call: sim.probe_move(call[1], _vector(call[2]), _vector(call[3])),
    "probe_end": lambda sim, call: sim.probe_end(call[1]),
}


#: Calls the session makes unguarded (a failure there fails the step): never refused.
_UNGUARDED = {"params", "reset", "clear_pins"}


def _apply(sim: Simulation, call: list[Any]) -> None:
    action = _CALLS.get(call[0])
    if action is None:
        raise ValueError(f"recording: unknown applied call {call[0]!r}")
    try:
        action(sim, call)
    except (IndexError, TypeError):
        raise ValueError(f"recording: a malformed applied call {str(call)[:120]}") from None
    except (KeyError, ValueError):
        # A touch or probe the sim refused when it was recorded too (the same state gives the
        # same answer): the session logs each call before making it and reports the refusal.
        if call[0] in _UNGUARDED:
            raise


class _Comparer:
    """Pairs computed and recorded frames by stamp as either arrives (a bounded wait)."""

    def __init__(self, result: ReplayResult, began: float) -> None:
        self.result, self.began = result, began
        self.recorded: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self.computed: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()

    def _compare(self, recorded: np.ndarray, computed: np.ndarray) -> None:
        deviation = float(np.max(np.abs(recorded.astype(np.float64) - computed.astype(np.float64))))
        result = self.result
        if result.frames_compared == 0:
            result.first_compared_s = time.perf_counter() - self.began
        result.frames_compared += 1
        result.deviations.append(deviation)
        result.max_deviation_m = max(result.max_deviation_m, deviation)

    def on_recorded(self, stamp: tuple[int, int], positions: np.ndarray) -> None:
        # one left waiting too long is from before the start, or of a step not replayed
        self._pair(stamp, positions, self.recorded, self.computed, unmatched=False)

    def on_computed(self, stamp: tuple[int, int], positions: np.ndarray) -> None:
        self._pair(stamp, positions, self.computed, self.recorded, unmatched=True)

    def _pair(self, stamp: tuple[int, int], positions: np.ndarray, waiting: OrderedDict, partners: OrderedDict,
              *, unmatched: bool) -> None:
        partner = partners.pop(stamp, None)
        if partner is not None:
            self._compare(partner, positions)  # the deviation is symmetric
            return
        waiting[stamp] = positions
        while len(waiting) > _PENDING:
            waiting.popitem(last=False)
            self.result.frames_unmatched += unmatched

    def finish(self) -> None:
        self.result.frames_unmatched += len(self.computed)
        self.computed.clear()


def run_replay(plan: ReplayPlan, *, on_frame: OnFrame | None = None) -> ReplayResult:
    """Re-simulate from ``plan``'s start to the recording's end; ``on_frame(step, model,
    positions, orientations)`` is called for every frame (rendering).  ``ValueError`` on a
    recording replay cannot go on with (a gap in the steps, a model it lacks)."""
    index, start = plan.index, plan.start
    result = ReplayResult(truncated=index.truncated, start_step=start.step, from_keyframe=start.keyframe,
                          start_s=index.seconds(start.log_time))
    comparer = _Comparer(result, plan.began)
    sim: Simulation | None = plan.simulation
    model: DualModel | None = None if plan.keyframe is None else index.model(plan.keyframe.model_version)
    report: dict[str, Any] = {}
    with index:
        _replay_steps(plan, sim, model, comparer, on_frame, report)
    comparer.finish()
    result.truncated = result.truncated or bool(report.get("truncated"))
    result.seconds = time.perf_counter() - plan.began
    return result


def _replay_steps(plan: ReplayPlan, sim: Simulation | None, model: DualModel | None, comparer: _Comparer,
                  on_frame: OnFrame | None, report: dict[str, Any]) -> None:
    index, start, result = plan.index, plan.start, comparer.result
    expected = start.step + 1 if start.keyframe else start.step  # the next record to step
    started = False
    for message in index.recording.messages(topics={APPLIED_TOPIC, names.PARTICLE_POSES}, report=report,
                                            starting_at=max(index.start_ns, start.log_time - LEAD_NS)):
        if message.topic == names.PARTICLE_POSES:
            frame = codecs.poses_from_msg(decode(message, PointCloud2))
            comparer.on_recorded((int(frame.stamp.sec), int(frame.stamp.nanosec)),
                                 frame.positions.astype(np.float32))
            continue
        record = applied_record(message)
        step = record["step"]
        if not started and step < expected:
            if start.keyframe and step == start.step and sim is not None:  # the keyframe's own frame
                comparer.on_computed(tuple(record["stamp"]), sim.positions.astype(np.float32))
                if on_frame is not None:
                    on_frame(step, model, sim.positions, sim.orientations)
            continue
        if step != expected:
            before = f"step {expected - 1}" if started or start.keyframe else "the start"
            raise ValueError(f"recording {index.path}: applied records jump from {before} to step {step} "
                             f"(the recorder missed some, or the sim restarted); replay needs every step")
        started = True
        expected = step + 1
        for call in record["calls"]:
            if call[0] == "model":
                model = index.model(int(call[1]))
                # the threads the sim was given (0: auto); every count gives the same bits
                threads = int(call[3]) if len(call) > 3 else 1
                sim = Simulation(model, params_from_json(call[2]), threads=max(0, threads))
            elif sim is not None:
                _apply(sim, call)
        if sim is None:
            raise ValueError(f"recording {index.path}: step {step} is applied before any model")
        sim.step()
        result.steps += 1
        comparer.on_computed(tuple(record["stamp"]), sim.positions.astype(np.float32))
        if on_frame is not None:
            on_frame(step, model, sim.positions, sim.orientations)


def replay_recording(path: str | Path, *, from_s: float | None = None, from_step: int | None = None,
                     on_frame: OnFrame | None = None) -> ReplayResult:
    """:func:`plan_replay` and :func:`run_replay`; ``ValueError`` on a recording replay cannot use."""
    return run_replay(plan_replay(path, from_s=from_s, from_step=from_step), on_frame=on_frame)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="palpate replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", metavar="IN.mcap", help="a recording: an .mcap file or a rosbag2 bag folder")
    parser.add_argument("--rrd", metavar="OUT.rrd", help="also render the replay into a Rerun recording")
    parser.add_argument("--publish", action="store_true",
                        help="instead, play the recorded inputs live onto a running node set at their times")
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--from", dest="from_s", type=float, metavar="SECONDS",
                       help="start at the last keyframe at or before SECONDS from the recording's start")
    start.add_argument("--from-step", type=int, metavar="N", help="start at the last keyframe at or before step N")
    return parser


def replay(argv: Sequence[str] | None = None) -> int:
    """``palpate replay IN.mcap [--from S | --from-step N] [--rrd OUT.rrd | --publish]``; exit 0
    when every frame matches within 1 µm, 1 above, 2 on a recording it cannot replay."""
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    finish = abort = None
    try:
        if args.publish and args.from_s is None and args.from_step is None:
            from .replay_live import publish_recording  # rclpy nodes: only this mode needs them

            return publish_recording(Path(args.recording))  # every input, from the first: no start needed
        plan = plan_replay(args.recording, from_s=args.from_s, from_step=args.from_step)
        with plan.index:
            print(_start_line(plan), file=sys.stderr)
            if args.publish:
                from .replay_live import publish_recording

                return publish_recording(plan.index.path, plan=plan)
            on_frame = None
            if args.rrd:
                on_frame, finish, abort = _rrd_writer(Path(args.rrd))
            result = run_replay(plan, on_frame=on_frame)
        if finish is not None:
            finish()
    except ValueError as error:
        if abort is not None:
            abort()
        print(f"palpate replay: error: {error}", file=sys.stderr)
        return 2
    if result.truncated:
        print("palpate replay: the recording ends early (its recorder was killed): replayed up to its "
              "last complete chunk", file=sys.stderr)
    fps = result.steps / result.seconds if result.seconds > 0 else float("inf")
    print(f"replayed {result.steps} steps in {result.seconds:.2f} s ({fps:.0f} steps/s; first frame compared "
          f"after {result.first_compared_s:.2f} s); {result.frames_unmatched} step(s) without a recorded frame")
    print(f"compared {result.frames_compared} frames, max deviation {result.max_deviation_m:.3g} m")
    return 0 if result.ok else 1


def _start_line(plan: ReplayPlan) -> str:
    start, index = plan.start, plan.index
    where = f"{index.seconds(start.log_time):.2f} s into the recording, model version {start.model_version}"
    if start.keyframe:
        return f"palpate replay: from the keyframe of step {start.step} ({where})"
    return f"palpate replay: from the sim's step {start.step}, where it made its model ({where})"


def _rrd_writer(output: Path):
    """A per-frame callback logging the skinned heart to ``output``, written via a temporary
    file that ``finish`` renames and ``abort`` removes, so a failed replay leaves nothing."""
    import rerun as rr  # optional heavy dependency: only --rrd needs it

    if not output.parent.is_dir():
        raise ValueError(f"cannot write {output}: folder {output.parent} does not exist")
    temporary = output.with_name(f".{output.name}.tmp")
    recording = rr.RecordingStream("palpate_replay")
    recording.save(str(temporary))
    skinners: dict[int, Any] = {}

    def on_frame(step: int, model: DualModel, positions: np.ndarray, orientations: np.ndarray) -> None:
        if model.version not in skinners:
            skinners[model.version] = Skinner(model)
            recording.log("heart", rr.Mesh3D(vertex_positions=model.vertices, triangle_indices=model.faces),
                          static=False)
        vertices, normals = skinners[model.version].skin(positions, orientations)
        recording.set_time("step", sequence=step)
        recording.log("heart", rr.Mesh3D(vertex_positions=vertices, vertex_normals=normals,
                                         triangle_indices=model.faces))

    def finish() -> None:
        recording.flush()
        recording.disconnect()
        temporary.replace(output)

    def abort() -> None:
        recording.disconnect()
        temporary.unlink(missing_ok=True)

    return on_frame, finish, abort


def info(path: str | Path) -> str:
    """A short table: topics, message counts, duration, model versions, applied events, keyframes."""
    path = Path(path)
    with Recording(path) as recording:
        return _info(recording)


def _info(recording: Recording) -> str:
    path, summary = recording.path, read_info(recording)
    lines = [f"recording  {path}" + ("  (truncated: its recorder was killed)" if summary.truncated else ""),
             f"duration   {summary.duration_s:.2f} s", "", f"{'topic':<40} {'type':<48} {'messages':>8}"]
    lines += [f"{topic:<40} {type_name:<48} {count:>8}" for topic, (type_name, count) in summary.topics.items()]
    versions: list[int] = []
    events: dict[str, int] = {}
    keyframes: list[str] = []
    for message in recording.messages(topics={names.DUAL_MODEL, APPLIED_TOPIC, KEYFRAME_TOPIC}):
        if message.topic == names.DUAL_MODEL:
            label = codecs.model_version_from_msg(decode(message, UInt8MultiArray))
            if label is not None and label not in versions:
                versions.append(label)
        elif message.topic == KEYFRAME_TOPIC:
            seconds = (message.log_time - summary.start_ns) * 1e-9
            try:
                version, step = codecs.keyframe_label_from_msg(decode(message, UInt8MultiArray))
                keyframes.append(f"{step:>10} {seconds:>10.2f} {version:>14} {len(message.data) / 1024:>9.0f}")
            except ValueError as error:
                keyframes.append(f"{'?':>10} {seconds:>10.2f}  unreadable: {error}")
        else:
            for call in applied_record(message)["calls"]:
                events[call[0]] = events.get(call[0], 0) + 1
    lines += ["", "model versions  " + (", ".join(str(v) for v in versions) or "none"),
              "applied events  " + (", ".join(f"{kind} {n}" for kind, n in sorted(events.items())) or "none"),
              "", f"keyframes  {len(keyframes) or 'none'}"
              + ("  (palpate replay starts at the first; --from SECONDS / --from-step N at the last before)"
                 if keyframes else "")]
    if keyframes:
        lines += [f"{'step':>10} {'time s':>10} {'model version':>14} {'size KiB':>9}", *keyframes]
    return "\n".join(lines)
