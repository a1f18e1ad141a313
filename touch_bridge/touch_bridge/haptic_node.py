"""Haptic node: a haptic arm or a 6-DoF mouse drives a touch, and feels the heart at 1 kHz.

The thin ROS side of :mod:`touch_bridge.haptics`.  Topics follow the haptic drivers'
conventions (geomagic_touch: ``pose`` out, ``force_command`` in):

- subscribes ``device.pose_topic`` (``geometry_msgs/PoseStamped``, the tool pose in the
  device frame), ``device.button_topic`` (``sensor_msgs/Joy``: ``buttons[0]`` held = grab,
  ``buttons[1]`` pressed = pin / unpin; with ``device.kind: spacemouse`` its axes move the
  tool too), ``/dual_model`` and ``/particle_poses`` (the deformed surface), and the sim's
  force of the touch it grabs with (``/palpate_sim/touch_force/<id>``) or of its probe
  (``/palpate_sim/probe_force``, the one whose frame names ``<device.touch_id>/0``);
- publishes ``/touch`` (the same contract as every other input), ``/probes`` (the free
  tool's probe, a SPHERE of ``device.tool_radius``, ``msgs_py.probes``), ``device.force_topic``
  (``geometry_msgs/WrenchStamped``, device frame, at ``device.rate_hz`` from its own
  thread with absolute deadlines) and ``/diagnostics``;
- serves ``~/enable_force`` (``std_srvs/SetBool``); force output starts off unless
  ``device.force_on_start`` is true.

The bridge starts this node for its ``device.*`` parameters (``bridge_node``); it also
runs alone: ``python -m touch_bridge.haptic_node --ros-args -p device.pose_topic:=...``.
On SIGINT / SIGTERM the last message it sends on the force topic is a zero wrench.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from sensor_msgs.msg import Joy, PointCloud2
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import SetBool
from visualization_msgs.msg import InteractiveMarkerFeedback, MarkerArray

from msgs_py import codecs, diagnostics, names, probes, qos
from msgs_py.diagnostics import BadInputLog, Level
from msgs_py.node_params import parameter_descriptor
from msgs_py.process import spin_node
from msgs_py.values import BEGIN, ProbeCommand, TouchEvent

from .haptics import DeviceParams, ForceRenderer, SpaceMouse, Surface, ToolTouch, params_from_mapping
from .skin import make_skinner

NODE_NAME = "palpate_haptic"
_KINDS = ("haptic", "spacemouse")
#: Poses published (writer sequence numbers) over which the input rate is judged.
BURST_WINDOW = 63

_DOUBLE, _STRING, _BOOL = ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_BOOL
#: name -> (default, type, description); ``DeviceParams`` fields plus the topics.
PARAMETERS: dict[str, tuple[Any, int, str]] = {
    "device.kind": ("haptic", _STRING, "'haptic' (a pose topic drives the tool) or 'spacemouse' "
                    "(the Joy topic's axes move it)"),
    "device.pose_topic": ("", _STRING, "geometry_msgs/PoseStamped of the tool; '' = no haptic device"),
    "device.button_topic": ("", _STRING, "sensor_msgs/Joy: buttons[0] held = grab, buttons[1] = pin/unpin"),
    "device.force_topic": ("", _STRING, "geometry_msgs/WrenchStamped out, device frame; '' = no force output"),
    "device.touch_id": ("haptic0", _STRING, "touch id of the device's touches on /touch"),
    "device.frame_id": ("", _STRING, "frame the device's poses are stamped in; '' accepts any"),
    "device.rate_hz": (1000.0, _DOUBLE, "force output rate [Hz]"),
    "device.scale": (1.0, _DOUBLE, "device metres to model metres [1]"),
    "device.offset": ([0.0, 0.0, 0.0], ParameterType.PARAMETER_DOUBLE_ARRAY,
                      "model point of the device origin [m]"),
    "device.max_force": (3.0, _DOUBLE, "force clamp [N]"),
    "device.max_force_step": (0.1, _DOUBLE, "steepest change of the force output [N/ms]"),
    "device.max_stiffness": (400.0, _DOUBLE, "cap of the local model's stiffness [N/m]"),
    "device.sim_timeout_s": (0.1, _DOUBLE, "no sim force for this long: force to zero [s]"),
    "device.force_on_start": (False, _BOOL, "render force from the start (else call ~/enable_force)"),
    "device.contact": (True, _BOOL, "the free tool is a probe (a sphere of device.tool_radius on the tool point): "
                       "it presses the surface, slides on it and leaves it without pulling"),
    "device.tool_radius": (0.003, _DOUBLE, "radius of the tool's probe [m]: at least the surface's edge length, "
                           "so that it cannot slip between vertices (the phantom at 2 100 particles: 3.2 mm mean)"),
    "device.speed": (0.05, _DOUBLE, "spacemouse: tool speed at full deflection [m/s]"),
}


class HapticNode(Node):
    """One device: tool in, touches out, force back (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, kind, description) in PARAMETERS.items():
            self.declare_parameter(name, default, parameter_descriptor(description, kind, read_only=True))
        value = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.kind = value["device.kind"]
        if self.kind not in _KINDS:
            raise ValueError(f"device.kind must be one of {_KINDS}, got {self.kind!r}")
        self.params: DeviceParams = params_from_mapping(
            {name[len("device."):]: value[name] for name in PARAMETERS
             if name[len("device."):] in DeviceParams.__dataclass_fields__})
        self.touch = ToolTouch(self.params)
        self.renderer = ForceRenderer(self.params, now=time.monotonic())
        self.bad = BadInputLog(self.get_logger().warning)
        self._lock = threading.Lock()
        self._skinner = None
        self._model_version: int | None = None
        self._surface: Surface | None = None
        self._tool: np.ndarray | None = None
        self._buttons: tuple[bool, bool] = (False, False)
        self._inputs: deque[tuple[float, int]] = deque(maxlen=BURST_WINDOW + 1)  # (stamp, writer sequence)
        self._force_sub = None
        self._mouse: SpaceMouse | None = None
        self._speed = float(value["device.speed"])
        self._sent = 0
        self._poses_in = 0
        # pose-to-force latency: a pose's device stamp, then the tick that first renders it
        self._pose_stamp_ns: int | None = None
        self._pending_pose: tuple | None = None  # (tool, stamp ns, monotonic) for the force loop
        self._latency_ms: deque[float] = deque(maxlen=2000)
        self._touch_pub = self.create_publisher(InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
        self._probe_pub = self.create_publisher(MarkerArray, names.PROBES, qos.PROBES)
        self._diag_pub = self.create_publisher(DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)
        self.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_model, qos.MODEL)
        self.create_subscription(PointCloud2, names.PARTICLE_POSES, self._on_poses, qos.POSES_SUBSCRIBER)
        if value["device.pose_topic"] and self.kind == "haptic":
            # Depth 1: the newest pose only. Queued poses are stale by the time the executor
            # reaches them: with depth 100 the p50 pose-to-force latency was 7 ms behind a
            # 1 kHz stream on a busy 2-core machine, 1.2 ms with depth 1 (bench/haptics.py).
            # The input rate is still known: the writer's sequence numbers count the poses
            # published, those dropped here included (_burst).
            self.create_subscription(PoseStamped, value["device.pose_topic"], self._on_pose, 1)
        if value["device.button_topic"]:
            self.create_subscription(Joy, value["device.button_topic"], self._on_joy, 100)
        self.create_subscription(WrenchStamped, names.touch_force_topic(self.params.touch_id),
                                 lambda msg: self._on_sim_force(msg, self.params.touch_id), 10)
        self.create_subscription(WrenchStamped, names.probe_force_topic(), self._on_probe_force, qos.PROBE_FORCE)
        self.create_service(SetBool, "~/enable_force", self._handle_enable_force)
        self._force_pub = None
        if value["device.force_topic"]:
            self._force_pub = self.create_publisher(WrenchStamped, value["device.force_topic"], 10)
        self.create_timer(1.0, self._publish_diagnostics)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._force_loop, name="haptic-force", daemon=True)
        if self._force_pub is not None:
            self._thread.start()
        self.get_logger().info(
            f"{self.kind} device '{self.params.touch_id}': pose {value['device.pose_topic'] or '-'}, buttons "
            f"{value['device.button_topic'] or '-'}, force {value['device.force_topic'] or '-'} at "
            f"{self.params.rate_hz:g} Hz (output {'on' if self.renderer.enabled else 'off'})")

    # -- inputs ------------------------------------------------------------------------------
    def _burst(self, stamp: float, sequence: int | None) -> bool:
        """True when poses come faster than ``max_input_hz``: over the received poses of the
        last ``BURST_WINDOW`` + 1 published (counted by the writer's sequence numbers, which
        also count the poses the depth-1 queue dropped; without them, over those received)."""
        if sequence is None:
            sequence = (self._inputs[-1][1] + 1) if self._inputs else 0
        if self._inputs and sequence <= self._inputs[-1][1]:
            self._inputs.clear()  # another writer, or the device restarted
        self._inputs.append((stamp, sequence))
        while len(self._inputs) > 2 and sequence - self._inputs[1][1] >= BURST_WINDOW:
            self._inputs.popleft()
        first_stamp, first_sequence = self._inputs[0]
        published = sequence - first_sequence
        if published < BURST_WINDOW:
            return False
        return stamp - first_stamp < published / self.params.max_input_hz

    def _refuse(self, kind: str, detail: str) -> None:
        self.bad.report(kind, detail)
        with self._lock:
            self.renderer.fault(f"refused input: {kind}")

    def _on_pose(self, msg: PoseStamped, info: dict) -> None:
        now = time.monotonic()
        # The rate is the driver's: its stamps (arrival times bunch up behind a busy executor).
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        sequence = info.get("publication_sequence_number") or None  # 0: the rmw does not count
        if self._burst(stamp if stamp > 0 else now, sequence):
            return self._refuse("burst", f"device poses above {self.params.max_input_hz:g} Hz")
        if self.params.frame_id and msg.header.frame_id != self.params.frame_id:
            return self._refuse("wrong_frame", f"pose in frame {msg.header.frame_id!r}, "
                                f"expected {self.params.frame_id!r}")
        try:
            position, _ = codecs.tool_pose_from_msg(msg)
        except ValueError as error:
            return self._refuse("bad_pose", str(error))
        self._poses_in += 1
        tool = self.params.to_model(position)
        stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec if stamp > 0 else None
        if self._thread.is_alive():
            # The force loop applies the newest pose at its next tick: this callback stays cheap,
            # so the executor does not fall behind a 1 kHz stream (poses it queued cost
            # 7.6 ms p50 of pose-to-force latency when each callback moved the touch itself).
            with self._lock:
                self._pending_pose = (tool, stamp_ns, now)
        else:
            self._move_tool(tool, None, now)
            self._pose_stamp_ns = stamp_ns

    def _apply_pending_pose(self) -> None:
        """Move the tool to the newest pose the callback stored (force loop, button change)."""
        with self._lock:
            pending, self._pending_pose = self._pending_pose, None
        if pending is not None:
            tool, stamp_ns, received = pending
            self._move_tool(tool, None, received)
            self._pose_stamp_ns = stamp_ns

    def _on_joy(self, msg: Joy) -> None:
        now = time.monotonic()
        if len(msg.buttons) < 2:
            return self._refuse("few_buttons", f"Joy with {len(msg.buttons)} buttons; the device needs 2 "
                                "(grab, pin)")
        buttons = (bool(msg.buttons[0]), bool(msg.buttons[1]))
        if self.kind == "haptic" and buttons == self._buttons:
            return  # the same buttons (a driver repeats them at its rate): the poses move the tool
        if self.kind == "spacemouse":
            try:
                tool = self._mouse_tool(msg.axes, now)
            except ValueError as error:
                return self._refuse("bad_axes", str(error))
            if tool is None:
                return
            return self._move_tool(tool, buttons, now)
        self._apply_pending_pose()
        if self._tool is not None:
            self._move_tool(self._tool, buttons, now)
        self._buttons = buttons

    def _mouse_tool(self, axes, now: float) -> np.ndarray | None:
        if self._mouse is None:
            if self._surface is None:
                return None
            start = self._surface.vertices.mean(axis=0)
            self._mouse = SpaceMouse(start, np.eye(3), speed=self._speed)
        return self._mouse.update(np.asarray(axes, dtype=np.float64), now)

    def _move_tool(self, tool: np.ndarray, buttons: tuple[bool, bool] | None, now: float) -> None:
        with self._lock:
            self._tool = tool
            self.renderer.on_tool(tool)
            before = self.touch.active
            events = self.touch.update(tool, buttons, self._surface, now)
            if self.touch.active != before:
                self._changed_touch()
        self._publish_events(events)

    def _changed_touch(self) -> None:
        """The tool drives another touch or probe (lock held): follow its force."""
        probing = self.touch.mode == "contact"
        self.renderer.touch_changed(self.touch.active, push_only=probing)
        self._follow_force(None if probing else self.touch.active)

    def _publish_events(self, events: list[TouchEvent | ProbeCommand]) -> None:
        stamp = self.get_clock().now().to_msg()
        commands = [dataclasses.replace(e, stamp=stamp) for e in events if isinstance(e, ProbeCommand)]
        for event in events:
            if isinstance(event, TouchEvent):
                self._touch_pub.publish(codecs.touch_to_msg(event, model_version=self._model_version
                                                            if event.kind == BEGIN else None))
        if commands:
            self._probe_pub.publish(probes.probes_to_msg(commands))

    def _follow_force(self, touch_id: str | None) -> None:
        """Listen to the sim's force of ``touch_id``: the device's first id is subscribed from
        the start (the sim declares its topic from the start too: no discovery wait)."""
        if self._force_sub is not None:
            self.destroy_subscription(self._force_sub)
            self._force_sub = None
        if touch_id is not None and touch_id != self.params.touch_id:
            self._force_sub = self.create_subscription(
                WrenchStamped, names.touch_force_topic(touch_id), self._on_sim_force, 10)

    def _on_sim_force(self, msg: WrenchStamped, touch_id: str | None = None) -> None:
        try:
            force, _ = codecs.wrench_from_msg(msg)
        except ValueError as error:
            return self._refuse("bad_sim_force", str(error))
        with self._lock:
            if touch_id is not None and touch_id != self.touch.active:
                return  # the first id's topic while the tool drives another touch
            if self._model_version is not None:
                self.renderer.on_sim_force(force, self._model_version, time.monotonic())

    def _on_probe_force(self, msg: WrenchStamped) -> None:
        try:
            probe, force = probes.probe_force_from_msg(msg)
        except ValueError as error:
            return self._refuse("bad_sim_force", str(error))
        with self._lock:
            if self.touch.mode != "contact" or probe != self.touch.active:
                return  # another probe's force (one topic carries them all), or the tool grabs
            if self._model_version is not None:
                self.renderer.on_sim_force(force, self._model_version, time.monotonic())

    def _on_model(self, msg: UInt8MultiArray) -> None:
        announced = codecs.model_version_from_msg(msg)
        if announced is not None:
            self._let_go(announced)  # before the decode and the skinner (tens of ms on a big model)
        try:
            model = codecs.model_from_msg(msg)
        except ValueError as error:
            return self.bad.report("bad_model", str(error))
        skinner = make_skinner(model)
        with self._lock:
            self._skinner = skinner
            self._model_version = model.version
        self._let_go(model.version)

    def _let_go(self, version: int) -> None:
        """A new model version: the tool lets go of a grab, a probe stays (the sim begins it
        again on the new model); the force goes to zero until the new model's first frame."""
        with self._lock:
            self.renderer.on_model_version(version)
            events = self.touch.let_go()
            if events:
                self._changed_touch()
        self._publish_events(events)

    def _on_poses(self, msg: PointCloud2) -> None:
        if self._skinner is None:
            return
        try:
            frame = codecs.poses_from_msg(msg)
        except ValueError as error:
            return self.bad.report("bad_poses", str(error))
        if frame.model_version != self._model_version:
            return
        vertices, normals = self._skinner.skin(frame.positions, frame.orientations)
        # The tree only when the tool is free (its probe waits to be clear of the surface): a tool
        # that drives a touch or its probe does not search (a grab begun while probing builds it once).
        surface = Surface(vertices, normals, indexed=self.touch.mode is None)
        with self._lock:
            self._surface = surface

    def _handle_enable_force(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        with self._lock:
            self.renderer.set_enabled(request.data)
        response.success, response.message = True, f"force output {'on' if request.data else 'off'}"
        self.get_logger().info(response.message)
        return response

    # -- output ------------------------------------------------------------------------------
    def _force_loop(self) -> None:
        """Publish the rendered force every period, on absolute deadlines (no drift)."""
        period = 1.0 / self.params.rate_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -10 * period:
                deadline = time.monotonic()  # fell far behind (the machine stalled): start again
            try:
                self._tick()
            except Exception:  # noqa: BLE001 - rclpy's RCLError: the context shut down under the loop
                if self.context.ok():
                    raise
                return

    def _tick(self) -> None:
        self._apply_pending_pose()
        now, wall_ns = time.monotonic(), time.time_ns()
        with self._lock:
            model_force = self.renderer.tick(now)
        pose_ns, self._pose_stamp_ns = self._pose_stamp_ns, None
        if pose_ns is not None:  # the first force that reflects that pose (device clock = ours)
            self._latency_ms.append((wall_ns - pose_ns) * 1e-6)
        self._publish_force(model_force, wall_ns)

    def _publish_force(self, model_force: np.ndarray, wall_ns: int | None = None) -> None:
        # Model frame -> device frame: only a uniform scale and an offset, so directions agree.
        # The stamp is when the force was computed (the tick), on the system clock like ROS time.
        wall_ns = time.time_ns() if wall_ns is None else wall_ns
        msg = codecs.wrench_to_msg(model_force, stamp=Time(sec=wall_ns // 10**9, nanosec=wall_ns % 10**9),
                                   frame_id=self.params.frame_id)
        self._force_pub.publish(msg)
        self._sent += 1

    def stop_force(self) -> None:
        """Stop the output thread; the last message sent is a zero wrench."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        if self._force_pub is not None:
            self._publish_force(np.zeros(3))

    def _publish_diagnostics(self) -> None:
        with self._lock:
            values = {"model_version": self._model_version or "none", "surface": self._surface is not None,
                      "touch_id": self.touch.active or "", "mode": self.touch.mode or "",
                      "force_output": "on" if self.renderer.enabled else "off",
                      "force_n": float(np.linalg.norm(self.renderer.output)), "zero_because": self.renderer.reason,
                      "force_messages": self._sent, "poses_in": self._poses_in, "pins": len(self.touch.pins),
                      "tool": [round(v, 4) for v in self._tool.tolist()] if self._tool is not None else "",
                      **_latency_values(self._latency_ms),
                      **{f"refused_{k}": v for k, v in self.bad.counts.items()}}
        level = Level.WARN if self.bad.total else Level.OK
        self._diag_pub.publish(diagnostics.diagnostic_array([diagnostics.status(
            f"{NODE_NAME}: {self.params.touch_id}", level, f"{self.kind} device", values)]))

    def destroy_node(self) -> None:
        self.stop_force()
        with self._lock:
            events = self.touch.release()  # the probe (or grab) ends with the node
        if self.context.ok():
            self._publish_events(events)
        super().destroy_node()


def _latency_values(samples) -> dict[str, float]:
    """p50 / p99 / max of the pose-to-force latencies (ms: device stamp of a pose to the stamp
    of the first force computed with it), over the last 2 000 poses."""
    if not samples:
        return {}
    values = np.fromiter(samples, dtype=np.float64)
    return {"pose_to_force_ms_p50": round(float(np.percentile(values, 50)), 3),
            "pose_to_force_ms_p99": round(float(np.percentile(values, 99)), 3),
            "pose_to_force_ms_max": round(float(values.max()), 3)}


def main(args: list[str] | None = None) -> int:
    # own_signals: the zero wrench goes out in destroy_node, while the context is valid
    spin_node(HapticNode, args, name=NODE_NAME, own_signals=True)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
