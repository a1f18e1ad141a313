"""Where the body holds the heart: the anchors of ``SolverParams.anchor = "auto"``.

In the chest the heart hangs from its great vessels and veins, and a segmentation keeps only
their first centimetres: each vessel ends where the segmentation was cropped, at the image's
border or where the annotator stopped.  Those cut ends are where the rest of the body held the
heart, so they are where the model is held.  A structure segmented without its vessels (a
ventricle's myocardium alone) has no cut end; it is held by its open base, where it met the
rest of the heart.

The rule (``find_anchors``), on the model's own voxels (the grid the labels came on):

1. **Cut ends.**  On each of the six sides of the grid (``-i``, ``+i``, ``-j``, ...):

   - *the image's border*: the labels reach the grid's first or last slice; the voxels within
     :data:`CUT_DEPTH_M` of it are a cut face (an annotator often stops a slice or two short);
   - *where the labels stop*: the labels' last slice on that side, when the tissue goes on
     straight below it (a crop: the cross-section :data:`GROWTH_DEPTH_M` further in is at most
     :data:`MAX_GROWTH` times the largest within :data:`CUT_DEPTH_M` of that slice; a rounded
     end -- an apex, the dome of an atrium -- grows much faster than that, 3-5x for a radius
     of 20-40 mm); the voxels within :data:`CUT_DEPTH_M` of that slice are the cut face.

   Each 26-connected piece of a cut face with at least :data:`MIN_CUT_AREA_M2` of area (a
   vessel 5 mm across) is one anchor, holding every particle that owns one of its voxels.

2. **The open base**, where no cut end is found: along the voxels' first principal axis (the
   long axis), the end whose :data:`OPENING_SLAB_M` slab, seen along the axis, encloses the larger
   hole (a ventricle's base is a ring around its opening, its apex a closed cap); where neither
   end is open (a closed whole heart whose vessels end inside the image, as the phantom's), the
   narrower end, whose :data:`BASE_SLAB_M` slab holds fewer voxels: where the vessels leave (the
   ventricles' dome is the broad end).  The particles whose rest positions lie in that slab
   (:data:`BASE_SLAB_M`, at most :data:`BASE_FRACTION` of the long axis) are one anchor.

An anchor holds each of its particles' centres at its rest position, as a pin does (the same
links and stiffness); its reaction force is a pin's (``Simulation.forces``).

3. **The pericardium** (``surface_support``).  Held by its vessels alone, a soft heart swings and
   bends about them (a 10 mm pull on the LV free wall of MM-WHS 1002 carries its centroid 7 mm).
   In the chest the pericardial sac and the organs around it keep the heart in place while it
   slides inside them: cardiac models put that on the epicardium as springs along the surface
   normal (Pfaller et al., "The importance of the pericardium for cardiac biomechanics",
   Biomech Model Mechanobiol 18:503-529, 2019; Strocchi et al., J Biomech 101:109645, 2020).
   So does this: every particle under the surface is pulled back along its rest normal ``n`` by
   ``k A ((x - x̄) . n)`` (``k`` = ``SolverParams.pericardium_stiffness`` in Pa/m, ``A`` the
   surface area its skinning weights give it), free along the surface (the step sets each
   spring's goal to the particle's own tangential position at the step's start).

What the rule found on the project's volumes, and what a pull does, is in docs/simulation.md,
"Anchors".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse

from msgs_py.values import ANCHOR_PREFIX, PERICARDIUM_ID, is_anchor_id  # noqa: F401 - the reserved touch ids

from .params import CHOICES

__all__ = ["ANCHOR_MODES", "ANCHOR_PREFIX", "PERICARDIUM_ID", "SurfaceSupport", "is_anchor_id", "surface_support", "BASE_SLAB_M", "CUT_DEPTH_M", "GROWTH_DEPTH_M", "MAX_GROWTH", "MIN_CUT_AREA_M2",
           "Anchor", "find_anchors"]

#: ``SolverParams.anchor``: the rule above; every particle softly tied to its rest position
#: (the tether); nothing (the paper's model floats).
ANCHOR_MODES = CHOICES["anchor"]
#: A cut face where the labels stop: the voxels within this of their last slice [m].
CUT_DEPTH_M = 1.5e-3
#: How far in the cross-section is compared with the cut face's [m].
GROWTH_DEPTH_M = 3e-3
#: A crop's cross-section grows at most this much over ``GROWTH_DEPTH_M``; a rounded end more.
MAX_GROWTH = 1.3
#: Smallest cut end [m²]: a vessel about 5 mm across.
MIN_CUT_AREA_M2 = 20e-6
#: The open base: the slab this thick at the wide end of the long axis [m].
BASE_SLAB_M = 8e-3
#: ... and at most this fraction of the long axis (a model a few centimetres long).
BASE_FRACTION = 0.15
#: An end's opening is looked for in a slab this thick (a base's rim is oblique to the long axis).
OPENING_SLAB_M = 24e-3
#: A voxel lies in its particle's cluster: within this many cluster sizes of it (median).
MAX_VOXEL_DISTANCE = 2.0
_SIDES = ("-i", "+i", "-j", "+j", "-k", "+k")


@dataclass(frozen=True)
class Anchor:
    """A set of particles held at their rest positions."""

    particles: np.ndarray  # (n,) int32, model order, ascending
    why: str               # what the rule found there, for people


@dataclass(frozen=True)
class SurfaceSupport:
    """The particles under the surface, with their share of it (the pericardium's springs)."""

    particles: np.ndarray  # (n,) int32, model order, ascending
    normals: np.ndarray    # (n, 3) unit outward normals at rest
    areas: np.ndarray      # (n,) m²


def surface_support(model) -> SurfaceSupport:
    """Each particle's share of the rest surface: the area vectors of the triangles (a third at
    each corner) summed through the skinning weights; particles with none are left out."""
    vertices = np.asarray(model.vertices, dtype=np.float64)
    faces = np.asarray(model.faces, dtype=np.int64)
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    at_vertex = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(at_vertex, faces[:, corner], cross / 6.0)  # half the cross product, a third per corner
    weights = sparse.csr_matrix((model.weights_data, model.weights_indices, model.weights_indptr),
                                shape=(len(vertices), len(model.particles)))
    vectors = np.asarray(weights.T @ at_vertex)
    areas = np.linalg.norm(vectors, axis=1)
    particles = np.flatnonzero(areas > 0.0).astype(np.int32)
    return SurfaceSupport(particles, vectors[particles] / areas[particles, None], areas[particles])


def find_anchors(model) -> list[Anchor]:
    """The anchors of ``model`` by the module's rule (cut ends, else the open base); none for a
    model whose voxels do not lie in their particles (a synthetic one made without a volume)."""
    voxels = np.asarray(model.voxels, dtype=np.int64)
    if not len(voxels) or not _voxels_describe_particles(model, voxels):
        return []
    anchors = _cut_ends(model, voxels)
    return anchors if anchors else _open_base(model, voxels)


def _voxels_describe_particles(model, voxels: np.ndarray) -> bool:
    """Whether the voxels lie in their particles' clusters (map f): the median distance from a
    voxel's centre to its particle at most :data:`MAX_VOXEL_DISTANCE` particle spacings."""
    spacing = np.asarray(model.spacing, dtype=np.float64)
    sample = slice(None, None, max(1, len(voxels) // 50_000))
    centres = np.asarray(model.origin) + (voxels[sample] * spacing) @ np.asarray(model.direction).T
    particles = np.asarray(model.particles, dtype=np.float64)
    gap = np.linalg.norm(centres - particles[np.asarray(model.voxel_particle)[sample]], axis=1)
    scale = (float(np.prod(spacing)) * len(voxels) / len(particles)) ** (1.0 / 3.0)  # a cluster's size
    return float(np.median(gap)) <= MAX_VOXEL_DISTANCE * max(scale, float(spacing.max()))


def _cut_ends(model, voxels: np.ndarray) -> list[Anchor]:
    shape = np.asarray(model.shape, dtype=np.int64)
    spacing = np.asarray(model.spacing, dtype=np.float64)
    low, high = voxels.min(axis=0), voxels.max(axis=0)
    box = high - low + 1
    mask = np.zeros(tuple(box), dtype=bool)
    local = voxels - low
    mask[tuple(local.T)] = True
    anchors = []
    for side in _SIDES:
        axis, up = "ijk".index(side[1]), side[0] == "+"
        face_area = float(np.prod(np.delete(spacing, axis)))
        counts = np.count_nonzero(mask, axis=tuple(a for a in range(3) if a != axis)).astype(np.float64)
        if up:
            counts = counts[::-1]  # from the outermost slice inwards
        at_border = (high[axis] == shape[axis] - 1) if up else (low[axis] == 0)
        depth = max(1, int(round(CUT_DEPTH_M / spacing[axis])))
        if at_border:
            why = f"cut end at the image's border ({side})"
        else:
            further = depth + max(1, int(round(GROWTH_DEPTH_M / spacing[axis])))
            if further >= len(counts) or counts[further] > MAX_GROWTH * counts[:depth].max():
                continue  # a rounded end (or too thin to tell)
            why = f"cut end where the labels stop ({side})"
        slab = np.zeros_like(mask)
        index = [slice(None)] * 3
        index[axis] = slice(box[axis] - depth, None) if up else slice(0, depth)
        slab[tuple(index)] = mask[tuple(index)]
        pieces, count = ndimage.label(slab, structure=np.ones((3, 3, 3), dtype=bool))
        if not count:
            continue
        # a piece's area: its voxels in the outermost slice it reaches on this side
        outer = np.take(pieces, box[axis] - 1 if up else 0, axis=axis)
        areas = np.bincount(outer.ravel(), minlength=count + 1)[1:] * face_area
        of_voxel = pieces[tuple(local.T)]
        for piece in np.flatnonzero(areas >= MIN_CUT_AREA_M2):
            particles = np.unique(np.asarray(model.voxel_particle)[of_voxel == piece + 1]).astype(np.int32)
            anchors.append(Anchor(particles, f"{why}, {areas[piece] * 1e6:.0f} mm²"))
    return anchors


def _open_base(model, voxels: np.ndarray) -> list[Anchor]:
    spacing = np.asarray(model.spacing, dtype=np.float64)
    points = np.asarray(model.origin, dtype=np.float64) + (voxels * spacing) @ np.asarray(model.direction).T
    centre = points.mean(axis=0)
    sample = points[:: max(1, len(points) // 200_000)] - centre
    axis = np.linalg.svd(sample, full_matrices=False)[2][0]
    t = (points - centre) @ axis
    openings = [_opening(points[t <= t.min() + OPENING_SLAB_M], axis),
                _opening(points[t >= t.max() - OPENING_SLAB_M], axis)]
    if max(openings) >= MIN_CUT_AREA_M2:
        flip = openings[1] > openings[0]  # the open end
    else:  # closed: the narrower end, where a whole heart's vessels leave (its ventricles' dome is broad)
        flip = np.count_nonzero(t >= t.max() - BASE_SLAB_M) < np.count_nonzero(t <= t.min() + BASE_SLAB_M)
    where = "open end" if max(openings) >= MIN_CUT_AREA_M2 else "narrow end (closed)"
    if flip:
        axis, t = -axis, -t
    rest = (np.asarray(model.particles, dtype=np.float64) - centre) @ axis
    slab = min(BASE_SLAB_M, BASE_FRACTION * float(t.max() - t.min()))  # a small model: its end, not half of it
    particles = np.flatnonzero(rest <= t.min() + slab).astype(np.int32)
    if not len(particles):
        particles = np.array([int(np.argmin(rest))], dtype=np.int32)
    return [Anchor(particles, f"open base: the {slab * 1e3:.3g} mm slab at the long axis's {where}")]


def _opening(points: np.ndarray, axis: np.ndarray, cell: float = 1e-3) -> float:
    """Area [m²] of the hole a slab of ``points`` encloses, seen along ``axis``: a ventricle's
    base is a ring around its opening, its apex a closed cap (no hole)."""
    if not len(points):
        return 0.0
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    cells = np.floor(np.stack([points @ u, points @ v], axis=1) / cell).astype(np.int64)
    cells -= cells.min(axis=0) - 1
    image = np.zeros(tuple(cells.max(axis=0) + 2), dtype=bool)
    image[tuple(cells.T)] = True
    image = ndimage.binary_closing(image, iterations=1)  # voxels sparser than the cells
    return float(np.count_nonzero(ndimage.binary_fill_holes(image) & ~image)) * cell * cell
