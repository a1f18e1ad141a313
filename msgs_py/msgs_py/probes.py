"""Probe codecs: ``visualization_msgs/MarkerArray`` in, ``geometry_msgs/WrenchStamped`` out.

A probe is a rigid sphere or capsule that presses the deformed surface without adhesion
(``dual_model_sim.contact``).  It is driven by markers RViz already draws, so a probe
publisher's markers show in RViz as they are:

- **The probe's id** is ``"<ns>/<id>"`` of its marker (:func:`msgs_py.values.probe_id`).
- **SPHERE** (``Marker.SPHERE``): ``pose.position`` = its centre, ``scale.x`` = ``scale.y`` =
  ``scale.z`` = its diameter; the orientation must be a quaternion (not zero) and is unused.
- **CYLINDER** (``Marker.CYLINDER``) = a capsule, an instrument's tip and shaft: ``scale.x`` =
  ``scale.y`` = its diameter, ``scale.z`` = the shaft's length (> 0); ``pose.position`` = the
  middle of the shaft (where RViz centres a cylinder) and the orientation turns +Z onto the
  shaft, pointing from the tip up the shaft.  So **the tip** (the centre of the end that
  presses) **is ``pose.position - scale.z / 2 * Z``**, and the library's capsule is the sphere of
  that diameter swept from the tip along +Z for ``scale.z`` (RViz draws the shaft without the
  round ends).
- **Friction** is ``text``: ``""`` (frictionless) or ``"mu=<μ>"`` with μ >= 0 (Coulomb).
- **lifetime** (>= 0) ends the probe that long after its last ADD arrived, as RViz lets such a
  marker go (0: it stays until deleted): a device that streams its pose sets one, so its
  probe does not stay pressing after the device died.
- **action** ``ADD`` (= ``MODIFY``) begins the probe or moves it (a changed size or μ begins
  it again), ``DELETE`` ends it (only ``ns`` and ``id`` are read), ``DELETEALL`` ends every
  probe of ``ns`` (``""``: every probe), as RViz does with markers.
- ``header.frame_id`` travels with the command (the sim requires the model frame of an ADD);
  ``color``, ``lifetime`` and the other fields are not read.

The sim publishes each probe's force on one topic (``names.PROBE_FORCE``), so a new probe
needs no new publisher (no discovery wait before its first force): ``header.frame_id`` =
:func:`probe_force_frame` names the probe, ``"<model frame>/probe/<probe id>"``, a frame
with the model frame's axes at the probe's tip; the force is in newtons, the model frame's
components, the torque zero.

Every decoder raises ``ValueError`` naming the problem (``codecs.NonFiniteError`` for NaN or
inf); every encoder checks what it writes the same way.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from .codecs import NonFiniteError, wrench_from_msg, wrench_to_msg
from .names import DEFAULT_FRAME_ID
from .values import PROBE_ADD, PROBE_DELETE, PROBE_DELETE_ALL, PROBE_KINDS, ProbeCommand, probe_id

__all__ = ["FRICTION_KEY", "MAX_PROBE_ID", "checked", "probe_force_frame", "probe_force_from_msg", "probe_force_to_msg",
           "probe_from_marker", "probe_id_from_force_frame", "probe_to_marker", "probes_from_msg",
           "probes_to_msg"]

#: ``Marker.text`` of a probe with friction: ``"mu=0.3"``.
FRICTION_KEY = "mu="
#: Longest probe id (``"<ns>/<id>"``), characters: the touch ids' limit.
MAX_PROBE_ID = 256
#: Scale components that must agree (a sphere's three, a capsule's x and y) may differ this much, relative.
SCALE_TOLERANCE = 1e-6
#: The colour (r, g, b, a) of the markers this side writes (RViz draws alpha 0 as nothing).
PROBE_COLOUR = (0.2, 0.6, 1.0, 0.6)
_FORCE_FRAME = "/probe/"
_SHAPES = {Marker.SPHERE: "SPHERE", Marker.CYLINDER: "CYLINDER"}


# --------------------------------------------------------------------------- quaternions


def _unit_quaternion(values: tuple[float, float, float, float], what: str) -> np.ndarray:
    q = np.array(values, dtype=np.float64)
    largest = float(np.max(np.abs(q)))  # scaled first: no overflow in the squares of a huge one
    if largest == 0.0 or largest * float(np.linalg.norm(q / largest)) < 1e-9:
        raise ValueError(f"{what}: the orientation is a zero quaternion (no axis)")
    q = q / largest
    return q / np.linalg.norm(q)


def _z_axis(q: np.ndarray) -> np.ndarray:
    """Where the unit quaternion ``(x, y, z, w)`` turns +Z."""
    x, y, z, w = q
    return np.array([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)])


def _turning_z_onto(axis: np.ndarray) -> np.ndarray:
    """The shortest-arc unit quaternion ``(x, y, z, w)`` turning +Z onto the unit ``axis``."""
    if axis[2] < -1.0 + 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])  # opposite: a half turn about X
    q = np.array([-axis[1], axis[0], 0.0, 1.0 + axis[2]])
    return q / np.linalg.norm(q)


# --------------------------------------------------------------------------- checks


def _finite_vector(values: Any, what: str) -> np.ndarray:
    try:
        vector = np.array(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be 3 numbers, got {values!r}") from None
    if vector.shape != (3,):
        raise ValueError(f"{what} must be 3 numbers, got {vector.size}")
    if not np.all(np.isfinite(vector)):
        raise NonFiniteError(f"{what} contains NaN or inf: {vector.tolist()}")
    return vector


def _size(value: Any, what: str, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise NonFiniteError(f"{what} must be finite, got {value}")
    if value < 0.0 or (positive and value == 0.0):
        raise ValueError(f"{what} must be {'> 0' if positive else '>= 0'}, got {value:g}")
    return value


def _check_id(ns: Any, marker_id: Any) -> str:
    if not isinstance(ns, str):
        raise ValueError(f"probe marker: ns must be a string, got {type(ns).__name__}")
    if isinstance(marker_id, bool) or not isinstance(marker_id, (int, np.integer)) \
            or not -2**31 <= int(marker_id) < 2**31:
        raise ValueError(f"probe marker: id must be an int32, got {marker_id!r}")
    name = probe_id(ns, marker_id)
    if len(name) > MAX_PROBE_ID:
        raise ValueError(f"probe id {name[:40]!r}... is longer than {MAX_PROBE_ID} characters")
    return name


def checked(command: ProbeCommand) -> ProbeCommand:
    """``command`` with its values checked and converted (float64 vectors, a unit axis, floats);
    ``ValueError`` (``NonFiniteError`` for NaN / inf) naming the first problem."""
    if not isinstance(command, ProbeCommand):
        raise ValueError(f"expected a ProbeCommand, got {type(command).__name__}")
    if command.kind not in PROBE_KINDS:
        raise ValueError(f"probe command kind must be one of {PROBE_KINDS}, got {command.kind!r}")
    name = _check_id(command.ns, command.marker_id)
    if not isinstance(command.frame_id, str):
        raise ValueError(f"probe {name!r}: frame_id must be a string")
    if command.kind != PROBE_ADD:
        return ProbeCommand(command.kind, command.ns, int(command.marker_id), stamp=command.stamp,
                            frame_id=command.frame_id)
    centre = _finite_vector(command.centre, f"probe {name!r}: centre")
    radius = _size(command.radius, f"probe {name!r}: radius", positive=True)
    length = _size(command.length, f"probe {name!r}: length", positive=False)
    friction = _size(command.friction, f"probe {name!r}: friction", positive=False)
    lifetime = _size(command.lifetime_s, f"probe {name!r}: lifetime", positive=False)
    axis = np.array([0.0, 0.0, 1.0]) if command.axis is None else \
        _finite_vector(command.axis, f"probe {name!r}: axis")
    largest = float(np.max(np.abs(axis)))
    if largest == 0.0 or largest * float(np.linalg.norm(axis / largest)) < 1e-12:
        raise ValueError(f"probe {name!r}: the axis is zero")
    axis = axis / largest
    return ProbeCommand(PROBE_ADD, command.ns, int(command.marker_id), centre=centre,
                        axis=axis / np.linalg.norm(axis), radius=radius, length=length, friction=friction,
                        lifetime_s=lifetime, stamp=command.stamp, frame_id=command.frame_id)


def _friction_from_text(text: str, name: str) -> float:
    if text == "":
        return 0.0
    if not text.startswith(FRICTION_KEY):
        raise ValueError(f"probe {name!r}: text must be empty or {FRICTION_KEY}<coefficient>, got {text[:40]!r}")
    try:
        value = float(text[len(FRICTION_KEY):])
    except ValueError:
        raise ValueError(f"probe {name!r}: text {text[:40]!r} has no number after {FRICTION_KEY}") from None
    return _size(value, f"probe {name!r}: friction ({FRICTION_KEY})", positive=False)


def _same(value: float, reference: float) -> bool:
    return abs(value - reference) <= SCALE_TOLERANCE * max(abs(reference), 1e-12)


# --------------------------------------------------------------------------- markers


def probe_to_marker(command: ProbeCommand) -> Marker:
    """Encode one probe command as a ``visualization_msgs/Marker`` (see the module docstring):
    an ``add`` of ``length`` 0 is a SPHERE, of ``length`` > 0 a CYLINDER."""
    command = checked(command)
    marker = Marker(header=Header(stamp=command.stamp if command.stamp is not None else Time(),
                                  frame_id=command.frame_id), ns=command.ns, id=command.marker_id)
    if command.kind == PROBE_DELETE:
        marker.action = Marker.DELETE
        return marker
    if command.kind == PROBE_DELETE_ALL:
        marker.action = Marker.DELETEALL
        return marker
    marker.action = Marker.ADD
    diameter = 2.0 * command.radius
    middle = command.centre
    if command.length > 0.0:
        marker.type = Marker.CYLINDER
        marker.scale.x = marker.scale.y = diameter
        marker.scale.z = command.length
        middle = command.centre + 0.5 * command.length * command.axis
        o = marker.pose.orientation
        o.x, o.y, o.z, o.w = _turning_z_onto(command.axis).tolist()
    else:
        marker.type = Marker.SPHERE
        marker.scale.x = marker.scale.y = marker.scale.z = diameter
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = middle.tolist()
    marker.color = ColorRGBA(r=PROBE_COLOUR[0], g=PROBE_COLOUR[1], b=PROBE_COLOUR[2], a=PROBE_COLOUR[3])
    if command.friction > 0.0:
        marker.text = f"{FRICTION_KEY}{command.friction!r}"
    nanoseconds = round(command.lifetime_s * 1e9)
    marker.lifetime.sec, marker.lifetime.nanosec = nanoseconds // 10**9, nanoseconds % 10**9
    return marker


def probe_from_marker(marker: Marker) -> ProbeCommand:
    """Decode one ``visualization_msgs/Marker`` into a :class:`~msgs_py.values.ProbeCommand`.

    Raises ``ValueError`` on another message type, an action other than ADD / DELETE /
    DELETEALL, a type other than SPHERE / CYLINDER, a diameter or shaft length that is not
    > 0, scale components that disagree, a zero quaternion, a malformed ``text`` or a
    friction coefficient below 0; ``codecs.NonFiniteError`` on NaN or inf.
    """
    if not isinstance(marker, Marker):
        raise ValueError(f"a probe must be a visualization_msgs/Marker, got {type(marker).__name__}")
    name = _check_id(marker.ns, marker.id)
    stamp, frame_id = marker.header.stamp, marker.header.frame_id
    if marker.action == Marker.DELETE:
        return ProbeCommand(PROBE_DELETE, marker.ns, marker.id, stamp=stamp, frame_id=frame_id)
    if marker.action == Marker.DELETEALL:
        return ProbeCommand(PROBE_DELETE_ALL, marker.ns, marker.id, stamp=stamp, frame_id=frame_id)
    if marker.action != Marker.ADD:
        raise ValueError(f"probe {name!r}: action {marker.action} is not ADD ({Marker.ADD}), "
                         f"DELETE ({Marker.DELETE}) or DELETEALL ({Marker.DELETEALL})")
    if marker.type not in _SHAPES:
        raise ValueError(f"probe {name!r}: type {marker.type} is not SPHERE ({Marker.SPHERE}) "
                         f"or CYLINDER ({Marker.CYLINDER})")
    p, o, s = marker.pose.position, marker.pose.orientation, marker.scale
    middle = _finite_vector((p.x, p.y, p.z), f"probe {name!r}: position")
    scale = _finite_vector((s.x, s.y, s.z), f"probe {name!r}: scale")
    if not all(math.isfinite(v) for v in (o.x, o.y, o.z, o.w)):
        raise NonFiniteError(f"probe {name!r}: the orientation contains NaN or inf")
    q = _unit_quaternion((o.x, o.y, o.z, o.w), f"probe {name!r}")
    diameter = _size(scale[0], f"probe {name!r}: diameter (scale.x)", positive=True)
    friction = _friction_from_text(marker.text, name)
    lifetime = marker.lifetime.sec + marker.lifetime.nanosec * 1e-9
    if lifetime < 0.0:
        raise ValueError(f"probe {name!r}: lifetime must be >= 0, got {lifetime:g} s")
    if marker.type == Marker.SPHERE:
        if not (_same(scale[1], diameter) and _same(scale[2], diameter)):
            raise ValueError(f"probe {name!r}: a SPHERE's scale must be (d, d, d), got {scale.tolist()}")
        return ProbeCommand(PROBE_ADD, marker.ns, marker.id, centre=middle, axis=np.array([0.0, 0.0, 1.0]),
                            radius=diameter / 2.0, friction=friction, lifetime_s=lifetime, stamp=stamp,
                            frame_id=frame_id)
    if not _same(scale[1], diameter):
        raise ValueError(f"probe {name!r}: a CYLINDER's scale.x and scale.y are its diameter and must agree, "
                         f"got {scale[0]:g} and {scale[1]:g}")
    length = _size(scale[2], f"probe {name!r}: shaft length (scale.z)", positive=True)
    axis = _z_axis(q)
    return ProbeCommand(PROBE_ADD, marker.ns, marker.id, centre=middle - 0.5 * length * axis, axis=axis,
                        radius=diameter / 2.0, length=length, friction=friction, lifetime_s=lifetime,
                        stamp=stamp, frame_id=frame_id)


def probes_to_msg(commands: Iterable[ProbeCommand]) -> MarkerArray:
    """Encode probe commands as one ``MarkerArray`` (in order)."""
    return MarkerArray(markers=[probe_to_marker(command) for command in commands])


def probes_from_msg(msg: MarkerArray) -> list[ProbeCommand]:
    """Decode a whole ``MarkerArray``; ``ValueError`` naming the first bad marker (a node that
    keeps the good ones decodes each with :func:`probe_from_marker`)."""
    if not isinstance(msg, MarkerArray):
        raise ValueError(f"probes must be a visualization_msgs/MarkerArray, got {type(msg).__name__}")
    commands = []
    for index, marker in enumerate(msg.markers):
        try:
            commands.append(probe_from_marker(marker))
        except ValueError as error:
            raise type(error)(f"markers[{index}]: {error}") from None
    return commands


# --------------------------------------------------------------------------- forces


def probe_force_frame(probe: str, frame_id: str = DEFAULT_FRAME_ID) -> str:
    """The ``frame_id`` of a probe's force: ``"<frame_id>/probe/<probe id>"``."""
    if not isinstance(probe, str) or not probe:
        raise ValueError("probe id must be a non-empty string")
    return f"{frame_id}{_FORCE_FRAME}{probe}"


def probe_id_from_force_frame(frame: str, frame_id: str = DEFAULT_FRAME_ID) -> str:
    """The probe id a force's ``frame_id`` names (the inverse of :func:`probe_force_frame`)."""
    prefix = f"{frame_id}{_FORCE_FRAME}"
    if not frame.startswith(prefix) or len(frame) == len(prefix):
        raise ValueError(f"probe force: frame_id {frame[:80]!r} is not {prefix!r} + a probe id")
    return frame[len(prefix):]


def probe_force_to_msg(probe: str, force: Any, *, stamp: Time | None = None,
                       frame_id: str = DEFAULT_FRAME_ID) -> WrenchStamped:
    """Encode the force (N, (3,), model frame) probe ``probe`` applies to the heart."""
    return wrench_to_msg(force, stamp=stamp, frame_id=probe_force_frame(probe, frame_id))


def probe_force_from_msg(msg: WrenchStamped, *, frame_id: str = DEFAULT_FRAME_ID) -> tuple[str, np.ndarray]:
    """Decode a probe's force: ``(probe id, force (3,) float64 N)``; ``ValueError`` on another
    frame, NaN or inf."""
    force, _ = wrench_from_msg(msg)
    return probe_id_from_force_frame(msg.header.frame_id, frame_id), force
