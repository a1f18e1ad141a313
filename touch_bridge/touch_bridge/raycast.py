"""First-hit ray casting on a triangle mesh.

Two backends: Embree through ``trimesh.ray.ray_pyembree`` (a BVH, built per
mesh pose; the default where ``embreex`` imports) and a brute-force numba
Möller–Trumbore kernel (no build cost, linear in triangles per ray) that
serves where Embree is missing and as the cross-check in the tests.

A cast can skip what the page does not show (:class:`HitFilter`): triangles of hidden
structures, and hits whose *rest* (material) position lies on the clipped side of a clip
plane -- the page clips in the rest frame, so a clip follows the heart as it deforms, and
a ray through the opening reaches what lies behind it.  Filtered casts run on the numba
kernel (Embree returns only the first hit).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

# Embree is optional: without it the numba kernel does the work.  Looked up, not imported:
# trimesh pulls in scipy.spatial and networkx, 0.66 s of the bridge's 1.2 s of imports, which
# a bridge pays only once it casts its first ray with Embree (the first cut).
HAVE_EMBREE = all(importlib.util.find_spec(name) is not None for name in ("embreex", "trimesh"))


def preload() -> None:
    """Import what the Embree backend needs (the bridge calls it in a thread once its
    first model is in, so that its first cut does not wait for the import)."""
    if HAVE_EMBREE:
        import trimesh.ray.ray_pyembree  # noqa: F401


def _embree_intersector(vertices: np.ndarray, faces: np.ndarray):
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    return RayMeshIntersector(trimesh.Trimesh(vertices, faces, process=False, validate=False))


@dataclass(frozen=True)
class HitFilter:
    """What a cast skips.

    Attributes
    ----------
    keep_faces : (F,) bool or None
        Triangles that may be hit (None: all).
    rest_vertices : (V, 3) float or None
        The rest positions of the vertices: where the clip planes are tested.
    planes : (K, 4) float
        Clip planes ``(nx, ny, nz, c)`` of the rest frame: a hit is kept where
        ``n . x_rest + c >= 0`` for every plane.  K = 0: none.
    """

    keep_faces: np.ndarray | None = None
    rest_vertices: np.ndarray | None = None
    planes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    @property
    def active(self) -> bool:
        return self.keep_faces is not None or len(self.planes) > 0


_NO_PLANES = np.zeros((0, 4))


@dataclass(frozen=True)
class RayHits:
    """Result of :func:`cast_rays` for N rays.

    Attributes
    ----------
    hit : (N,) bool
        Whether the ray hit the mesh (in front of its origin).
    points : (N, 3) float64
        First hit point; NaN where ``hit`` is False.
    triangles : (N,) int64
        Index of the hit triangle; -1 where ``hit`` is False.
    distances : (N,) float64
        Distance from the origin along the unit direction; inf where no hit.
    """

    hit: np.ndarray
    points: np.ndarray
    triangles: np.ndarray
    distances: np.ndarray


def _validate(vertices, faces, origins, directions):
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    origins = np.ascontiguousarray(np.asarray(origins, dtype=np.float64).reshape(-1, 3))
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"cast_rays: vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"cast_rays: faces must be (F, 3) with F > 0, got {faces.shape}")
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise ValueError("cast_rays: faces name vertices out of range")
    if origins.shape != directions.shape:
        raise ValueError(f"cast_rays: origins {origins.shape} and directions {directions.shape} differ")
    if not (np.all(np.isfinite(origins)) and np.all(np.isfinite(directions))):
        raise ValueError("cast_rays: rays must be finite")
    norms = np.linalg.norm(directions, axis=1)
    if np.any(norms < 1e-12):
        raise ValueError("cast_rays: a ray direction has zero length")
    return vertices, faces, origins, np.ascontiguousarray(directions / norms[:, None])


class MeshRaycaster:
    """Ray caster for one pose of a mesh (build once, cast many).

    Parameters
    ----------
    vertices : (V, 3) float
        Vertex positions (this pose).
    faces : (F, 3) int
        Triangles.
    backend : {"auto", "embree", "numba"}
        "auto" picks Embree when it is installed.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, backend: str = "auto") -> None:
        if backend not in ("auto", "embree", "numba"):
            raise ValueError(f"cast_rays: unknown backend {backend!r} (auto, embree, numba)")
        if backend == "embree" and not HAVE_EMBREE:
            raise ValueError("cast_rays: the embree backend needs embreex and trimesh installed")
        self.vertices, self.faces, _, _ = _validate(vertices, faces, np.zeros((0, 3)), np.zeros((0, 3)))
        self.backend = "embree" if backend == "auto" and HAVE_EMBREE else ("numba" if backend == "auto" else backend)
        self._embree = None
        if self.backend == "embree":
            self._embree = _embree_intersector(self.vertices, self.faces)

    def cast(self, origins: np.ndarray, directions: np.ndarray, *, skip: HitFilter | None = None) -> RayHits:
        """First hits of rays ``origins + t * directions``, t > 0 (see :class:`RayHits`);
        with ``skip``, the first hit that :class:`HitFilter` keeps."""
        _, _, origins, directions = _validate(self.vertices, self.faces, origins, directions)
        n = origins.shape[0]
        keep, rest, planes = self._filter_arrays(skip)
        if self._embree is not None and n and keep is None:
            triangles = np.asarray(self._embree.intersects_first(origins, directions), dtype=np.int64)
            distances = np.full(n, np.inf)
            hit = triangles >= 0
            if np.any(hit):
                # exact distance to the hit triangle's plane (Embree works in float32)
                tri = self.vertices[self.faces[triangles[hit]]]
                normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                denom = np.einsum("ij,ij->i", normal, directions[hit])
                ok = np.abs(denom) > 1e-30
                t = np.where(ok, np.einsum("ij,ij->i", normal, tri[:, 0] - origins[hit]) / np.where(ok, denom, 1.0),
                             np.inf)
                distances[hit] = t
                bad = ~np.isfinite(distances) | (distances < 0)
                hit &= ~bad
                triangles[bad] = -1
                distances[bad] = np.inf
        else:
            faces = self.faces.shape[0]
            distances, triangles = _first_hits(self.vertices, self.faces, origins, directions,
                                               np.ones(faces, np.bool_) if keep is None else keep,
                                               self.vertices if rest is None else rest, planes)
            hit = triangles >= 0
        points = np.full((n, 3), np.nan)
        points[hit] = origins[hit] + directions[hit] * distances[hit, None]
        return RayHits(hit, points, triangles, distances)

    def _filter_arrays(self, skip: HitFilter | None):
        """(keep (F,) bool, rest (V, 3), planes (K, 4)) for the kernel; keep None: no filter."""
        if skip is None or not skip.active:
            return None, None, _NO_PLANES
        faces = self.faces.shape[0]
        keep = np.ones(faces, np.bool_) if skip.keep_faces is None else \
            np.ascontiguousarray(skip.keep_faces, dtype=np.bool_)
        if keep.shape != (faces,):
            raise ValueError(f"cast_rays: keep_faces must be ({faces},), got {keep.shape}")
        planes = np.ascontiguousarray(np.asarray(skip.planes, dtype=np.float64).reshape(-1, 4))
        if not np.all(np.isfinite(planes)):
            raise ValueError("cast_rays: clip planes must be finite")
        rest = self.vertices if skip.rest_vertices is None else \
            np.ascontiguousarray(skip.rest_vertices, dtype=np.float64)
        if rest.shape != self.vertices.shape:
            raise ValueError(f"cast_rays: rest_vertices must be {self.vertices.shape}, got {rest.shape}")
        return keep, rest, planes


def cast_rays(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray, *,
              backend: str = "auto", skip: HitFilter | None = None) -> RayHits:
    """First intersection of each ray with a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    origins, directions : (N, 3) float
        Ray origins and (not necessarily unit) directions.
    backend : {"auto", "embree", "numba"}
    skip : HitFilter, optional
        Hidden triangles and clip planes the hit must respect.

    Returns
    -------
    RayHits
    """
    return MeshRaycaster(vertices, faces, backend=backend).cast(origins, directions, skip=skip)


@njit(cache=True, parallel=True)
def _first_hits(vertices, faces, origins, directions, keep, rest, planes):
    n = origins.shape[0]
    distances = np.full(n, np.inf)
    triangles = np.full(n, -1, dtype=np.int64)
    for r in prange(n):
        ox, oy, oz = origins[r, 0], origins[r, 1], origins[r, 2]
        dx, dy, dz = directions[r, 0], directions[r, 1], directions[r, 2]
        best = np.inf
        best_tri = -1
        for f in range(faces.shape[0]):
            if not keep[f]:
                continue
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            e1x = vertices[b, 0] - vertices[a, 0]
            e1y = vertices[b, 1] - vertices[a, 1]
            e1z = vertices[b, 2] - vertices[a, 2]
            e2x = vertices[c, 0] - vertices[a, 0]
            e2y = vertices[c, 1] - vertices[a, 1]
            e2z = vertices[c, 2] - vertices[a, 2]
            px = dy * e2z - dz * e2y
            py = dz * e2x - dx * e2z
            pz = dx * e2y - dy * e2x
            det = e1x * px + e1y * py + e1z * pz
            if abs(det) < 1e-300:
                continue
            inv = 1.0 / det
            tx, ty, tz = ox - vertices[a, 0], oy - vertices[a, 1], oz - vertices[a, 2]
            u = (tx * px + ty * py + tz * pz) * inv
            if u < 0.0 or u > 1.0:
                continue
            qx = ty * e1z - tz * e1y
            qy = tz * e1x - tx * e1z
            qz = tx * e1y - ty * e1x
            v = (dx * qx + dy * qy + dz * qz) * inv
            if v < 0.0 or u + v > 1.0:
                continue
            t = (e2x * qx + e2y * qy + e2z * qz) * inv
            if t > 0.0 and t < best and _kept(rest, a, b, c, u, v, planes):
                best = t
                best_tri = f
        distances[r] = best
        triangles[r] = best_tri
    return distances, triangles


@njit(cache=True, inline="always")
def _kept(rest, a, b, c, u, v, planes):
    """Whether the rest position at barycentric (u, v) of triangle (a, b, c) is on the kept side
    of every clip plane."""
    w = 1.0 - u - v
    for k in range(planes.shape[0]):
        side = planes[k, 3]
        for axis in range(3):
            side += planes[k, axis] * (w * rest[a, axis] + u * rest[b, axis] + v * rest[c, axis])
        if side < 0.0:
            return False
    return True
