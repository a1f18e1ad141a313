"""A simulated haptic device: a scripted tool path at 1 kHz, and a record of the force it feels.

For tests, the demo and anyone without hardware.  It plays once the haptic node reports the
deformed surface on ``/diagnostics`` (or ``adapter_wait_s`` after the model arrived).  It publishes what a haptic driver
publishes (``geometry_msgs/PoseStamped`` tool poses and ``sensor_msgs/Joy`` buttons, device
frame) and records the ``geometry_msgs/WrenchStamped`` it receives.  The script, relative
to a surface point ``p`` of the model with outward normal ``n`` and a tangent ``t`` (the
vertex furthest along ``-x`` unless ``target`` names one), gives where the tool's ball (its
probe, ``tool_radius``, as the haptic node's ``device.tool_radius``) is nearest the heart:
the tool point is ``tool_radius`` further out along ``n``.

=========  ==============================================================
0.0–0.5 s  hover 10 mm outside (``p + 10 mm n``)
0.5–1.2 s  press 2 mm into the surface (the tool's probe: the surface pushes back)
1.2–1.6 s  hold it there
1.6–2.0 s  slide 4 mm along ``t``, still pressed (a probe slides, it does not drag)
2.0–2.3 s  back out to 5 mm, then 1 mm outside
2.5 s      grab (``buttons[0]`` down) and pull out to 8 mm (2.5–3.5 s)
3.6 s      pin (``buttons[1]`` pressed): the pin holds the pulled wall
3.9 s      let go of both buttons, move away to 20 mm
4.7 s      press ``buttons[1]`` again: unpin
5.3 s      end
=========  ==============================================================
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from sensor_msgs.msg import Joy
from std_msgs.msg import UInt8MultiArray

from msgs_py import codecs, names, qos
from msgs_py.diagnostics import values_of
from msgs_py.model_file import DualModel
from msgs_py.node_params import parameter_descriptor
from msgs_py.process import spin_node

from .haptic_node import NODE_NAME as HAPTIC_NODE
from .haptics import DeviceParams
from .skin import make_skinner

NODE_NAME = "palpate_device"
#: (time s, offset along the normal mm, along the tangent mm, grab held, pin held)
SCRIPT: list[tuple[float, float, float, bool, bool]] = [
    (0.0, 10.0, 0.0, False, False), (0.5, 10.0, 0.0, False, False), (1.2, -2.0, 0.0, False, False),
    (1.6, -2.0, 0.0, False, False), (2.0, -2.0, 4.0, False, False), (2.2, 5.0, 4.0, False, False),
    (2.3, 1.0, 4.0, False, False), (2.5, 1.0, 4.0, True, False), (3.5, 8.0, 4.0, True, False),
    (3.6, 8.0, 4.0, True, True), (3.9, 8.0, 4.0, False, False), (4.5, 20.0, 4.0, False, False),
    (4.7, 20.0, 4.0, False, True), (4.9, 20.0, 4.0, False, False), (5.3, 20.0, 4.0, False, False)]
#: The press's hold (s): the tool is still and 2 mm in (bench/haptics.py measures the surface there).
HOLD_S = (1.2, 1.6)


def script_at(t: float) -> tuple[float, float, bool, bool]:
    """(offset along the normal mm, along the tangent mm, grab, pin) at time ``t``: offsets
    linear between the script's points, buttons as at the last point passed."""
    times = [row[0] for row in SCRIPT]
    index = max(0, min(int(np.searchsorted(times, t, side="right")) - 1, len(SCRIPT) - 1))
    normal = float(np.interp(t, times, [row[1] for row in SCRIPT]))
    tangent = float(np.interp(t, times, [row[2] for row in SCRIPT]))
    return normal, tangent, SCRIPT[index][3], SCRIPT[index][4]


def tangent_of(normal: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit ``normal`` (the slide's direction)."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    tangent = np.cross(normal, helper)
    return tangent / np.linalg.norm(tangent)


def surface_target(model: DualModel, target: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The rest surface point the script presses (``target``'s nearest vertex, or the one
    furthest along -x) and its outward unit normal."""
    skinner = make_skinner(model)
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))
    vertices, normals = skinner.skin(model.particles, quats)
    vertices, normals = np.asarray(vertices, np.float64), np.asarray(normals, np.float64)
    index = int(np.argmin(vertices[:, 0])) if target is None else \
        int(np.argmin(np.linalg.norm(vertices - target, axis=1)))
    normal = normals[index] / np.linalg.norm(normals[index])
    return vertices[index], normal


class SimulatedDevice(Node):
    """Plays :data:`SCRIPT` once the model is known, then records until ``duration``."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        specs = {
            "pose_topic": ("/palpate_device/pose", ParameterType.PARAMETER_STRING, "PoseStamped out"),
            "button_topic": ("/palpate_device/joy", ParameterType.PARAMETER_STRING, "Joy out"),
            "force_topic": ("/palpate_device/force_command", ParameterType.PARAMETER_STRING, "WrenchStamped in"),
            "frame_id": ("palpate_device", ParameterType.PARAMETER_STRING, "frame of the poses"),
            "rate_hz": (1000.0, ParameterType.PARAMETER_DOUBLE, "pose rate [Hz]"),
            "scale": (1.0, ParameterType.PARAMETER_DOUBLE, "device metres to model metres (as the adapter's)"),
            "offset": ([0.0, 0.0, 0.0], ParameterType.PARAMETER_DOUBLE_ARRAY, "model point of the device origin [m]"),
            "target": ([0.0], ParameterType.PARAMETER_DOUBLE_ARRAY, "model point to press [m]; [0.0] = automatic"),
            "tool_radius": (DeviceParams().tool_radius, ParameterType.PARAMETER_DOUBLE,
                            "radius of the tool's probe, as the haptic node's device.tool_radius [m]"),
            "record_path": ("", ParameterType.PARAMETER_STRING, "write the received forces as JSON here"),
            "loops": (1, ParameterType.PARAMETER_INTEGER, "times to play the script (0 = forever)"),
            "adapter_wait_s": (30.0, ParameterType.PARAMETER_DOUBLE,
                               "play once the haptic node reports the deformed surface on /diagnostics, or after "
                               "this long with the model [s]; 0 = at once"),
        }
        for name, (default, kind, description) in specs.items():
            self.declare_parameter(name, default, parameter_descriptor(description, kind, read_only=True))
        p = {name: self.get_parameter(name).value for name in specs}
        self.frame_id, self.rate_hz = p["frame_id"], float(p["rate_hz"])
        self.scale, self.offset = float(p["scale"]), np.asarray(p["offset"], dtype=np.float64)
        self.target = np.asarray(p["target"], dtype=np.float64) if len(p["target"]) == 3 else None
        self.record_path, self.loops = p["record_path"], int(p["loops"])
        self.tool_radius = float(p["tool_radius"])
        self.adapter_wait_s = float(p["adapter_wait_s"])
        self._pose_pub = self.create_publisher(PoseStamped, p["pose_topic"], 100)
        self._joy_pub = self.create_publisher(Joy, p["button_topic"], 100)
        self.create_subscription(WrenchStamped, p["force_topic"], self._on_force, 1000)
        self.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_model, qos.MODEL)
        self.create_subscription(DiagnosticArray, names.DIAGNOSTICS, self._on_diagnostics, qos.DIAGNOSTICS)
        self.adapter_ready = False  # the haptic node has the deformed surface (its probe can begin)
        self._model_at: float | None = None
        self.received: list[tuple[float, list[float]]] = []  # (stamp s, force N) of each wrench
        self.loop_starts: list[float] = []  # wall time each play of the script began
        self.point: np.ndarray | None = None
        self.normal: np.ndarray | None = None
        self.tangent: np.ndarray | None = None
        self.done = threading.Event()
        self._start = time.monotonic()
        self._thread: threading.Thread | None = None
        self._buttons_sent: tuple[bool, bool] | None = None
        self._joy_sent_at = -1.0
        self.create_timer(0.1, self._on_timer)

    def _on_timer(self) -> None:
        if self._thread is None and self._model_at is not None and (
                self.adapter_ready or time.monotonic() - self._model_at >= self.adapter_wait_s):
            # The script starts once the adapter sees the heart: a haptic node still loading its
            # skinner (seconds on a busy machine) would miss the press.
            self._thread = threading.Thread(target=self._play, name="device-script", daemon=True)
            self._thread.start()
        if self.done.is_set() and self._thread is not None:
            self.get_logger().info(f"script done; {len(self.received)} force messages received")
            self.context.try_shutdown()  # ends rclpy.spin: the script is the whole run

    def _on_model(self, msg: UInt8MultiArray) -> None:
        if self._model_at is not None:
            return  # keep pressing the same place after a cut
        model = codecs.model_from_msg(msg)
        self.point, self.normal = surface_target(model, self.target)
        self.tangent = tangent_of(self.normal)
        self._model_at = time.monotonic()
        self.get_logger().info(f"pressing {np.round(self.point * 1e3, 1).tolist()} mm, normal "
                               f"{np.round(self.normal, 3).tolist()}")

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.startswith(f"{HAPTIC_NODE}:") and values_of(status).get("surface") == "True":
                self.adapter_ready = True

    def _on_force(self, msg: WrenchStamped) -> None:
        force, _ = codecs.wrench_from_msg(msg)
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9  # when the adapter rendered it
        self.received.append((stamp, force.tolist()))

    def _play(self) -> None:
        period, loop = 1.0 / self.rate_hz, 0
        while not self.done.is_set() and (self.loops == 0 or loop < self.loops):
            begin = time.monotonic()
            self.loop_starts.append(time.time())
            deadline = begin
            while not self.done.is_set():
                t = time.monotonic() - begin
                if t > SCRIPT[-1][0]:
                    break
                self._publish(self.tool_at(t), *script_at(t)[2:])
                deadline += period
                delay = deadline - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -period:
                    deadline = time.monotonic()  # late: skip the missed periods, as a driver does (no burst)
            loop += 1
        self.done.set()

    def tool_at(self, t: float) -> np.ndarray:
        """The tool point (model frame) ``t`` seconds into the script."""
        normal_mm, tangent_mm, _, _ = script_at(t)
        return self.point + (normal_mm * 1e-3 + self.tool_radius) * self.normal + tangent_mm * 1e-3 * self.tangent

    def _publish(self, model_point: np.ndarray, grab: bool, pin: bool) -> None:
        stamp = self.get_clock().now().to_msg()
        pose = PoseStamped()
        pose.header.stamp, pose.header.frame_id = stamp, self.frame_id
        x, y, z = ((model_point - self.offset) / self.scale).tolist()
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        pose.pose.orientation.w = 1.0
        self._pose_pub.publish(pose)
        now = time.monotonic()
        if (grab, pin) == self._buttons_sent and now - self._joy_sent_at < 0.1:
            return  # buttons as a driver sends them: on change, and 10 times a second
        self._buttons_sent, self._joy_sent_at = (grab, pin), now
        joy = Joy()
        joy.header.stamp, joy.header.frame_id = stamp, self.frame_id
        joy.buttons = [int(grab), int(pin)]
        self._joy_pub.publish(joy)

    def write_record(self) -> None:
        if self.record_path:
            Path(self.record_path).write_text(json.dumps({"forces": self.received}))

    def destroy_node(self) -> None:
        self.done.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.write_record()
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    spin_node(lambda: SimulatedDevice(), args if args is not None else sys.argv)


if __name__ == "__main__":
    main()
