"""The sim's anchors as the bridge shows them: where the body holds the heart.

The sim holds the heart where the body does (``dual_model_sim.anchors``): each anchor is a set
of particles kept at their rest positions, a pin nobody placed.  It publishes them latched on
``/palpate_sim/anchors`` (``msgs_py.anchors``: per model version, each anchor's id, held points
and why), and each anchor's reaction force as a pin's, on ``/palpate_sim/touch_force/<anchor
id>``.  The bridge node decodes the message; :class:`AnchorBook` keeps what it said:

- Only the anchors of the model the bridge shows are shown.  The latest message is kept
  whatever its version: the sim publishes once per model version, right after it takes the
  model, and on the bridge those anchors can arrive before the model they belong to (the CT
  heart's 60 MB model decodes for a while) -- they show once that model is in, and anchors of
  any other version never show.
- A message that contradicts itself (two anchors with one id, a point a kilometre off, more
  anchors or points than any heart has) is refused with the reason, and the anchors the book
  held stay.

The page draws the points as dots and shows the anchors' total reaction force (the magnitude of
their forces' sum: what holds the heart against the fingers) beside the touches' forces; Rerun
gets ``heart/anchors`` and an arrow at each anchor's centre.

With ``anchor: auto`` the sim also holds the heart by its pericardium (springs over the surface,
touch id ``pericardium``, ``msgs_py.values.PERICARDIUM_ID``), whose reaction force it publishes
beside the anchors' on ``/palpate_sim/touch_force/pericardium``.  The page shows it on a line of
its own (``pericardium_mN`` in the status, :func:`amend_with_pericardium`); Rerun plots it as
``forces/pericardium`` beside ``forces/anchor<n>`` (no arrow: it has no one point).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from msgs_py.anchors import AnchorMarker
from msgs_py.values import PERICARDIUM_ID, is_anchor_id

__all__ = ["MAX_ANCHORS", "MAX_ANCHOR_POINTS", "MAX_COORDINATE_M", "Anchor", "AnchorBook", "amend_with_pericardium"]

#: More anchors than this in one message is refused (the sim's rules find a handful).
MAX_ANCHORS = 64
#: More held points than this, all anchors together, is refused (a model has ~2 000 particles).
MAX_ANCHOR_POINTS = 65536
#: A point farther than this from the model frame's origin is refused [m].
MAX_COORDINATE_M = 1000.0


@dataclass(frozen=True)
class Anchor:
    """One anchor of the current model.

    Attributes
    ----------
    anchor_id : str
        ``anchor<n>``: the touch id its reaction force is published under.
    points : (n, 3) float64
        The held points (the anchored particles' rest positions), metres, model frame.
    why : str
        The sim's reason (``cut end, image border +z``).
    """

    anchor_id: str
    points: np.ndarray
    why: str

    @property
    def centre(self) -> np.ndarray:
        """(3,) the mean of the held points: where Rerun draws the anchor's force."""
        return self.points.mean(axis=0)


class AnchorBook:
    """The latest anchors message and the model version it belongs to (see the module docstring)."""

    def __init__(self) -> None:
        self.version: int | None = None
        self._anchors: tuple[Anchor, ...] = ()

    def receive(self, version: int, anchors: Sequence[AnchorMarker]) -> None:
        """Keep model ``version``'s anchors (replacing what the book held).

        Raises
        ------
        ValueError
            Naming what is wrong; the book keeps what it held.
        """
        if isinstance(version, bool) or not isinstance(version, (int, np.integer)) or not 0 < version < 2**32:
            raise ValueError(f"anchors: model version {version!r} is not a uint32 > 0")
        if len(anchors) > MAX_ANCHORS:
            raise ValueError(f"anchors: {len(anchors)} anchors, at most {MAX_ANCHORS} are shown")
        kept, seen, total = [], set(), 0
        for marker in anchors:
            if not is_anchor_id(marker.anchor_id):
                raise ValueError(f"anchors: id {marker.anchor_id!r} is not 'anchor' + digits")
            if marker.anchor_id in seen:
                raise ValueError(f"anchors: {marker.anchor_id} appears twice")
            seen.add(marker.anchor_id)
            points = np.array(marker.points, dtype=np.float64)
            if points.ndim != 2 or points.shape[1] != 3 or not len(points):
                raise ValueError(f"anchors: {marker.anchor_id}'s points are {points.shape}, not (n > 0, 3)")
            if not np.isfinite(points).all():
                raise ValueError(f"anchors: {marker.anchor_id} has a non-finite point")
            if np.abs(points).max() > MAX_COORDINATE_M:
                raise ValueError(f"anchors: {marker.anchor_id} has a point {np.abs(points).max():.3g} m off "
                                 f"(more than {MAX_COORDINATE_M:g} m)")
            total += len(points)
            if total > MAX_ANCHOR_POINTS:
                raise ValueError(f"anchors: more than {MAX_ANCHOR_POINTS} points in all")
            points.flags.writeable = False
            kept.append(Anchor(marker.anchor_id, points, str(marker.why)))
        self.version = int(version)
        self._anchors = tuple(kept)

    def shown(self, model_version: int | None) -> tuple[Anchor, ...]:
        """The anchors to show with model ``model_version``: the book's if they are that
        model's, else none."""
        return self._anchors if model_version is not None and model_version == self.version else ()

    @staticmethod
    def total_force(anchors: Sequence[Anchor], forces: dict[str, np.ndarray]) -> np.ndarray | None:
        """(3,) N: the sum of ``anchors``' forces in ``forces`` (``{id: (3,) N}``), or None when
        none of them has one."""
        held = [np.asarray(forces[anchor.anchor_id], dtype=np.float64) for anchor in anchors
                if anchor.anchor_id in forces]
        return np.sum(held, axis=0) if held else None


def amend_with_pericardium(status: dict, forces: dict) -> dict:
    """``status`` (the page status ``BridgeCore.on_poses`` sends) with ``pericardium_mN``, the magnitude
    of the pericardium's recent reaction force in ``forces`` (``BridgeCore.forces()``: ``{id:
    (point, force N)}``) in mN, when the status carries the force readout (touches, or the
    anchors' force) and the sim reports one; else ``status`` as it is.

    Only with the readout: the bridge sends statuses while there are touches or anchor forces,
    and the one after the last of them clears the readout -- a pericardium line in that one
    would stay on the page.  The pericardium and the anchors come and go together
    (``anchor: auto``), so its line shows whenever theirs does.
    """
    entry = forces.get(PERICARDIUM_ID)
    if entry is None or not (status.get("touches") or "anchors_mN" in status):
        return status
    return {**status, "pericardium_mN": round(float(np.linalg.norm(entry[1])) * 1e3, 2)}
