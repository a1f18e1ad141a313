"""Benchmark of the haptic device path: builder, sim and bridge (with its haptic node) as
processes, the simulated device in its own process.

Measures, at the device (what a haptic driver would see):

- the force-message rate and its period jitter (p99 |period - 1 ms|, from the adapter's
  stamps), beside a bare 1 kHz ``time.sleep`` loop measured in another process in the
  same run (the peer: what Python on this machine can do at best);
- the local model's latency: from a device pose's stamp to the stamp of the first force
  the adapter computed with it (the haptic node reports it on ``/diagnostics``), and the
  force's transport (arrival at the device minus the adapter's stamp);
- smoothness: the p99 step between consecutive forces while pressing;
- time to zero force after the button is released, after the sim is killed (SIGKILL), and
  after the bridge is stopped (SIGTERM: the adapter's last wrench);
- pressing with the tool's probe (the device's script: its ball 2 mm into the surface, held,
  slid, lifted): the rate at the device while the probe presses, the deformed surface's
  distance from the probe's surface while held (the surface = the reduced mesh skinned from
  the sim's poses with the bridge's 8 influences; the distance = the nearest point of its
  triangles from the probe's centre minus the radius, so negative = the mesh reaches into the
  ball), and from the first pose frame whose mesh no longer reaches the ball as it lifts off
  to the first zero force at the device.

Prints a markdown table, writes ``bench/results/haptics.json``.
Usage: ``python bench/haptics.py [--seconds 10]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/soak.py

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
for package in ("msgs_py", "dual_model_builder", "dual_model_sim", "touch_bridge", "palpate"):
    sys.path.insert(0, str(ROOT / package))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

TOPICS = {"pose_topic": "/bench_device/pose", "button_topic": "/bench_device/joy",
          "force_topic": "/bench_device/force_command"}

_BARE_LOOP = """
import json, sys, time
period, n, stamps = 1e-3, int(sys.argv[1]), []
deadline = time.monotonic()
for _ in range(n):
    deadline += period
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    stamps.append(time.monotonic())
print(json.dumps(stamps))
"""


def jitter_ms(stamps: np.ndarray, period_s: float = 1e-3) -> dict[str, float]:
    periods = np.diff(np.sort(stamps))
    return {"rate_hz": float(1.0 / periods.mean()) if periods.size else 0.0,
            "p99_jitter_ms": float(np.percentile(np.abs(periods - period_s), 99) * 1e3) if periods.size else 0.0,
            "max_period_ms": float(periods.max() * 1e3) if periods.size else 0.0}


class Listener:
    """Records (stamp, arrival, force) of every wrench on the device's force topic."""

    def __init__(self) -> None:
        import rclpy
        from geometry_msgs.msg import WrenchStamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node("bench_haptics", context=self.context)
        self.records: list[tuple[float, float, float, float, float]] = []
        self.node.create_subscription(WrenchStamped, TOPICS["force_topic"], self._on, 2000)
        from diagnostic_msgs.msg import DiagnosticArray

        from msgs_py import names, qos
        self.haptic_status: dict[str, str] = {}  # the haptic node's last /diagnostics values
        from sensor_msgs.msg import Joy
        from std_msgs.msg import UInt8MultiArray
        self.grab_ends: list[float] = []   # wall time (the device's stamp) a grab ended: pin or release
        self._held = False
        self.node.create_subscription(Joy, TOPICS["button_topic"], self._on_joy, 2000)
        self.models: list[tuple[float, object]] = []  # (arrival wall time, model) of each /dual_model
        self.node.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_model, qos.MODEL)
        from nav_msgs.msg import Path as PathMsg
        self.cut_pub = self.node.create_publisher(PathMsg, names.CUT, qos.CUT)
        self.node.create_subscription(DiagnosticArray, names.DIAGNOSTICS, self._on_diagnostics, qos.DIAGNOSTICS)
        from geometry_msgs.msg import WrenchStamped as Wrench
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import MarkerArray
        self.poses: list[tuple[float, int, np.ndarray, np.ndarray]] = []  # (stamp, version, positions, quats)
        self.probe_poses: list[tuple[float, np.ndarray | None, float]] = []  # (step stamp, centre or None, radius)
        self.probe_forces: list[tuple[float, np.ndarray]] = []  # (stamp, force on the heart)
        self.node.create_subscription(PointCloud2, names.PARTICLE_POSES, self._on_poses, qos.POSES_SUBSCRIBER)
        from std_msgs.msg import String

        from palpate.seek import APPLIED_TOPIC
        self.node.create_subscription(String, APPLIED_TOPIC, self._on_applied, qos.APPLIED)
        self.probe_markers = 0
        self._probe_radius = 3e-3  # until a begin says (the device's default ball)
        self.node.create_subscription(MarkerArray, names.PROBES, self._on_probes, qos.PROBES)
        self.node.create_subscription(Wrench, names.probe_force_topic(), self._on_probe_force, qos.PROBE_FORCE)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _on(self, msg) -> None:
        f = msg.wrench.force
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self.records.append((stamp, time.time(), f.x, f.y, f.z))

    def _on_joy(self, msg) -> None:
        held = bool(msg.buttons[0]) and not bool(msg.buttons[1])
        if self._held and not held:
            self.grab_ends.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        self._held = held

    def _on_model(self, msg) -> None:
        from msgs_py import codecs
        self.models.append((time.time(), codecs.model_from_msg(msg)))

    def _on_poses(self, msg) -> None:
        from msgs_py import codecs
        frame = codecs.poses_from_msg(msg)
        self.poses.append((frame.stamp.sec + frame.stamp.nanosec * 1e-9, frame.model_version,
                           frame.positions.astype(np.float32), frame.orientations.astype(np.float32)))

    def _on_probes(self, msg) -> None:
        self.probe_markers += len(msg.markers)

    def _on_applied(self, msg) -> None:
        # Where the sim put the probe at each step (not where the device asked, which a busy
        # machine delivers late): the step's probe calls, stamped like its pose frame.
        record = json.loads(msg.data)
        stamp = record["stamp"][0] + record["stamp"][1] * 1e-9
        for call in record["calls"]:
            if call[0] in ("probe_begin", "probe_move"):
                if call[0] == "probe_begin":
                    self._probe_radius = float(call[3])
                self.probe_poses.append((stamp, np.asarray(call[2]), self._probe_radius))
            elif call[0] == "probe_end" or (call[0] in ("model", "reset") and self.probe_poses):
                self.probe_poses.append((stamp, None, 0.0))

    def _on_probe_force(self, msg) -> None:
        from msgs_py import probes
        _, force = probes.probe_force_from_msg(msg)
        self.probe_forces.append((msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, force))

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if "pose_to_force_ms_p99" in values:
                self.haptic_status = values

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def since(self, start_wall: float) -> np.ndarray:
        rows = [r for r in list(self.records) if r[1] >= start_wall]
        return np.array(rows).reshape(-1, 5)

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _seconds(values) -> str:
    return ", ".join("none" if v is None else f"{v * 1e3:.1f} ms" for v in values) or "none in the window"


def time_to_zero(listener: Listener, event_wall: float, timeout_s: float = 2.0) -> float | None:
    """Seconds from ``event_wall`` to the first zero force the device received."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        rows = listener.since(event_wall)
        zero = rows[np.linalg.norm(rows[:, 2:], axis=1) == 0.0] if rows.size else rows
        if zero.size:
            return float(zero[0, 1] - event_wall)
        time.sleep(0.01)
    return None


def cut_while_grabbing(listener: Listener, tries: int = 3) -> list[float | None]:
    """Send a cut while the device grabs with a force; seconds from the new model's arrival
    here to the first zero force at the device, per try."""
    from soak import top_stroke

    from msgs_py import codecs
    out = []
    rng = np.random.default_rng(3)
    for _ in range(tries):
        deadline = time.time() + 15
        while time.time() < deadline:  # wait for a grab with a force (the script loops)
            rows = listener.since(time.time() - 0.05)
            if listener._held and rows.size and np.linalg.norm(rows[-1, 2:]) > 1e-3:
                break
            time.sleep(0.002)
        else:
            out.append(None)
            continue
        models = len(listener.models)
        stroke = top_stroke(listener.models[-1][1], 0.01, rng)
        listener.cut_pub.publish(codecs.cut_to_msg(*stroke))
        deadline = time.time() + 10
        while len(listener.models) == models and time.time() < deadline:
            time.sleep(0.001)
        out.append(time_to_zero(listener, listener.models[-1][0]) if len(listener.models) > models else None)
        time.sleep(1.0)
    return out


def _closest_on_triangles(point: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(T,) distance from ``point`` to each triangle (a, b, c) (Ericson's closest-point regions)."""
    ab, ac, ap = b - a, c - a, point - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp, cp = point - b, point - c
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    total = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v, w = vb / total, vc / total
        closest = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        for region, q in (
                ((d1 <= 0) & (d2 <= 0), a), ((d3 >= 0) & (d4 <= d3), b), ((d6 >= 0) & (d5 <= d6), c),
                ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * (d1 / (d1 - d3))[:, None]),
                ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * (d2 / (d2 - d6))[:, None]),
                ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
                 b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)))[:, None])):
            closest = np.where(region[:, None], q, closest)
    return np.linalg.norm(point - closest, axis=1)


def probe_contact(listener: Listener, start: float, end: float) -> dict[str, object]:
    """The probe measures of the window ``[start, end]`` (wall seconds) from what the listener heard."""
    from dual_model_sim.skinning import Skinner

    model = listener.models[-1][1]
    skinner = Skinner(model, k=8)
    faces = np.asarray(model.faces)
    commands = sorted(listener.probe_poses, key=lambda row: row[0])
    command_stamps = np.array([row[0] for row in commands])
    forces = sorted(listener.probe_forces, key=lambda row: row[0])
    force_stamps = np.array([t for t, _ in forces])

    def command_at(t: float):
        """The probe's centre as the sim applied it at ``t`` and since when it is unchanged (None: no probe)."""
        index = int(np.searchsorted(command_stamps, t, side="right")) - 1
        if index < 0 or commands[index][1] is None:
            return None
        centre, radius = commands[index][1], commands[index][2]
        still = index
        while still > 0 and commands[still - 1][1] is not None and \
                np.linalg.norm(commands[still - 1][1] - centre) < 1e-6:
            still -= 1
        return centre, radius, commands[still][0]

    def force_at(t: float) -> np.ndarray:
        index = int(np.searchsorted(force_stamps, t, side="right")) - 1
        return forces[index][1] if index >= 0 else np.zeros(3)

    held, gaps = [], []  # surface distances while held; (stamp, distance) of every frame with a probe
    held_frames: list[dict] = []
    for stamp, version, positions, quats in listener.poses:
        if not start <= stamp <= end or version != model.version:
            continue
        probe = command_at(stamp)
        if probe is None:
            continue
        centre, radius, since = probe
        vertices = np.asarray(skinner.skin(positions.astype(np.float64), quats.astype(np.float64))[0], np.float64)
        near = np.nonzero(np.linalg.norm(vertices - centre, axis=1) < radius + 8e-3)[0]
        if near.size == 0:
            gaps.append((stamp, np.inf))
            continue
        rows = faces[np.isin(faces, near).any(axis=1)]
        distance = float(np.min(_closest_on_triangles(centre, vertices[rows[:, 0]], vertices[rows[:, 1]],
                                                      vertices[rows[:, 2]]))) - radius
        gaps.append((stamp, distance))
        if stamp - since >= 0.1 and np.linalg.norm(force_at(stamp)) > 0.0:  # still for 100 ms, pressing
            held.append(distance)
            # The vertices alone (what the contact constrains; a triangle between them reaches in
            # further by its sagitta).
            at_vertices = float(np.min(np.linalg.norm(vertices[near] - centre, axis=1))) - radius
            held_frames.append({"stamp": stamp, "distance_mm": distance * 1e3, "vertex_distance_mm": at_vertices * 1e3,
                                "still_s": stamp - since,
                                "force_n": force_at(stamp).tolist(), "centre_mm": (centre * 1e3).tolist()})
    # Lift-offs: a frame whose mesh no longer reaches the ball right after one that did. The
    # device's contact ends with its last non-zero force around it (within 0.3 s: the grab that
    # follows comes later); the time is from that frame to the first zero force arriving after.
    zero_after = []
    records = listener.since(start)
    nonzero = np.linalg.norm(records[:, 2:], axis=1) > 0.0
    for (t0, d0), (t1, d1) in zip(gaps, gaps[1:]):
        if not (d0 < 0.0 <= d1 and t1 - t0 < 0.1):
            continue
        around = nonzero & (records[:, 1] >= t1 - 0.3) & (records[:, 1] <= t1 + 0.3)
        if not around.any():
            continue
        last = records[around, 1].max()
        after = records[(~nonzero) & (records[:, 1] > last), 1]
        if after.size:
            zero_after.append(float(after.min() - t1))
    # The device's rate while its probe presses: its wrenches stamped within a sim frame (1/60 s)
    # whose probe force is not zero, over the time those frames cover.
    frames = sorted({round(t, 4) for t, f in forces if start <= t <= end and np.linalg.norm(f) > 0.0})
    in_contact = np.zeros(len(records), dtype=bool)
    for t in frames:
        in_contact |= (records[:, 0] >= t) & (records[:, 0] < t + 1.0 / 60.0)
    seconds = len(frames) / 60.0
    stamps = np.sort(records[in_contact, 0])
    periods = np.diff(stamps)
    periods = periods[periods < 0.2]  # within one press, not across the gap to the next
    pressing = {"rate_hz": float(stamps.size / seconds) if seconds else 0.0,
                "p99_jitter_ms": float(np.percentile(np.abs(periods - 1e-3), 99) * 1e3) if periods.size else 0.0,
                "max_period_ms": float(periods.max() * 1e3) if periods.size else 0.0}
    held_arr = np.abs(np.array(held))
    at_vertices = np.array([frame["vertex_distance_mm"] for frame in held_frames])
    return {"held_frames": len(held), "held_distance_mm": [float(v) * 1e3 for v in held],
            "held_vertex_distance_mm_min_max": [float(at_vertices.min()), float(at_vertices.max())] if held else None,
            "held_abs_distance_mm_p50": float(np.median(held_arr) * 1e3) if held else None,
            "held_abs_distance_mm_max": float(held_arr.max() * 1e3) if held else None,
            "zero_after_leaving_s": zero_after,
            "pressing": pressing, "pressing_seconds": seconds, "held": held_frames}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the steady-rate window")
    args = parser.parse_args()
    from palpate.launch import NodeSet

    device_params = {f"device.{k}": v for k, v in TOPICS.items()}
    device_params.update({"device.force_on_start": True})
    # The heart tethered to its rest shape (tissue held in place): a probe only pushes, and the node
    # set's heart floats free (no gravity, no pins), so repeated presses would push it away from the
    # point the device's script presses.
    overrides = {"builder": {"state_dir": "", "particles": 2100}, "sim": {"solver.tether": True},
                 "bridge": {"page": False, **device_params}}
    bare = subprocess.Popen([sys.executable, "-c", _BARE_LOOP, str(int(args.seconds * 1000))],
                            stdout=subprocess.PIPE, text=True)
    results: dict[str, object] = {"load_before": os.getloadavg()}
    with NodeSet(("builder", "sim", "bridge"), overrides=overrides) as nodes:
        listener = Listener()
        device = subprocess.Popen([sys.executable, "-m", "touch_bridge.sim_device_node", "--ros-args",
                                   *sum((["-p", f"{k}:={v}"] for k, v in TOPICS.items()), []),
                                   "-p", "loops:=0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.time() + 90
            while time.time() < deadline and len(listener.records) < 500:
                time.sleep(0.2)
            start = time.time()
            time.sleep(args.seconds)
            window = listener.since(start)
            bare_stamps = np.array(json.loads(bare.communicate(timeout=60)[0]))
            results["device"] = jitter_ms(window[:, 0]) if window.size else {}
            results["bare_loop"] = jitter_ms(bare_stamps)
            latency = (window[:, 1] - window[:, 0]) * 1e3 if window.size else np.zeros(0)
            results["transport_ms_p50"] = float(np.median(latency)) if latency.size else None
            results["transport_ms_p99"] = float(np.percentile(latency, 99)) if latency.size else None
            forces = window[:, 2:] if window.size else np.zeros((0, 3))
            pressing = forces[np.linalg.norm(forces, axis=1) > 0.0]
            steps = np.linalg.norm(np.diff(pressing, axis=0), axis=1)
            results["force_max_n"] = float(np.linalg.norm(forces, axis=1).max()) if forces.size else 0.0
            results["step_p99_n"] = float(np.percentile(steps, 99)) if steps.size else 0.0
            results["load_during"] = os.getloadavg()
            results["probe"] = probe_contact(listener, start, start + args.seconds)
            # Grab ends (the script pins, then lets go) within the window: time to zero force.
            ends = [t for t in listener.grab_ends if start <= t <= start + args.seconds - 0.3]
            results["zero_after_grab_end_s"] = [time_to_zero(listener, t) for t in ends]
            # A cut while the tool holds the heart: from the new model's arrival to zero force.
            results["zero_after_model_change_s"] = cut_while_grabbing(listener)
            status = listener.haptic_status
            results["pose_to_force_ms"] = {k: float(status[f"pose_to_force_ms_{k}"])
                                           for k in ("p50", "p99", "max") if f"pose_to_force_ms_{k}" in status}
            # After the sim dies: the forces stop arriving; the adapter's time-out zeroes them.
            event = time.time()
            os.killpg(nodes.processes["sim"].pid, signal.SIGKILL)  # each node has its own group
            results["zero_after_sim_kill_s"] = time_to_zero(listener, event)
            event = time.time()
            os.killpg(nodes.processes["bridge"].pid, signal.SIGTERM)
            results["zero_after_bridge_sigterm_s"] = time_to_zero(listener, event)
        finally:
            device.send_signal(signal.SIGINT)
            device.wait(timeout=10)
            listener.close()
    latency = results.get("pose_to_force_ms", {})
    table = [
        "| measure | device (haptic node) | bare 1 kHz loop (peer, same run) | target |",
        "|---|---|---|---|",
        f"| rate | {results['device'].get('rate_hz', 0):.1f} Hz | {results['bare_loop']['rate_hz']:.1f} Hz | ≥ 990 Hz |",
        f"| p99 period jitter | {results['device'].get('p99_jitter_ms', 0):.3f} ms | "
        f"{results['bare_loop']['p99_jitter_ms']:.3f} ms | ≤ 0.5 ms |",
        f"| longest period | {results['device'].get('max_period_ms', 0):.2f} ms | "
        f"{results['bare_loop']['max_period_ms']:.2f} ms | |",
        f"| device pose → first force computed with it (local model), p50 / p99 / max | "
        f"{latency.get('p50', float('nan')):.2f} / {latency.get('p99', float('nan')):.2f} / "
        f"{latency.get('max', float('nan')):.2f} ms | | ≤ 2 ms with the transport below |",
        f"| force transport (adapter's stamp → device), p50 / p99 | {results['transport_ms_p50']:.2f} / "
        f"{results['transport_ms_p99']:.2f} ms | | |",
        f"| largest force / p99 step | {results['force_max_n']:.3f} N / {results['step_p99_n'] * 1e3:.2f} mN | | ≤ 3 N |",
        f"| zero after the grab ends (pin or release; from the device's button stamp) | "
        f"{_seconds(results['zero_after_grab_end_s'])} | | ≤ 50 ms |",
        f"| zero after a cut while grabbing (from the new model's arrival) | "
        f"{_seconds(results['zero_after_model_change_s'])} | | ≤ 50 ms |",
        f"| zero after sim SIGKILL | {_seconds([results['zero_after_sim_kill_s']])} | | ≤ 150 ms |",
        f"| zero after bridge SIGTERM | {_seconds([results['zero_after_bridge_sigterm_s']])} | | last message zero |",
        f"| load average before / during | {results['load_before'][0]:.2f} / {results['load_during'][0]:.2f} | | |",
    ]
    probe = results["probe"]
    pressing = probe["pressing"]
    held = probe["held_distance_mm"]
    table += [
        "",
        "| pressing with the tool's probe (3 mm ball, 2 mm in) | device (haptic node) | target |",
        "|---|---|---|",
        f"| rate at the device while pressing | {pressing.get('rate_hz', 0):.1f} Hz "
        f"(p99 jitter {pressing.get('p99_jitter_ms', 0):.2f} ms, {probe['pressing_seconds']:.1f} s) | ≥ 990 Hz |",
        f"| surface distance from the probe while held, p50 / max of abs ({probe['held_frames']} frames; "
        f"signed min / max) | "
        + (f"{probe['held_abs_distance_mm_p50']:.3f} / {probe['held_abs_distance_mm_max']:.3f} mm "
           f"({min(held):+.3f} / {max(held):+.3f}; the vertices alone "
           f"{probe['held_vertex_distance_mm_min_max'][0]:+.3f} / {probe['held_vertex_distance_mm_min_max'][1]:+.3f})"
           if held else "none held") + " | ≤ 0.3 mm |",
        f"| zero force after leaving the surface (first pose frame whose mesh no longer reaches the ball "
        f"→ first zero at the device) | {_seconds(probe['zero_after_leaving_s'])} | ≤ 50 ms |",
    ]
    print("\n".join(table))
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "haptics.json").write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
