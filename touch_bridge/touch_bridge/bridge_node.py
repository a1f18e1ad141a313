"""Bridge node: touch page, scripted strokes, RViz feedback and Rerun around the node set.

Topics (names in ``msgs_py.names``):

- subscribes ``/dual_model`` (latched), ``/particle_poses``, ``/diagnostics``
  (the sim's step time, for the Rerun time series), the sim's anchors
  (``/palpate_sim/anchors``, latched), every touch's, pin's and anchor's force
  (``/palpate_sim/touch_force/<id>``) and the RViz interactive marker feedback
  topic (parameter ``rviz_feedback_topic``);
- publishes ``/touch`` (``InteractiveMarkerFeedback``), ``/cut``
  (``nav_msgs/Path``) and its own status on ``/diagnostics``.

The logic lives in :class:`touch_bridge.bridge_core.BridgeCore` (no ROS); this
node declares parameters, owns the page server and the Rerun view, and encodes
the core's events.  Page messages arrive on the server's thread and are
published from there (rclpy publishers are thread-safe), which keeps the
touch-to-/touch path free of executor latency.
"""

from __future__ import annotations

import array
import functools
import os
import signal
import stat
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt8MultiArray
from visualization_msgs.msg import InteractiveMarkerFeedback, MarkerArray

from msgs_py import codecs, diagnostics, names, qos
from msgs_py.anchors import anchors_from_msg
from msgs_py.diagnostics import BadInputLog, Level
from msgs_py.node_params import parameter_descriptor
from msgs_py.process import exit_now, spin_node
from msgs_py.values import PERICARDIUM_ID, Stroke, TouchEvent

from . import raycast, skin
from .bridge_core import BridgeCore
from .rerun_view import RerunView
from .script import load_script
from .server import TouchServer
from .haptic_node import PARAMETERS as DEVICE_PARAMETERS
from .image_feed import ImageFeed
from .rerun_view import death_signal_preexec
from .viewer_input import ViewerClickInput, ViewerInputServer

#: Where RViz's interactive marker server publishes feedback in the palpate RViz set-up.
DEFAULT_RVIZ_FEEDBACK = names.RVIZ_FEEDBACK


# Read once at start: a change needs a restart, so every parameter is read-only.
_descriptor = functools.partial(parameter_descriptor, read_only=True)


_STRING, _INT, _BOOL, _DOUBLE, _STRINGS = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_INTEGER,
                                           ParameterType.PARAMETER_BOOL, ParameterType.PARAMETER_DOUBLE,
                                           ParameterType.PARAMETER_STRING_ARRAY)

#: Default cap on the size of ``script_path`` (parameter ``max_script_bytes``): a script is
#: read whole, and real ones are a few kB.
MAX_SCRIPT_BYTES = 4 * 2**20


def check_input_file(path: str, what: str, *, max_bytes: int) -> str | None:
    """Why ``path`` cannot be read as the input file ``what``; None if it can.

    The file must exist, be a regular file (not a folder, FIFO or device, which
    would block or never end), be readable by this process and hold at most
    ``max_bytes`` bytes.
    """
    try:
        info = os.stat(path)
    except OSError as error:
        return f"{what} {path!r} cannot be read: {error.strerror or error}"
    if not stat.S_ISREG(info.st_mode):
        return f"{what} {path!r} is not a regular file"
    if not os.access(path, os.R_OK):
        return f"{what} {path!r} is not readable"
    if info.st_size > max_bytes:
        return f"{what} {path!r} is too large: {info.st_size} bytes, the size cap is {max_bytes} bytes"
    return None


#: (name, default, descriptor) of every parameter; config/bridge.yaml lists the same.
PARAMETERS: list[tuple[str, Any, ParameterDescriptor]] = [
    ("page", True, _descriptor("Serve the multi-touch browser page", _BOOL)),
    ("host", "127.0.0.1", _descriptor("Address the page server binds; not loopback needs a token", _STRING)),
    ("port", 8765, _descriptor("Page server TCP port (0 picks a free one; the URL is logged)", _INT,
                               low=0, high=65535)),
    ("token", "", _descriptor("Shared secret required as ?token= by the page (empty: none; "
                              "required for a non-loopback host, >= 8 characters)", _STRING)),
    ("allowed_origins", [""], _descriptor("Extra Origins accepted on the WebSocket (empty: only the "
                                          "page's own origin)", _STRINGS)),
    ("max_frame_bytes", 65536, _descriptor("Largest WebSocket frame accepted from a page [bytes]", _INT,
                                           low=64, high=16777216)),
    ("max_clients", 8, _descriptor("Simultaneous page connections", _INT, low=1, high=1024)),
    ("script_path", "", _descriptor("YAML/JSON scripted strokes played once the model arrives "
                                    "(empty: none)", _STRING)),
    ("max_script_bytes", MAX_SCRIPT_BYTES, _descriptor("Largest script_path file read [bytes]", _INT,
                                                       low=1, high=2**31 - 1)),
    ("script_delay_s", 0.5, _descriptor("Wait after the first poses before the script starts [s]", _DOUBLE)),
    ("rviz_feedback_topic", DEFAULT_RVIZ_FEEDBACK, _descriptor(
        "RViz interactive-marker feedback passed straight through to /touch (empty: off)", _STRING)),
    ("rerun", "none", _descriptor("Rerun live view: none | spawn (native viewer) | serve (web viewer on "
                                  "the host address) | save (.rrd file)", _STRING,
                                  constraints="one of none, spawn, serve, save")),
    ("rerun_input", True, _descriptor("With rerun: serve, also serve the viewer page whose clicks grab the "
                                      "heart (click to grab, click again to set the target)", _BOOL)),
    ("rerun_save_path", "palpate.rrd", _descriptor("The .rrd file of rerun: save", _STRING)),
    ("rerun_every", 1, _descriptor("Log every n-th pose frame to Rerun", _INT, low=1, high=1000)),
    ("rerun_graph", True, _descriptor("Draw the particle graph in Rerun (line strips)", _BOOL)),
    ("rerun_graph_every", 4, _descriptor("Log the graph every n-th Rerun frame (line strips are costly)", _INT,
                                         low=1, high=1000)),
    ("rerun_grpc_port", 0, _descriptor("gRPC port of the spawned/served viewer (0: default/free)", _INT,
                                       low=0, high=65535)),
    ("rerun_web_port", 0, _descriptor("HTTP port of the served web viewer (0: free)", _INT, low=0, high=65535)),
    ("skin_threads", 1, _descriptor("Threads for skinning in the bridge: 1 the serial kernels (robust on a "
                                    "loaded machine), N their parallel twins (the same result), 0 auto "
                                    "(by the mesh's size, then timed)", _INT, low=0, high=256)),
    ("raycast_backend", "auto", _descriptor("Ray casting on the deformed surface: auto | embree | numba",
                                            _STRING, constraints="one of auto, embree, numba")),
    ("frame_id", names.DEFAULT_FRAME_ID, _descriptor("Frame stamped on /touch and /cut", _STRING)),
    ("diagnostics_period_s", 1.0, _descriptor("Period of the bridge's /diagnostics status [s]", _DOUBLE)),
    ("image_path", "", _descriptor("Intensity image (CT/MR) on the labels' grid, shown as slices on the page "
                                   "(empty: none; palpate up --image sets it); refused with the reason when "
                                   "its grid differs from the model's", _STRING)),
    ("image_max_side", 256, _descriptor("Largest side of the image copy the page gets [voxels]", _INT,
                                        low=16, high=512)),
    ("keep_alive_s", 0.5, _descriptor("Period of the KEEP_ALIVE feedback sent for every held touch, so that "
                                      "the sim can end the touches of a bridge that died (0: never) [s]",
                                      _DOUBLE)),
]


def validate(values: dict[str, Any]) -> list[str]:
    """Problems with a set of parameter values (empty if fine)."""
    problems = []
    if values["rerun"] not in ("none", "spawn", "serve", "save"):
        problems.append(f"rerun must be one of none, spawn, serve, save (got {values['rerun']!r})")
    if values["raycast_backend"] not in ("auto", "embree", "numba"):
        problems.append(f"raycast_backend must be auto, embree or numba (got {values['raycast_backend']!r})")
    if values["token"] and len(values["token"]) < 8:
        problems.append("token must have at least 8 characters")
    if not values["script_delay_s"] >= 0:
        problems.append("script_delay_s must be >= 0")
    if not values["diagnostics_period_s"] > 0:
        problems.append("diagnostics_period_s must be > 0")
    if not values["keep_alive_s"] >= 0:
        problems.append("keep_alive_s must be >= 0")
    if values["image_path"]:
        problem = check_input_file(values["image_path"], "image_path", max_bytes=2**34)
        if problem is not None and not Path(values["image_path"]).is_dir():  # a DICOM series is a folder
            problems.append(problem)
    if not (isinstance(values["max_script_bytes"], int) and values["max_script_bytes"] >= 1):
        problems.append("max_script_bytes must be an integer >= 1")
    elif values["script_path"]:
        problem = check_input_file(values["script_path"], "script_path", max_bytes=values["max_script_bytes"])
        if problem is not None:
            problems.append(problem)
    save = values["rerun_save_path"]
    if values["rerun"] == "save":
        if not save:
            problems.append("rerun_save_path must name a file for rerun: save")
        elif os.path.lexists(save) and not Path(save).is_file():
            problems.append(f"rerun_save_path {save!r} exists and is not a regular file")
        elif not Path(save).resolve().parent.is_dir():
            problems.append(f"rerun_save_path {save!r}: its folder does not exist")
    return problems


def device_arguments(values: dict[str, Any]) -> list[str]:
    """``--ros-args -p device.x:=v ...`` for the haptic node, from the bridge's ``device.*`` values."""
    args = ["--ros-args"]
    for name, value in values.items():
        if value == "" or value is None:
            continue  # the haptic node's default is the empty string
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, (list, tuple, array.array)):
            text = "[" + ", ".join(repr(float(v)) for v in value) + "]"
        else:
            text = str(value)
        args += ["-p", f"{name}:={text}"]
    return args


class BridgeNode(Node):
    """ROS 2 adapter around :class:`BridgeCore`, the touch page server and the Rerun view."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(kwargs.pop("node_name", names.BRIDGE_NODE), **kwargs)
        for name, default, descriptor in PARAMETERS:
            self.declare_parameter(name, default, descriptor)
        for name, (default, kind, description) in DEVICE_PARAMETERS.items():
            self.declare_parameter(name, default, _descriptor(description, kind))
        self.device_values = {name: self.get_parameter(name).value for name in DEVICE_PARAMETERS}
        values = {name: self.get_parameter(name).value for name, _, _ in PARAMETERS}
        values["allowed_origins"] = [o for o in (values["allowed_origins"] or []) if o]
        problems = validate(values)
        if problems:
            raise ValueError("invalid bridge parameters: " + "; ".join(problems))
        self.params = values
        self._frame_id: str = values["frame_id"]
        self._bad = BadInputLog(self.get_logger().warning)
        self._lock = threading.Lock()
        self._step_ms: float | None = None
        self._script = load_script(values["script_path"]) if values["script_path"] else None
        self._script_started = False
        self._first_poses: float | None = None
        self.touches_sent = 0
        self.cuts_sent = 0

        # -- interfaces (publishers first: the core may emit as soon as the server runs)
        self._touch_pub = self.create_publisher(InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
        self._cut_pub = self.create_publisher(PathMsg, names.CUT, qos.CUT)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)

        self.view = None
        if values["rerun"] != "none":
            self.view = RerunView(None, mode=values["rerun"], save_path=values["rerun_save_path"],
                                  grpc_port=values["rerun_grpc_port"], web_port=values["rerun_web_port"],
                                  show_graph=values["rerun_graph"], graph_every=values["rerun_graph_every"])
        self.server = None
        self.viewer_input = None
        self.core = BridgeCore(emit_touch=self._publish_touch, emit_cut=self._publish_cut, view=self.view,
                               backend=values["raycast_backend"], rerun_every=values["rerun_every"],
                               skin_threads=values["skin_threads"])
        if values["page"]:
            self.server = TouchServer(host=values["host"], port=values["port"],
                                      allowed_origins=values["allowed_origins"] or None,
                                      max_frame_bytes=values["max_frame_bytes"],
                                      max_clients=values["max_clients"], token=values["token"] or None,
                                      on_message=self.core.on_page_message,
                                      on_disconnect=self.core.on_page_disconnect)
            self.core.page = self.server

        self.image = None
        if values["image_path"] and self.server is not None:
            self.image = ImageFeed(values["image_path"], publish=self.server.set_image,
                                   log_error=self.get_logger().error, log_info=self.get_logger().info,
                                   max_side=values["image_max_side"])

        if self.view is not None and values["rerun"] == "serve" and values["rerun_input"]:
            clicks = ViewerClickInput()
            self.viewer_input = ViewerInputServer(
                self.view, on_event=lambda event: self.core.on_viewer_click(clicks.handle(event))).start()

        self.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_dual_model, qos.MODEL)
        self.create_subscription(PointCloud2, names.PARTICLE_POSES, self._on_particle_poses, qos.POSES_SUBSCRIBER)
        self.create_subscription(DiagnosticArray, names.DIAGNOSTICS, self._on_diagnostics, qos.DIAGNOSTICS)
        self.create_subscription(MarkerArray, names.anchors_topic(), self._on_anchors, qos.ANCHORS)
        if values["rviz_feedback_topic"]:
            self.create_subscription(InteractiveMarkerFeedback, values["rviz_feedback_topic"],
                                     self._on_rviz_feedback, qos.TOUCH)
        self._force_subs: dict[str, Any] = {}
        self._force_prefix = f"/{names.SIM_NODE}/{names.TOUCH_FORCE[2:]}/"
        self.create_timer(0.5, self._discover_forces)
        self.device = None
        if self.device_values["device.pose_topic"] or self.device_values["device.button_topic"]:
            self.device = self._start_device()
        self.create_timer(1.0 / 60.0, self._on_tick)
        self.create_timer(values["diagnostics_period_s"], self._publish_diagnostics)
        self.keep_alives_sent = 0
        if values["keep_alive_s"] > 0:
            self.create_timer(values["keep_alive_s"], self.send_keep_alives)

        if self.server is not None:
            threading.Thread(target=skin.preload, name="bridge-preload-skin", daemon=True).start()
            self.server.start()
            self.get_logger().info(f"touch page: {self.server.url}")
        if self.image is not None:
            self.image.start()
        if self.view is not None and self.view.web_url:
            self.get_logger().info(f"Rerun web viewer: {self.view.web_url}")
        if self.viewer_input is not None:
            self.get_logger().info(f"Rerun web viewer with click input: {self.viewer_input.url}")
        self.get_logger().info(f"bridge up (rerun: {values['rerun']}, script: {values['script_path'] or 'none'})")

    # -- subscriptions ----------------------------------------------------------------------
    def _on_dual_model(self, msg: UInt8MultiArray) -> None:
        current = self.core.model
        try:
            announced = codecs.model_version_from_msg(msg)
            if current is not None and announced == current.version:
                return
            model = codecs.model_from_msg(msg)
        except ValueError as error:
            self._bad.report("dual_model", str(error))
            return
        if current is None:  # out of the start's way, before the first cut needs it
            threading.Thread(target=raycast.preload, name="bridge-preload", daemon=True).start()
        self.core.set_model(model)
        if self.image is not None:
            self.image.set_model(model)
        self.get_logger().info(f"model version {model.version}: {model.n_particles} particles, "
                               f"{model.n_vertices} vertices")
        if self.view is not None and not self.core.mapper.has_poses:
            self.view.log_rest()

    def _on_particle_poses(self, msg: PointCloud2) -> None:
        try:
            frame = codecs.poses_from_msg(msg)
        except ValueError as error:
            self._bad.report("particle_poses", str(error))
            return
        try:
            cost = self.core.on_poses(frame.model_version, frame.positions, frame.orientations,
                                      step_ms=self._step_ms)
        except ValueError as error:
            self._bad.report("particle_poses", str(error))
            return
        if cost is not None and self._first_poses is None:
            self._first_poses = self.get_clock().now().nanoseconds * 1e-9

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith(": solver"):
                value = diagnostics.values_of(status).get("step_ms_mean")
                try:
                    self._step_ms = float(value) if value is not None else self._step_ms
                except ValueError:
                    pass

    def _on_anchors(self, msg: MarkerArray) -> None:
        try:
            version, anchors = anchors_from_msg(msg)
            current = self.core.on_anchors(version, anchors)
        except ValueError as error:
            self._bad.report("anchors", str(error))
            return
        # at once: the topic discovery would find them a period later (the pericardium's, where
        # the sim has one, comes with its anchors: anchor auto)
        for touch_id in [anchor.anchor_id for anchor in anchors] + [PERICARDIUM_ID] * bool(anchors):
            self._follow_force(names.touch_force_topic(touch_id), touch_id)
        ids = ", ".join(f"{anchor.anchor_id} ({anchor.why})" for anchor in anchors) or "none"
        self.get_logger().info(f"anchors of model version {version}: {ids}"
                               + ("" if current else "; shown once that model is in"))

    def _discover_forces(self) -> None:
        """Follow every touch's force topic the sim has (its own touches and others')."""
        for topic, types in self.get_topic_names_and_types():
            if topic.startswith(self._force_prefix) and topic not in self._force_subs:
                try:
                    touch_id = names.touch_id_from_token(topic[len(self._force_prefix):])
                except ValueError as error:
                    self._bad.report("force_topic", str(error))
                    continue
                self._follow_force(topic, touch_id)

    def _follow_force(self, topic: str, touch_id: str) -> None:
        if topic not in self._force_subs:
            self._force_subs[topic] = self.create_subscription(
                WrenchStamped, topic, lambda msg, touch_id=touch_id: self._on_force(touch_id, msg), qos.FORCE)

    def _on_force(self, touch_id: str, msg: WrenchStamped) -> None:
        try:
            force, _ = codecs.wrench_from_msg(msg)
        except ValueError as error:
            self._bad.report("touch_force", str(error))
            return
        self.core.on_force(touch_id, force)

    def _start_device(self) -> subprocess.Popen:
        """The haptic node for the ``device.*`` parameters, as a child process: its 1 kHz loop
        then shares no interpreter lock with the bridge's skinning and logging."""
        command = [sys.executable, "-m", "touch_bridge.haptic_node", *device_arguments(self.device_values)]
        process = subprocess.Popen(command, preexec_fn=death_signal_preexec(signal.SIGTERM))
        self.get_logger().info(f"haptic device node started (pid {process.pid}) for "
                               f"{self.device_values['device.pose_topic'] or self.device_values['device.button_topic']}")
        return process

    def _stop_device(self) -> None:
        if self.device is None:
            return
        self.device.send_signal(signal.SIGINT)  # it sends a zero wrench last
        try:
            self.device.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.device.kill()
            self.device.wait()
        self.device = None

    def _on_rviz_feedback(self, msg: InteractiveMarkerFeedback) -> None:
        # straight through: RViz already speaks the /touch contract
        try:
            codecs.touch_from_msg(msg)
        except ValueError as error:
            self._bad.report("rviz_feedback", str(error))
            return
        self._touch_pub.publish(msg)
        self.touches_sent += 1

    # -- timers -----------------------------------------------------------------------------
    def _on_tick(self) -> None:
        if self._script is not None and not self._script_started and self._first_poses is not None:
            now = self.get_clock().now().nanoseconds * 1e-9
            if now - self._first_poses >= self.params["script_delay_s"]:
                self._script_started = True
                self.core.play(self._script)
                self.get_logger().info(f"playing {self._script.source} ({self._script.duration:.1f} s)")
        if self.core.playing:
            self.core.tick()

    @property
    def script_done(self) -> bool:
        """True once a configured script has started and finished."""
        return self._script is not None and self._script_started and not self.core.playing

    @property
    def script_state(self) -> str:
        """none | waiting | playing | done."""
        if self._script is None:
            return "none"
        if not self._script_started:
            return "waiting"
        return "done" if not self.core.playing else "playing"

    def stats(self) -> dict[str, Any]:
        costs = [c.total for c in self.core.stats.costs]
        return {
            "model_version": self.core.model.version if self.core.model is not None else "none",
            "frames": self.core.stats.frames,
            "frame_ms_p50": 1e3 * float(np.percentile(costs, 50)) if costs else 0.0,
            "frame_ms_p99": 1e3 * float(np.percentile(costs, 99)) if costs else 0.0,
            "pose_rate_hz": self.core.pose_rate_hz() or 0.0,
            "page_clients": len(self.server.clients) if self.server is not None else 0,
            "page_messages": self.core.stats.page_messages,
            "page_errors": self.core.stats.page_errors,
            "page_misses": self.core.stats.page_misses,
            "touches_sent": self.touches_sent,
            "cuts_sent": self.cuts_sent,
            "stale_poses": self.core.stats.stale_poses,
            "anchors": len(self.core.anchors_shown()),
            "bad_input_total": self._bad.total,
            # what the page server refused or dropped before a message reached the bridge
            **({f"server_{key}": value for key, value in dict(self.server.stats).items()}
               if self.server is not None else {}),
            "script": self.script_state,
            "image": self.image.state if self.image is not None else "none",
            # without the token: /diagnostics is readable by every DDS participant on the machine
            "page_url": self.server.url.split("?", 1)[0] if self.server is not None else "",
            "rerun_url": (self.view.web_url or "") if self.view is not None else "",
            "rerun_input_url": self.viewer_input.url if self.viewer_input is not None else "",
        }

    def _publish_diagnostics(self) -> None:
        values = self.stats()
        if self.core.model is None:
            level, message = Level.WARN, "waiting for /dual_model"
        else:
            level, message = Level.OK, f"{values['frames']} frames, {values['frame_ms_p50']:.2f} ms p50"
        status = diagnostics.status(f"{self.get_name()}: bridge", level, message, values)
        self._diagnostics_pub.publish(diagnostics.diagnostic_array([status], self.get_clock().now().to_msg()))

    def send_keep_alives(self) -> int:
        """Send KEEP_ALIVE feedback for every held (finger-down) touch; how many went out.

        The sim ends an unpinned touch it has not heard of for its ``touch_timeout_s``,
        so a bridge that dies without MOUSE_UP leaves no touch behind; these keep the
        touches of a live bridge whose finger rests without moving.
        """
        model = self.core.model
        count = 0
        for touch_id in self.core.held_touch_ids():
            self._touch_pub.publish(codecs.touch_to_msg(
                codecs.KEEP_ALIVE, touch_id, model_version=model.version if model is not None else None,
                stamp=self.get_clock().now().to_msg(), frame_id=self._frame_id))
            count += 1
        self.keep_alives_sent += count
        return count

    # -- publishing (any thread) ------------------------------------------------------------
    def _publish_touch(self, event: TouchEvent) -> None:
        model = self.core.model
        msg = codecs.touch_to_msg(event.kind, event.touch_id, event.point,
                                  model_version=model.version if model is not None else None,
                                  stamp=self.get_clock().now().to_msg(), frame_id=self._frame_id)
        self._touch_pub.publish(msg)
        self.touches_sent += 1

    def _publish_cut(self, stroke: Stroke) -> None:
        self._cut_pub.publish(codecs.cut_to_msg(stroke.points, stroke.directions,
                                                stamp=self.get_clock().now().to_msg(), frame_id=self._frame_id))
        self.cuts_sent += 1

    def destroy_node(self, *, flush_timeout_s: float = 0.5) -> None:
        """Stop the servers, end every held touch on ``/touch`` (pins stay), flush, destroy.

        Needs a valid context for the MOUSE_UP messages: :func:`main` handles SIGINT and
        SIGTERM itself so that rclpy does not shut the context down first.
        """
        self._stop_device()
        if self.image is not None:
            self.image.close()  # a reader's child still at work ends here
        if self.viewer_input is not None:
            self.viewer_input.stop()
            self.viewer_input = None
        if self.server is not None:
            self.server.stop()  # each page's held touches end (on_page_disconnect)
            self.server = None
        self.core.close()
        if self.context.ok():
            try:
                self.core.end_held()  # scripts and viewer clicks
                self._touch_pub.wait_for_all_acked(Duration(seconds=flush_timeout_s))
            except Exception as error:  # noqa: BLE001 - shutting down: report, go on
                self.get_logger().warning(f"could not end the held touches: {type(error).__name__}: {error}")
        if self.view is not None:
            self.view.close()
            self.view = None
            self.core.view = None
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    """Run the bridge until SIGINT or SIGTERM; then end the held touches and exit (< 2 s).

    ``own_signals``: rclpy's own handler would shut the context down before
    ``destroy_node`` runs, and the MOUSE_UP of the page's held touches could no longer be
    published; so a signal only stops the spin loop.  A node that cannot start prints
    one ``[ERROR]`` line and exits with status 2.
    """
    spin_node(BridgeNode, args, name=names.BRIDGE_NODE, own_signals=True)
    exit_now(0)  # skips the interpreter's teardown of numba's kernels (0.3-0.5 s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
