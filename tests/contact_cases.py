"""The palpation cases that the simulation's probes and the benchmark share (issue 20, item 3).

A case is a body of voxels (a :class:`~dual_model_builder.volume.Volume` to build the dual model
from), what holds it, where it is pressed and which way, and the finite-element reference force of
a rigid frictionless sphere pressed there (``fem_contact.solve_contact``). Model frame, metres,
newtons. Pure numpy/scipy and the builder's loader; no ROS.

=============  ===========================================  ===========================================
               ``block()``                                  ``heart_wall()``
=============  ===========================================  ===========================================
body           40 x 40 x 20 mm, 1 mm voxels, occupying      MM-WHS CT 1002 label 205 (LV myocardium),
               [0, 40] x [0, 40] x [0, 20] mm                smoothed (2 mm Gaussian, level 0.5), on
                                                            the CT's 0.49 x 0.49 x 0.63 mm voxels
held           the bottom layer of voxels (FE: the nodes    the base: voxels within ``BASE_SLAB_M`` of
               of the bottom face clamped)                  the base-most voxel along the long axis
                                                            (FE: the nodes there), as bench/material.py
pressed at     the top face's centre, along -z              the LV free wall's epicardium mid-way from
                                                            base to apex, along the inward normal
FE mesh        a quarter of the block (it is symmetric),    a graded grid of the CT voxels: 1 mm cells
               0.5 mm cells within 8 mm of the press        within 10 mm of the press point, ~3 mm
               axis and the top, 1 mm elsewhere             elsewhere (majority of the CT voxels);
                                                            its surface nodes meet the sphere on the
                                                            smooth surface (``fem_contact_points``)
=============  ===========================================  ===========================================

Both FE models use selective reduced integration (``INTEGRATION``).

The sphere starts touching the FE surface (``fem_contact.touching_centre`` from ``press_point``
along ``press_direction``) and moves ``depth`` along ``press_direction``; a simulated probe
should do the same on its own surface, so that both depths count from first touch.

Data: the heart reads ``$PALPATE_DATA`` or ``../shared/data`` beside the repository;
``heart_wall()`` is None when the file is absent (tests skip on that). Solves are cached in the
process and on disk under ``.pytest_cache/fem_contact/`` (keyed by the inputs and the FE code,
docstrings and comments aside).
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import ndimage

import fem_contact
import fem_reference as fem
from dual_model_builder.volume import Volume, load_volume

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PALPATE_DATA", ROOT.parent / "shared" / "data"))
MMWHS_1002 = DATA / "mmwhs" / "ct_train_1002_label.nii.gz"
CACHE = ROOT / ".pytest_cache" / "fem_contact"
MM = 1e-3
#: Passive myocardium's modulus, the sim's default (``SolverParams.youngs_modulus``), Pa.
YOUNGS_MODULUS = 18e3
#: The FE elements' quadrature: selective reduced integration, because full integration locks at
#: nu = 0.49 (Hertz +11.7 % with 1 mm cells, +6.6 % with 0.5 mm; selective: -1.2 %, +0.8 %;
#: at nu = 0.45 full +2.1 %, selective -1.2 %; tests/test_fem_reference.py).
INTEGRATION = "selective"
#: Heart base slab: voxels (FE nodes) within this distance of the base-most voxel along the long axis.
BASE_SLAB_M = 8e-3
#: Width of the Gaussian that smooths the heart's voxels into a surface (its 0.5 level; the
#: surface normal is its gradient), m. Measured within 4 mm of the press point: at 1 / 1.5 / 2 mm
#: the surface strays 0.23 / 0.13 / 0.05 mm rms from a paraboloid (the segmentation's bumps;
#: the normal turns 7 degrees from 1 to 2 mm) and its radius of curvature is 16 / 19 / 23 mm;
#: 2 mm moves the level inward by about sigma**2 / radius = 0.17 mm.
SURFACE_SIGMA_M = 2e-3

__all__ = ["ContactCase", "block", "heart_wall", "cases", "fem_force", "label_centre", "YOUNGS_MODULUS",
           "BASE_SLAB_M", "INTEGRATION"]


@dataclass(frozen=True, eq=False)  # eq=False: hashed by identity (lru_cache)
class ContactCase:
    """A body, its hold and its press point; see the module docstring.

    Attributes
    ----------
    name : str
    volume : Volume
        The voxels to build the dual model from (the simulation's body).
    press_point : (3,) float64 ndarray
        A point of the voxels' surface, metres.
    press_direction : (3,) float64 ndarray
        Unit, into the body: the way the probe moves.
    fem_mesh : VoxelMesh
        The FE mesh (see :attr:`note`).
    fem_clamped : (n, 3) bool ndarray
        The FE mesh's held node components (symmetry rollers included).
    fem_contact_points : (n, 3) float64 ndarray or None
        Where the FE surface nodes meet the sphere: on the heart the nodes moved onto the smooth
        surface (``solve_contact``'s ``contact_points``); None where the nodes are on it already.
    symmetry : int
        How many copies of ``fem_mesh`` make the body (4 for a quarter); :meth:`fem_force` unfolds.
    note : str
        What the FE mesh is, in words (for tables).
    hold : callable
        ``(k, 3) voxel centres -> (k,) bool``, the rule behind :meth:`held_voxels`.
    """

    name: str
    volume: Volume
    press_point: np.ndarray
    press_direction: np.ndarray
    fem_mesh: fem.VoxelMesh
    fem_clamped: np.ndarray
    fem_contact_points: np.ndarray | None
    symmetry: int
    note: str
    hold: Callable[[np.ndarray], np.ndarray] = dataclasses.field(repr=False)

    @property
    def mask(self) -> np.ndarray:
        return self.volume.mask

    @property
    def spacing(self) -> np.ndarray:
        return self.volume.spacing

    @property
    def origin(self) -> np.ndarray:
        return self.volume.origin

    def held_voxels(self, voxel_positions) -> np.ndarray:
        """(k,) bool: which of the voxel centres ``voxel_positions`` (k, 3), metres, are held
        (the simulation pins the particles that own them)."""
        points = np.asarray(voxel_positions, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"voxel_positions must be (k, 3), got shape {points.shape}")
        return self.hold(points)

    def sphere_start(self, radius: float) -> np.ndarray:
        """Centre of a sphere of ``radius`` touching the FE surface at the press point, metres."""
        points = self.fem_mesh.nodes if self.fem_contact_points is None else self.fem_contact_points
        return fem_contact.touching_centre(points[fem_contact.surface_nodes(self.fem_mesh)],
                                           self.press_point, self.press_direction, radius)

    def fem_force(self, radius: float, depth: float, poisson_ratio: float,
                  youngs_modulus: float = YOUNGS_MODULUS, *, normal: str = "sphere") -> fem_contact.ContactSolution:
        """FE contact of a rigid frictionless sphere of ``radius`` pressed ``depth`` (metres).

        ``normal`` as ``fem_contact.solve_contact``'s: "sphere" (the sphere's own normal, what a
        probe pushes along) or "axis" (Hertz's idealisation; its force follows Hertz's
        ``1 / (1 - nu**2)``, the sphere normal's far less: see ``fem_contact``).

        Cached in this process and on disk. For a symmetric FE mesh the totals (``reaction``,
        ``force``, ``contact_area``, ``area_radius``, ``active_count``) are the whole body's; the
        per-node arrays are the FE mesh's own.
        """
        return fem_force(self, float(radius), float(depth), float(poisson_ratio), float(youngs_modulus), normal)


def cases() -> list[ContactCase]:
    """The cases whose data are here (the block always; the heart when its file is)."""
    heart = heart_wall()
    return [block()] if heart is None else [block(), heart]


# --- the block ------------------------------------------------------------------------------------

#: The block's voxels and the fine FE region around its press axis (see the module docstring).
BLOCK_SHAPE = (40, 40, 20)
BLOCK_FINE_M = 8e-3
BLOCK_FINE_CELL_M = 0.5e-3


@lru_cache(maxsize=1)
def block() -> ContactCase:
    """40 x 40 x 20 mm of 1 mm voxels, bottom layer held, pressed at the top centre along -z.

    FE: the quarter x, y >= 20 mm (rollers on the two cut planes, which the press's axis
    lies in), cells of 0.5 mm within 8 mm of the axis and of the top face, 1 mm elsewhere:
    24 389 nodes, 73 167 dofs, 2-4 active-set solves, 30-120 s a press here (two cores shared
    with other jobs). R = 3 mm, 1 mm deep, nu = 0.45 (the smallest contact, a = 1.7 mm): 50.5 mN,
    full integration 51.4; on the block's own 1 mm voxels 46.4 and 50.6
    (``test_block_case_fe_is_converged_on_its_voxels``).
    """
    volume = Volume(mask=np.ones(BLOCK_SHAPE, dtype=bool), spacing=np.full(3, MM),
                    origin=np.full(3, 0.5 * MM), direction=np.eye(3), source="contact_cases.block",
                    labels=(1,))
    width, height = BLOCK_SHAPE[0] * MM, BLOCK_SHAPE[2] * MM
    lateral = _two_cell_edges(BLOCK_FINE_M, width / 2, BLOCK_FINE_CELL_M, MM)
    vertical = height - _two_cell_edges(BLOCK_FINE_M, height, BLOCK_FINE_CELL_M, MM)[::-1]
    mesh = fem.graded_mesh([lateral, lateral, vertical], origin=[width / 2, width / 2, 0.0])
    clamped = np.zeros((len(mesh.nodes), 3), dtype=bool)
    clamped[mesh.corners[:, 2] == 0] = True
    clamped[mesh.corners[:, 0] == 0, 0] = True  # the plane x = 20 mm: mirror symmetry
    clamped[mesh.corners[:, 1] == 0, 1] = True
    bottom_layer = 1.0 * MM                      # voxel centres of the bottom layer lie at 0.5 mm
    return ContactCase(
        name="block", volume=volume, press_point=np.array([width / 2, width / 2, height]),
        press_direction=np.array([0.0, 0.0, -1.0]), fem_mesh=mesh, fem_clamped=clamped,
        fem_contact_points=None, symmetry=4,
        note=(f"quarter block, {BLOCK_FINE_CELL_M / MM:g} mm cells within {BLOCK_FINE_M / MM:g} mm "
              f"of the axis and top, 1 mm elsewhere, {3 * len(mesh.nodes)} dofs"),
        hold=lambda points: points[:, 2] < bottom_layer)


def _two_cell_edges(fine_extent: float, total: float, fine: float, coarse: float) -> np.ndarray:
    """Edges 0 ... ``total``: cells of ``fine`` up to ``fine_extent``, then of ``coarse``."""
    near = np.arange(round(fine_extent / fine) + 1) * fine
    far = fine_extent + np.arange(1, round((total - fine_extent) / coarse) + 1) * coarse
    return np.concatenate([near, far])


# --- the heart wall -------------------------------------------------------------------------------

#: Graded heart FE grid, ``(reach, cell)`` in metres from the press point outward along each grid
#: axis: cells of about ``cell`` (whole CT voxels; 0 = one voxel) up to ``reach``, the last level
#: beyond; a cell is foreground where at least half its CT voxels are (``fem_reference.coarsen``'s
#: rule). 14 635 elements, 55 626 dofs, 1-3 min a press here (two cores shared with other jobs).
#: nu = 0.45, 1 mm deep: R = 3 mm 17.9 mN, R = 8 mm 21.0 mN; with the CT's own voxels to 6 mm and
#: 3 mm cells beyond (92 241 dofs, 4-5 min) 19.4 and 21.9 mN: these 1 mm cells read 8 / 4 % low,
#: as on the block (selective integration is soft where a contact spans few cells).
HEART_LEVELS = ((10e-3, 1e-3), (np.inf, 3e-3))


@lru_cache(maxsize=1)
def heart_wall() -> ContactCase | None:
    """MM-WHS 1002 label 205, smoothed, base held, pressed on the LV free wall; None without the data.

    The voxels are the label's mask smoothed by a Gaussian of ``SURFACE_SIGMA_M`` and cut at 0.5
    (its largest piece): the segmentation's own surface has bumps of a few tenths of a millimetre
    (``SURFACE_SIGMA_M``), which a 1 mm press would press instead of the wall. The simulation
    builds from these voxels too.

    The long axis is the voxels' first principal axis, pointing away from the left atrium
    (label 420) towards the apex (bench/material.py's rule); the free wall is the side away from
    the right ventricle (label 600): the press point is where the ray from the long axis,
    mid-way between the base-most and apex-most voxels, along the direction from the RV's
    centre to the LV myocardium's (made normal to the long axis), last crosses the smooth
    surface (the 0.5 level of that smoothed field, interpolated) — the epicardium. The press direction is the inward normal there (that field's gradient).

    FE: a graded grid of the CT's voxels (``HEART_LEVELS``: 1 mm cells near the press point,
    3 mm cells far away), its largest 6-connected piece, the base slab's nodes clamped; the
    surface nodes near the press meet the sphere where they project onto the smooth surface.

    Held at the base alone, the ventricle moves as a whole: 42-58 % of the press depth is the
    wall 25-35 mm away moving along with it (R = 3-8 mm, 1-2 mm deep), so this case's force is
    as much the ventricle's bending about its base as the local indentation (hence its weak
    dependence on R).
    """
    if not MMWHS_1002.is_file():
        return None
    full = load_volume(MMWHS_1002, labels=[205])
    sigma = SURFACE_SIGMA_M / full.spacing
    pad = np.ceil(4 * sigma).astype(int)
    box = [(max(s.start - p, 0), min(s.stop + p, n))
           for s, p, n in zip(ndimage.find_objects(full.mask.astype(np.int8))[0], pad, full.shape)]
    raw = np.ascontiguousarray(full.mask[tuple(slice(a, b) for a, b in box)])
    origin = full.index_to_physical(np.array([[a for a, _ in box]]))[0]
    raw_volume = Volume(mask=raw, spacing=full.spacing, origin=origin, direction=full.direction)
    mask = ndimage.gaussian_filter(raw.astype(np.float64), sigma, mode="constant") >= 0.5
    pieces, _ = ndimage.label(mask)
    mask = pieces == 1 + int(np.argmax(np.bincount(pieces.ravel())[1:]))
    volume = Volume(mask=mask, spacing=full.spacing, origin=origin, direction=full.direction,
                    source=f"{MMWHS_1002} label 205, smoothed (Gaussian {SURFACE_SIGMA_M / MM:g} mm, level 0.5)",
                    labels=(205,), label_map=np.where(mask, 205, 0).astype(np.int32))
    voxels = volume.index_to_physical(np.argwhere(mask))
    centre = voxels.mean(axis=0)
    axis = np.linalg.svd(voxels[::7] - centre, full_matrices=False)[2][0]
    if (label_centre(420) - centre) @ axis > 0:
        axis = -axis
    t = (voxels - centre) @ axis
    lateral = centre - label_centre(600)
    lateral -= (lateral @ axis) * axis
    lateral /= np.linalg.norm(lateral)
    mid = centre + 0.5 * (t.min() + t.max()) * axis
    exit_point = _exit_point(volume, mid, lateral)
    smooth = _SmoothSurface.around(raw_volume, exit_point, 15 * MM)
    point = smooth.crossing(exit_point - 3 * MM * lateral, exit_point + 3 * MM * lateral)
    direction = smooth.inward_normal(point[None])[0]

    base = float(t.min()) + BASE_SLAB_M
    mesh = _graded_heart_mesh(volume, point)
    clamped = np.repeat(((mesh.nodes - centre) @ axis <= base + 1e-9)[:, None], 3, axis=1)
    return ContactCase(
        name="heart wall", volume=volume, press_point=point, press_direction=direction, fem_mesh=mesh,
        fem_clamped=clamped, fem_contact_points=smooth.project(mesh.nodes), symmetry=1,
        note=("graded CT grid (" + ", ".join(f"{c / MM if c else 'CT'}" + (f" to {r / MM:g}" if np.isfinite(r) else "")
                                            for r, c in HEART_LEVELS)
              + f" mm from the press), {len(mesh.hexes)} elements, "
              f"{3 * len(mesh.nodes)} dofs; base slab {BASE_SLAB_M / MM:g} mm clamped"),
        hold=lambda points: (points - centre) @ axis <= base)


def label_centre(label: int) -> np.ndarray:
    """Mean position of (every 97th voxel of) MM-WHS 1002's ``label``, metres."""
    other = load_volume(MMWHS_1002, labels=[label])
    return other.index_to_physical(np.argwhere(other.mask)[::97]).mean(axis=0)


def _to_index(volume: Volume, points) -> np.ndarray:
    return ((np.asarray(points) - volume.origin) @ volume.direction) / volume.spacing


def _exit_point(volume: Volume, start: np.ndarray, direction: np.ndarray, step: float = 0.02 * MM) -> np.ndarray:
    """Where the ray from ``start`` along ``direction`` last leaves the voxels (the outer surface)."""
    reach = float(np.linalg.norm(np.array(volume.shape) * volume.spacing))
    s = np.arange(0.0, reach, step)
    ijk = np.rint(_to_index(volume, start + s[:, None] * direction)).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < volume.shape), axis=1)
    inside[inside] = volume.mask[tuple(ijk[inside].T)]
    if not inside.any():
        raise ValueError("the ray from the long axis meets no voxel")
    last = int(np.flatnonzero(inside)[-1])
    return start + (s[last] + step / 2) * direction


@dataclass(frozen=True)
class _SmoothSurface:
    """The voxels smoothed by a Gaussian of ``SURFACE_SIGMA_M`` on a crop; the surface is its 0.5 level."""

    volume: Volume
    low: np.ndarray      # (3,) int: the crop's first voxel
    fields: np.ndarray   # (4, X, Y, Z): the smoothed mask and its derivatives along i, j, k

    @classmethod
    def around(cls, volume: Volume, point: np.ndarray, half_m: float) -> _SmoothSurface:
        sigma = SURFACE_SIGMA_M / volume.spacing
        half = np.ceil(half_m / volume.spacing + 4 * sigma).astype(int)
        middle = np.rint(_to_index(volume, point)).astype(int)
        low = np.maximum(middle - half, 0)
        crop = volume.mask[tuple(slice(a, b) for a, b in zip(low, middle + half + 1))].astype(np.float64)
        orders = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
        fields = np.stack([ndimage.gaussian_filter(crop, sigma, order=o, mode="constant") for o in orders])
        return cls(volume, low, fields)

    def _sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(level - 0.5, physical gradient (k, 3), inside the crop (k,)) at ``points`` (k, 3)."""
        where = (_to_index(self.volume, points) - self.low).T
        inside = np.all((where >= 0) & (where <= np.array(self.fields.shape[1:])[:, None] - 1), axis=0)
        values = np.stack([ndimage.map_coordinates(f, where, order=1, mode="nearest") for f in self.fields])
        gradient = (values[1:].T / self.volume.spacing) @ self.volume.direction.T  # d/dx = D (d/dijk / s)
        return values[0] - 0.5, gradient, inside

    def inward_normal(self, points: np.ndarray) -> np.ndarray:
        gradient = self._sample(points)[1]
        return gradient / np.linalg.norm(gradient, axis=1, keepdims=True)

    def crossing(self, inner: np.ndarray, outer: np.ndarray, step: float = 0.01 * MM) -> np.ndarray:
        """Where the segment from ``inner`` to ``outer`` last leaves the surface (level falls below 0.5)."""
        s = np.arange(0.0, 1.0 + 1e-12, step / np.linalg.norm(outer - inner))
        level = self._sample(inner + s[:, None] * (outer - inner))[0]
        out = np.flatnonzero((level[:-1] >= 0) & (level[1:] < 0))
        if len(out) == 0:
            raise ValueError("the segment does not cross the smooth surface")
        k = out[-1]
        f = level[k] / (level[k] - level[k + 1])
        return inner + (s[k] + f * (s[k + 1] - s[k])) * (outer - inner)

    def project(self, points: np.ndarray, steps: int = 3) -> np.ndarray:
        """``points`` moved onto the surface along its gradient (Newton steps), those in the crop."""
        points = np.array(points, dtype=np.float64)
        for _ in range(steps):
            level, gradient, inside = self._sample(points)
            g2 = np.einsum("ij,ij->i", gradient, gradient)
            move = inside & (g2 > 0)
            points[move] -= (level[move] / g2[move])[:, None] * gradient[move]
        return points


def _graded_boundaries(n: int, centre: float, levels) -> np.ndarray:
    """Cell boundaries 0 ... n (voxel indices) outward from ``centre``: ``levels`` is
    ``((reach, cell), ...)`` in voxels, cells of ``cell`` while within ``reach``, the last beyond;
    an end cell under half its neighbour joins it."""
    middle = int(round(centre))

    def outward(limit: int, sign: int) -> list[int]:
        cuts, position = [], middle
        while sign * (limit - position) > 0:
            distance = abs(position - middle)
            cell = next(c for r, c in levels if distance < r or r == levels[-1][0])
            position = position + sign * cell
            cuts.append(max(0, min(n, position)))
        return cuts

    cuts = np.array(sorted(set(outward(0, -1) + [middle] + outward(n, +1)) | {0, n}))
    if len(cuts) > 2 and 2 * (cuts[1] - cuts[0]) < cuts[2] - cuts[1]:
        cuts = np.delete(cuts, 1)
    if len(cuts) > 2 and 2 * (cuts[-1] - cuts[-2]) < cuts[-2] - cuts[-3]:
        cuts = np.delete(cuts, -2)
    return cuts


def _graded_heart_mesh(volume: Volume, point: np.ndarray) -> fem.VoxelMesh:
    centre = _to_index(volume, point)
    cuts = []
    for axis in range(3):
        h = volume.spacing[axis]
        levels = [(r / h, max(int(round(c / h)), 1)) for r, c in HEART_LEVELS]
        cuts.append(_graded_boundaries(volume.shape[axis], centre[axis], levels))
    counts = volume.mask.astype(np.int32)
    for axis, c in enumerate(cuts):
        counts = np.add.reduceat(counts, c[:-1], axis=axis)
    widths = [np.diff(c) for c in cuts]
    size = widths[0][:, None, None] * widths[1][None, :, None] * widths[2][None, None, :]
    mask = 2 * counts >= size
    labels, _ = ndimage.label(mask)
    mask = labels == 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
    edges = [(c - 0.5) * s for c, s in zip(cuts, volume.spacing)]
    return fem.graded_mesh(edges, mask=mask, origin=volume.origin, direction=volume.direction)


# --- the FE force, cached -------------------------------------------------------------------------

def _unfold(solution: fem_contact.ContactSolution, case: ContactCase) -> fem_contact.ContactSolution:
    """A symmetric FE mesh's totals made the whole body's (mirror images about the cut planes)."""
    if case.symmetry == 1:
        return solution
    mesh = case.fem_mesh
    copies = np.where(mesh.corners[:, 0] == 0, 1, 2) * np.where(mesh.corners[:, 1] == 0, 1, 2)
    area = case.symmetry * solution.contact_area
    axial = (solution.reaction @ case.press_direction) * case.press_direction  # the lateral parts cancel
    return dataclasses.replace(
        solution, reaction=case.symmetry * axial, force=case.symmetry * solution.force, contact_area=area,
        area_radius=float(np.sqrt(area / np.pi)), active_count=int(copies[solution.active].sum()))


def _code(path: Path) -> bytes:
    """The module's syntax tree less its docstrings: what the FE computes, not how it is described."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef)) and ast.get_docstring(node) is not None:
            node.body = node.body[1:] or [ast.Pass()]
    return ast.dump(tree).encode()


def _cache_key(case: ContactCase, radius: float, depth: float, nu: float, E: float, normal: str) -> str:
    digest = hashlib.sha256(f"{INTEGRATION} {normal}".encode())
    for path in (Path(fem_contact.__file__), Path(fem.__file__)):
        digest.update(_code(path))
    mesh = case.fem_mesh
    points = mesh.nodes if case.fem_contact_points is None else case.fem_contact_points
    for array in (mesh.nodes, mesh.hexes, mesh.element_sizes(), case.fem_clamped, points, case.press_point,
                  case.press_direction, np.array([radius, depth, nu, E])):
        digest.update(np.ascontiguousarray(array).tobytes())
    return f"{case.name.replace(' ', '_')}-{digest.hexdigest()[:24]}"


@lru_cache(maxsize=64)
def fem_force(case: ContactCase, radius: float, depth: float, nu: float, E: float,
              normal: str = "sphere") -> fem_contact.ContactSolution:
    """:meth:`ContactCase.fem_force` (cached here and on disk under ``CACHE``)."""
    path = CACHE / f"{_cache_key(case, radius, depth, nu, E, normal)}.npz"
    if path.is_file():
        with np.load(path) as stored:
            fields = {f.name: stored[f.name] for f in dataclasses.fields(fem_contact.ContactSolution)}
        return fem_contact.ContactSolution(**{k: (v if v.ndim else v.item()) for k, v in fields.items()})
    solution = fem_contact.solve_contact(
        case.fem_mesh, youngs_modulus=E, poisson_ratio=nu, clamped=case.fem_clamped, integration=INTEGRATION,
        centre=case.sphere_start(radius), radius=radius, axis_direction=case.press_direction, depth=depth,
        contact_points=case.fem_contact_points, normal=normal)
    solution = _unfold(solution, case)
    CACHE.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez_compressed(partial, **dataclasses.asdict(solution))
    partial.replace(path)  # atomic: a reader never sees half a file
    return solution
