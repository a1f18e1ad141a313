"""Sim node: steps the oriented-particles solver at a fixed rate and publishes poses.

Topics and services (names in ``msgs_py.names``):

- subscribes ``/dual_model`` (latched ``UInt8MultiArray``), ``/touch``
  (``InteractiveMarkerFeedback``) and ``/probes`` (``MarkerArray`` of SPHERE / CYLINDER
  markers, ``msgs_py.probes``);
- publishes ``/particle_poses`` (``PointCloud2``) every step, what the step applied
  (``~/applied``, ``std_msgs/String`` JSON: the exact input of each frame, for recordings
  and ``palpate replay``), the reaction force of every touch and pin
  (``~/touch_force/<id token>``, ``geometry_msgs/WrenchStamped``, stamped like the
  frame), the force of every probe (``~/probe_force``, one ``WrenchStamped`` per probe and
  frame, its ``frame_id`` naming the probe), a keyframe of the sim's whole state every
  ``keyframe_period_s`` and after each new model (``~/keyframe``, ``std_msgs/UInt8MultiArray``, see
  :mod:`dual_model_sim.keyframes`; with the real solver only) and ``/diagnostics``;
- serves ``~/clear_pins`` and ``~/reset`` (``std_srvs/Trigger``).

The node declares, decodes, calls and encodes; the logic is
:class:`dual_model_sim.session.SimSession` (no ROS): handlers only hand it what
arrived, and the step (an rclpy timer or a :class:`~dual_model_sim.session.StepPacer`
thread) is the one place that mutates the solver.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String, UInt8MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import InteractiveMarkerFeedback, MarkerArray

from dual_model_sim import keyframes, materials
from dual_model_sim import params as solver_params
from dual_model_sim.params import SolverParams
from dual_model_sim.session import Frame, PinsFile, SimSession, StepPacer
from dual_model_sim.solver import Simulation, warm_up
from msgs_py import codecs, diagnostics, names, probes, qos
from msgs_py.anchors import ANCHOR_PREFIX, AnchorMarker, anchors_to_msg
from msgs_py.diagnostics import BadInputLog, Level
from msgs_py.model_file import DualModel
from msgs_py.node_params import parameter_descriptor as _descriptor
from msgs_py.process import limit_blas_threads, spin_node
from msgs_py.state import default_state_dir, file_stem

SOLVER_PREFIX = "solver."
#: ``materials.<key>.youngs_modulus`` [Pa]: the material of one structure (``label_<value>``
#: or a structure name token, see dual_model_sim.materials); set on the command line, in
#: config/sim.yaml or at run time (``ros2 param set``), as many as there are structures.
MATERIAL_PARAMETER = re.compile(r"materials\.([^.]+)\.youngs_modulus")
MATERIALS_PREFIX = "materials"
_DOUBLE, _INT, _STRING, _BOOL = (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER,
                                 ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_BOOL)


#: Where the node's defaults differ from the library's ``SolverParams()``: the node holds the
#: heart as the body does (a user's first pull deforms it); the library's Simulation floats, as
#: the paper's model does, unless asked.
NODE_SOLVER_DEFAULTS = {"anchor": "auto"}


def solver_parameter_specs() -> list[tuple[str, Any, ParameterDescriptor]]:
    """(ROS name, default, descriptor) for every ``SolverParams`` field.

    Description, unit and range come from ``params.PARAMETER_SPECS``, the one place a
    solver parameter is documented; ``params.validate`` remains the full check (open
    bounds, integer types), wired to the set-parameters callback.
    """
    defaults = SolverParams(**NODE_SOLVER_DEFAULTS)
    specs = []
    for field in dataclasses.fields(SolverParams):
        default = getattr(defaults, field.name)
        spec = solver_params.PARAMETER_SPECS[field.name]
        description = f"{spec.description} [{spec.unit}]"
        if isinstance(default, str):
            specs.append((SOLVER_PREFIX + field.name, default, _descriptor(
                description, _STRING, constraints=" or ".join(solver_params.CHOICES[field.name]))))
            continue
        if isinstance(default, bool):
            kind = _BOOL
        elif isinstance(default, int):
            kind = _INT
        elif isinstance(default, float):
            kind = _DOUBLE
        elif field.name == "materials":
            continue
        elif isinstance(default, tuple):
            kind = ParameterType.PARAMETER_DOUBLE_ARRAY
            default = [float(v) for v in default]
            description += f"; each component in [{spec.low}, {spec.high}]"
        else:
            continue  # not expressible as one ROS parameter (materials: see MATERIAL_PARAMETER)
        specs.append((SOLVER_PREFIX + field.name, default,
                      _descriptor(description, kind, low=spec.low, high=spec.high)))
    return specs


#: (name, default, descriptor) of the node's own parameters; config/sim.yaml lists the same.
PARAMETERS: list[tuple[str, Any, ParameterDescriptor]] = [
    ("rate_hz", 60.0, _descriptor("Solver step and /particle_poses publish rate [Hz]", _DOUBLE,
                                  low=1.0, high=1000.0)),
    ("step_clock", "timer", _descriptor(
        "What paces the step: 'timer' = an rclpy timer on the executor (skips every period that "
        "has fully passed); 'thread' = a step thread sleeping to absolute deadlines that catches "
        "up (at most max_catch_up frames) after a late wake", _STRING, read_only=True,
        constraints="thread or timer")),
    ("max_catch_up", 3, _descriptor(
        "step_clock 'thread': frames stepped back to back after a late wake before the schedule "
        "restarts from now (the frames beyond are skipped and counted)", _INT, low=0, high=60, read_only=True)),
    ("frame_id", names.DEFAULT_FRAME_ID, _descriptor(
        "Frame of the model's rest particles; stamped on poses, required of touches (empty accepts any)",
        _STRING, read_only=True)),
    ("queue_size", 256, _descriptor(
        "Most touch events held between two steps; further events are dropped and counted",
        _INT, low=1, high=100000, read_only=True)),
    ("diagnostics_period_s", 1.0, _descriptor(
        "Period of /diagnostics [s]", _DOUBLE, low=0.05, high=60.0, read_only=True)),
    ("threads", 0, _descriptor(
        "Threads of the solver's step (bitwise the same result on any). 0 = auto: one on a "
        "model under 8 000 particles, and on a larger one whichever of one and all cores the "
        "sim times faster where it runs, timed again every 600 steps (on an idle two-core "
        "machine two threads made a 20 000-particle step ~1.8x faster; with a core busy "
        "elsewhere, slower than one). N = at most N, never more than the cores. BLAS: one "
        "thread, or N", _INT, low=0, high=256, read_only=True)),
    ("pin_reattach_factor", 1.5, _descriptor(
        "On a new model version a pin is re-attached to the nearest new particle if that lies within "
        "this many median graph edge lengths of the pinned rest point; else it is dropped and reported",
        _DOUBLE, low=0.0, high=100.0)),
    ("touch_timeout_s", 3.0, _descriptor(
        "An unpinned touch not heard of (any /touch event with its id, KEEP_ALIVE included) for "
        "this long is ended, as if its publisher had sent MOUSE_UP (a bridge that died); "
        "0 = never. Pins never time out [s]", _DOUBLE, low=0.0, high=3600.0)),
    ("state_dir", default_state_dir(), _descriptor(
        "Folder of the pins file (<node>-pins-<model version>.json), written atomically on every "
        "pin change and read back when the same model version arrives after a crash; "
        "empty = pins are not persisted", _STRING, read_only=True)),
    ("force_touch_ids", ["haptic0"], _descriptor(
        "Touch ids whose force topics exist from the start (a device that knows its id then gets "
        "its first force without waiting for discovery); other ids get theirs on their first frame",
        ParameterType.PARAMETER_STRING_ARRAY, read_only=True)),
    ("keyframe_period_s", 1.0, _descriptor(
        "Seconds between two keyframes on ~/keyframe (the sim's whole state, what a replay starts from "
        "mid-recording; one also follows each new model at once); 0 = none [s]", _DOUBLE, low=0.0, high=3600.0)),
    ("keep_pins_on_exit", False, _descriptor(
        "Keep the pins file on a clean exit (SIGINT/SIGTERM) too, so that the next start with the "
        "same model version restores the pins; false = only a crash keeps them", _BOOL, read_only=True)),
]


def _limit_blas(threads: int) -> int:
    """One BLAS thread (or ``threads``); the solver's own threads are set per step."""
    limit_blas_threads(max(1, int(threads)))
    return int(threads)


def _material_problem(name: str, value: Any) -> str | None:
    """Why ``name`` := ``value`` is not a material parameter (None: it is)."""
    match = MATERIAL_PARAMETER.fullmatch(name)
    if match is None:
        return (f"{name}: a material parameter is materials.<key>.youngs_modulus (key: label_<value> "
                f"or a structure name token)")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"{name} must be a number of pascals, got {value!r}"
    problems = solver_params.validate(SolverParams(materials={match.group(1): float(value)}))
    return "; ".join(problems) or None


def _solver_value(field: str, value: Any) -> Any:
    # ROS arrays arrive as lists/array('d'); the dataclass holds tuples.
    if field == "gravity":
        return tuple(float(v) for v in value)
    return value


class SimNode(Node):
    """ROS 2 adapter around :class:`dual_model_sim.session.SimSession`."""

    def __init__(self, *, simulation_factory: Callable[[DualModel, SolverParams], Any] | None = None,
                 **kwargs: Any) -> None:
        # Undeclared names are allowed only for the material table (_on_set_parameters
        # refuses any other), whose keys depend on the model's structures.
        kwargs.setdefault("allow_undeclared_parameters", True)
        super().__init__(kwargs.pop("node_name", names.SIM_NODE), **kwargs)
        if simulation_factory is None:
            simulation_factory = Simulation
        for name, default, descriptor in PARAMETERS:
            self.declare_parameter(name, default, descriptor)
        self._solver_names = {}
        for name, default, descriptor in solver_parameter_specs():
            self.declare_parameter(name, default, descriptor)
            self._solver_names[name] = name[len(SOLVER_PREFIX):]
        self._declare_materials()
        values = {name: self.get_parameter(name).value for name, _, _ in PARAMETERS}
        self._params = self._read_solver_params()
        problems = solver_params.validate(self._params)
        if problems:
            raise ValueError("invalid solver parameters: " + "; ".join(problems))
        if values["step_clock"] not in ("thread", "timer"):
            raise ValueError(f"step_clock must be 'thread' or 'timer', got {values['step_clock']!r}")
        self._threads = _limit_blas(values["threads"])
        real_solver = simulation_factory is Simulation
        if real_solver:
            simulation_factory = functools.partial(Simulation, threads=self._threads)
        self._frame_id: str = values["frame_id"]
        self._rate_hz: float = values["rate_hz"]
        self._step_clock: str = values["step_clock"]
        self._keep_pins_on_exit: bool = values["keep_pins_on_exit"]
        pins_file = None
        if values["state_dir"]:
            pins_file = PinsFile(Path(values["state_dir"]).expanduser(), file_stem(self.get_fully_qualified_name()))
        self._bad = BadInputLog(self.get_logger().warning)
        self.session = SimSession(
            simulation_factory, self._params, decode_model=self._decode_model, frame_id=self._frame_id,
            queue_size=values["queue_size"], touch_timeout_s=values["touch_timeout_s"],
            pin_reattach_factor=values["pin_reattach_factor"], pins_file=pins_file,
            report=self._bad.report, log=self.get_logger())

        self.session.threads = self._threads
        self._poses_pub = self.create_publisher(PointCloud2, names.PARTICLE_POSES, qos.POSES)
        self._applied_pub = self.create_publisher(String, names.APPLIED, qos.APPLIED)
        # A stand-in simulation (tests) has no snapshot to make keyframes of.
        self._keyframes = keyframes.KeyframeClock(values["keyframe_period_s"]) if real_solver else None
        self._keyframe_pub = self.create_publisher(UInt8MultiArray, names.KEYFRAME, qos.KEYFRAME)
        self._keyframes_published, self._keyframe_cpu_s = 0, 0.0
        self._force_pubs: dict[str, Any] = {}
        self._declared_force_ids = set(values["force_touch_ids"])
        self._force_live: set[str] = set()
        for touch_id in self._declared_force_ids:
            self._force_publisher(touch_id)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)
        self.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_dual_model, qos.MODEL)
        self.create_subscription(InteractiveMarkerFeedback, names.TOUCH, self._on_touch, qos.TOUCH)
        self.create_subscription(MarkerArray, names.PROBES, self._on_probes, qos.PROBES)
        self._probe_force_pub = self.create_publisher(WrenchStamped, names.PROBE_FORCE, qos.PROBE_FORCE)
        self._anchors_pub = self.create_publisher(MarkerArray, names.ANCHORS, qos.ANCHORS)
        self._probes_live: set[str] = set()
        self.create_service(Trigger, names.CLEAR_PINS, self._handle_clear_pins)
        self.create_service(Trigger, names.RESET, self._handle_reset)
        self._step_timer = self._pacer = None
        if self._step_clock == "timer":
            self._step_timer = self.create_timer(1.0 / self._rate_hz, self._on_step)
        else:
            self._pacer = StepPacer(self._on_step, self._rate_hz, max_catch_up=values["max_catch_up"],
                                    ok=self.context.ok, log=self.get_logger())
        self.create_timer(values["diagnostics_period_s"], self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        if self._pacer is not None:
            self._pacer.start()
        self.session.start(warm_up=warm_up if real_solver else None)
        self.get_logger().info(f"sim ready at {self._rate_hz:g} Hz ({self._step_clock} clock, "
                               f"{self._threads or 'auto'} solver thread(s)), waiting for {names.DUAL_MODEL}")

    # ------------------------------------------------------------------ parameters

    def _declare_materials(self) -> None:
        """Declare the ``materials.<key>.youngs_modulus`` given at start-up (command line or
        parameter file), as doubles; a start-up value that is not a number is refused."""
        for name, override in sorted(self._parameter_overrides.items()):
            if not name.startswith(MATERIALS_PREFIX + "."):
                continue
            problem = _material_problem(name, override.value)
            if problem:
                raise ValueError(problem)
            self.declare_parameter(name, float(override.value), _descriptor(
                "Young's modulus of one structure [Pa]", _DOUBLE, low=0.0, high=1e9), ignore_override=True)

    def _materials(self, changed: Sequence[Parameter] = ()) -> dict[str, float]:
        """The material table: the declared ``materials.*`` parameters, with ``changed`` applied
        (a parameter set to NOT_SET is removed)."""
        table = {MATERIAL_PARAMETER.fullmatch(f"{MATERIALS_PREFIX}.{name}").group(1): p.value
                 for name, p in self.get_parameters_by_prefix(MATERIALS_PREFIX).items()
                 if p.type_ != Parameter.Type.NOT_SET}
        for p in changed:
            key = MATERIAL_PARAMETER.fullmatch(p.name).group(1)
            if p.type_ == Parameter.Type.NOT_SET:
                table.pop(key, None)
            else:
                table[key] = p.value
        return table

    def _read_solver_params(self) -> SolverParams:
        values = {field: _solver_value(field, self.get_parameter(name).value)
                  for name, field in self._solver_names.items()}
        return dataclasses.replace(SolverParams(), materials=self._materials(), **values)

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        # rclpy checks each value against its descriptor's type and range; the solver's
        # parameters also need params.validate (open bounds, the gravity vector), and the
        # material table the current model's structures.
        material_changes = []
        for p in parameters:
            if p.name.startswith(MATERIALS_PREFIX + "."):
                problem = _material_problem(p.name, 1.0 if p.type_ == Parameter.Type.NOT_SET else p.value)
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
                material_changes.append(p)
            elif not self.has_parameter(p.name):
                return SetParametersResult(successful=False, reason=f"{p.name}: no such parameter")
        changes = {self._solver_names[p.name]: _solver_value(self._solver_names[p.name], p.value)
                   for p in parameters if p.name in self._solver_names}
        if material_changes:
            changes["materials"] = self._materials(material_changes)
        if not changes:
            return SetParametersResult(successful=True)
        try:
            candidate = dataclasses.replace(self._params, **changes)
        except (TypeError, ValueError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        problems = solver_params.validate(candidate)
        model = self.session.model
        if model is not None and material_changes:
            problems += materials.problems(model, dict(candidate.materials))
        if problems:
            return SetParametersResult(successful=False, reason="; ".join(problems))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, parameters: list[Parameter]) -> None:
        if any(p.name in self._solver_names or p.name.startswith(MATERIALS_PREFIX + ".")
               for p in parameters):
            self._params = self._read_solver_params()
            self.session.set_params(self._params)
        for parameter in parameters:
            if parameter.name == "pin_reattach_factor":
                self.session.pin_reattach_factor = float(parameter.value)
            elif parameter.name == "touch_timeout_s":
                self.session.touch_timeout_s = float(parameter.value)
            elif parameter.name == "keyframe_period_s" and self._keyframes is not None:
                self._keyframes.period_s = float(parameter.value)
            elif parameter.name == "rate_hz" and parameter.value != self._rate_hz:
                self._rate_hz = float(parameter.value)
                if self._step_timer is not None:
                    self._step_timer.timer_period_ns = int(1e9 / self._rate_hz)
                    self._step_timer.reset()
                if self._pacer is not None:
                    self._pacer.set_rate(self._rate_hz)

    # ------------------------------------------------------------------ handlers: decode, hand over

    @staticmethod
    def _decode_model(msg: UInt8MultiArray) -> DualModel:
        return codecs.model_from_msg(msg)  # in the session's preparer thread, off the executor

    def _on_dual_model(self, msg: UInt8MultiArray) -> None:
        try:
            announced = codecs.model_version_from_msg(msg)
        except ValueError as error:
            self._bad.report("malformed_model", str(error))
            return
        if not self.session.offer_model(msg, announced):
            self.get_logger().debug(f"model version {announced} republished; keeping the simulation state")

    def _on_touch(self, msg: InteractiveMarkerFeedback) -> None:
        try:
            event = codecs.touch_from_msg(msg)
        except codecs.NonFiniteError as error:
            self._bad.report("non_finite_touch", str(error))
            return
        except ValueError as error:
            self._bad.report("malformed_touch", str(error))
            return
        self.session.on_touch(event)

    def _on_probes(self, msg: MarkerArray) -> None:
        for marker in msg.markers:  # each on its own: a bad marker leaves the others' probes alone
            try:
                command = probes.probe_from_marker(marker)
            except codecs.NonFiniteError as error:
                self._bad.report("non_finite_probe", str(error))
                continue
            except ValueError as error:
                self._bad.report("malformed_probe", str(error))
                continue
            self.session.probes.on_command(command)

    def _handle_clear_pins(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = True
        response.message = f"released {self.session.request_clear_pins()} pin(s)"
        return response

    def _handle_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        response.success = self.session.request_reset()
        response.message = "reset to the rest pose" if response.success else "no model yet"
        return response

    # ------------------------------------------------------------------ the step: call, encode

    @property
    def step_period_s(self) -> float:
        """The step period in effect (1 / rate_hz)."""
        return 1.0 / self._rate_hz

    @property
    def pin_report(self) -> dict[str, list[str]]:
        """Pins kept and dropped by the last model swap."""
        return self.session.pin_report

    def _on_step(self) -> None:
        start = time.perf_counter()
        # The frame's stamp is its tick (the wake), not the end of a step of varying length.
        stamp = self.get_clock().now().to_msg()
        frame = self.session.step()
        if frame is None:
            return
        self._poses_pub.publish(codecs.poses_to_msg(frame.positions, frame.orientations,
                                                    model_version=frame.version, stamp=stamp,
                                                    frame_id=self._frame_id))
        self._applied_pub.publish(String(data=json.dumps(
            {"step": frame.step, "model_version": frame.version, "stamp": [stamp.sec, stamp.nanosec],
             "calls": list(frame.applied)})))
        self._publish_forces(stamp)
        self._publish_probe_forces(stamp)
        self._publish_keyframe(frame)
        if any(call and call[0] in ("model", "params") for call in frame.applied):
            self._publish_anchors(frame.version, stamp)
        self.session.record_frame(start, time.perf_counter())

    def _publish_anchors(self, version: int, stamp: Any) -> None:
        """The anchors of the model now in use, after a new model or new parameters (latched)."""
        sim = self.session.simulation
        if not hasattr(sim, "anchors"):  # a stand-in simulation (tests) has none
            return
        reasons = sim.anchor_reasons()
        rest = np.asarray(sim.model.particles, dtype=np.float64)
        self._anchors_pub.publish(anchors_to_msg(version, [
            AnchorMarker(anchor_id, rest[state.particles], reasons.get(anchor_id, "anchored"))
            for anchor_id, state in sorted(sim.anchors.items(), key=lambda item: int(item[0][len(ANCHOR_PREFIX):]))],
            stamp=stamp, frame_id=self._frame_id))

    def _publish_keyframe(self, frame: Frame) -> None:
        if self._keyframes is None or not self._keyframes.due(new_model=keyframes.makes_model(frame.applied)):
            return
        cpu = time.thread_time()
        keyframe = self.session.keyframe()
        self._keyframe_pub.publish(codecs.keyframe_to_msg(keyframes.keyframe_to_arrays(keyframe),
                                                          model_version=keyframe.model_version, step=keyframe.step))
        self._keyframes_published += 1
        self._keyframe_cpu_s += time.thread_time() - cpu

    def _force_publisher(self, touch_id: str) -> Any:
        publisher = self._force_pubs.get(touch_id)
        if publisher is None:
            publisher = self.create_publisher(WrenchStamped, names.touch_force_topic(
                touch_id, self.get_name(), self.get_namespace()), qos.FORCE)
            self._force_pubs[touch_id] = publisher
        return publisher

    def _publish_forces(self, stamp: Any) -> None:
        forces = self.session.forces()
        for touch_id, force in forces.items():
            self._force_publisher(touch_id).publish(codecs.wrench_to_msg(force, stamp=stamp,
                                                                         frame_id=self._frame_id))
        for touch_id in self._force_live - set(forces):
            # Ended: one zero so plots and devices see it end; the pre-declared ids keep their topic.
            self._force_pubs[touch_id].publish(codecs.wrench_to_msg([0.0, 0.0, 0.0], stamp=stamp,
                                                                    frame_id=self._frame_id))
            if touch_id not in self._declared_force_ids:
                self.destroy_publisher(self._force_pubs.pop(touch_id))
        self._force_live = set(forces)

    def _publish_probe_forces(self, stamp: Any) -> None:
        forces = self.session.probes.forces(self.session.simulation)
        ended = {probe: [0.0, 0.0, 0.0] for probe in self._probes_live - set(forces)}  # one zero: a device sees it end
        for probe, force in {**forces, **ended}.items():
            self._probe_force_pub.publish(probes.probe_force_to_msg(probe, force, stamp=stamp, frame_id=self._frame_id))
        self._probes_live = set(forces)

    def destroy_node(self) -> None:
        if self._pacer is not None:
            self._pacer.stop()
        self.session.close(keep_pins=self._keep_pins_on_exit)
        super().destroy_node()

    # ------------------------------------------------------------------ diagnostics

    def stats(self) -> dict[str, Any]:
        """Counters for diagnostics and tests."""
        return {
            "rate_hz": self._rate_hz,
            "threads": self._threads,
            "step_clock": self._step_clock,
            "skipped_frames": self._pacer.skipped if self._pacer is not None else 0,
            "keyframes_published": self._keyframes_published,
            "keyframe_cpu_ms_mean": 1e3 * self._keyframe_cpu_s / max(1, self._keyframes_published),
            **self.session.stats(),
            "bad_input_total": self._bad.total,
            **{f"bad_input.{kind}": count for kind, count in sorted(self._bad.counts.items())},
        }

    def _publish_diagnostics(self) -> None:
        values = self.stats()
        if self.session.simulation is None:
            level, message = Level.WARN, f"waiting for {names.DUAL_MODEL}"
        elif values["achieved_rate_hz"] < 0.9 * self._rate_hz:
            level, message = Level.WARN, (f"running at {values['achieved_rate_hz']:.1f} Hz of "
                                          f"{self._rate_hz:g} Hz")
        else:
            level, message = Level.OK, f"running at {values['achieved_rate_hz']:.1f} Hz"
        status = diagnostics.status(f"{self.get_name()}: solver", level, message, values)
        self._diagnostics_pub.publish(diagnostics.diagnostic_array([status], self.get_clock().now().to_msg()))


def main(args: Sequence[str] | None = None) -> int:
    # malloc thresholds: see msgs_py.process; BLAS threads come from the `threads` parameter
    spin_node(SimNode, args, blas_threads=None, name=names.SIM_NODE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
