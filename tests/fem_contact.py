"""Frictionless contact of a rigid sphere with the voxel finite-element body of ``fem_reference``.

What it models. A rigid sphere of radius ``R`` starts with its centre at ``centre`` (touching the
undeformed surface) and is moved ``depth`` along the unit press direction ``a``, to
``c = centre + depth a``. The body is linear elastic (``fem_reference``: small strain, Q1
voxels), held at its ``clamped`` nodes, and may not enter the sphere; the sphere pushes without
friction and without adhesion. Contact is node-to-sphere on the body's *surface nodes* (the voxel
corners on a boundary face): a contact node ``i`` at ``x_i`` keeps to the sphere along the
sphere's normal there, ``n_i = (x_i - c) / |x_i - c|``, linearised: ``n_i . u_i = R - |x_i - c|``
(small strain, like the rest of the reference), and slides freely in the two tangent directions.
(``normal="axis"`` holds it along the press direction instead: Hertz's own idealisation, which
reproduces Johnson's surface displacements; the tests check both against Hertz.) On a voxel
staircase, ``contact_points`` places the nodes on the smooth surface they approximate.

How. Each contact node's displacement is written in its own frame ``[n_i, t1_i, t2_i]`` (a
per-node rotation of the 3x3 node block, so the AMG's node blocks survive); its normal component
is then a prescribed dof like any other and is eliminated by ``fem_reference.solve_constrained``
(smoothed-aggregation AMG + CG). The active set starts as every surface node the moved sphere
overlaps and is only ever *reduced*: after each solve, the nodes whose normal reaction would pull
the body towards the sphere (tensile, ``n_i . (K u)_i < 0``) are released, all at once, and the
problem is solved again, until no active node pulls. Monotone release cannot cycle; adding nodes
back as well cycled at the rim for 50 iterations (DESIGN.md, third round). Afterwards every free
surface node's distance from the moved sphere is checked: ``max_penetration`` is how far the
deepest one lies inside it (release can only be wrong by leaving a node free that should touch).

Accuracy (tests/test_fem_reference.py: a 100 mm cube, 1 mm cells under the sphere, R = 8 mm,
1 mm deep, a / R = 0.35; the cube itself adds about 2 %): with ``normal="axis"``, Hertz within
1.5 % at nu = 0.3, 0.45 and 0.49 (selective integration; full integration locks, +11 % at 0.49)
and Johnson's radial surface displacement within 4-12 %; with the sphere's normal 2-4 % below
Hertz at nu = 0.45-0.49.

The sphere's normal and Poisson's ratio. Along the sphere's normal the pressure has an outward
part ``r / R`` across the press, which Hertz's theory (``a << R``) leaves out; through the
``1 - 2 nu`` coupling of surface shear and normal displacement it stiffens a compressible body
and not an incompressible one. So with the sphere's own normal the force follows Hertz's
``1 / (1 - nu**2)`` much less: on the cube, R = 5 mm, 1 mm deep (a / R = 0.45), 60.7 / 64.2 mN
at nu = 0 / 0.45 against the axis normal's 53.3 / 66.1 (Hertz 53.7 / 67.3).

Units: metres, newtons, pascals. ROS-free: numpy, scipy, pyamg (through ``fem_reference``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

import fem_reference as fem

__all__ = ["ContactSolution", "solve_contact", "surface_nodes", "nodal_areas", "touching_centre"]

#: A node is tensile when its normal reaction is below ``-TENSILE_RTOL`` times the largest one:
#: the CG tolerance makes reactions of ~1e-8 relative noise, which must not count as pulling.
TENSILE_RTOL = 1e-6


@dataclass(frozen=True)
class ContactSolution:
    """Result of :func:`solve_contact`.

    Attributes
    ----------
    displacement : (n, 3) float64 ndarray
        Nodal displacement, metres, model frame.
    reaction : (3,) float64 ndarray
        Total force the sphere applies to the body, newtons: ``sum normal_reaction[i] n_i``.
    force : float
        ``reaction . axis_direction``, newtons (positive: the sphere pushes along the press).
    normal_reaction : (n,) float64 ndarray
        Each node's normal contact force, newtons (>= 0 on the active nodes, 0 elsewhere).
    active : (n,) bool ndarray
        The nodes in contact at the end.
    active_count : int
    contact_radius : float
        Largest distance of an active node from the press axis (the line through the sphere's
        centre along ``axis_direction``), metres.
    contact_area : float
        Area of the active nodes' share of the boundary faces (a quarter of each face a node is
        a corner of), projected onto the plane normal to the press, m².
    area_radius : float
        ``sqrt(contact_area / pi)``, metres: the radius of a disc of the same area.
    max_penetration : float
        Deepest a free surface node lies inside the moved sphere, metres (0 when none does).
    dofs : int
        ``3 n``, constrained dofs included.
    solves : int
        Active-set iterations (one AMG setup + CG solve each).
    iterations : int
        Conjugate-gradient iterations, all solves together.
    seconds : float
        Wall time (assembly, all solves).
    """

    displacement: np.ndarray
    reaction: np.ndarray
    force: float
    normal_reaction: np.ndarray
    active: np.ndarray
    active_count: int
    contact_radius: float
    contact_area: float
    area_radius: float
    max_penetration: float
    dofs: int
    solves: int
    iterations: int
    seconds: float


def _boundary_faces(mesh: fem.VoxelMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces between a foreground voxel and background: (f, 4) nodes, (f, 3) outward unit normal, (f,) area."""
    mask = np.zeros(mesh.shape, dtype=bool)
    mask[tuple(mesh.voxels.T)] = True
    padded = np.pad(mask, 1)
    lattice = tuple(s + 1 for s in mesh.shape)
    keys = np.ravel_multi_index(tuple(mesh.corners.T), lattice)  # sorted: nodes are in C order
    nodes, normals, areas = [], [], []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for side in (0, 1):
            step = np.zeros(3, dtype=np.int64)
            step[axis] = 1 if side else -1
            outside = ~padded[tuple(mesh.voxels.T + 1 + step[:, None])]
            voxels = mesh.voxels[outside]
            corner = np.zeros((4, 3), dtype=np.int64)  # the face's 4 corners, offsets in the voxel
            corner[:, axis] = side
            corner[:, others] = [[0, 0], [1, 0], [1, 1], [0, 1]]
            lattice_index = voxels[:, None, :] + corner[None]
            face_keys = np.ravel_multi_index(tuple(np.moveaxis(lattice_index, -1, 0)), lattice)
            nodes.append(np.searchsorted(keys, face_keys))
            normal = mesh.direction[:, axis] * (1.0 if side else -1.0)
            normals.append(np.broadcast_to(normal, (len(voxels), 3)))
            areas.append(np.prod(mesh.element_sizes()[outside][:, others], axis=1))
    return np.concatenate(nodes), np.concatenate(normals), np.concatenate(areas)


def surface_nodes(mesh: fem.VoxelMesh) -> np.ndarray:
    """(n,) bool: the nodes on a boundary face of the voxels (fewer than 8 voxels around them)."""
    return np.bincount(mesh.hexes.ravel(), minlength=len(mesh.nodes)) < 8


def nodal_areas(mesh: fem.VoxelMesh, direction=None) -> np.ndarray:
    """Each node's share of the boundary faces' area, m² (a quarter of each face it is a corner of).

    Parameters
    ----------
    mesh : VoxelMesh
    direction : (3,) array_like, optional
        Unit vector: project each face's area onto the plane normal to it (``|n_face . direction|``
        times the area); default the faces' own area.

    Returns
    -------
    (n,) float64 ndarray
        Zero off the surface.
    """
    nodes, normals, areas = _boundary_faces(mesh)
    if direction is not None:
        areas = areas * np.abs(normals @ np.asarray(direction, dtype=np.float64))
    return np.bincount(nodes.ravel(), weights=np.repeat(areas / 4, 4), minlength=len(mesh.nodes))


def _unit(name: str, vector) -> np.ndarray:
    v = np.asarray(vector, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.linalg.norm(v) > 0:
        raise ValueError(f"{name} must be a finite, non-zero (3,) vector, got {vector!r}")
    return v / np.linalg.norm(v)


def _positive(name: str, value) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be positive and finite (metres), got {value!r}")
    return value


def touching_centre(points, point, direction, radius: float) -> np.ndarray:
    """Centre of the sphere that, moved along ``direction`` towards ``point``, first touches ``points``.

    The sphere starts at ``point - radius * direction`` (touching ``point`` from outside) and is
    moved along ``direction`` to where the first of ``points`` lies on its surface: back, when
    some point would already be inside (a concave surface), forward when none is near.

    Parameters
    ----------
    points : (k, 3) array_like
        Surface points (e.g. ``mesh.nodes[surface_nodes(mesh)]``), metres.
    point : (3,) array_like
        The press point, metres.
    direction : (3,) array_like
        Press direction (normalised here).
    radius : float
        Sphere radius, metres.

    Returns
    -------
    (3,) float64 ndarray
    """
    a = _unit("direction", direction)
    radius = _positive("radius", radius)
    start = np.asarray(point, dtype=np.float64) - radius * a
    w = np.asarray(points, dtype=np.float64) - start
    along = w @ a
    lateral2 = np.einsum("ij,ij->i", w, w) - along**2
    near = lateral2 < radius**2
    if not near.any():
        raise ValueError("no point lies within the sphere's radius of the press axis: nothing to touch")
    # point k is on the surface of the sphere at start + t a when (along - t)^2 + lateral^2 = R^2
    t = along[near] - np.sqrt(radius**2 - lateral2[near])
    return start + float(t.min()) * a


def _frames(normals: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-node orthonormal frames whose first column is the normal and whose next columns are the
    node's clamped axes (e.g. a symmetry plane's roller), with the normal made orthogonal to them.

    Returns the (k, 3, 3) frames and the (k, 3) bool mask of their constrained columns.
    """
    frames = np.empty((len(normals), 3, 3))
    fixed = np.zeros((len(normals), 3), dtype=bool)
    eye = np.eye(3)
    for k, (n, h) in enumerate(zip(normals, held)):
        axes = np.flatnonzero(h)
        n = n - eye[axes].T @ (eye[axes] @ n)  # the roller takes the normal force along its axis
        if np.linalg.norm(n) < 0.5:
            raise ValueError(f"a contact node is clamped along axes {axes.tolist()} that the sphere "
                             "pushes along: clamp it fully or leave it out of the surface")
        free_axes = [a for a in range(3) if a not in axes]
        columns = np.column_stack([n, *eye[axes], *eye[free_axes]])
        q, r = np.linalg.qr(columns)
        frames[k] = q * np.sign(np.diag(r))
        fixed[k, : 1 + len(axes)] = True
    return frames, fixed


def solve_contact(mesh: fem.VoxelMesh, *, youngs_modulus, poisson_ratio: float, clamped, centre,
                  radius: float, axis_direction, depth: float, surface=None, contact_points=None,
                  normal: str = "sphere", integration: str = "full", rtol: float = 1e-8,
                  maxiter: int = 2000, max_solves: int = 50) -> ContactSolution:
    """Press a rigid frictionless sphere ``depth`` into ``mesh`` along ``axis_direction``.

    Parameters
    ----------
    mesh : VoxelMesh
    youngs_modulus : float, (m,) or mask-shaped array_like
        Pascals (> 0), per element allowed.
    poisson_ratio : float
        In [0, 0.5).
    clamped : (n,) or (n, 3) bool array_like
        Nodes (or node components, model-frame axes: rollers on a symmetry plane) held at zero
        displacement; they alone must stop every rigid motion. A contact node may be clamped
        along axes normal to the sphere's normal (a roller on a plane through the press axis).
    centre : (3,) array_like
        The sphere's centre before the press (touching the surface: :func:`touching_centre`), m.
    radius : float
        Sphere radius, metres (> 0).
    axis_direction : (3,) array_like
        Press direction (normalised here; non-zero).
    depth : float
        How far the sphere moves along ``axis_direction``, metres (> 0).
    surface : (n,) bool array_like, optional
        The nodes that may touch the sphere; default :func:`surface_nodes`. Fully clamped nodes
        never do.
    contact_points : (n, 3) array_like, optional
        Where each node meets the sphere, metres; default the nodes themselves. A voxel
        staircase's corners stand up to half a cell proud of the surface it approximates, and a
        press as deep as a cell then rests on a few corners: pass the nodes moved onto the
        smooth surface (gap, normal, contact radius and penetration are measured there; the
        elastic body stays the voxels).
    normal : {"sphere", "axis"}
        The direction a contact node is held along: ``"sphere"``, the sphere's normal at the node
        (what a frictionless sphere pushes along; its pressure then has an outward part ``r / R``
        across the press); ``"axis"``, the press direction, with the gap measured along it
        (Hertz's small-slope idealisation: no traction across the press, Johnson's surface field).
    integration : {"full", "selective"}
        The elements' quadrature (``fem_reference.hex_stiffness``): "selective" for nu near 0.5.
    rtol, maxiter : float, int
        Conjugate-gradient tolerance and iteration limit of each solve.
    max_solves : int
        Active-set iteration limit (RuntimeError beyond it; each release removes nodes, so the
        count is at most the number of initially overlapped nodes).

    Returns
    -------
    ContactSolution
    """
    start = time.perf_counter()
    n = len(mesh.nodes)
    held = fem.dof_mask("clamped", clamped, n)
    radius = _positive("radius", radius)
    depth = _positive("depth", depth)
    a = _unit("axis_direction", axis_direction)
    centre = np.asarray(centre, dtype=np.float64)
    if centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise ValueError(f"centre must be a finite (3,) vector (metres), got {centre!r}")
    if surface is None:
        surface = surface_nodes(mesh)
    surface = np.asarray(surface)
    if surface.dtype != bool or surface.shape != (n,):
        raise ValueError(f"surface must be a boolean mask over the {n} nodes, got {surface.dtype} {surface.shape}")
    if not held.any():
        raise ValueError("nothing is clamped: the body could move rigidly and the problem would be singular")
    fem.check_poisson_ratio(poisson_ratio)
    E = fem.element_moduli(mesh, youngs_modulus)
    fem.check_no_rigid_motion(mesh, held)

    points = mesh.nodes if contact_points is None else np.asarray(contact_points, dtype=np.float64)
    if points.shape != (n, 3) or not np.all(np.isfinite(points)):
        raise ValueError(f"contact_points must be finite, shape ({n}, 3), got {points.shape}")
    if normal not in ("sphere", "axis"):
        raise ValueError(f'normal must be "sphere" or "axis", got {normal!r}')
    c = centre + depth * a
    offset = points - c
    distance = np.linalg.norm(offset, axis=1)
    candidate = surface & ~held.all(axis=1)
    active = candidate & (distance < radius)
    if not active.any():
        raise ValueError(f"the sphere (radius {radius:g} m, moved {depth:g} m from {centre.tolist()}) overlaps "
                         "no surface node: start it touching the surface (touching_centre) or press deeper")
    if normal == "sphere":
        normals = offset / np.where(distance > 0, distance, 1.0)[:, None]
        gap = radius - distance  # how far each node must move out along its normal to reach the surface
    else:
        ahead = offset @ a
        normals = np.broadcast_to(a, (n, 3))
        gap = np.sqrt(np.maximum(radius**2 - (distance**2 - ahead**2), 0.0)) - ahead

    K = fem.assemble(mesh, youngs_modulus=E, poisson_ratio=poisson_ratio, integration=integration)
    modes = fem.rigid_modes(mesh.nodes)
    u = np.zeros(3 * n)
    solves = iterations = 0
    while True:
        if solves == max_solves:
            raise RuntimeError(f"the active set did not settle in {max_solves} solves")
        index = np.flatnonzero(active)
        frames, frame_fixed = _frames(normals[index], held[index])
        blocks = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        blocks[index] = frames
        T = sp.bsr_matrix((blocks, np.arange(n), np.arange(n + 1)), shape=(3 * n, 3 * n)).tocsr()
        fixed = held.copy()
        fixed[index] = frame_fixed
        v0 = np.zeros((n, 3))
        v0[index, 0] = gap[index]
        v, count = fem.solve_constrained((T.T @ K @ T).tocsr(), fixed.ravel(), v0.ravel(), T.T @ modes,
                                         rtol=rtol, maxiter=maxiter, x0=T.T @ u)
        u = T @ v
        solves += 1
        iterations += count
        force = (K @ u).reshape(n, 3)
        directions = frames[:, :, 0]  # the normal, less any roller's axis (whose reaction is its own)
        normal_reaction = np.zeros(n)
        normal_reaction[index] = np.einsum("ij,ij->i", force[index], directions)
        tensile = active & (normal_reaction < -TENSILE_RTOL * normal_reaction.max())
        if not tensile.any():
            break
        active &= ~tensile
        if not active.any():
            raise RuntimeError("every contact node pulled: the sphere lost contact (is the press direction inward?)")

    displacement = u.reshape(n, 3)
    reaction = (normal_reaction[index, None] * directions).sum(axis=0)
    inside = radius - np.linalg.norm(points + displacement - c, axis=1)
    free = candidate & ~active
    lateral = offset[index] - np.outer(offset[index] @ a, a)
    area = float(nodal_areas(mesh, a)[index].sum())
    return ContactSolution(
        displacement=displacement, reaction=reaction, force=float(reaction @ a),
        normal_reaction=normal_reaction, active=active, active_count=len(index),
        contact_radius=float(np.linalg.norm(lateral, axis=1).max()), contact_area=area,
        area_radius=float(np.sqrt(area / np.pi)),
        max_penetration=float(max(0.0, inside[free].max(initial=0.0))), dofs=3 * n, solves=solves,
        iterations=iterations, seconds=time.perf_counter() - start)
