"""The cross-section of a dual model on a clip plane: the cap the touch page draws over the cut.

The page clips the heart in its *rest* frame (the material's own coordinates), so the opening
moves and stretches with the tissue as it is pulled.  The surface alone is only the heart's
outside -- the labels meet inside it without a surface between them -- so what the cut shows
comes from the voxels: a grid of cells on the rest plane, each cell inside a kept voxel
coloured by that voxel's structure, so a wall's thickness and the blood pool behind it show (a
cell as fine as the surface: its median edge, at least a voxel).
Each grid corner is skinned to the particles of the cells around it (the voxels' map f, in
equal shares), so the cap deforms with the particles as the surface does and its cells stay
joined.

:func:`cross_section` is plain numpy: a voxel lookup per cell centre (binary search in the
voxels' C-order keys), no kernel to compile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .structures import label_indices

__all__ = ["MAX_CELLS_PER_SIDE", "CapSection", "Sections", "cross_section", "normalise_planes"]

#: The grid is at most this many cells along each side (the cell grows on big sections).
MAX_CELLS_PER_SIDE = 512


@dataclass(frozen=True)
class CapSection:
    """The cap of one clip plane.

    Attributes
    ----------
    origin : (3,) float64
        Rest position of grid corner (0, 0), metres.
    axis_u, axis_v : (3,) float64
        One cell's edges: corner (i, j) lies at ``origin + i * axis_u + j * axis_v``.
    cells_u, cells_v : int
        Grid size in cells.
    corners : (C, 2) uint16
        (i, j) of every corner used by a cell.
    skin_index : (C, 4) uint16
        Particles each corner follows (padded with 0 at weight 0).
    skin_weight : (C, 4) float32
        Their weights; rows sum to 1.
    cells : (N,) uint32
        Linear index ``j * cells_u + i`` of each cell inside a kept voxel.
    cell_structure : (N,) uint16
        The row of the structure table of each cell's voxel.
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    cells_u: int
    cells_v: int
    corners: np.ndarray
    skin_index: np.ndarray
    skin_weight: np.ndarray
    cells: np.ndarray
    cell_structure: np.ndarray


def normalise_planes(planes) -> np.ndarray:
    """(K, 4) float64 planes ``(n, c)`` scaled so that ``|n| = 1``; ValueError on a zero or
    non-finite plane."""
    planes = np.asarray(planes, dtype=np.float64).reshape(-1, 4)
    if not np.all(np.isfinite(planes)):
        raise ValueError("clip planes must be finite")
    norms = np.linalg.norm(planes[:, :3], axis=1)
    if np.any(norms < 1e-9):
        raise ValueError("a clip plane's normal has zero length")
    return planes / norms[:, None]


class _VoxelIndex:
    """Rows of ``model.voxels`` by (i, j, k), found by binary search in their C-order keys."""

    def __init__(self, model) -> None:
        self.shape = np.asarray(model.shape, dtype=np.int64)
        keys = self._keys(np.asarray(model.voxels, dtype=np.int64))
        self.order = None if keys.size < 2 or np.all(keys[1:] > keys[:-1]) else np.argsort(keys, kind="stable")
        self.keys = keys if self.order is None else keys[self.order]
        # model frame -> fractional (i, j, k)
        self.to_index = np.linalg.inv(np.asarray(model.direction) * np.asarray(model.spacing)[None, :])
        self.origin = np.asarray(model.origin, dtype=np.float64)

    def _keys(self, ijk: np.ndarray) -> np.ndarray:
        return (ijk[:, 0] * self.shape[1] + ijk[:, 1]) * self.shape[2] + ijk[:, 2]

    def rows(self, points: np.ndarray) -> np.ndarray:
        """Row of the voxel holding each point (nearest voxel centre), -1 where none is kept."""
        ijk = np.rint((points - self.origin) @ self.to_index.T).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        keys = self._keys(np.where(inside[:, None], ijk, 0))
        at = np.clip(np.searchsorted(self.keys, keys), 0, max(len(self.keys) - 1, 0))
        found = inside & (self.keys[at] == keys) if len(self.keys) else np.zeros(len(keys), bool)
        rows = at if self.order is None else self.order[at]
        return np.where(found, rows, -1)


class Sections:
    """Cross-sections of one model (keeps its voxel lookup between calls)."""

    def __init__(self, model) -> None:
        self.model = model
        self.index = _VoxelIndex(model)
        self.vertices = np.asarray(model.vertices, dtype=np.float64)
        self.faces = np.asarray(model.faces, dtype=np.int64)
        corners = self.vertices[self.faces]
        edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)
        # As fine as the surface it caps: its median edge (MM-WHS 1002: 1.5 mm, not the 0.49 mm
        # voxel -- 9x fewer cells, which the page skins and draws as it does the surface; at the
        # voxel's size the cap cost the page as much as the heart itself)
        self.cell = max(float(np.min(model.spacing)), float(np.median(edges)) if edges.size else 0.0)

    def caps(self, planes, *, step: float | None = None) -> list[CapSection]:
        """The cap of every plane, each clipped by the others."""
        planes = normalise_planes(planes)
        return [self.cross_section(planes, k, step=step) for k in range(len(planes))]

    def cross_section(self, planes, plane: int, *, step: float | None = None) -> CapSection:
        """See :func:`cross_section`."""
        return _cross_section(self, planes, plane, step)


def cross_section(model, planes, plane: int, *, step: float | None = None) -> CapSection:
    """The cap of clip plane ``planes[plane]``, clipped by the other planes.

    Parameters
    ----------
    model : DualModel
    planes : (K, 4) float
        Rest-frame clip planes ``(nx, ny, nz, c)``; the kept side is ``n . x + c >= 0``.
    plane : int
        Which of them to cap.
    step : float, optional
        Cell size in metres (default: the reduced surface's median edge, at least the smallest
        voxel size; grown so that neither side has more than :data:`MAX_CELLS_PER_SIDE`
        cells).

    Returns
    -------
    CapSection (no cells where the plane misses the voxels)
    """
    return Sections(model).cross_section(planes, plane, step=step)


def _empty(origin, axis_u, axis_v, cells_u: int = 0, cells_v: int = 0) -> CapSection:
    return CapSection(origin, axis_u, axis_v, cells_u, cells_v, np.zeros((0, 2), np.uint16),
                      np.zeros((0, 4), np.uint16), np.zeros((0, 4), np.float32), np.zeros(0, np.uint32),
                      np.zeros(0, np.uint16))


def _cross_section(sections: Sections, planes, plane: int, step: float | None) -> CapSection:
    model = sections.model
    planes = normalise_planes(planes)
    if not 0 <= plane < len(planes):
        raise ValueError(f"cross_section: plane {plane} of {len(planes)}")
    normal, offset = planes[plane, :3], planes[plane, 3]
    others = np.delete(planes, plane, axis=0)
    spacing = np.asarray(model.spacing, dtype=np.float64)
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    axis_u = np.cross(normal, helper)
    axis_u /= np.linalg.norm(axis_u)
    axis_v = np.cross(normal, axis_u)
    # The section's rim lies on the surface: the triangles the plane crosses bound it.
    side = sections.vertices @ normal + offset
    corner_sides = side[sections.faces]
    crossed = (corner_sides.min(axis=1) <= 0.0) & (corner_sides.max(axis=1) >= 0.0)
    if not np.any(crossed):
        return _empty(np.zeros(3), axis_u, axis_v)
    on_plane = -offset * normal
    rim = sections.vertices[np.unique(sections.faces[crossed])] - on_plane
    u_of, v_of = rim @ axis_u, rim @ axis_v
    margin = float(spacing.max())
    low_u, high_u = u_of.min() - margin, u_of.max() + margin
    low_v, high_v = v_of.min() - margin, v_of.max() + margin
    cell = sections.cell if step is None else float(step)
    if not cell > 0:
        raise ValueError(f"cross_section: step must be > 0, got {step}")
    cell = max(cell, (high_u - low_u) / MAX_CELLS_PER_SIDE, (high_v - low_v) / MAX_CELLS_PER_SIDE)
    cells_u = int(np.ceil((high_u - low_u) / cell))
    cells_v = int(np.ceil((high_v - low_v) / cell))
    origin = on_plane + low_u * axis_u + low_v * axis_v
    step_u, step_v = axis_u * cell, axis_v * cell
    j, i = np.divmod(np.arange(cells_u * cells_v, dtype=np.int64), cells_u)
    points = origin + (i[:, None] + 0.5) * step_u + (j[:, None] + 0.5) * step_v
    rows = sections.index.rows(points)
    if len(others):
        rows[np.any(points @ others[:, :3].T + others[:, 3] < 0.0, axis=1)] = -1
    inside = rows >= 0
    if not np.any(inside):
        return _empty(origin, step_u, step_v, cells_u, cells_v)
    cells = np.flatnonzero(inside)
    particle = model.voxel_particle[rows[inside]].astype(np.int64)
    labels = model.voxel_label[rows[inside]] if model.has_labels else np.zeros(len(cells), dtype=np.int64)
    corners, skin_index, skin_weight = _corner_weights(i[inside], j[inside], particle, cells_u + 1,
                                                       model.n_particles)
    return CapSection(origin, step_u, step_v, cells_u, cells_v, corners, skin_index, skin_weight,
                      cells.astype(np.uint32), label_indices(model, labels))


def _corner_weights(i: np.ndarray, j: np.ndarray, particle: np.ndarray, row: int, n_particles: int):
    """Corners of the cells (i, j) and, per corner, the particles of the (<= 4) cells around it
    in equal shares: ((C, 2) uint16 corners, (C, 4) uint16 particles, (C, 4) float32 weights)."""
    corner_i = np.concatenate([i, i + 1, i, i + 1])
    corner_j = np.concatenate([j, j, j + 1, j + 1])
    corner = corner_j * row + corner_i
    pairs, counts = np.unique(corner * n_particles + np.tile(particle, 4), return_counts=True)
    pair_corner, pair_particle = np.divmod(pairs, n_particles)
    unique_corners, first, per_corner = np.unique(pair_corner, return_index=True, return_counts=True)
    slot = np.arange(len(pairs)) - np.repeat(first, per_corner)
    skin_index = np.zeros((len(unique_corners), 4), dtype=np.uint16)
    skin_weight = np.zeros((len(unique_corners), 4), dtype=np.float32)
    owner = np.repeat(np.arange(len(unique_corners)), per_corner)
    skin_index[owner, slot] = pair_particle
    skin_weight[owner, slot] = counts
    skin_weight /= skin_weight.sum(axis=1, keepdims=True)
    corner_j_out, corner_i_out = np.divmod(unique_corners, row)
    return np.column_stack([corner_i_out, corner_j_out]).astype(np.uint16), skin_index, skin_weight
