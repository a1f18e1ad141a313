"""The virtual particles' state: touches and pins (:class:`TouchState`).

Plain data, no solver: the solver, the session and the snapshots all speak it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ProbeState", "TouchState"]


@dataclass
class TouchState:
    """A virtual particle: a touch (finger down) and/or a pin.

    Attributes
    ----------
    touch_id : str
    particles : (k,) int32
        Model particles it is tied to: the k nearest to the touched point (nearest
        first), or with ``touch_radius`` > 0 every particle with voxels within it.
    offsets : (k, 3) float64
        The linked point in each particle's rest frame: link l pulls
        ``x_j + R_j offsets[l]`` to ``target + goals[l]``.
    anchor_rest : (3,) float64
        The touched point in the rest configuration (mean of ``x̄_j + offsets - goals``),
        metres.
    target : (3,) float64
        Where the virtual particle is now, metres, model frame.
    active : bool
        The finger is down (begun and not ended).
    pinned : bool
        Pinned: the virtual particle stays after the touch ends.
    goals : (k, 3) float64
        Each link's goal relative to ``target``, metres, model frame: zeros for a grab of
        the k nearest particles (every link holds the touched point itself); for a
        radius grab, where the centre of the particle's grabbed voxels was relative to
        the touched point, so the grabbed patch translates with the virtual particle.
    shares : (k,) float64
        Each link's stiffness relative to a full link: 1, or for a radius grab the
        fraction of the particle's voxels inside the radius.
    """

    touch_id: str
    particles: np.ndarray
    offsets: np.ndarray
    anchor_rest: np.ndarray
    target: np.ndarray
    active: bool = True
    pinned: bool = False
    goals: np.ndarray | None = None  # None: zeros
    shares: np.ndarray | None = None  # None: ones

    def __post_init__(self) -> None:
        k = len(self.particles)
        self.goals = np.zeros((k, 3)) if self.goals is None else np.asarray(self.goals, dtype=np.float64)
        self.shares = np.ones(k) if self.shares is None else np.asarray(self.shares, dtype=np.float64)
        if self.goals.shape != (k, 3) or self.shares.shape != (k,):
            raise ValueError(f"touch {self.touch_id!r}: goals must be ({k}, 3) and shares ({k},), "
                             f"got {self.goals.shape} and {self.shares.shape}")


@dataclass
class ProbeState:
    """A probe: a rigid sphere (``length`` 0) or capsule pressing the deformed surface.

    Attributes
    ----------
    probe_id : str
    radius : float
        m, > 0.
    length : float
        m, >= 0: the capsule's shaft (the segment from ``centre`` along ``axis``); 0 is a sphere.
    friction : float
        Coulomb coefficient μ >= 0 (0: frictionless).
    centre, axis : (3,) float64
        The commanded pose: the tip's centre (m, model frame) and the unit shaft direction.
    current, current_axis : (3,) float64
        The pose the contact acts at now: it follows the commanded one at the probe's speed
        limit (``SolverParams.probe_max_speed``), so a fast move cannot jump a wall.
    current_radius : float
        m: the radius the contact acts with now; a probe that begins overlapping the
        surface starts at its clearance and grows to ``radius`` at the speed limit.
    local_depth : float
        m: how far the surface under the probe gives beyond what the particles show (the
        sub-particle compliance of :mod:`dual_model_sim.contact`); the contact acts with the
        radius ``current_radius - local_depth`` on the skinned surface.
    stick_vertex : (k,) int64
        Friction only: the surface vertices sticking to the probe.
    stick_point : (k, 3) float64
        Where each sticks, in the probe's frame (relative to ``current``), m.
    """

    probe_id: str
    radius: float
    length: float
    friction: float
    centre: np.ndarray
    axis: np.ndarray
    current: np.ndarray
    current_axis: np.ndarray
    current_radius: float
    local_depth: float = 0.0
    stick_vertex: np.ndarray | None = None
    stick_point: np.ndarray | None = None

    #: The ragged arrays of a snapshot: (name, width or None, dtype).
    ARRAYS = (("stick_vertex", None, np.int64), ("stick_point", 3, np.float64))
    _VECTORS = ("centre", "axis", "current", "current_axis")

    def __post_init__(self) -> None:
        for name in self._VECTORS:
            setattr(self, name, np.array(getattr(self, name), dtype=np.float64).reshape(3))
        self.stick_vertex = (np.zeros(0, dtype=np.int64) if self.stick_vertex is None
                             else np.asarray(self.stick_vertex, dtype=np.int64).reshape(-1))
        self.stick_point = (np.zeros((0, 3)) if self.stick_point is None
                            else np.asarray(self.stick_point, dtype=np.float64).reshape(-1, 3))
        if len(self.stick_vertex) != len(self.stick_point):
            raise ValueError(f"probe {self.probe_id!r}: {len(self.stick_vertex)} sticking vertices "
                             f"but {len(self.stick_point)} points")

    def to_json(self) -> dict:
        """The scalars and vectors as JSON-able values (floats round-trip exactly)."""
        out = {"probe_id": self.probe_id, "radius": self.radius, "length": self.length,
               "friction": self.friction, "current_radius": self.current_radius,
               "local_depth": self.local_depth}
        out.update({name: [float(c) for c in getattr(self, name)] for name in self._VECTORS})
        return out

    @classmethod
    def from_json(cls, item: dict, arrays: dict) -> "ProbeState":
        """The inverse of :meth:`to_json` with the ragged ``arrays`` (``ValueError`` if malformed)."""
        try:
            scalars = {name: float(item[name]) for name in ("radius", "length", "friction", "current_radius",
                                                         "local_depth")}
            vectors = {name: np.array(item[name], dtype=np.float64) for name in cls._VECTORS}
            probe_id = item["probe_id"]
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"snapshot probe is malformed: {error!r}") from None
        if not isinstance(probe_id, str) or not probe_id:
            raise ValueError("snapshot probe id must be a non-empty string")
        if any(v.shape != (3,) or not np.all(np.isfinite(v)) for v in vectors.values()):
            raise ValueError(f"snapshot probe {probe_id!r}: its vectors must be 3 finite numbers")
        return cls(probe_id=probe_id, **scalars, **vectors, **arrays)

    def copy(self) -> "ProbeState":
        return ProbeState(**{**self.to_json(), "stick_vertex": self.stick_vertex.copy(),
                             "stick_point": self.stick_point.copy()})
