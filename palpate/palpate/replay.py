"""``palpate replay IN.mcap`` and ``palpate info IN.mcap``: re-simulate a recording offline.

The sim publishes, for every step, what the step applied (``/palpate_sim/applied``,
``std_msgs/String`` JSON, see docs/ros.md): the step index, the model version, the stamp
of the pose frame the step produced, and the calls it made on the simulation, in order:
``["model", version, params, threads]`` (a new simulation of that model), ``["params", {...}]``,
``["reset"]``, ``["clear_pins"]``, ``["begin" | "move", id, [x, y, z]]``,
``["end" | "pin" | "unpin", id]``.  Replay builds the same simulation from the recorded
model, makes the same calls before the same steps, steps it, and compares every pose
frame of the recording (float32 on the wire) with the one it computes — no DDS timing is
involved.  The sim's floating point is deterministic on one thread, so the frames are
bit-identical there; with a numba thread pool the sums may be taken in another order.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String, UInt8MultiArray

from dual_model_sim.session import params_from_json
from dual_model_sim.skinning import Skinner
from dual_model_sim.solver import Simulation
from msgs_py import codecs, names
from msgs_py.model_file import DualModel

from .recording import read_info, read_messages

__all__ = ["APPLIED_TOPIC", "ReplayResult", "TOLERANCE_M", "info", "replay", "replay_recording"]

APPLIED_TOPIC = f"/{names.SIM_NODE}/{names.APPLIED[2:]}"
#: Largest deviation a replay may show, metres.
TOLERANCE_M = 1e-6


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

    @property
    def ok(self) -> bool:
        return self.frames_compared > 0 and self.max_deviation_m <= TOLERANCE_M


def _stamp_key(stamp: Any) -> tuple[int, int]:
    return int(stamp.sec), int(stamp.nanosec)


def _apply(sim: Simulation, call: list[Any]) -> None:
    kind = call[0]
    try:
        if kind == "params":
            sim.set_params(params_from_json(call[1]))
        elif kind == "reset":
            sim.reset()
        elif kind == "clear_pins":
            sim.clear_pins()
        elif kind == "begin":
            sim.touch_begin(call[1], np.asarray(call[2], dtype=np.float64))
        elif kind == "move":
            sim.touch_move(call[1], np.asarray(call[2], dtype=np.float64))
        elif kind == "end":
            sim.touch_end(call[1])
        elif kind == "pin":
            sim.pin(call[1])
        elif kind == "unpin":
            sim.unpin(call[1])
        else:
            raise ValueError(f"recording: unknown applied call {kind!r}")
    except KeyError:
        pass  # the sim refused this call when it was recorded too (same state, same answer)


def _load(path: Path) -> tuple[dict[int, DualModel], list[dict[str, Any]], dict[tuple[int, int], np.ndarray], bool]:
    """Models by version, applied records by step, recorded pose positions by stamp."""
    report: dict[str, Any] = {}
    models: dict[int, DualModel] = {}
    applied: list[dict[str, Any]] = []
    frames: dict[tuple[int, int], np.ndarray] = {}
    topics = {names.DUAL_MODEL, names.PARTICLE_POSES, APPLIED_TOPIC}
    for message in read_messages(path, topics=topics, report=report):
        if message.topic == names.DUAL_MODEL:
            try:
                model = codecs.model_from_msg(deserialize_message(message.data, UInt8MultiArray))
            except ValueError as error:
                raise ValueError(f"recording {path}: a /dual_model payload fails validation: {error}") from None
            models[model.version] = model
        elif message.topic == names.PARTICLE_POSES:
            frame = codecs.poses_from_msg(deserialize_message(message.data, PointCloud2))
            frames[_stamp_key(frame.stamp)] = frame.positions.astype(np.float32)
        else:
            try:
                record = json.loads(deserialize_message(message.data, String).data)
            except json.JSONDecodeError as error:
                raise ValueError(f"recording {path}: an applied record is not JSON: {error}") from None
            applied.append(record)
    missing = [topic for topic, have in ((names.DUAL_MODEL, models), (APPLIED_TOPIC, applied),
                                         (names.PARTICLE_POSES, frames)) if not have]
    if missing:
        raise ValueError(f"recording {path} has no messages on {missing}; replay needs the model, the "
                         f"sim's applied events and the poses (record with `palpate record` while the sim runs)")
    applied.sort(key=lambda record: record["step"])
    return models, applied, frames, bool(report["truncated"])


def replay_recording(path: str | Path, *, on_frame: Any = None) -> ReplayResult:
    """Re-simulate ``path``; ``on_frame(step, model, positions, orientations)`` is called
    for every step (rendering).  Raises ``ValueError`` on a recording replay cannot use."""
    path = Path(path)
    start = time.perf_counter()
    models, applied, frames, truncated = _load(path)
    result = ReplayResult(truncated=truncated)
    sim: Simulation | None = None
    version = None
    first = applied[0]
    if not any(call[0] == "model" for call in first["calls"]):
        raise ValueError(f"recording {path} starts at step {first['step']} after the sim's first model: "
                         f"start the recorder before the sim's first step (or before a cut)")
    previous_step = None
    for record in applied:
        if previous_step is not None and record["step"] != previous_step + 1:
            raise ValueError(f"recording {path}: applied records jump from step {previous_step} to "
                             f"{record['step']} (the recorder missed some); replay needs every step")
        previous_step = record["step"]
        for call in record["calls"]:
            if call[0] == "model":
                version = int(call[1])
                if version not in models:
                    raise ValueError(f"recording {path}: model version {version} is applied but not recorded")
                # the threads the sim was given (0: auto); every count gives the same bits
                threads = int(call[3]) if len(call) > 3 else 1
                sim = Simulation(models[version], params_from_json(call[2]), threads=max(0, threads))
            elif sim is not None:
                _apply(sim, call)
        if sim is None:
            continue
        sim.step()
        result.steps += 1
        recorded = frames.get(tuple(record["stamp"]))
        if recorded is not None:
            deviation = float(np.max(np.abs(recorded.astype(np.float64)
                                            - sim.positions.astype(np.float32).astype(np.float64))))
            result.frames_compared += 1
            result.deviations.append(deviation)
            result.max_deviation_m = max(result.max_deviation_m, deviation)
        else:
            result.frames_unmatched += 1
        if on_frame is not None:
            on_frame(record["step"], models[version], sim.positions, sim.orientations)
    result.seconds = time.perf_counter() - start
    return result


def replay(argv: Sequence[str] | None = None) -> int:
    """``palpate replay IN.mcap [--rrd OUT.rrd]``; exit 0 when every frame matches within 1 µm."""
    parser = argparse.ArgumentParser(prog="palpate replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", metavar="IN.mcap")
    parser.add_argument("--rrd", metavar="OUT.rrd", help="also render the replay into a Rerun recording")
    parser.add_argument("--publish", action="store_true",
                        help="instead, play the recorded inputs live onto a running node set at their times")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        if args.publish:
            from .replay_live import publish_recording  # rclpy nodes: only this mode needs them

            return publish_recording(Path(args.recording))
        on_frame, finish = (None, None) if not args.rrd else _rrd_writer(Path(args.rrd))
        result = replay_recording(args.recording, on_frame=on_frame)
        if finish is not None:
            finish()
    except ValueError as error:
        print(f"palpate replay: error: {error}", file=sys.stderr)
        return 2
    if result.truncated:
        print("palpate replay: the recording ends early (its recorder was killed): replayed up to its "
              "last complete chunk", file=sys.stderr)
    fps = result.steps / result.seconds if result.seconds > 0 else float("inf")
    print(f"replayed {result.steps} steps in {result.seconds:.2f} s ({fps:.0f} steps/s); "
          f"{result.frames_unmatched} step(s) without a recorded frame")
    print(f"compared {result.frames_compared} frames, max deviation {result.max_deviation_m:.3g} m")
    return 0 if result.ok else 1


def _rrd_writer(output: Path):
    """A per-frame callback logging the skinned heart to ``output`` (written via a temporary
    file and renamed at the end, so a failed replay leaves nothing)."""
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

    return on_frame, finish


def info(path: str | Path) -> str:
    """A short table: topics, message counts, duration, model versions, applied events."""
    path = Path(path)
    summary = read_info(path)
    lines = [f"recording  {path}" + ("  (truncated: its recorder was killed)" if summary.truncated else ""),
             f"duration   {summary.duration_s:.2f} s", "", f"{'topic':<40} {'type':<48} {'messages':>8}"]
    lines += [f"{topic:<40} {type_name:<48} {count:>8}" for topic, (type_name, count) in summary.topics.items()]
    versions: list[int] = []
    events: dict[str, int] = {}
    for message in read_messages(path, topics={names.DUAL_MODEL, APPLIED_TOPIC}):
        if message.topic == names.DUAL_MODEL:
            label = codecs.model_version_from_msg(deserialize_message(message.data, UInt8MultiArray))
            if label is not None and label not in versions:
                versions.append(label)
        else:
            for call in json.loads(deserialize_message(message.data, String).data)["calls"]:
                events[call[0]] = events.get(call[0], 0) + 1
    lines += ["", "model versions  " + (", ".join(str(v) for v in versions) or "none"),
              "applied events  " + (", ".join(f"{kind} {n}" for kind, n in sorted(events.items())) or "none")]
    return "\n".join(lines)
