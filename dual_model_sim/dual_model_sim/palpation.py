"""Palpation maps: a raster of probe presses over a model's surface, one stiffness per point.

A *press* is what a clinician's fingertip or a robot's probe does to find a lump: a rigid
sphere (:meth:`Simulation.probe_begin`) starts just outside the surface, moves ``depth``
inward along the surface's normal, the tissue settles, and the force the probe applies
along the press divided by the depth is the point's stiffness, N/m.  The probe is ended and
the simulation restored to its state before the press (:meth:`Simulation.snapshot` /
:meth:`~Simulation.restore`), so every press of a map starts from the same state and no
press feels the one before it.

The depth counts from first touch on the surface the probe meets (the skinned reduced mesh,
its vertices: the contact acts on them): the sphere's start is moved along the press until
the first vertex lies on it, as ``tests/fem_contact.touching_centre`` does for the finite
elements, so both depths mean the same.  The press direction is the surface's inward normal
*at the probe's scale* (the area-weighted normal of the faces within ``radius``): one
facet's normal turns with the mesh's steps, the fingertip does not.

A map (:func:`stiffness_map`) presses a list of points; :func:`surface_raster` makes that
list as a grid over a patch of surface, and :func:`boundary_particles` holds a piece of
tissue where it was cut out of a body.  :func:`vertex_values` spreads the map's values over
the mesh (surface colour).  No ROS; numpy and the solver.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from msgs_py.model_file import DualModel

from .params import SolverParams
from .skinning import Skinner
from .solver import Simulation

__all__ = ["CSV_COLUMNS", "Press", "StiffnessMap", "boundary_particles", "press", "press_normals", "stiffness_map",
           "surface_raster", "touching_centre", "vertex_values"]

#: The probe starts this many radii outside its first touch (it then moves in at the ramp's pace).
START_CLEARANCE = 0.1
#: Frames of the ramp from the start to full depth (1/3 s at 60 Hz: slow against the
#: probe's speed bound, ``contact.MAX_STEP_FRACTION`` radii per sub-step).
RAMP_FRAMES = 20
#: Frames between two readings of the settling force.
CHECK_EVERY = 25
#: Velocity damping of the default parameters, 1/s.  A press is quasi-static: damping changes
#: how fast it settles, not where (one press on the phantom's wall, 2 100 particles: 79.19 /
#: 79.18 / 79.16 N/m at 3 / 10 / 30 1/s, settled in 175 / 125 / 75 frames).
PRESS_DAMPING = 30.0
#: The probe id a press uses.
PROBE_ID = "palpation"

CSV_COLUMNS = ("index", "x_mm", "y_mm", "z_mm", "nx", "ny", "nz", "stiffness_n_per_m", "force_n",
               "fx_n", "fy_n", "fz_n", "radius_mm", "depth_mm", "frames", "settled")


@dataclass(frozen=True)
class Press:
    """One press (:func:`press`).

    Attributes
    ----------
    point : (3,) float64
        The surface point pressed, metres, model frame.
    normal : (3,) float64
        The press direction, unit, into the tissue.
    stiffness : float
        ``force . normal / depth``, N/m, at the last reading.
    force : (3,) float64
        The force the probe applies to the tissue at the last reading, newtons.
    frames : int
        Frames stepped (ramp and settling).
    settled : bool
        Two readings ``CHECK_EVERY`` frames apart agreed within ``rtol``.
    """

    point: np.ndarray
    normal: np.ndarray
    stiffness: float
    force: np.ndarray
    frames: int
    settled: bool


@dataclass(frozen=True)
class StiffnessMap:
    """A raster of presses (:func:`stiffness_map`).

    Attributes
    ----------
    points : (n, 3) float64
        Surface points pressed, metres, model frame.
    normals : (n, 3) float64
        Press directions, unit, inward.
    stiffness : (n,) float64
        N/m per point.
    forces : (n, 3) float64
        Newtons on the tissue, per point.
    frames : (n,) int64
    settled : (n,) bool
    radius, depth : float
        The probe's radius and the press depth, metres.
    seconds : float
        Wall time of the presses (the model's preparation and the pins excluded).
    """

    points: np.ndarray
    normals: np.ndarray
    stiffness: np.ndarray
    forces: np.ndarray
    frames: np.ndarray
    settled: np.ndarray
    radius: float
    depth: float
    seconds: float

    def __len__(self) -> int:
        return len(self.stiffness)

    @property
    def peak(self) -> int:
        """Index of the stiffest point."""
        return int(np.argmax(self.stiffness))

    @property
    def median(self) -> float:
        """Median stiffness, N/m."""
        return float(np.median(self.stiffness))

    @property
    def contrast(self) -> float:
        """Peak stiffness over the median: how much a lump stands out (1: a uniform map)."""
        return float(self.stiffness[self.peak] / self.median)

    def rows(self) -> list[dict]:
        """One dict per press, keyed by :data:`CSV_COLUMNS` (millimetres, newtons)."""
        rows = []
        for i in range(len(self)):
            p, n, f = self.points[i] * 1e3, self.normals[i], self.forces[i]
            rows.append({"index": i, "x_mm": p[0], "y_mm": p[1], "z_mm": p[2], "nx": n[0], "ny": n[1],
                         "nz": n[2], "stiffness_n_per_m": self.stiffness[i], "force_n": float(f @ n),
                         "fx_n": f[0], "fy_n": f[1], "fz_n": f[2], "radius_mm": self.radius * 1e3,
                         "depth_mm": self.depth * 1e3, "frames": int(self.frames[i]),
                         "settled": int(bool(self.settled[i]))})
        return rows

    def write_csv(self, path: str | os.PathLike) -> Path:
        """Write the table (:data:`CSV_COLUMNS`, one row per press) to ``path``; returns it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.DictWriter(handle, fieldnames=CSV_COLUMNS)
            writer.writeheader()
            for row in self.rows():
                writer.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
        return path


# ---------------------------------------------------------------------- validation


def _positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value}")
    return value


def _points(name: str, value) -> np.ndarray:
    points = np.asarray(value, dtype=np.float64)
    if points.ndim == 1 and points.shape == (3,):
        points = points[None]
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (n, 3), got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{name} contain NaN or inf")
    return np.ascontiguousarray(points)


def _unit_rows(name: str, value, n: int) -> np.ndarray:
    vectors = _points(name, value)
    if vectors.shape[0] != n:
        raise ValueError(f"{name}: {vectors.shape[0]} rows for {n} points")
    norm = np.linalg.norm(vectors, axis=1)
    if np.any(norm < 1e-12):
        raise ValueError(f"{name} contain a zero vector")
    return vectors / norm[:, None]


# ---------------------------------------------------------------------- geometry


def _face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, 3) centroids, (F, 3) unit outward normals, (F,) areas."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    twice = np.linalg.norm(cross, axis=1)
    return (a + b + c) / 3.0, cross / np.maximum(twice, 1e-300)[:, None], 0.5 * twice


def press_normals(vertices, faces, points, scale: float) -> np.ndarray:
    """(n, 3) inward unit normals at ``points``: minus the area-weighted normal of the faces
    whose centroid lies within ``scale`` (the nearest face's alone where none does).

    ``vertices`` (V, 3) float and ``faces`` (F, 3) int (counter-clockwise from outside) are a
    triangle mesh, ``points`` (n, 3) float on it, metres; ``scale`` > 0, metres (the probe's radius).
    """
    vertices = _points("vertices", vertices)
    faces = np.asarray(faces, dtype=np.int64)
    points = _points("points", points)
    scale = _positive("scale", scale)
    centroid, normal, area = _face_geometry(vertices, faces)
    out = np.empty_like(points)
    for i, p in enumerate(points):
        distance = np.linalg.norm(centroid - p, axis=1)
        near = distance <= scale
        if not near.any():
            near = distance == distance.min()
        total = (normal[near] * area[near, None]).sum(axis=0)
        out[i] = -total / np.linalg.norm(total)
    return out


def _first_hits(origins: np.ndarray, direction: np.ndarray, vertices: np.ndarray, faces: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Where each ray ``origin + t direction`` (t > 0) first enters the surface through a face
    that faces it (Möller–Trumbore): (n,) distance t (inf on a miss) and (n,) face (-1)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    facing = np.cross(e1, e2) @ direction < 0.0
    a, e1, e2 = a[facing], e1[facing], e2[facing]
    index = np.flatnonzero(facing)
    pvec = np.cross(direction, e2)
    det = np.einsum("fi,fi->f", e1, pvec)
    ok = np.abs(det) > 1e-30
    a, e1, e2, pvec, det, index = a[ok], e1[ok], e2[ok], pvec[ok], det[ok], index[ok]
    inv = 1.0 / det
    best = np.full(len(origins), np.inf)
    face = np.full(len(origins), -1, dtype=np.int64)
    for i, o in enumerate(origins):
        s = o - a
        u = np.einsum("fi,fi->f", s, pvec) * inv
        q = np.cross(s, e1)
        v = (q @ direction) * inv
        t = np.einsum("fi,fi->f", e2, q) * inv
        hit = (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 0.0)
        if hit.any():
            k = np.flatnonzero(hit)[np.argmin(t[hit])]
            best[i], face[i] = t[k], index[k]
    return best, face


def _basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to the unit ``direction``."""
    e = np.eye(3)[int(np.argmin(np.abs(direction)))]
    u = e - (e @ direction) * direction
    u /= np.linalg.norm(u)
    return u, np.cross(direction, u)


def surface_raster(model: DualModel, centre, direction, *, half_width: float, pitch: float,
                   labels: Sequence[int] | None = None) -> np.ndarray:
    """A grid of surface points: where rays along ``direction`` first meet the model's surface.

    The grid lies in the plane through ``centre`` normal to ``direction``, ``pitch`` apart
    out to ``half_width`` along two axes of that plane (a square of ``(2 k + 1)²`` points,
    ``k = floor(half_width / pitch)``); from far outside, each point's ray along
    ``direction`` is followed to the first rest-mesh face it enters.

    Parameters
    ----------
    model : DualModel
        Its rest ``vertices`` / ``faces`` (and ``vertex_label`` with ``labels``).
    centre : (3,) float
        The grid's centre, metres, model frame (on or off the surface).
    direction : (3,) float
        Into the tissue (normalised here): e.g. minus the wall's outward normal.
    half_width, pitch : float
        Metres, > 0.
    labels : sequence of int, optional
        Keep the hits whose face's three vertices all carry one of these structure labels
        (the model's ``vertex_label``); default every hit.

    Returns
    -------
    (n, 3) float64
        Surface points, metres, grid order (the second axis fastest); rays that miss, or
        hit another structure, are left out.

    ``ValueError`` for bad values, for ``labels`` on a model without labels, and when no
    point is left (an empty region).
    """
    centre = _points("centre", centre)
    if centre.shape[0] != 1:
        raise ValueError(f"centre must be 3 numbers, got shape {centre.shape}")
    direction = _unit_rows("direction", direction, 1)[0]
    half_width = _positive("half_width", half_width)
    pitch = _positive("pitch", pitch)
    vertices = np.asarray(model.vertices, dtype=np.float64)
    faces = np.asarray(model.faces, dtype=np.int64)
    if faces.size == 0:
        raise ValueError("the model has no surface mesh to press")
    k = int(math.floor(half_width / pitch + 1e-9))
    steps = np.arange(-k, k + 1) * pitch
    u, v = _basis(direction)
    grid = centre[0] + steps[:, None, None] * u + steps[None, :, None] * v
    reach = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    origins = grid.reshape(-1, 3) - (reach + float(np.linalg.norm(centre[0] - vertices.mean(axis=0)))) * direction
    t, face = _first_hits(origins, direction, vertices, faces)
    keep = face >= 0
    if labels is not None:
        if model.vertex_label is None:
            raise ValueError("labels given but the model has no structure labels")
        wanted = np.asarray(list(labels), dtype=np.int64)
        if wanted.size == 0:
            raise ValueError("labels must name at least one structure")
        on = np.isin(model.vertex_label, wanted)
        keep &= np.where(face >= 0, on[faces[np.maximum(face, 0)]].all(axis=1), False)
    if not keep.any():
        raise ValueError("the region is empty: no ray from the grid meets the surface"
                         + ("" if labels is None else f" on labels {list(labels)}"))
    return origins[keep] + t[keep, None] * direction


def boundary_particles(model: DualModel, axes: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """Particles with a voxel on the voxel grid's first or last slice along any of ``axes``.

    A piece cut out of a larger body by a box is held where the box cut it (the faces normal
    to the wall, not the wall's own surfaces): pass the axes whose box faces cut tissue.

    Returns
    -------
    (k,) int64, sorted model particle indices.
    """
    voxels = np.asarray(model.voxels, dtype=np.int64)
    shape = np.asarray(model.shape, dtype=np.int64)
    on = np.zeros(len(voxels), dtype=bool)
    for a in axes:
        if a not in (0, 1, 2):
            raise ValueError(f"axes must be among 0, 1, 2, got {a!r}")
        on |= (voxels[:, a] == 0) | (voxels[:, a] == shape[a] - 1)
    return np.unique(np.asarray(model.voxel_particle)[on]).astype(np.int64)


# ---------------------------------------------------------------------- pressing


def touching_centre(vertices, faces, point, normal, radius: float) -> np.ndarray:
    """Centre of the sphere of ``radius`` that, moved along ``normal`` towards ``point``, first
    touches the triangle mesh (``vertices`` (V, 3), ``faces`` (F, 3)): a face, an edge or a
    vertex.  Metres; ``normal`` is normalised here.  ``ValueError`` when it meets nothing.

    The sphere comes from ``3 radius`` outside ``point``; the first contact is the least
    travel over the triangles near the press axis of (face) the centre at ``radius`` from
    the face's plane with its foot inside the triangle, (edge) the centre at ``radius``
    from the edge's line with its foot on the edge, (vertex) the centre at ``radius`` from
    the vertex.
    """
    vertices = _points("vertices", vertices)
    faces = np.asarray(faces, dtype=np.int64)
    point = _points("point", point)[0]
    normal = _unit_rows("normal", normal, 1)[0]
    radius = _positive("radius", radius)
    start = point - 3.0 * radius * normal
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    reach = radius + np.maximum(np.linalg.norm(b - a, axis=1), np.linalg.norm(c - a, axis=1))
    w = a - start
    lateral = np.linalg.norm(w - np.outer(w @ normal, normal), axis=1)
    near = lateral <= reach
    if not near.any():
        raise ValueError(f"no surface lies within the probe's radius ({radius:g} m) of the press axis "
                         f"through {point.tolist()}: nothing to press")
    a, b, c = a[near], b[near], c[near]
    best = np.inf
    # vertices
    corners = np.unique(np.concatenate([a, b, c]), axis=0) - start
    along = corners @ normal
    side2 = np.einsum("ij,ij->i", corners, corners) - along**2
    ok = side2 <= radius**2
    t = along[ok] - np.sqrt(radius**2 - side2[ok])
    if (t >= 0.0).any():
        best = min(best, float(np.min(t[t >= 0.0])))
    # edges: the centre's line meets the cylinder of ``radius`` around the edge
    for p0, p1 in ((a, b), (b, c), (c, a)):
        d = p1 - p0
        length = np.linalg.norm(d, axis=1)
        e = d / np.maximum(length, 1e-300)[:, None]
        w = start - p0
        n_perp = normal - (e @ normal)[:, None] * e
        w_perp = w - np.einsum("ij,ij->i", w, e)[:, None] * e
        qa = np.einsum("ij,ij->i", n_perp, n_perp)
        qb = 2.0 * np.einsum("ij,ij->i", w_perp, n_perp)
        qc = np.einsum("ij,ij->i", w_perp, w_perp) - radius**2
        disc = qb**2 - 4.0 * qa * qc
        ok = (qa > 1e-24) & (disc >= 0.0)
        t = np.full(len(qa), np.inf)
        t[ok] = (-qb[ok] - np.sqrt(disc[ok])) / (2.0 * qa[ok])  # entering the cylinder
        foot = np.full(len(qa), -1.0)
        foot[ok] = np.einsum("ij,ij->i", w[ok] + t[ok, None] * normal, e[ok])
        ok &= (t >= 0.0) & (foot >= 0.0) & (foot <= length)
        if ok.any():
            best = min(best, float(np.min(t[ok])))
    # faces: the centre at ``radius`` in front of the plane, its foot inside the triangle
    m = np.cross(b - a, c - a)
    m /= np.maximum(np.linalg.norm(m, axis=1), 1e-300)[:, None]
    m *= np.where(m @ normal > 0.0, -1.0, 1.0)[:, None]  # towards the coming sphere
    approach = -(m @ normal)
    ok = approach > 1e-12
    t = np.full(len(a), np.inf)
    t[ok] = (np.einsum("ij,ij->i", start - a[ok], m[ok]) - radius) / approach[ok]
    ok &= t >= 0.0
    ok[ok] = _inside_triangle(start + t[ok, None] * normal - radius * m[ok], a[ok], b[ok], c[ok])
    if ok.any():
        best = min(best, float(np.min(t[ok])))
    if not np.isfinite(best):
        raise ValueError(f"the probe (radius {radius:g} m) meets no surface along the press through "
                         f"{point.tolist()}: nothing to press")
    return start + best * normal


def _inside_triangle(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n,) bool: ``p`` (on the triangles' planes) lies within triangle (a, b, c), row by row."""
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    denom = d00 * d11 - d01**2
    safe = np.where(np.abs(denom) > 1e-300, denom, 1.0)
    v = (d11 * d20 - d01 * d21) / safe
    w = (d00 * d21 - d01 * d20) / safe
    return (np.abs(denom) > 1e-300) & (v >= -1e-12) & (w >= -1e-12) & (v + w <= 1.0 + 1e-12)


def press(sim: Simulation, point, normal, *, radius: float = 3e-3, depth: float = 1e-3,
          rtol: float = 1e-3, max_frames: int = 3000, surface: np.ndarray | None = None) -> Press:
    """Press ``sim``'s surface at ``point`` along ``normal`` and restore ``sim`` afterwards.

    Parameters
    ----------
    sim : Simulation
        Pressed from its current state (pins and touches as they are); on return (or an
        exception) it is back in that state, bitwise.
    point : (3,) float
        A surface point, metres, model frame.
    normal : (3,) float
        The press direction, into the tissue (normalised here).
    radius, depth : float
        The probe sphere's radius and how far it moves in from first touch, metres, > 0.
    rtol : float
        Settled when two readings ``CHECK_EVERY`` frames apart differ by at most this
        fraction.
    max_frames : int
        Give up settling after this many frames (``settled`` False).
    surface : (V, 3) float, optional
        The skinned vertices of ``sim``'s current state (computed when not given; a map
        passes them once).

    Returns
    -------
    Press

    ``ValueError`` for bad values or when nothing lies under the probe; ``RuntimeError``
    when a step diverges.
    """
    point = _points("point", point)[0]
    normal = _unit_rows("normal", normal, 1)[0]
    radius = _positive("radius", radius)
    depth = _positive("depth", depth)
    rtol = _positive("rtol", rtol)
    if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < RAMP_FRAMES:
        raise ValueError(f"max_frames must be an integer >= {RAMP_FRAMES}, got {max_frames!r}")
    if surface is None:
        surface = Skinner(sim.model).skin(sim.positions, sim.orientations)[0]
    touch = touching_centre(np.asarray(surface, dtype=np.float64), np.asarray(sim.model.faces, dtype=np.int64),
                             point, normal, radius)
    start = touch - START_CLEARANCE * radius * normal
    travel = depth + START_CLEARANCE * radius
    before = sim.snapshot()
    try:
        sim.probe_begin(PROBE_ID, start, radius)
        previous = None
        stiffness, settled, frame = 0.0, False, 0
        for frame in range(1, int(max_frames) + 1):
            sim.probe_move(PROBE_ID, start + min(1.0, frame / RAMP_FRAMES) * travel * normal)
            report = sim.step()
            if report.diverged:
                raise RuntimeError(f"the press at {point.tolist()} diverged at frame {frame}: {report.message}")
            if frame >= RAMP_FRAMES and frame % CHECK_EVERY == 0:
                stiffness = float(sim.probe_force(PROBE_ID) @ normal) / depth
                if previous is not None and abs(stiffness - previous) <= rtol * abs(stiffness):
                    settled = True
                    break
                previous = stiffness
        force = sim.probe_force(PROBE_ID)
        stiffness = float(force @ normal) / depth
    finally:
        sim.restore(before)
    return Press(point=point, normal=normal, stiffness=stiffness, force=force, frames=frame, settled=settled)


def stiffness_map(model: DualModel, points, *, normals=None, radius: float = 3e-3, depth: float = 1e-3,
                  params: SolverParams | None = None, pins=None, rtol: float = 1e-3, max_frames: int = 3000,
                  progress: Callable[[int, int, Press], None] | None = None) -> StiffnessMap:
    """Press ``model`` at each of ``points``, one press at a time from the same held state.

    Parameters
    ----------
    model : DualModel
    points : (n, 3) float
        Surface points, metres, model frame (e.g. :func:`surface_raster`); n >= 1.
    normals : (n, 3) float, optional
        Press directions into the tissue; default the inward normal at the probe's scale
        ``radius`` on the rest mesh (see the module docstring).
    radius, depth : float
        Probe sphere radius and press depth, metres, > 0 (see :func:`press`).
    params : SolverParams, optional
        The solver's parameters (the material table included: a lump's stiffer material is
        what the map finds); default ``SolverParams(damping=PRESS_DAMPING)``.
    pins : (k,) int, optional
        Model particles held at their rest positions for every press (where the body is cut
        or held: :func:`boundary_particles`); without pins the probe pushes the body away.
    rtol, max_frames :
        Settling, per press (:func:`press`).
    progress : callable, optional
        ``progress(i, n, press)`` after each press.

    Returns
    -------
    StiffnessMap

    ``ValueError`` for bad values (an empty list of points among them), ``RuntimeError``
    when a press diverges.
    """
    radius = _positive("radius", radius)
    depth = _positive("depth", depth)
    points = _points("points", points)
    if points.shape[0] == 0:
        raise ValueError("no points to press (an empty region)")
    vertices = np.asarray(model.vertices, dtype=np.float64)
    faces = np.asarray(model.faces, dtype=np.int64)
    if faces.size == 0:
        raise ValueError("the model has no surface mesh to press")
    normals = (press_normals(vertices, faces, points, radius) if normals is None
               else _unit_rows("normals", normals, points.shape[0]))
    n_particles = int(np.asarray(model.particles).shape[0])
    pins = np.zeros(0, dtype=np.int64) if pins is None else np.asarray(pins)
    if pins.ndim != 1 or (pins.size and not np.issubdtype(pins.dtype, np.integer)):
        raise ValueError(f"pins must be a 1-D array of particle indices, got {pins.dtype} {pins.shape}")
    if pins.size and (pins.min() < 0 or pins.max() >= n_particles):
        raise ValueError(f"pins name particles outside 0..{n_particles - 1}")
    params = SolverParams(damping=PRESS_DAMPING) if params is None else params
    sim = Simulation(model, params.replace(touch_particles=1, touch_radius=0.0))
    rest = np.asarray(model.particles, dtype=np.float64)
    for j in np.unique(pins):
        sim.touch_begin(f"pin{j}", rest[j])  # one particle, the nearest: j itself
        sim.pin(f"pin{j}")
        sim.touch_end(f"pin{j}")
    sim.set_params(params)
    surface = Skinner(model).skin(sim.positions, sim.orientations)[0]
    presses = []
    start = time.perf_counter()
    for i, (p, n) in enumerate(zip(points, normals)):
        presses.append(press(sim, p, n, radius=radius, depth=depth, rtol=rtol, max_frames=max_frames,
                             surface=surface))
        if progress is not None:
            progress(i, len(points), presses[-1])
    return StiffnessMap(points=points, normals=normals, stiffness=np.array([p.stiffness for p in presses]),
                        forces=np.array([p.force for p in presses]),
                        frames=np.array([p.frames for p in presses], dtype=np.int64),
                        settled=np.array([p.settled for p in presses]), radius=radius, depth=depth,
                        seconds=time.perf_counter() - start)


def vertex_values(vertices, points, values, *, reach: float) -> np.ndarray:
    """Spread per-point ``values`` over mesh ``vertices`` (a map shown as surface colour).

    Each vertex takes the Gaussian-weighted mean of the values at the points within
    ``reach`` of it (the Gaussian's sigma is ``reach / 2``), NaN where none is.

    Parameters
    ----------
    vertices : (V, 3) float
    points : (n, 3) float
    values : (n,) float
    reach : float
        Metres, > 0 (e.g. the raster's pitch times 1.5).

    Returns
    -------
    (V,) float64
    """
    vertices = _points("vertices", vertices)
    points = _points("points", points)
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (points.shape[0],):
        raise ValueError(f"values must be ({points.shape[0]},), got {values.shape}")
    reach = _positive("reach", reach)
    distance2 = ((vertices[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    weight = np.where(distance2 <= reach**2, np.exp(-distance2 / (2 * (reach / 2) ** 2)), 0.0)
    total = weight.sum(axis=1)
    out = np.full(len(vertices), np.nan)
    has = total > 0
    out[has] = (weight[has] @ values) / total[has]
    return out
