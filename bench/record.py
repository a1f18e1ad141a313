"""Benchmark of recordings: the sim's frame jitter with and without `palpate record`, the
sim's CPU and jitter with and without keyframes, sizes, replay speed and seek time.

Builder and sim run as processes (the phantom, 2 100 particles, 60 Hz); a touch pulls the
heart back and forth the whole time.  Two phases, each of windows that alternate so both
sides see the same machine:

1. without / with the recorder (its own process, started late: each of those recordings is
   then replayed from its first keyframe);
2. a long recording (``--long-minutes``, default 10) with the recorder running throughout,
   in windows without / with keyframes (the sim's ``keyframe_period_s`` 0 and 1 s, set at
   run time): the sim process's CPU (user + system, psutil) and its p99 period jitter.

The jitter is the p99 of |period - 1/60 s| of the sim's own frame stamps (its step clock),
read by a light subscriber here.  On the long recording: the keyframes' size and bytes per
minute, the replay from a keyframe at its middle (steps per second, x real time), and
``palpate replay --from`` near its end as a command (time to its first compared frame).

Prints markdown tables and writes ``bench/results/record.json``.
Usage: ``python bench/record.py [--window 15] [--pairs 2] [--long-minutes 10] [--keep]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
for package in ("msgs_py", "dual_model_builder", "dual_model_sim", "touch_bridge", "palpate"):
    sys.path.insert(0, str(ROOT / package))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


class Probe:
    """Pose stamps, the current model, a touch that pulls back and forth, the sim's parameters."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter_client import AsyncParameterClient
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import UInt8MultiArray
        from visualization_msgs.msg import InteractiveMarkerFeedback

        from msgs_py import codecs, names, qos

        self.codecs = codecs
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node("bench_record", context=self.context)
        self.stamps: list[float] = []
        self.model = None
        self.node.create_subscription(PointCloud2, names.PARTICLE_POSES, self._on_poses, qos.POSES_SUBSCRIBER)
        self.node.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_model, qos.MODEL)
        self.touch = self.node.create_publisher(InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
        self.parameters = AsyncParameterClient(self.node, names.SIM_NODE)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _on_poses(self, msg) -> None:
        self.stamps.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)

    def _on_model(self, msg) -> None:
        self.model = self.codecs.model_from_msg(msg)

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.02)

    def set_keyframe_period(self, seconds: float) -> None:
        from rclpy.parameter import Parameter

        if not self.parameters.wait_for_services(timeout_sec=10.0):
            raise RuntimeError("the sim's parameter services did not appear")
        future = self.parameters.set_parameters([Parameter("keyframe_period_s", value=float(seconds))])
        deadline = time.monotonic() + 10
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.02)
        if not future.done() or not future.result().results[0].successful:
            raise RuntimeError(f"setting keyframe_period_s to {seconds} failed")

    def pull(self, seconds: float) -> None:
        """A touch at the top of the heart, moved up and down 3 mm at 1 Hz (120 moves a second)."""
        model = self.model
        point = model.particles[np.argmax(model.particles[:, 2])]
        self.touch.publish(self.codecs.touch_to_msg("begin", "bench", point, model_version=model.version))
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            t = time.monotonic() - start
            self.touch.publish(self.codecs.touch_to_msg("move", "bench", point + [0, 0, 3e-3 * np.sin(2 * np.pi * t)]))
            time.sleep(1 / 120)
        self.touch.publish(self.codecs.touch_to_msg("end", "bench"))

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def jitter(stamps: list[float], period: float = 1 / 60) -> dict[str, float]:
    periods = np.diff(np.asarray(stamps))
    if periods.size < 2:
        return {"frames": len(stamps), "p99_jitter_ms": float("nan"), "rate_hz": 0.0}
    return {"frames": len(stamps), "rate_hz": float(1 / periods.mean()),
            "p99_jitter_ms": float(np.percentile(np.abs(periods - period), 99) * 1e3)}


def recorder(path: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "palpate.cli", "record", str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGINT)
    process.wait(timeout=60)


def window(probe: Probe, seconds: float, sim: "psutil.Process") -> dict[str, float]:  # noqa: F821
    """One window of the pull: the frames' jitter and the sim process's CPU (share of one core)."""
    first = len(probe.stamps)
    cpu, wall = sum(sim.cpu_times()[:2]), time.monotonic()
    probe.pull(seconds)
    cpu, wall = sum(sim.cpu_times()[:2]) - cpu, time.monotonic() - wall
    return {**jitter(probe.stamps[first:]), "sim_cpu": cpu / wall, "load": os.getloadavg()[0]}


def _row(r: dict, label: str) -> str:
    return (f"| {r['pair']} | {label} | {r['frames']} | {r['rate_hz']:.1f} | {r['p99_jitter_ms']:.2f} | "
            f"{100 * r['sim_cpu']:.1f} % | {r['load']:.1f} |")


def _keyframe_cpu_ms(probe: Probe, timeout_s: float = 5.0) -> float:
    """``keyframe_cpu_ms_mean`` from the sim's next ``/diagnostics``."""
    from diagnostic_msgs.msg import DiagnosticArray

    from msgs_py import names, qos

    found: list[float] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        found.extend(float(v.value) for status in msg.status for v in status.values if v.key == "keyframe_cpu_ms_mean")

    subscription = probe.node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, on_diagnostics, qos.DIAGNOSTICS)
    deadline = time.monotonic() + timeout_s
    while not found and time.monotonic() < deadline:
        time.sleep(0.05)
    probe.node.destroy_subscription(subscription)
    return found[-1] if found else float("nan")


def seek_command(path: Path, seconds: float) -> dict[str, float]:
    """``palpate replay PATH --from SECONDS`` as a command: its wall time, and the time from
    its start to its first compared frame (wall - replay time + the replay's own first-frame time)."""
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "palpate.cli", "replay", str(path), "--from", f"{seconds:.3f}"],
                          capture_output=True, text=True, timeout=1800)
    wall = time.monotonic() - start
    match = re.search(r"replayed (\d+) steps in ([\d.]+) s .*first frame compared after ([\d.]+) s", done.stdout)
    if done.returncode != 0 or match is None:
        raise RuntimeError(f"palpate replay --from failed ({done.returncode}): {done.stdout[-400:]} "
                           f"{done.stderr[-400:]}")
    steps, replay_s, first_s = int(match[1]), float(match[2]), float(match[3])
    return {"wall_s": wall, "steps": steps, "replay_s": replay_s, "first_compared_in_replay_s": first_s,
            "first_compared_from_command_s": wall - replay_s + first_s,
            "last_line": done.stdout.strip().splitlines()[-1]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--window", type=float, default=15.0, help="seconds per window")
    parser.add_argument("--pairs", type=int, default=2, help="without/with recorder pairs")
    parser.add_argument("--long-minutes", type=float, default=10.0, help="minutes of the long recording")
    parser.add_argument("--keep", action="store_true", help="keep the recordings (printed folder)")
    args = parser.parse_args()
    import psutil

    from palpate.launch import NodeSet
    from palpate.recording import read_info
    from palpate.seek import index_recording, plan_replay
    from palpate.replay import run_replay, replay_recording

    folder = Path(tempfile.mkdtemp(prefix="palpate-bench-record-"))
    rows, keyframe_rows, recordings = [], [], []
    long_path = folder / "long.mcap"
    with NodeSet(("builder", "sim"), overrides={"builder": {"state_dir": ""}, "sim": {"state_dir": ""}}) as nodes:
        sim = psutil.Process(nodes.processes["sim"].pid)
        probe = Probe()
        deadline = time.time() + 120
        while (probe.model is None or len(probe.stamps) < 60) and time.time() < deadline:
            time.sleep(0.2)
        print("Without / with the recorder (started late; keyframes every 1 s):\n")
        print("| window | recorder | frames | rate Hz | p99 jitter ms | sim CPU | load |")
        print("|---|---|---|---|---|---|---|", flush=True)
        for pair in range(args.pairs):
            for recording in (False, True):
                process, path = None, folder / f"run{pair}.mcap"
                if recording:
                    process = recorder(path)
                    time.sleep(3.0)  # the recorder's start-up is not part of the window
                stats = window(probe, args.window, sim)
                if process is not None:
                    stop(process)
                    recordings.append(path)
                rows.append({"pair": pair, "recorder": recording, **stats})
                print(_row(rows[-1], "yes" if recording else "no"), flush=True)
        process = recorder(long_path)
        time.sleep(3.0)
        print(f"\nWithout / with keyframes (the recorder running throughout, {args.long_minutes:g} min):\n")
        print("| window | keyframes | frames | rate Hz | p99 jitter ms | sim CPU | load |")
        print("|---|---|---|---|---|---|---|", flush=True)
        began = time.monotonic()
        pair = 0
        while time.monotonic() - began < args.long_minutes * 60:
            for period in (0.0, 1.0):
                probe.set_keyframe_period(period)
                keyframe_rows.append({"pair": pair, "keyframes": period > 0, **window(probe, args.window, sim)})
                print(_row(keyframe_rows[-1], "1 s" if period else "off"), flush=True)
            pair += 1
        keyframe_cpu_ms = _keyframe_cpu_ms(probe)
        stop(process)
        probe.close()

    late = [replay_recording(path) for path in recordings]  # each recorder joined a running sim
    sizes = [path.stat().st_size / max(read_info(path).duration_s, 1e-9) * 60 / 2**20 for path in recordings]
    index = index_recording(long_path)
    kf_bytes = [point.size for point in index.keyframes]
    long_mib_min = long_path.stat().st_size / index.duration_s * 60 / 2**20
    on = [r for r in keyframe_rows if r["keyframes"]]
    kf_per_min = len(kf_bytes) / (len(on) * args.window / 60) if on else 0.0
    middle = plan_replay(long_path, from_s=index.duration_s / 2)
    mid = run_replay(middle)
    seek = seek_command(long_path, index.duration_s * 0.9)

    def median(key: str, keyframes: bool) -> float:
        return float(np.median([r[key] for r in keyframe_rows if r["keyframes"] == keyframes]))

    summary = {
        "rows": rows, "keyframe_rows": keyframe_rows, "recorder_mib_per_minute": sizes,
        "recorder_jitter_ratio": float(np.median([r["p99_jitter_ms"] for r in rows if r["recorder"]])
                                       / np.median([r["p99_jitter_ms"] for r in rows if not r["recorder"]])),
        "late_replays": [{"start_step": r.start_step, "from_keyframe": r.from_keyframe, "steps": r.steps,
                          "frames": r.frames_compared, "max_deviation_m": r.max_deviation_m,
                          "steps_per_s": r.steps / r.seconds} for r in late],
        "keyframe_cpu_ratio": median("sim_cpu", True) / median("sim_cpu", False),
        "keyframe_cpu_ms_in_sim": keyframe_cpu_ms,
        "keyframe_jitter_ratio": median("p99_jitter_ms", True) / median("p99_jitter_ms", False),
        "keyframe_bytes_median": float(np.median(kf_bytes)), "keyframes": len(kf_bytes),
        "keyframe_mib_per_minute_at_1s": float(np.median(kf_bytes)) * 60 / 2**20, "keyframes_per_minute_on": kf_per_min,
        "long_minutes": index.duration_s / 60, "long_mib_per_minute": long_mib_min,
        "long_gib": long_path.stat().st_size / 2**30,
        "mid_replay": {"from_s": index.duration_s / 2, "start_step": mid.start_step, "steps": mid.steps,
                       "seconds": mid.seconds, "steps_per_s": mid.steps / mid.seconds,
                       "realtime": mid.steps / mid.seconds / 60.0, "frames": mid.frames_compared,
                       "max_deviation_m": mid.max_deviation_m, "first_compared_s": mid.first_compared_s},
        "seek_command": {"from_s": index.duration_s * 0.9, **seek},
    }
    print(f"\nrecording size: {', '.join(f'{s:.0f}' for s in sizes)} MiB per minute; p99 jitter with / without "
          f"the recorder (medians): {summary['recorder_jitter_ratio']:.2f}")
    for path, r in zip(recordings, late):
        print(f"late recording {path.name}: from the keyframe of step {r.start_step}, {r.steps} steps, "
              f"compared {r.frames_compared} frames, max deviation {r.max_deviation_m:.3g} m")
    print(f"\nmedians, keyframes / none: sim CPU {100 * median('sim_cpu', True):.1f} % / "
          f"{100 * median('sim_cpu', False):.1f} % = {summary['keyframe_cpu_ratio']:.3f}; p99 jitter "
          f"{median('p99_jitter_ms', True):.2f} / {median('p99_jitter_ms', False):.2f} ms = "
          f"{summary['keyframe_jitter_ratio']:.3f}; a keyframe's CPU in the sim (build + publish, its "
          f"diagnostics): {keyframe_cpu_ms:.2f} ms")
    print(f"keyframe: {summary['keyframe_bytes_median'] / 1024:.0f} KiB, "
          f"{summary['keyframe_mib_per_minute_at_1s']:.1f} MiB per minute at 1 s ({kf_per_min:.1f} a minute "
          f"measured); the recording {long_mib_min:.0f} MiB per minute, {summary['long_gib']:.2f} GiB")
    print(f"replay from the keyframe of step {mid.start_step} ({index.duration_s / 2:.0f} s in): {mid.steps} steps in "
          f"{mid.seconds:.1f} s = {summary['mid_replay']['steps_per_s']:.0f} steps/s = "
          f"{summary['mid_replay']['realtime']:.1f}x real time; compared {mid.frames_compared} frames, "
          f"max deviation {mid.max_deviation_m:.3g} m; first frame compared after {mid.first_compared_s:.2f} s")
    print(f"`palpate replay --from {summary['seek_command']['from_s']:.0f}` on the "
          f"{summary['long_minutes']:.0f}-minute recording: first compared frame "
          f"{seek['first_compared_from_command_s']:.2f} s after the command started "
          f"({seek['first_compared_in_replay_s']:.2f} s after its imports), whole command {seek['wall_s']:.1f} s; "
          f"{seek['last_line']}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "record.json").write_text(json.dumps(summary, indent=2))
    if args.keep:
        print(f"\nrecordings kept in {folder}")
    else:
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
