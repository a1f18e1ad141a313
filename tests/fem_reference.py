"""Linear-elastic finite-element reference on a voxel mask (what the sim's forces are checked against).

Model. Small-strain, static, isotropic linear elasticity (Hooke's law with Young's modulus ``E``
in pascals and Poisson's ratio ``nu``); lengths in metres, forces in newtons, stiffness in N/m.
No body force, gravity, inertia, damping or contact.

Element. One trilinear 8-node hexahedron (Q1: scikit-fem ``ElementVector(ElementHex1())`` on a
one-element ``MeshHex``, exact quadrature on the box) per foreground voxel; the nodes are the
voxel corners, shared between neighbouring voxels. Voxel ``(i, j, k)`` has its centre at
``origin + direction @ (spacing * [i, j, k])``, the same model frame as the simulation's
particles, so FE nodes sit half a voxel off the particles (at the corners, not the centres). The
grid is uniform, so one element matrix is computed (in the grid axes, then rotated by
``direction``) and scattered for every voxel, scaled by that voxel's ``E``. Full integration has
no zero-energy (hourglass) modes, but Q1 is known to be somewhat too stiff in bending (shear
locking) and increasingly too stiff as ``nu -> 0.5`` (volumetric locking), which is why
``nu >= 0.5`` is refused; the convergence check (:func:`coarsen`) measures this on the grid used.

Boundary conditions (the FE side; the sim side is pinned particles and a pulled particle patch).
*Clamped* nodes: displacement zero, all three components (or per component, for rollers).
*Prescribed* nodes: displacement equal to one vector ``d`` (per component optionally), so a
prescribed patch translates rigidly (no rotation, no contraction), the analogue of a patch of
particles moved together. Every other node is traction-free. The reported *reaction* is the total
force the prescribed nodes exert on the body, ``sum of (K u)`` over the prescribed dofs, and the
*stiffness* is ``reaction . d / |d|**2``.

Solver. Free dofs are solved by conjugate gradients preconditioned with pyamg smoothed-aggregation
AMG (rigid-body modes as near-null space, 3x3 node blocks); the constrained dofs are eliminated
symmetrically so the node blocks survive. ROS-free: numpy, scipy, scikit-fem, pyamg.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyamg
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import cg
from skfem import Basis, ElementHex1, ElementVector, MeshHex, asm
from skfem.models.elasticity import lame_parameters, linear_elasticity

__all__ = ["VoxelMesh", "FemSolution", "voxel_mesh", "coarsen", "hex_stiffness", "assemble", "solve",
           "solve_constrained", "graded_mesh", "box_stiffnesses", "rigid_modes", "dof_mask", "check_no_rigid_motion", "check_poisson_ratio",
           "element_moduli"]

_REF = MeshHex()
#: (8, 3) int: corner offset (0 or 1 per grid axis) of each local node, in scikit-fem's element order.
CORNERS = np.rint(_REF.p[:, _REF.t[:, 0]].T).astype(np.int64)


@dataclass(frozen=True)
class VoxelMesh:
    """Hexahedral mesh of a voxel mask, one element per foreground voxel.

    Attributes
    ----------
    nodes : (n, 3) float64 ndarray
        Node positions in the model frame, metres (voxel corners).
    hexes : (m, 8) int64 ndarray
        Node indices of each element, in the element's local node order (:data:`CORNERS`).
    voxels : (m, 3) int64 ndarray
        Voxel index ``(i, j, k)`` of each element.
    corners : (n, 3) int64 ndarray
        Corner-lattice index of each node: on a uniform grid node ``c`` lies at
        ``origin + direction @ (spacing * (corners[c] - 0.5))``.
    shape : tuple of int
        Shape ``(X, Y, Z)`` of the mask.
    spacing : (3,) float64 ndarray
        Voxel size along each grid axis, metres (on a graded grid: the smallest).
    origin : (3,) float64 ndarray
        Centre of voxel ``(0, 0, 0)``, metres.
    direction : (3, 3) float64 ndarray
        Orthogonal matrix whose columns are the grid axes in the model frame.
    sizes : (m, 3) float64 ndarray or None
        Each element's box edges along the grid axes, metres, on a graded grid
        (:func:`graded_mesh`); None on a uniform one, where every element is ``spacing``.
    """

    nodes: np.ndarray
    hexes: np.ndarray
    voxels: np.ndarray
    corners: np.ndarray
    shape: tuple
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    sizes: np.ndarray | None = None

    def element_sizes(self) -> np.ndarray:
        """(m, 3) box edges of every element, metres."""
        return np.broadcast_to(self.spacing, self.voxels.shape) if self.sizes is None else self.sizes


@dataclass(frozen=True)
class FemSolution:
    """Result of :func:`solve`.

    Attributes
    ----------
    displacement : (n, 3) float64 ndarray
        Nodal displacement, metres, model frame.
    reaction : (3,) float64 ndarray
        Total force the prescribed nodes exert on the body, newtons (sum of ``K u`` over the
        prescribed dofs).
    stiffness : float
        ``reaction . d / |d|**2``, N/m.
    dofs : int
        Number of degrees of freedom, ``3 n`` (constrained ones included).
    iterations : int
        Conjugate-gradient iterations.
    seconds : float
        Wall time of assembly, AMG setup and solve.
    """

    displacement: np.ndarray
    reaction: np.ndarray
    stiffness: float
    dofs: int
    iterations: int
    seconds: float


def _as_mask(mask) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 3:
        raise ValueError(f"mask must be 3-D (X, Y, Z), got shape {mask.shape}")
    if mask.dtype != bool:
        raise ValueError(f"mask must be boolean, got dtype {mask.dtype}")
    if not mask.any():
        raise ValueError("mask is empty: no foreground voxel to mesh")
    return mask


def _as_spacing(spacing) -> np.ndarray:
    spacing = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,)).copy()
    if not (np.all(np.isfinite(spacing)) and np.all(spacing > 0)):
        raise ValueError(f"spacing must be positive and finite (metres), got {spacing}")
    return spacing


def voxel_mesh(mask, spacing, *, origin=None, direction=None) -> VoxelMesh:
    """Mesh the foreground voxels of ``mask`` with one hexahedron each.

    Parameters
    ----------
    mask : (X, Y, Z) bool array_like
        Foreground voxels.
    spacing : float or (3,) array_like
        Voxel size along each grid axis, metres.
    origin : (3,) array_like, optional
        Centre of voxel ``(0, 0, 0)`` in the model frame, metres; default zeros.
    direction : (3, 3) array_like, optional
        Orthogonal matrix, columns the grid axes in the model frame; default identity.

    Returns
    -------
    VoxelMesh
        Nodes at the voxel corners, numbered in C order of their corner-lattice index.
    """
    mask = _as_mask(mask)
    spacing = _as_spacing(spacing)
    origin, direction = _check_frame(origin, direction)
    voxels, hexes, corners = _lattice(mask)
    nodes = origin + (spacing * (corners - 0.5)) @ direction.T
    return VoxelMesh(nodes=nodes, hexes=hexes, voxels=voxels, corners=corners, shape=mask.shape,
                     spacing=spacing, origin=origin, direction=direction)


def _check_frame(origin, direction) -> tuple[np.ndarray, np.ndarray]:
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    direction = np.eye(3) if direction is None else np.asarray(direction, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin must be a finite (3,) vector, got {origin!r}")
    if direction.shape != (3, 3) or not np.allclose(direction.T @ direction, np.eye(3), atol=1e-9):
        raise ValueError(f"direction must be an orthogonal 3x3 matrix (a rotation), got {direction!r}")
    return origin, direction


def _lattice(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(m, 3) voxels in C order, (m, 8) their nodes, (n, 3) the nodes' corner-lattice indices."""
    voxels = np.argwhere(mask).astype(np.int64)
    lattice = tuple(s + 1 for s in mask.shape)
    corner = voxels[:, None, :] + CORNERS[None, :, :]  # (m, 8, 3)
    keys = np.ravel_multi_index(tuple(np.moveaxis(corner, -1, 0)), lattice)
    unique, hexes = np.unique(keys, return_inverse=True)
    corners = np.stack(np.unravel_index(unique, lattice), axis=1).astype(np.int64)
    return voxels, hexes.reshape(-1, 8).astype(np.int64), corners


def graded_mesh(edges, *, mask=None, origin=None, direction=None) -> VoxelMesh:
    """Mesh a tensor-product grid of boxes whose edges need not be uniform (fine where it matters).

    Parameters
    ----------
    edges : sequence of three 1-D array_like
        Node coordinates along each grid axis, metres, strictly increasing (``len >= 2``).
    mask : (X, Y, Z) bool array_like, optional
        Which boxes are foreground, ``X = len(edges[0]) - 1`` ...; default all.
    origin : (3,) array_like, optional
        Model-frame position of grid coordinate (0, 0, 0), metres; default zeros.
    direction : (3, 3) array_like, optional
        Orthogonal matrix, columns the grid axes in the model frame; default identity.

    Returns
    -------
    VoxelMesh
        With ``sizes`` set (each box's edges); ``origin`` is the centre of box ``(0, 0, 0)``.
    """
    edges = [np.asarray(e, dtype=np.float64) for e in edges]
    if len(edges) != 3 or any(e.ndim != 1 or len(e) < 2 or not np.all(np.isfinite(e))
                              or not np.all(np.diff(e) > 0) for e in edges):
        raise ValueError("edges must be three finite, strictly increasing 1-D arrays of at least 2 values")
    shape = tuple(len(e) - 1 for e in edges)
    mask = _as_mask(np.ones(shape, dtype=bool) if mask is None else mask)
    if mask.shape != shape:
        raise ValueError(f"mask must have the grid's shape {shape}, got {mask.shape}")
    shift, direction = _check_frame(origin, direction)
    voxels, hexes, corners = _lattice(mask)
    grid = np.stack([e[c] for e, c in zip(edges, corners.T)], axis=1)
    widths = [np.diff(e) for e in edges]
    sizes = np.stack([w[v] for w, v in zip(widths, voxels.T)], axis=1)
    first = np.array([(e[0] + e[1]) / 2 for e in edges])
    return VoxelMesh(nodes=shift + grid @ direction.T, hexes=hexes, voxels=voxels, corners=corners,
                     shape=shape, spacing=np.array([w.min() for w in widths]),
                     origin=shift + direction @ first, direction=direction, sizes=sizes)


def coarsen(mask, spacing, factor: int = 2):
    """Merge ``factor**3`` blocks of voxels into one, for a mesh-convergence check.

    A coarse voxel is foreground when at least half of its block is (the mask is padded with
    background up to a multiple of ``factor``).

    Parameters
    ----------
    mask : (X, Y, Z) bool array_like
    spacing : float or (3,) array_like
        Fine voxel size, metres.
    factor : int
        Block edge, in voxels (>= 1).

    Returns
    -------
    mask : (ceil(X/f), ceil(Y/f), ceil(Z/f)) bool ndarray
    spacing : (3,) float64 ndarray
        ``factor * spacing``.
    shift : (3,) float64 ndarray
        Where the coarse voxel ``(0, 0, 0)`` centre lies relative to the fine one, along the grid
        axes, metres: pass ``origin=origin + direction @ shift`` to :func:`voxel_mesh` so both
        meshes cover the same place.
    """
    mask = _as_mask(mask)
    spacing = _as_spacing(spacing)
    if int(factor) != factor or factor < 1:
        raise ValueError(f"factor must be a positive integer, got {factor!r}")
    f = int(factor)
    padded = np.pad(mask, [(0, (-s) % f) for s in mask.shape])
    X, Y, Z = (s // f for s in padded.shape)
    counts = padded.reshape(X, f, Y, f, Z, f).sum(axis=(1, 3, 5))
    coarse = 2 * counts >= f**3
    if not coarse.any():
        raise ValueError(f"coarsening by {f} leaves the mask empty (no block at least half foreground)")
    return coarse, spacing * f, spacing * (f - 1) / 2


def check_poisson_ratio(poisson_ratio) -> float:
    """``poisson_ratio`` as a float in [0, 0.5), or ValueError."""
    nu = float(poisson_ratio)
    if not (0.0 <= nu < 0.5):
        raise ValueError(f"poisson_ratio must be in [0, 0.5) (0.5 is incompressible), got {poisson_ratio!r}")
    return nu


INTEGRATIONS = ("full", "selective")


def hex_stiffness(spacing, poisson_ratio: float, direction=None, *, integration: str = "full") -> np.ndarray:
    """Stiffness matrix of one voxel element for ``E = 1 Pa``.

    Parameters
    ----------
    spacing : (3,) array_like
        Box edges along the grid axes, metres.
    poisson_ratio : float
        In [0, 0.5).
    direction : (3, 3) array_like, optional
        Grid axes in the model frame (columns); default identity.
    integration : {"full", "selective"}
        ``"full"``: 2x2x2 Gauss points, exact on the box, which locks as ``nu -> 0.5`` (too stiff:
        +9 % on Hertz at nu = 0.49 with 1 mm cells under a 2.8 mm contact, measured in
        tests/test_fem_reference.py). ``"selective"``: the shear (``mu``) part so, the
        volumetric (``lambda``) part at the centre only (selective reduced integration, Hughes
        1980), which removes that locking and keeps no zero-energy mode (the shear part has none).

    Returns
    -------
    (24, 24) float64 ndarray
        N/m per Pa; dof ``3 a + c`` is component ``c`` (model frame) of local node ``a``
        (:data:`CORNERS`). Multiply by the element's ``E``.
    """
    spacing = _as_spacing(spacing)
    nu = check_poisson_ratio(poisson_ratio)
    if integration not in INTEGRATIONS:
        raise ValueError(f"integration must be one of {INTEGRATIONS}, got {integration!r}")
    box = MeshHex(_REF.p * spacing[:, None], _REF.t)
    basis = Basis(box, ElementVector(ElementHex1()))
    lam, mu = lame_parameters(1.0, nu)
    # scikit-fem's dof of (node t[a], component c) -> ours, 3 a + c
    order = basis.nodal_dofs[:, _REF.t[:, 0]].T.ravel()
    if integration == "full":
        K = asm(linear_elasticity(lam, mu), basis).toarray()[np.ix_(order, order)]
    else:
        K = mu * asm(linear_elasticity(0.0, 1.0), basis).toarray()[np.ix_(order, order)]
        divergence = ((2 * CORNERS - 1) / (4 * spacing)).ravel()  # d N_a / d x_c at the centre
        K = K + lam * np.prod(spacing) * np.outer(divergence, divergence)
    R = np.eye(3) if direction is None else np.asarray(direction, dtype=np.float64)
    Q = np.kron(np.eye(8), R)  # grid-axis components -> model-frame components
    K = Q @ K @ Q.T
    return 0.5 * (K + K.T)


#: Box edges at which :func:`box_stiffnesses` samples the element matrix (any 6 whose features are independent).
_SAMPLE_BOXES = np.array([[1, 1, 1], [2, 1, 1], [1, 2, 1], [1, 1, 2], [1, 2, 3], [3, 1, 2]], dtype=np.float64)


def _box_features(sizes: np.ndarray) -> np.ndarray:
    """(k, 6): the Q1 box matrix is ``sum_f feature_f M_f``, exactly (full integration): the
    derivative pair (p, q) integrates to ``V / (h_p h_q)``, i.e. ``V / h_p**2`` or the third edge."""
    hx, hy, hz = np.asarray(sizes, dtype=np.float64).T
    return np.stack([hy * hz / hx, hx * hz / hy, hx * hy / hz, hx, hy, hz], axis=-1)


def box_stiffnesses(sizes, poisson_ratio: float, direction=None, *, integration: str = "full") -> np.ndarray:
    """Element matrices of many boxes at once, for ``E = 1 Pa`` (graded grids).

    Six :func:`hex_stiffness` samples determine the matrix of every box: it is linear in the
    six size features of ``_box_features``.

    Parameters
    ----------
    sizes : (k, 3) array_like
        Box edges along the grid axes, metres.
    poisson_ratio : float
        In [0, 0.5).
    direction : (3, 3) array_like, optional
        Grid axes in the model frame (columns); default identity.
    integration : {"full", "selective"}
        As :func:`hex_stiffness`.

    Returns
    -------
    (k, 24, 24) float64 ndarray
        As :func:`hex_stiffness`, one per box.
    """
    samples = np.stack([hex_stiffness(box, poisson_ratio, direction, integration=integration)
                        for box in _SAMPLE_BOXES])
    basis = np.linalg.solve(_box_features(_SAMPLE_BOXES), samples.reshape(6, -1))
    return (_box_features(sizes) @ basis).reshape(-1, 24, 24)


def element_moduli(mesh: VoxelMesh, youngs_modulus) -> np.ndarray:
    E = np.asarray(youngs_modulus, dtype=np.float64)
    m = len(mesh.hexes)
    if E.ndim == 0:
        E = np.full(m, float(E))
    elif E.shape == tuple(mesh.shape):
        E = E[tuple(mesh.voxels.T)]
    elif E.shape != (m,):
        raise ValueError(f"youngs_modulus must be a scalar, an ({m},) array over the elements or "
                         f"a mask-shaped {tuple(mesh.shape)} array, got shape {E.shape}")
    if not (np.all(np.isfinite(E)) and np.all(E > 0)):
        raise ValueError("youngs_modulus must be positive and finite (pascals) on every element")
    return E


def assemble(mesh: VoxelMesh, *, youngs_modulus, poisson_ratio: float, integration: str = "full") -> sp.csr_matrix:
    """Global stiffness matrix.

    Parameters
    ----------
    mesh : VoxelMesh
    youngs_modulus : float, (m,) or mask-shaped array_like
        Pascals, per element (only the foreground values of a mask-shaped array are used).
    poisson_ratio : float
        In [0, 0.5).
    integration : {"full", "selective"}
        As :func:`hex_stiffness`.

    Returns
    -------
    (3 n, 3 n) scipy.sparse.csr_matrix
        N/m; dof ``3 i + c`` is component ``c`` of node ``i``.
    """
    E = element_moduli(mesh, youngs_modulus)
    if mesh.sizes is None:
        ke = hex_stiffness(mesh.spacing, poisson_ratio, mesh.direction, integration=integration).reshape(1, -1)
    else:
        sizes, which = np.unique(mesh.sizes, axis=0, return_inverse=True)
        ke = box_stiffnesses(sizes, poisson_ratio, mesh.direction,
                             integration=integration).reshape(len(sizes), -1)[which.ravel()]
    n = len(mesh.nodes)
    index = np.int32 if 3 * n < 2**31 else np.int64
    dofs = (3 * mesh.hexes[:, :, None] + np.arange(3)).reshape(-1, 24).astype(index)
    rows = np.repeat(dofs, 24, axis=1).ravel()
    cols = np.tile(dofs, (1, 24)).ravel()
    data = (E[:, None] * ke).ravel()
    return sp.coo_matrix((data, (rows, cols)), shape=(3 * n, 3 * n)).tocsr()


def rigid_modes(points: np.ndarray) -> np.ndarray:
    """(3 k, 6) translations and small rotations (about the centroid) of ``points`` (k, 3)."""
    p = points - points.mean(axis=0)
    p = p / max(float(np.abs(p).max()), 1e-300)
    B = np.zeros((len(p), 3, 6))
    B[:, :, :3] = np.eye(3)
    x, y, z = p.T
    B[:, 1, 3], B[:, 2, 3] = -z, y   # e_x cross p
    B[:, 0, 4], B[:, 2, 4] = z, -x   # e_y cross p
    B[:, 0, 5], B[:, 1, 5] = -y, x   # e_z cross p
    return B.reshape(-1, 6)


def dof_mask(name: str, mask, n: int) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.dtype != bool:
        raise ValueError(f"{name} must be a boolean mask over the nodes, got dtype {mask.dtype}")
    if mask.shape == (n,):
        return np.repeat(mask[:, None], 3, axis=1)
    if mask.shape == (n, 3):
        return mask.copy()
    raise ValueError(f"{name} must have shape ({n},) or ({n}, 3) (per component), got {mask.shape}")


def check_no_rigid_motion(mesh: VoxelMesh, fixed: np.ndarray) -> None:
    """Raise unless the constrained dofs ``fixed`` (n, 3) stop every face-connected piece moving rigidly."""
    mask = np.zeros(mesh.shape, dtype=bool)
    mask[tuple(mesh.voxels.T)] = True
    labels, count = ndimage.label(mask)  # 6-connected: pieces touching by an edge or corner hinge
    piece = labels[tuple(mesh.voxels.T)]
    for label in range(1, count + 1):
        nodes = np.unique(mesh.hexes[piece == label])
        rows = rigid_modes(mesh.nodes[nodes])[fixed[nodes].ravel()]
        if rows.shape[0] < 6 or np.linalg.matrix_rank(rows, tol=1e-8) < 6:
            raise ValueError(
                f"the constraints leave a rigid-body motion free (piece {label} of {count}, "
                f"{int(np.sum(piece == label))} face-connected voxels): the problem would be "
                "singular; clamp or prescribe more nodes")


def solve_constrained(K: sp.spmatrix, fixed: np.ndarray, u0: np.ndarray, near_null: np.ndarray, *,
                      rtol: float = 1e-10, maxiter: int = 2000, x0: np.ndarray | None = None
                      ) -> tuple[np.ndarray, int]:
    """Solve ``K u = 0`` on the free dofs with ``u = u0`` on the ``fixed`` ones (AMG + CG).

    Parameters
    ----------
    K : (N, N) scipy.sparse matrix
        Symmetric stiffness, N/m, with 3x3 node blocks (dof ``3 i + c``).
    fixed : (N,) bool ndarray
        Constrained dofs.
    u0 : (N,) float64 ndarray
        Their values, metres (ignored on the free dofs).
    near_null : (N, k) float64 ndarray
        Near-null space for smoothed aggregation (the rigid modes in the dofs' basis).
    rtol, maxiter : float, int
        Conjugate-gradient tolerance (residual 2-norm relative to the right-hand side) and
        iteration limit (RuntimeError beyond it).
    x0 : (N,) float64 ndarray, optional
        Starting guess for the free dofs (a previous solution); default ``u0``.

    Returns
    -------
    u : (N,) float64 ndarray
        Displacement, equal to ``u0`` on the fixed dofs.
    iterations : int
        Conjugate-gradient iterations.
    """
    u0 = np.where(fixed, u0, 0.0)
    # Symmetric elimination: zero the constrained rows and columns, put `scale` on their diagonal.
    keep = sp.diags((~fixed).astype(np.float64))
    scale = float(K.diagonal()[fixed].mean())
    A = (keep @ K @ keep + sp.diags(scale * fixed)).tocsr()
    A.eliminate_zeros()
    b = -(keep @ (K @ u0)) + scale * u0
    A = A.tobsr(blocksize=(3, 3))
    amg = pyamg.smoothed_aggregation_solver(A, B=near_null)
    iterations = 0

    def count(_):
        nonlocal iterations
        iterations += 1

    start = u0 if x0 is None else np.where(fixed, u0, x0)
    u, info = cg(A, b, x0=start, rtol=rtol, maxiter=maxiter, M=amg.aspreconditioner(), callback=count)
    if info != 0:
        residual = np.linalg.norm(b - A @ u) / np.linalg.norm(b)
        raise RuntimeError(f"CG did not converge in {maxiter} iterations (relative residual {residual:.2e})")
    u[fixed] = u0[fixed]
    return u, iterations


def solve(mesh: VoxelMesh, *, youngs_modulus, poisson_ratio: float, clamped, prescribed,
          displacement, rtol: float = 1e-10, maxiter: int = 2000, integration: str = "full") -> FemSolution:
    """Static displacement of ``mesh`` with clamped nodes and a rigidly moved node patch.

    Parameters
    ----------
    mesh : VoxelMesh
    youngs_modulus : float, (m,) or mask-shaped array_like
        Pascals (> 0), per element allowed (e.g. a stiff inclusion).
    poisson_ratio : float
        In [0, 0.5).
    clamped : (n,) or (n, 3) bool array_like
        Nodes (or node components) held at zero displacement. Must not be empty.
    prescribed : (n,) or (n, 3) bool array_like
        Nodes (or node components) moved by ``displacement``; disjoint from ``clamped``.
    displacement : (3,) array_like
        Prescribed displacement, metres, model frame; non-zero.
    rtol : float
        Conjugate-gradient tolerance on the residual 2-norm relative to the right-hand side.
    maxiter : int
        Conjugate-gradient iteration limit (RuntimeError beyond it).
    integration : {"full", "selective"}
        As :func:`hex_stiffness`.

    Returns
    -------
    FemSolution
    """
    start = time.perf_counter()
    n = len(mesh.nodes)
    clamped = dof_mask("clamped", clamped, n)
    prescribed = dof_mask("prescribed", prescribed, n)
    d = np.asarray(displacement, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.any(d):
        raise ValueError(f"displacement must be a finite, non-zero (3,) vector (metres), got {displacement!r}")
    if not clamped.any():
        raise ValueError("nothing is clamped: the body could move rigidly and the problem would be singular")
    if not prescribed.any():
        raise ValueError("prescribed is empty: no node is moved, so there is no reaction to measure")
    if (clamped & prescribed).any():
        raise ValueError(f"clamped and prescribed overlap on {int((clamped & prescribed).any(axis=1).sum())} "
                         "node(s): a dof cannot be both held and moved")
    check_poisson_ratio(poisson_ratio)
    E = element_moduli(mesh, youngs_modulus)
    fixed = clamped | prescribed
    check_no_rigid_motion(mesh, fixed)

    K = assemble(mesh, youngs_modulus=E, poisson_ratio=poisson_ratio, integration=integration)
    u0 = np.where(prescribed, d, 0.0).ravel()
    u, iterations = solve_constrained(K, fixed.ravel(), u0, rigid_modes(mesh.nodes), rtol=rtol, maxiter=maxiter)
    force = (K @ u).reshape(n, 3)
    reaction = np.where(prescribed, force, 0.0).sum(axis=0)
    return FemSolution(displacement=u.reshape(n, 3), reaction=reaction,
                       stiffness=float(reaction @ d / (d @ d)), dofs=3 * n, iterations=iterations,
                       seconds=time.perf_counter() - start)
