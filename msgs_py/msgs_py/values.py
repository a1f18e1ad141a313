"""The values that cross the wire, each defined once: touch events, cut strokes and probe commands.

Plain numpy data, no ROS: the codecs (``msgs_py.codecs``) turn them into standard
messages and back; the builder, the sim and the bridge use them as they are.
Positions are metres in the model frame (``names.DEFAULT_FRAME_ID``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .names import DEFAULT_FRAME_ID

__all__ = ["BEGIN", "CLICK", "END", "KEEP_ALIVE", "MOVE", "PIN", "PROBE_ADD", "PROBE_DELETE", "PROBE_DELETE_ALL",
           "PROBE_KINDS", "TOUCH_KINDS", "UNPIN", "ProbeCommand", "Stroke", "TouchEvent", "load_stroke", "probe_id"]

BEGIN, MOVE, END, PIN, UNPIN, KEEP_ALIVE, CLICK = "begin", "move", "end", "pin", "unpin", "keep_alive", "click"
#: Touch kinds; ``keep_alive`` and ``click`` are what RViz also sends and carry no action.
TOUCH_KINDS = (BEGIN, MOVE, END, PIN, UNPIN, KEEP_ALIVE, CLICK)


@dataclass(frozen=True, eq=False)
class TouchEvent:
    """One touch event.

    Attributes
    ----------
    kind : str
        One of ``TOUCH_KINDS``.
    touch_id : str
        Names the touch (the interactive marker name); non-empty.
    point : (3,) float64 or None
        ``begin``: the touched point on the surface; ``move``: the new target;
        otherwise ``None``.  Metres.
    model_version : int or None
        The model version the touch refers to; ``None`` means "the current model".
    stamp : builtin_interfaces/Time or None
        The message's stamp, as received (``None`` for an event made here).
    """

    kind: str
    touch_id: str
    point: np.ndarray | None = None
    model_version: int | None = None
    stamp: Any = None
    frame_id: str = DEFAULT_FRAME_ID
    client_id: str = ""


PROBE_ADD, PROBE_DELETE, PROBE_DELETE_ALL = "add", "delete", "delete_all"
#: Probe command kinds: a marker's ADD (begin the probe, or move it), DELETE (end it), DELETEALL.
PROBE_KINDS = (PROBE_ADD, PROBE_DELETE, PROBE_DELETE_ALL)


def probe_id(ns: str, marker_id: int) -> str:
    """The id of the probe a marker names: ``"<ns>/<id>"`` (``"haptic0/0"``)."""
    return f"{ns}/{int(marker_id)}"


@dataclass(frozen=True, eq=False)
class ProbeCommand:
    """One probe marker, decoded: begin or move a probe (``add``), end it (``delete``), end many
    (``delete_all``).  ``msgs_py.probes`` checks and converts it; a probe is a rigid sphere
    (``length`` 0) or capsule that presses the deformed surface (``dual_model_sim.contact``).

    Attributes
    ----------
    kind : str
        One of ``PROBE_KINDS``.
    ns : str
        The marker's namespace; with ``marker_id`` it names the probe (:attr:`probe_id`).
        ``delete_all``: the namespace whose probes end (``""``: every probe).
    marker_id : int
        The marker's id (int32).
    centre : (3,) float64 or None
        ``add``: the tip's centre (a sphere's centre), metres, model frame.
    axis : (3,) float64 or None
        ``add``: the unit shaft direction, from the tip up the shaft (a sphere's is unused).
    radius : float
        ``add``: metres, > 0.
    length : float
        ``add``: the shaft's length, metres, >= 0 (0: a sphere).
    friction : float
        ``add``: Coulomb coefficient μ >= 0 (0: frictionless).
    lifetime_s : float
        ``add``: the probe ends this long after its last ``add`` arrived, seconds >= 0 (the
        marker's ``lifetime``, as RViz lets a marker go); 0: it stays until deleted.
    stamp : builtin_interfaces/Time or None
        The marker's stamp, as received.
    frame_id : str
        The frame the pose is given in.
    """

    kind: str
    ns: str = ""
    marker_id: int = 0
    centre: np.ndarray | None = None
    axis: np.ndarray | None = None
    radius: float = 0.0
    length: float = 0.0
    friction: float = 0.0
    lifetime_s: float = 0.0
    stamp: Any = None
    frame_id: str = DEFAULT_FRAME_ID

    @property
    def probe_id(self) -> str:
        return probe_id(self.ns, self.marker_id)

    @property
    def shape(self) -> tuple[float, float, float]:
        """``(radius, length, friction)``: what a probe keeps from its begin on."""
        return (self.radius, self.length, self.friction)


@dataclass(frozen=True, eq=False)
class Stroke:
    """A cut stroke on the non-deformed surface.

    Attributes
    ----------
    points : (S, 3) float64
        Stroke points, metres, model frame, ``S >= 1`` (a cut needs ``S >= 2``).
    directions : (S, 3) float64
        Unit ray directions from the eye through each point (into the model); given
        directions of any non-zero length are normalised.
    stamp : builtin_interfaces/Time or None
        The message's stamp, as received.
    frame_id : str
        The frame the points are given in.
    """

    points: np.ndarray
    directions: np.ndarray
    stamp: Any = None
    frame_id: str = DEFAULT_FRAME_ID

    def __post_init__(self) -> None:
        points = _as_points(self.points, "stroke points")
        directions = _as_points(self.directions, "stroke directions")
        if directions.shape != points.shape:
            raise ValueError(f"stroke: {points.shape[0]} points but {directions.shape[0]} directions")
        # Divide by the largest component first: no overflow in the norm of a huge direction.
        scale = np.max(np.abs(directions), axis=1, keepdims=True)
        if np.any(scale == 0.0):
            raise ValueError("stroke: a ray direction is zero (a point coincides with the eye?)")
        scaled = directions / scale
        norm = np.linalg.norm(scaled, axis=1, keepdims=True)
        if np.any(scale < 1e-12 / norm):
            raise ValueError("stroke: a ray direction is zero (a point coincides with the eye?)")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "directions", scaled / norm)

    @classmethod
    def from_eye(cls, points: Any, eye: Any) -> "Stroke":
        """A stroke whose rays all start at ``eye`` (3,) metres, model frame."""
        points = _as_points(points, "stroke points")
        eye = np.asarray(eye, dtype=np.float64).reshape(-1)
        if eye.shape != (3,) or not np.all(np.isfinite(eye)):
            raise ValueError(f"stroke: eye must be three finite numbers, got {eye.tolist()}")
        return cls(points=points, directions=points - eye)

    @property
    def length(self) -> float:
        """Length of the polyline through the points, metres."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def to_json(self) -> dict[str, list]:
        return {"points": self.points.tolist(), "directions": self.directions.tolist()}


def _as_points(values: Any, what: str) -> np.ndarray:
    try:
        array = np.array(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"stroke: {what} must be a list of [x, y, z] numbers") from None
    if array.size == 0:
        raise ValueError(f"stroke: {what} are empty; a stroke needs at least one point")
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"stroke: {what} must have shape (S, 3), got {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise ValueError(f"stroke: {what} contain NaN or inf (first at index {bad})")
    return array


def load_stroke(path: str | Path) -> Stroke:
    """Read a stroke from JSON or YAML.

    The file holds ``{"points": [[x, y, z], ...], "directions": [[dx, dy, dz], ...]}``
    or ``{"points": [...], "eye": [x, y, z]}`` (metres, model frame).

    Raises
    ------
    ValueError
        If the file is missing, unreadable, or the stroke is invalid.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"stroke: '{path}' does not exist or is not a regular file")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml  # optional: only YAML strokes need it

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as error:  # json and yaml raise several types
        raise ValueError(f"stroke: cannot parse '{path}': {error}") from None
    if not isinstance(data, dict) or "points" not in data:
        raise ValueError(f"stroke: '{path}' must hold a mapping with 'points' and 'directions' or 'eye'")
    if "directions" in data:
        return Stroke(points=data["points"], directions=data["directions"])
    if "eye" in data:
        return Stroke.from_eye(data["points"], data["eye"])
    raise ValueError(f"stroke: '{path}' has no 'directions' and no 'eye'")


#: Touch ids of the sim's anchors: ``anchor0``, ``anchor1``, ... (reserved: no user touch takes one).
ANCHOR_PREFIX = "anchor"
#: Touch id of the sim's pericardium (the surface's springs of ``anchor: auto``), reserved too.
PERICARDIUM_ID = "pericardium"


def is_anchor_id(touch_id: str) -> bool:
    """Whether ``touch_id`` is an anchor's (``anchor`` + digits)."""
    rest = touch_id[len(ANCHOR_PREFIX):] if touch_id.startswith(ANCHOR_PREFIX) else ""
    return rest.isascii() and rest.isdigit()


def is_reserved_id(touch_id: str) -> bool:
    """Whether ``touch_id`` is the sim's own (an anchor's or the pericardium's), not a user's."""
    return touch_id == PERICARDIUM_ID or is_anchor_id(touch_id)
