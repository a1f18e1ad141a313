"""The model's groups and their material, prepared once per model (no state, no ROS).

Masses and rest ellipsoids from the voxels (map f), the shape-matching groups (particle i
and its graph neighbours) as CSR with their extents and moduli, the calibration law of the
shape stiffness, the Poisson term's offsets, and the particles' memory order.  The solver
(:mod:`dual_model_sim.solver`) calls them; they are also its public names.
"""

from __future__ import annotations

import numpy as np

from msgs_py.model_file import DualModel

from .params import MIN_COMPLIANCE

#: Density used for particle masses (kg/m³, myocardium ~1060): masses, energies and the
#: inertia of the motion are physical; static forces do not depend on it.
DENSITY_KG_M3 = 1060.0

#: c of the calibration law k_i = c E V_i / λ_i (:func:`shape_stiffness`), dimensionless:
#: fitted once against the finite-element reference (tests/fem_reference.py) over the
#: beam in bending and stretch and the MM-WHS 1002 heart at 600–6 000 particles
#: (bench/material.py, docs/simulation.md).  1 would match a strain along each group's
#: widest direction exactly; the rest is the typical elongation of interior groups.
SHAPE_CALIBRATION = 1.23


def particle_mass_and_moments(model: DualModel) -> tuple[np.ndarray, np.ndarray]:
    """Masses (P,) kg and rest ellipsoid moments per unit mass C_j (P, 3, 3) m², model frame.

    C_j is the covariance of the voxel centres merged into particle j (map f) plus one
    voxel's own moment ``D diag(s²/12) Dᵀ``; it is the ``R diag(a²) Rᵀ / 5`` of the solid
    ellipsoid with those second moments.  Semi-axes are clamped to at least half the
    smallest voxel side (a particle of one voxel or of one voxel row stays a solid), and
    C_j is made exactly symmetric.  A particle without voxels gets one voxel's mass and
    moment.
    """
    n = model.n_particles
    spacing = np.asarray(model.spacing, dtype=np.float64)
    direction = np.asarray(model.direction, dtype=np.float64)
    voxel_volume = float(np.prod(spacing) * abs(np.linalg.det(direction)))
    counts = np.bincount(model.voxel_particle, minlength=n).astype(np.float64)
    mass = np.maximum(counts, 1.0) * voxel_volume * DENSITY_KG_M3
    pos = model.voxel_positions()
    f = model.voxel_particle
    safe = np.maximum(counts, 1.0)
    mean = np.zeros((n, 3))
    for d in range(3):
        mean[:, d] = np.bincount(f, weights=pos[:, d], minlength=n) / safe
    rel = pos - mean[f]
    cov = np.zeros((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = np.bincount(f, weights=rel[:, a] * rel[:, b], minlength=n) / safe
            cov[:, b, a] = cov[:, a, b]
    own = (direction * (spacing ** 2 / 12.0)) @ direction.T
    cov += own
    values, vectors = np.linalg.eigh(cov)
    floor = (0.5 * float(spacing.min())) ** 2 / 5.0  # semi-axis >= half a voxel side
    values = np.maximum(values, floor)
    moments = np.einsum("pik,pk,pjk->pij", vectors, values, vectors)
    moments = 0.5 * (moments + np.swapaxes(moments, 1, 2))
    return mass, np.ascontiguousarray(moments)


def group_extents(mass: np.ndarray, offsets: np.ndarray, group_ptr: np.ndarray,
                  group_idx: np.ndarray) -> np.ndarray:
    """Largest principal second moment λ_i of each group's members about its centroid.

    Parameters
    ----------
    mass : (P,) float64
        Particle masses, kg.
    offsets : (E, 3) float64
        Rest offsets x̄_j - c̄_i of the members, entry by entry of the CSR groups, m.
    group_ptr : (P + 1,) int
    group_idx : (E,) int
        Groups as CSR (group i = ``group_idx[group_ptr[i]:group_ptr[i + 1]]``).

    Returns
    -------
    (P,) float64
        λ_i = the largest eigenvalue of M_i = Σ_j m_j (x̄_j - c̄_i)(x̄_j - c̄_i)ᵀ, kg m²;
        0 for a group of one particle.
    """
    outer = mass[group_idx][:, None, None] * offsets[:, :, None] * offsets[:, None, :]
    moment = np.add.reduceat(outer, np.asarray(group_ptr[:-1], dtype=np.int64), axis=0)
    return np.linalg.eigvalsh(moment)[:, -1]


def volume_offsets(mass: np.ndarray, moments: np.ndarray, offsets: np.ndarray, group_ptr: np.ndarray,
                   group_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the Poisson term needs of the rest groups: ``(u (E, 3), base (P,))``.

    ``u`` of entry (i, j) is M_i⁻¹ r_j with r_j = x̄_j − c̄_i and the regularised rest
    moment M_i = Σ_j m_j (r_j r_jᵀ + C_j) (the members' own ellipsoids keep a flat group's
    M_i invertible); ``base_i`` = tr(Σ_j m_j r_j r_jᵀ M_i⁻¹), the value of tr(R_iᵀ B_i) at
    rest, so e_i = tr(R_iᵀ B_i) − base_i is 0 at rest and base_i / 3 · tr ε under a small
    strain ε (3 for a round group of many members, 2 along a flat one's plane).
    """
    start = np.asarray(group_ptr[:-1], dtype=np.int64)
    m = mass[group_idx]
    outer = m[:, None, None] * offsets[:, :, None] * offsets[:, None, :]
    spread = np.add.reduceat(outer, start, axis=0)
    regular = spread + np.add.reduceat(m[:, None, None] * moments[group_idx], start, axis=0)
    inverse = np.linalg.inv(regular)
    inverse = 0.5 * (inverse + np.swapaxes(inverse, 1, 2))
    owner = np.repeat(np.arange(len(start)), np.diff(np.asarray(group_ptr, dtype=np.int64)))
    u = np.ascontiguousarray(np.einsum("eij,ej->ei", inverse[owner], offsets))
    base = np.einsum("pij,pji->p", spread, inverse)
    return u, base


def group_moduli(volume: np.ndarray, moduli: np.ndarray, group_ptr: np.ndarray,
                 group_idx: np.ndarray) -> np.ndarray:
    """Each group's Young's modulus where its members differ (a material per structure).

    A group's shape matching spans its members' material, which acts in series: its
    compliance is the members' volume-weighted mean compliance, so its modulus is the
    volume-weighted harmonic mean ``E_i = Σ_j V_j / Σ_j (V_j / E_j)``.  Giving a group
    its own particle's modulus instead stiffens the material one particle around a stiff
    structure: on the palpable-lump case (tests/test_material.py) the lump read 9–20 %
    stiffer than finite elements that way, and within 13 % with the harmonic mean.

    Parameters
    ----------
    volume, moduli : (P,) float64
        Particle volumes (m³) and moduli (Pa), in the order of the groups.
    group_ptr, group_idx : CSR groups (group i = ``group_idx[group_ptr[i]:group_ptr[i + 1]]``).

    Returns
    -------
    (P,) float64, Pa.
    """
    start = np.asarray(group_ptr[:-1], dtype=np.int64)
    members = volume[group_idx]
    return np.add.reduceat(members, start) / np.add.reduceat(members / moduli[group_idx], start)


def shape_stiffness(volume: np.ndarray, extent: np.ndarray, youngs_modulus: float | np.ndarray) -> np.ndarray:
    """The calibration law: group stiffness per unit member mass, k_i = c E V_i / λ_i.

    A group matched to a small strain ε stores ½ k_i Σ_j m_j |ε r_j|² = ½ k_i tr(ε M_i ε)
    (r_j = x̄_j - c̄_i, M_i = Σ m_j r_j r_jᵀ); a uniaxial strain along the group's widest
    axis stores ½ k_i λ_i ε², which the continuum stores as ½ E ε² in the particle's
    volume V_i when k_i = E V_i / λ_i.  The constant c = :data:`SHAPE_CALIBRATION`,
    fitted once against finite elements, absorbs what one number per group cannot
    (interior groups are not round, and the particles relax away from the affine field).
    See docs/simulation.md for the derivation and the checks.

    Parameters
    ----------
    volume : (P,) float64
        Particle volumes V_i (voxel count × voxel volume), m³.
    extent : (P,) float64
        λ_i from :func:`group_extents`, kg m².
    youngs_modulus : float or (P,) float64
        E, Pa, > 0: one for all, or each particle's own (a material per structure).

    Returns
    -------
    (P,) float64
        k_i, s⁻²; a group without extent (a lone particle) gets the largest finite k of
        the model (it has no shape to keep, only its neighbours' goals to follow).
    """
    volume = np.asarray(volume, dtype=np.float64)
    extent = np.asarray(extent, dtype=np.float64)
    if volume.shape != extent.shape or volume.ndim != 1:
        raise ValueError(f"volume and extent must be (P,) arrays, got {volume.shape} and {extent.shape}")
    modulus = np.broadcast_to(np.asarray(youngs_modulus, dtype=np.float64), volume.shape)
    if not (np.all(np.isfinite(modulus)) and np.all(modulus > 0.0)):
        raise ValueError(f"youngs_modulus must be positive finite pascals, got {youngs_modulus}")
    floor = 1e-12 * float(extent.max()) if extent.size and extent.max() > 0.0 else 0.0
    solid = extent > floor
    k = np.empty_like(volume)
    k[solid] = SHAPE_CALIBRATION * modulus[solid] * volume[solid] / extent[solid]
    k[~solid] = k[solid].max() if solid.any() else 1.0 / MIN_COMPLIANCE
    return k


def _voxel_offsets(model: DualModel, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every particle's voxels relative to its rest position, for radius grabs.

    Returns ``(offsets (N, 3) m, ptr (P + 1,) int64, reach (P,) m)``: particle j's voxel
    centres are ``rest[j] + offsets[ptr[j]:ptr[j + 1]]``, none farther than ``reach[j]``.
    """
    n = rest.shape[0]
    f = np.asarray(model.voxel_particle, dtype=np.int64)
    order = np.argsort(f, kind="stable")
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(f, minlength=n), out=ptr[1:])
    offsets = model.voxel_positions()[order] - rest[f[order]]
    reach = np.zeros(n)
    np.maximum.at(reach, f[order], np.sqrt(np.einsum("ij,ij->i", offsets, offsets)))
    return offsets, ptr, reach


def particle_order(group_ptr: np.ndarray, group_idx: np.ndarray) -> np.ndarray:
    """(P,) int64 renumbering of the particles for memory locality: reverse Cuthill–McKee.

    A group gathers its members' rows and scatters their goals; numbering graph
    neighbours close together keeps those rows in the same cache lines (measured: step
    5–6 % faster on real models; a Morton order of the positions was slower).  Callers
    never see it: every accessor, touch and pin speaks model indices.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    n = group_ptr.shape[0] - 1
    graph = csr_matrix((np.ones(group_idx.shape[0], dtype=np.int8), group_idx.astype(np.int32),
                        group_ptr.astype(np.int32)), shape=(n, n))
    return np.asarray(reverse_cuthill_mckee(graph, symmetric_mode=True), dtype=np.int64)


def build_groups(edges: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shape-matching groups: particle i and its graph neighbours, as CSR.

    Returns ``indptr`` (n+1,) int64, ``members`` int32 (sorted per row) and
    ``transpose`` int64: ``transpose[e]`` is the entry (j, i) for entry e = (i, j).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if edges.size and (edges.min() < 0 or edges.max() >= n):
        raise ValueError("edges name particles out of range")
    edges = edges[edges[:, 0] != edges[:, 1]]
    self_loops = np.arange(n, dtype=np.int64)
    rows = np.concatenate([self_loops, edges[:, 0], edges[:, 1]])
    cols = np.concatenate([self_loops, edges[:, 1], edges[:, 0]])
    keys = np.unique(rows * n + cols)
    rows, cols = keys // n, keys % n
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    transpose = np.lexsort((rows, cols)).astype(np.int64)  # symmetric pattern: t-th (col,row) = (row,col)ᵀ
    return indptr, cols.astype(np.int32), transpose


def rigid_shape_error(x: np.ndarray, rest: np.ndarray, mass: np.ndarray) -> float:
    """Mass-weighted RMS distance (m) between ``x`` and the best rigid motion of ``rest``."""
    w = mass / mass.sum()
    cx, cr = w @ x, w @ rest
    a = (x - cx).T @ ((rest - cr) * w[:, None])
    u, _, vt = np.linalg.svd(a)
    if np.linalg.det(u @ vt) < 0:
        u[:, -1] *= -1.0
    r = u @ vt
    aligned = (rest - cr) @ r.T + cx
    return float(np.sqrt(w @ np.einsum("ij,ij->i", x - aligned, x - aligned)))
