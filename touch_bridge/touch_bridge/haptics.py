"""Haptic and 6-DoF input devices: tool pose in, touches out, force back at 1 kHz.

ROS-free.  Three parts, each driven by the device node with plain numbers:

- :class:`ToolTouch` turns the tool point (model frame) and the device's buttons into
  touch events on the contract (``/touch``) and probe commands (``/probes``): **grab** while
  ``buttons[0]`` is held (a touch begins at the surface point nearest the tool and moves
  with the tool, keeping its offset from it, so nothing jumps at the grab), **pin / unpin**
  on a press of ``buttons[1]``, and **contact**: while the tool is not grabbing it is a
  probe, a sphere of ``tool_radius`` centred on the tool point (``dual_model_sim.contact``),
  so it presses the deformed surface, slides along it and leaves it without pulling it
  out.  A grab ends the probe; the probe begins (again) once the tool's ball is clear of the
  surface (outside it, no vertex within ``tool_radius``): a probe begun in tissue a pin or
  a grab holds would push against it.
- :class:`ForceRenderer` renders the force the device feels at the device rate (1 kHz)
  from the sim's force for the touch (60 Hz) with a local model between frames: the last
  force plus a stiffness times the tool's displacement since that frame, the stiffness a
  secant estimate from successive frames (``ΔF·Δx / |Δx|²``, clamped to
  ``max_stiffness``).  The device feels the opposite of the force the touch applies to
  the heart.  Safety: the output is clamped to ``max_force`` and changes by at most
  ``max_force_step`` N per ms; it goes to zero (at that rate, so within
  ``max_force / max_force_step`` ms, 30 ms by default) when force output is off, the
  touch ends, the sim's forces stop for ``sim_timeout_s``, the model version changes,
  or an input is not finite.  A probe only pushes: between frames its local model never
  turns the force round (once the tool has moved out by the frame's force over the
  stiffness the force is zero, not a pull towards the surface).
- :class:`SpaceMouse` integrates a 6-DoF mouse's axes (``sensor_msgs/Joy`` as the spacenav
  driver publishes them: axes 0–2 translation x right, y forward, z up; 3–5 rotation,
  unused) into a tool point moving in the camera's frame: right = camera x, up = camera
  y, forward (push the cap away) = into the screen (camera -z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from msgs_py import values
from msgs_py.values import BEGIN, END, MOVE, PIN, PROBE_ADD, PROBE_DELETE, UNPIN, ProbeCommand, TouchEvent

__all__ = ["PROBE_LIFETIME_S", "DeviceParams", "ForceRenderer", "SpaceMouse", "Surface", "ToolTouch", "validate"]

#: The lifetime of the device's probe markers [s]: the sim ends the probe this long after the
#: last one (they come at ``move_rate_hz`` while poses arrive), so a device or node that died
#: leaves no probe pressing the heart.  0.5 s ended live probes on a 2-core machine at load 8
#: (the node's pose stream stalled that long); a second did not.
PROBE_LIFETIME_S = 1.0


@dataclass(frozen=True)
class DeviceParams:
    """One input device (the bridge's ``device.*`` parameters)."""

    touch_id: str = "haptic0"
    frame_id: str = ""                       #: frame the poses are stamped in; "" accepts any
    rate_hz: float = 1000.0                  #: force output rate
    scale: float = 1.0                       #: device metres → model metres
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: model point of the device origin, m
    max_force: float = 3.0                   #: N, a desk device's continuous limit
    max_force_step: float = 0.1              #: N per ms: the steepest change of the output
    max_stiffness: float = 400.0             #: N/m, cap of the local model's stiffness
    sim_timeout_s: float = 0.1               #: no sim force for this long: force to zero
    force_on_start: bool = False
    contact: bool = True                     #: the free tool is a probe: it presses and slides
    tool_radius: float = 0.003               #: m, the radius of the tool's probe
    move_rate_hz: float = 120.0              #: most touch moves sent per second
    max_input_hz: float = 5000.0             #: pose or button bursts above this are refused

    def to_model(self, device_point: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(device_point, dtype=np.float64) + np.asarray(self.offset)


def validate(params: DeviceParams) -> list[str]:
    """Every problem with ``params``, each naming the parameter, its value and the rule."""
    problems = []
    if not isinstance(params.touch_id, str) or not params.touch_id:
        problems.append(f"device.touch_id must be a non-empty string, got {params.touch_id!r}")
    for name, low, high in (("rate_hz", 1.0, 10000.0), ("max_force", 0.0, 50.0), ("max_force_step", 0.0, 10.0),
                            ("max_stiffness", 0.0, 1e5), ("sim_timeout_s", 0.0, 10.0),
                            ("move_rate_hz", 1.0, 10000.0), ("max_input_hz", 1.0, 1e5),
                            ("tool_radius", 0.0, 0.05)):
        value = getattr(params, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and low < value <= high):
            problems.append(f"device.{name} must be in ({low:g}, {high:g}], got {value!r}")
    if not (math.isfinite(params.scale) and params.scale > 0):
        problems.append(f"device.scale must be a finite number > 0, got {params.scale!r}")
    if len(params.offset) != 3 or not all(math.isfinite(v) for v in params.offset):
        problems.append(f"device.offset must be three finite numbers (m), got {list(params.offset)!r}")
    return problems


@dataclass
class Surface:
    """The deformed surface as the device sees it: vertices and outward unit normals (model frame).

    ``nearest(point) -> (vertex position, normal, signed distance)``; the signed distance
    is negative inside (behind the nearest vertex's tangent plane).  ``indexed=False``
    defers the search tree to the first query: a tool that drives a touch does not query,
    and a tree of a 60 k-vertex surface costs ~7 ms at each 60 Hz frame.
    """

    vertices: np.ndarray
    normals: np.ndarray
    indexed: bool = True
    _tree: object = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.indexed:
            self._index()

    def _index(self) -> None:
        from scipy.spatial import cKDTree  # scipy: a builder and sim dependency too; loaded on first use

        # Unbalanced, non-compact: half the build time of the defaults, the same queries.
        self._tree = cKDTree(np.asarray(self.vertices, dtype=np.float64), balanced_tree=False,
                             compact_nodes=False)

    def nearest(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        if self._tree is None:
            self._index()
        _, index = self._tree.query(point)
        vertex = np.asarray(self.vertices[index], dtype=np.float64)
        normal = np.asarray(self.normals[index], dtype=np.float64)
        return vertex, normal, float(np.dot(point - vertex, normal))


class ToolTouch:
    """Touch events and probe commands from the tool point and the buttons (see the module docstring)."""

    def __init__(self, params: DeviceParams) -> None:
        self.params = params
        self.active: str | None = None          # id of the touch or probe the tool drives now
        self.mode: str | None = None            # "grab" (a touch) or "contact" (a probe)
        self.pins: list[str] = []               # ids this device pinned, newest last
        self._serial = 0
        self._buttons = (False, False)
        self._last_move = -math.inf
        self._offset = np.zeros(3)              # a grab's target minus the tool point

    @property
    def probe_id(self) -> str:
        """The id of the tool's probe (marker ``ns`` = ``touch_id``, ``id`` 0)."""
        return values.probe_id(self.params.touch_id, 0)

    def _new_id(self) -> str:
        self._serial += 1
        return self.params.touch_id if self._serial == 1 else f"{self.params.touch_id}.{self._serial}"

    def _probe(self, kind: str, tool: np.ndarray | None = None) -> ProbeCommand:
        if kind == PROBE_DELETE:
            return ProbeCommand(PROBE_DELETE, self.params.touch_id, 0)
        return ProbeCommand(PROBE_ADD, self.params.touch_id, 0, centre=np.array(tool, dtype=np.float64),
                            radius=self.params.tool_radius, lifetime_s=PROBE_LIFETIME_S)

    def update(self, tool: np.ndarray, buttons: tuple[bool, bool] | None, surface: Surface | None,
               now: float) -> list[TouchEvent | ProbeCommand]:
        """Events for the tool at ``tool`` (model frame) and, if given, the buttons' state
        (``surface`` None: no model yet, nothing begins)."""
        events: list[TouchEvent | ProbeCommand] = []
        grab, pin = self._buttons if buttons is None else buttons
        pressed_pin = pin and not self._buttons[1]
        self._buttons = (grab, pin)
        if (self.mode == "grab" and not grab) or (self.mode == "contact" and (grab or not self.params.contact)):
            events += self.release()
        if self.mode is None and surface is not None:
            if grab:
                point, _, _ = surface.nearest(tool)
                self.active, self.mode = self._new_id(), "grab"
                self._offset = point - tool
                events.append(TouchEvent(BEGIN, self.active, point.copy()))
                self._last_move = -math.inf  # the target follows the tool at once
            elif self.params.contact and self._clear(tool, surface):
                self.active, self.mode = self.probe_id, "contact"
                events.append(self._probe(PROBE_ADD, tool))  # an ADD carries its pose: no move yet
                self._last_move = now
        if self.active is not None and now - self._last_move >= 1.0 / self.params.move_rate_hz:
            events.append(TouchEvent(MOVE, self.active, np.asarray(tool, dtype=np.float64) + self._offset)
                          if self.mode == "grab" else self._probe(PROBE_ADD, tool))
            self._last_move = now
        if pressed_pin:
            events += self._toggle_pin()
        return events

    def _clear(self, tool: np.ndarray, surface: Surface) -> bool:
        """The tool's ball is outside the surface and no vertex lies within it."""
        vertex, _, signed = surface.nearest(tool)
        return signed >= 0.0 and float(np.linalg.norm(tool - vertex)) >= self.params.tool_radius

    def _toggle_pin(self) -> list[TouchEvent | ProbeCommand]:
        if self.mode == "grab":  # pin the touch where it is; the tool is free again
            touch_id, self.active, self.mode = self.active, None, None
            self.pins.append(touch_id)
            return [TouchEvent(PIN, touch_id), TouchEvent(END, touch_id)]
        if self.pins:  # free or probing: the newest pin lets go
            return [TouchEvent(UNPIN, self.pins.pop())]
        return []

    def release(self) -> list[TouchEvent | ProbeCommand]:
        """End the touch or probe the tool drives (the button went up or down, a fault, a stop)."""
        if self.active is None:
            return []
        active, mode, self.active, self.mode = self.active, self.mode, None, None
        return [TouchEvent(END, active) if mode == "grab" else self._probe(PROBE_DELETE)]

    def let_go(self) -> list[TouchEvent | ProbeCommand]:
        """A new model version: a grab ends (its material is gone); a probe stays, the sim
        begins it again on the new model."""
        return self.release() if self.mode == "grab" else []


class ForceRenderer:
    """The force the device feels, one call of :meth:`tick` per output period."""

    def __init__(self, params: DeviceParams, *, now: float) -> None:
        self.params = params
        self.enabled = bool(params.force_on_start)
        self.output = np.zeros(3)
        self.reason = "no force from the sim yet"  # why the target is zero, "" when rendering
        self._force: np.ndarray | None = None      # the touch's force at the last frame, N
        self._tool_at_frame = np.zeros(3)
        self._stiffness = 0.0
        self._last_frame = -math.inf
        self._last_tick = now
        self._version: int | None = None
        self._tool = np.zeros(3)
        self._touching = False
        self._push_only = False

    def set_enabled(self, on: bool) -> None:
        self.enabled = bool(on)

    def touch_changed(self, touch_id: str | None, *, push_only: bool = False) -> None:
        """The tool now drives ``touch_id`` (None: no touch; ``push_only``: a probe, whose
        force never pulls): forget the last touch's force."""
        self._touching = touch_id is not None
        self._push_only = bool(push_only)
        self._force = None
        self._stiffness = 0.0

    def on_tool(self, tool: np.ndarray) -> None:
        self._tool = np.asarray(tool, dtype=np.float64)

    def on_model_version(self, version: int) -> None:
        if self._version is not None and version != self._version:
            self._force = None  # a cut: no force until the new model's first frame
            self._stiffness = 0.0
        self._version = version

    def on_sim_force(self, force: np.ndarray, version: int, now: float) -> None:
        """The force (N, model frame) the device's touch applies to the model at a sim frame."""
        force = np.asarray(force, dtype=np.float64)
        if self._version is not None and version != self._version:
            return  # a frame of another model version
        if self._force is not None:
            moved = self._tool - self._tool_at_frame
            step2 = float(moved @ moved)
            if step2 > 1e-12:  # secant stiffness along the tool's motion, smoothed over frames
                secant = float((force - self._force) @ moved) / step2
                secant = min(max(secant, 0.0), self.params.max_stiffness)
                self._stiffness = 0.7 * self._stiffness + 0.3 * secant
        self._force, self._tool_at_frame, self._last_frame = force, self._tool.copy(), now

    def target(self, now: float) -> np.ndarray:
        """The force the local model asks for now (before clamping and rate limiting)."""
        if not self.enabled:
            self.reason = "force output is off"
        elif not self._touching:
            self.reason = "no touch"
        elif self._force is None:
            self.reason = "waiting for the sim's force"
        elif now - self._last_frame > self.params.sim_timeout_s:
            self.reason = "the sim's forces stopped"
        else:
            force = self._force + self._stiffness * (self._tool - self._tool_at_frame)
            if self._push_only and float(force @ self._force) <= 0.0:
                self.reason = "the probe touches nothing"  # a frame without contact, or the tool left it since
                return np.zeros(3)
            self.reason = ""
            # The device feels what the heart does to the touch: minus the touch's force.
            return -force
        return np.zeros(3)

    def tick(self, now: float) -> np.ndarray:
        """The force to send now: the target clamped to ``max_force``, rate-limited."""
        dt_ms = max(0.0, (now - self._last_tick) * 1e3)
        self._last_tick = now
        wanted = self.target(now)
        norm = float(np.linalg.norm(wanted))
        if not math.isfinite(norm):
            wanted, norm, self.reason = np.zeros(3), 0.0, "a non-finite force"
        if norm > self.params.max_force:
            wanted *= self.params.max_force / norm
        change = wanted - self.output
        limit = self.params.max_force_step * max(dt_ms, 1e-3)
        size = float(np.linalg.norm(change))
        self.output = self.output + (change if size <= limit else change * (limit / size))
        return self.output.copy()

    def fault(self, reason: str) -> None:
        """A refused input: stop rendering the touch's force until a new frame arrives."""
        self._force = None
        self.reason = reason


class SpaceMouse:
    """A tool point driven by a 6-DoF mouse's axes in the camera's frame.

    ``camera`` is the 3x3 rotation whose columns are the camera's x (right), y (up) and z
    (towards the viewer) axes in the model frame; ``speed`` the tool speed (m/s) at full
    deflection (axes in [-1, 1]).
    """

    def __init__(self, start: np.ndarray, camera: np.ndarray, *, speed: float = 0.05) -> None:
        self.tool = np.asarray(start, dtype=np.float64).copy()
        self.camera = np.asarray(camera, dtype=np.float64)
        if self.camera.shape != (3, 3) or not np.allclose(self.camera.T @ self.camera, np.eye(3), atol=1e-6):
            raise ValueError("SpaceMouse camera must be a 3x3 rotation")
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"SpaceMouse speed must be > 0 m/s, got {speed!r}")
        self.speed = float(speed)
        self._last: float | None = None

    def update(self, axes: list[float] | np.ndarray, now: float) -> np.ndarray:
        """Move by the axes held since the last message; the new tool point (model frame)."""
        axes = np.asarray(axes, dtype=np.float64)
        if axes.shape[0] < 3 or not np.all(np.isfinite(axes[:3])):
            raise ValueError(f"6-DoF mouse: need 3 finite translation axes, got {axes.tolist()}")
        dt = 0.0 if self._last is None else min(max(now - self._last, 0.0), 0.1)
        self._last = now
        right, forward, up = np.clip(axes[:3], -1.0, 1.0)
        velocity = self.camera @ np.array([right, up, -forward]) * self.speed
        self.tool = self.tool + velocity * dt
        return self.tool.copy()


def params_from_mapping(values: dict) -> DeviceParams:
    """``DeviceParams`` from ``{name: value}`` (unknown names refused)."""
    known = {f.name for f in fields(DeviceParams)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown device parameter(s) {unknown}; known: {sorted(known)}")
    if "offset" in values:
        values = {**values, "offset": tuple(float(v) for v in values["offset"])}
    params = DeviceParams(**values)
    problems = validate(params)
    if problems:
        raise ValueError("; ".join(problems))
    return params
