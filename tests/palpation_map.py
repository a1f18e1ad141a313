"""The palpation map of the phantom's lump (issue 20, item 4): the case, its FE reference, its numbers.

Shared by ``tests/test_palpation_map.py`` and ``bench/palpation.py`` (:func:`lump_rows`).

=====================  ==============================================  ==============================================
                       simulation                                      finite elements
=====================  ==============================================  ==============================================
body                   ``palpation_cli.phantom_wall``: the phantom     the same voxels on a graded grid: one cell per
                       (scale 2, 0.4 x 0.4 x 1 mm) LV free wall, a     voxel within ``FE_FINE_HALF_M`` of the press
                       40 mm box around the wall's centre, labels      point, ``FE_COARSE`` voxels per cell beyond
                       1 and 7; its dual model (``PARTICLES``,         (a cell foreground where half its voxels are,
                       ``EDGE_FACTOR``)                                the inclusion's where half of those are)
held                   a pin at every particle with a voxel on the     the nodes on those faces clamped
                       box faces that cut the wall
press                  a probe sphere of ``RADIUS_M``, ``DEPTH_M``     ``fem_contact.solve_contact``: a rigid
                       from first touch along the inward normal at     frictionless sphere, the same radius and
                       the probe's scale, settled                      depth from first touch, along the same normal
material               E, ``materials`` {label_7: 10 E}, nu 0.45       E per cell, 10 E in the inclusion, nu 0.45
=====================  ==============================================  ==============================================

The raster: ``RASTER_PITCH_M`` apart out to ``RASTER_HALF_M`` around the wall's centre moved
by ``RASTER_OFFSET_M`` along the wall (so no raster point lies on the inclusion's
projection: the nearest is 1.8 mm from it).  The map's *contrast* is its peak over its
median.  FE presses the map's peak point and the ``FE_CONTROLS`` raster points whose
simulated stiffness ranks at the median (the median point and its neighbours in rank); FE's
contrast is the peak's stiffness over the median of the controls'.  FE solves are cached on
disk under ``.pytest_cache/palpation_map/``, keyed by the inputs and the FE code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

import fem_contact
import fem_reference as fem
from dual_model_builder.phantom import INCLUSION_LABEL
from dual_model_builder.pipeline import build_dual_model
from dual_model_sim import palpation
from dual_model_sim.params import MYOCARDIUM_YOUNGS_MODULUS, SolverParams
from palpate.palpation_cli import WallPiece, phantom_wall

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / ".pytest_cache" / "palpation_map"

INCLUSION_MM = 3.5
INCLUSION_YOUNGS_MODULUS = 10.0 * MYOCARDIUM_YOUNGS_MODULUS
POISSON_RATIO = 0.45
RADIUS_M = 3e-3
DEPTH_M = 2e-3
#: The dual model of the wall piece: ~1.6 mm between particles, ~1 mm mesh edges (both finer
#: than the 3 mm probe; at the builder's default edge factor, 1.9, the map's own noise is
#: as large as the lump).
PARTICLES = 5000
EDGE_FACTOR = 1.0
RASTER_HALF_M = 6e-3
RASTER_PITCH_M = 3e-3
RASTER_OFFSET_M = (1.5e-3, 1.5e-3)
FE_CONTROLS = 3
#: Graded FE grid: cells of one voxel within this distance of the press point (per axis), of
#: ``FE_COARSE`` voxels beyond.
FE_FINE_HALF_M = 5e-3
FE_COARSE = (2, 3, 2)


@lru_cache(maxsize=2)
def piece(inclusion_mm: float = INCLUSION_MM) -> WallPiece:
    return phantom_wall(inclusion_mm=inclusion_mm)


@lru_cache(maxsize=2)
def model(inclusion_mm: float = INCLUSION_MM):
    return build_dual_model(piece(inclusion_mm).volume, particles=PARTICLES, edge_factor=EDGE_FACTOR, seed=0)


def inclusion_projection() -> np.ndarray:
    """Where the inclusion's centre projects onto the wall's surface along its normal, metres."""
    return np.array(piece().inclusion["surface_m"])


def raster(inclusion_mm: float = INCLUSION_MM) -> np.ndarray:
    wall = piece(inclusion_mm)
    u, v = _tangents(wall.inward)
    centre = wall.point + RASTER_OFFSET_M[0] * u + RASTER_OFFSET_M[1] * v
    return palpation.surface_raster(model(inclusion_mm), centre, wall.inward, half_width=RASTER_HALF_M,
                                    pitch=RASTER_PITCH_M)


def _tangents(inward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    axis = int(np.argmax(np.abs(inward)))
    u, v = (np.eye(3)[a] for a in range(3) if a != axis)
    return u, v


def params(*, inclusion: bool = True) -> SolverParams:
    table = {f"label_{INCLUSION_LABEL}": INCLUSION_YOUNGS_MODULUS} if inclusion else {}
    return SolverParams(poisson_ratio=POISSON_RATIO, damping=palpation.PRESS_DAMPING, materials=table)


def pins(inclusion_mm: float = INCLUSION_MM) -> np.ndarray:
    return palpation.boundary_particles(model(inclusion_mm), piece(inclusion_mm).cut_axes)


@lru_cache(maxsize=4)
def sim_map(*, inclusion: bool = True) -> palpation.StiffnessMap:
    """The simulated map over :func:`raster` (``inclusion``: with the inclusion's material)."""
    return palpation.stiffness_map(model(), raster(), radius=RADIUS_M, depth=DEPTH_M,
                                   params=params(inclusion=inclusion), pins=pins())


def sim_at(points: np.ndarray, *, inclusion: bool = True) -> palpation.StiffnessMap:
    return palpation.stiffness_map(model(), points, radius=RADIUS_M, depth=DEPTH_M,
                                   params=params(inclusion=inclusion), pins=pins())


def control_indices(stiffness: np.ndarray, count: int = FE_CONTROLS) -> np.ndarray:
    """The ``count`` raster points whose stiffness ranks nearest the median (the median's own first)."""
    order = np.argsort(stiffness, kind="stable")
    middle = len(order) // 2
    ranks = sorted(range(len(order)), key=lambda r: (abs(r - middle), r))[:count]
    return order[ranks]


# ---------------------------------------------------------------------- finite elements


def _boundaries(n: int, centre: float, half: int, coarse: int) -> np.ndarray:
    """Cell boundaries 0..n in voxels: single voxels within ``half`` of ``centre``, ``coarse`` beyond."""
    lo, hi = max(int(round(centre)) - half, 0), min(int(round(centre)) + half, n)
    cuts = np.unique(np.concatenate([[0], np.arange(lo, -1, -coarse), np.arange(lo, hi + 1),
                                     np.arange(hi, n + 1, coarse), [n]]))
    # an end cell under half its neighbour joins it
    if len(cuts) > 2 and 2 * (cuts[1] - cuts[0]) < cuts[2] - cuts[1]:
        cuts = np.delete(cuts, 1)
    if len(cuts) > 2 and 2 * (cuts[-1] - cuts[-2]) < cuts[-2] - cuts[-3]:
        cuts = np.delete(cuts, -2)
    return cuts


def fe_mesh(wall: WallPiece, point: np.ndarray, *, inclusion: bool = True):
    """(graded mesh, per-cell moduli, clamped nodes) of ``wall`` refined around ``point``."""
    volume = wall.volume
    centre = (np.asarray(point) - volume.origin) / volume.spacing
    half = np.rint(FE_FINE_HALF_M / volume.spacing).astype(int)
    cuts = [_boundaries(n, c, h, k) for n, c, h, k in zip(volume.shape, centre, half, FE_COARSE)]
    counts = volume.mask.astype(np.int32)
    stiff = (volume.label_map == INCLUSION_LABEL).astype(np.int32)
    for axis, c in enumerate(cuts):
        counts = np.add.reduceat(counts, c[:-1], axis=axis)
        stiff = np.add.reduceat(stiff, c[:-1], axis=axis)
    widths = [np.diff(c) for c in cuts]
    size = widths[0][:, None, None] * widths[1][None, :, None] * widths[2][None, None, :]
    mask = 2 * counts >= size
    edges = [(c - 0.5) * s for c, s in zip(cuts, volume.spacing)]
    mesh = fem.graded_mesh(edges, mask=mask, origin=volume.origin)
    hard = (2 * stiff >= np.maximum(counts, 1))[tuple(mesh.voxels.T)]
    moduli = np.where(inclusion & hard, INCLUSION_YOUNGS_MODULUS, MYOCARDIUM_YOUNGS_MODULUS)
    clamped = np.zeros(len(mesh.nodes), dtype=bool)
    lattice = np.array(mask.shape)
    for a in wall.cut_axes:
        clamped |= (mesh.corners[:, a] == 0) | (mesh.corners[:, a] == lattice[a])
    return mesh, moduli, clamped


def fe_stiffness(point, normal, *, inclusion: bool = True) -> float:
    """FE contact stiffness (N/m) of a sphere pressed at ``point`` along ``normal`` (cached on disk)."""
    point = np.asarray(point, dtype=np.float64)
    normal = np.asarray(normal, dtype=np.float64)
    mesh, moduli, clamped = fe_mesh(piece(), point, inclusion=inclusion)
    path = CACHE / f"{_cache_key(mesh, moduli, clamped, point, normal)}.npz"
    if path.is_file():
        with np.load(path) as stored:
            return float(stored["stiffness"])
    surface = fem_contact.surface_nodes(mesh)
    centre = fem_contact.touching_centre(mesh.nodes[surface], point, normal, RADIUS_M)
    start = time.perf_counter()
    solution = fem_contact.solve_contact(mesh, youngs_modulus=moduli, poisson_ratio=POISSON_RATIO,
                                         clamped=clamped, centre=centre, radius=RADIUS_M,
                                         axis_direction=normal, depth=DEPTH_M)
    stiffness = solution.force / DEPTH_M
    CACHE.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(partial, stiffness=stiffness, seconds=time.perf_counter() - start, dofs=solution.dofs)
    partial.replace(path)  # atomic: a reader never sees half a file
    return stiffness


def _cache_key(mesh, moduli, clamped, point: np.ndarray, normal: np.ndarray) -> str:
    digest = hashlib.sha256()
    for source in (Path(fem_contact.__file__), Path(fem.__file__)):
        digest.update(source.read_bytes())
    for array in (mesh.nodes, mesh.hexes, moduli, clamped, point, normal,
                  np.array([RADIUS_M, DEPTH_M, POISSON_RATIO])):
        digest.update(np.ascontiguousarray(array).tobytes())
    return f"press-{digest.hexdigest()[:24]}"


# ---------------------------------------------------------------------- the numbers


def lump_rows(lump_map: palpation.StiffnessMap | None = None) -> dict:
    """The lump map's numbers against FE contact (for ``bench/palpation.py`` and the tests).

    Keys: ``presses``, ``peak_offset_mm`` (the map's peak from the inclusion's projection),
    ``sim_peak_n_per_m``, ``sim_median_n_per_m``, ``sim_contrast``; ``fe_peak_n_per_m``,
    ``fe_controls_n_per_m`` (FE at the controls), ``fe_contrast``, ``contrast_ratio`` (sim / FE);
    ``sim_contrast_fe_points_without_material`` (the same points pressed without the inclusion's
    material: ~1); ``map_seconds`` (the presses' wall time), ``seconds_per_press``,
    ``fe_seconds`` (this call's FE: 0 when cached); the case (``particles``, ``radius_mm``,
    ``depth_mm``, ``pitch_mm``, ``stiffness_n_per_m`` the whole map).
    """
    result = sim_map(inclusion=True) if lump_map is None else lump_map
    peak = result.peak
    controls = control_indices(result.stiffness)
    start = time.perf_counter()
    fe_peak = fe_stiffness(result.points[peak], result.normals[peak])
    fe_controls = [fe_stiffness(result.points[i], result.normals[i]) for i in controls]
    fe_seconds = time.perf_counter() - start
    fe_contrast = fe_peak / float(np.median(fe_controls))
    chosen = np.concatenate([[peak], controls])
    plain = sim_at(result.points[chosen], inclusion=False).stiffness
    return {
        "presses": len(result), "particles": PARTICLES, "radius_mm": RADIUS_M * 1e3, "depth_mm": DEPTH_M * 1e3,
        "pitch_mm": RASTER_PITCH_M * 1e3,
        "peak_offset_mm": float(np.linalg.norm(result.points[peak] - inclusion_projection()) * 1e3),
        "sim_peak_n_per_m": float(result.stiffness[peak]), "sim_median_n_per_m": result.median,
        "sim_contrast": result.contrast,
        "fe_peak_n_per_m": fe_peak, "fe_controls_n_per_m": fe_controls, "fe_contrast": fe_contrast,
        "contrast_ratio": result.contrast / fe_contrast,
        "sim_contrast_fe_points_without_material": float(plain[0] / np.median(plain[1:])),
        "map_seconds": result.seconds, "seconds_per_press": result.seconds / len(result),
        "fe_seconds": fe_seconds, "stiffness_n_per_m": result.stiffness.round(3).tolist(),
    }
