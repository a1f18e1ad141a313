"""Anchor codec: where the sim holds the heart, as a ``visualization_msgs/MarkerArray``.

The sim anchors the heart where the body holds it (``dual_model_sim.anchors``): each anchor is
a set of particles held at their rest positions, a pin the user did not place.  The sim
publishes them on ``/palpate_sim/anchors`` (latched, once per model version and whenever the
``anchor`` parameter changes), in markers RViz draws as they are:

- The first marker is ``DELETEALL`` (RViz drops the anchors of the last model).
- Then one ``SPHERE_LIST`` marker per anchor: ``ns`` = ``"anchors/<model version>"``, ``id`` =
  its index, ``points`` = the held points (the anchored particles' rest positions, metres,
  model frame; they stay there), ``scale`` x = y = z = the dots' drawn size, ``text`` =
  ``"<anchor id>: <why>"`` (``anchor0: cut end, image border +z``).  The anchor id is the touch
  id its reaction force is published under, as a pin's: ``/palpate_sim/touch_force/<anchor id>``.
- No anchor (``anchor: none`` or ``tether``, or a rule that found nothing): the DELETEALL alone,
  its ``ns`` still naming the model version.

``anchors_from_msg`` raises ``ValueError`` naming the problem (``codecs.NonFiniteError`` for
NaN or inf).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from .codecs import NonFiniteError
from .names import DEFAULT_FRAME_ID
from .values import ANCHOR_PREFIX, is_anchor_id

__all__ = ["ANCHOR_COLOUR", "ANCHOR_PREFIX", "AnchorMarker", "anchors_from_msg", "anchors_to_msg", "is_anchor_id"]

#: The markers' colour (r, g, b, a).
ANCHOR_COLOUR = (0.55, 0.6, 0.68, 1.0)
_NS = "anchors/"


@dataclass(frozen=True)
class AnchorMarker:
    """One anchor as the wire carries it."""

    anchor_id: str
    points: np.ndarray  # (n, 3) float64, metres, model frame
    why: str


def anchors_to_msg(version: int, anchors: Sequence[AnchorMarker], *, stamp: Time | None = None,
                   frame_id: str = DEFAULT_FRAME_ID, dot_size: float = 2e-3) -> MarkerArray:
    """The MarkerArray of model ``version``'s anchors (see the module's conventions)."""
    header = Header(frame_id=frame_id, stamp=stamp or Time())
    ns = f"{_NS}{int(version)}"
    markers = [Marker(header=header, ns=ns, id=0, action=Marker.DELETEALL)]
    for index, anchor in enumerate(anchors):
        points = np.asarray(anchor.points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or not len(points):
            raise ValueError(f"anchor {anchor.anchor_id!r}: points must be (n, 3) with n > 0, got {points.shape}")
        if not np.isfinite(points).all():
            raise NonFiniteError(f"anchor {anchor.anchor_id!r}: non-finite point")
        if not is_anchor_id(anchor.anchor_id):
            raise ValueError(f"anchor id {anchor.anchor_id!r} is not {ANCHOR_PREFIX!r} + digits")
        marker = Marker(header=header, ns=ns, id=index, type=Marker.SPHERE_LIST, action=Marker.ADD,
                        text=f"{anchor.anchor_id}: {anchor.why}", frame_locked=True)
        marker.pose.orientation.w = 1.0
        marker.scale.x = marker.scale.y = marker.scale.z = float(dot_size)
        marker.color = ColorRGBA(r=ANCHOR_COLOUR[0], g=ANCHOR_COLOUR[1], b=ANCHOR_COLOUR[2], a=ANCHOR_COLOUR[3])
        marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points]
        markers.append(marker)
    return MarkerArray(markers=markers)


def anchors_from_msg(msg: MarkerArray) -> tuple[int, list[AnchorMarker]]:
    """(model version, anchors) of an anchors MarkerArray; ValueError naming what is wrong."""
    markers = list(msg.markers)
    if not markers or markers[0].action != Marker.DELETEALL:
        raise ValueError("anchors: the first marker must be DELETEALL")
    version = _version(markers[0].ns)
    anchors = []
    for marker in markers[1:]:
        if _version(marker.ns) != version:
            raise ValueError(f"anchors: marker ns {marker.ns!r} is not model version {version}'s")
        if marker.type != Marker.SPHERE_LIST or marker.action != Marker.ADD:
            raise ValueError(f"anchors: marker {marker.id} is not an ADD of a SPHERE_LIST")
        anchor_id, sep, why = marker.text.partition(": ")
        if not sep or not is_anchor_id(anchor_id):
            raise ValueError(f"anchors: marker {marker.id} text {marker.text!r} is not '<anchor id>: <why>'")
        points = np.array([(p.x, p.y, p.z) for p in marker.points], dtype=np.float64).reshape(-1, 3)
        if not len(points):
            raise ValueError(f"anchors: {anchor_id} has no points")
        if not np.isfinite(points).all():
            raise NonFiniteError(f"anchors: {anchor_id} has a non-finite point")
        anchors.append(AnchorMarker(anchor_id=anchor_id, points=points, why=why))
    return version, anchors


def _version(ns: str) -> int:
    digits = ns[len(_NS):] if ns.startswith(_NS) else ""
    if not (digits.isascii() and digits.isdigit()):
        raise ValueError(f"anchors: marker ns {ns!r} is not 'anchors/<model version>'")
    return int(digits)
