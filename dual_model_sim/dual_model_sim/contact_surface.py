"""The probes' contact surface: the reduced mesh, sampled as finely as the probe needs.

The reduced mesh is as coarse as the display allows (the shortest-edge reduction stops at
edges of ``edge_factor`` × the marching-cubes mean: on a flat face they grow to 4 mm and
more), while a 3 mm probe pressed 1 mm touches a patch of 1.7 mm radius.  Its vertices
alone would let such a probe sink between them (one to three vertices carried the whole
contact and the force read 0.43–0.56 × finite elements).  So each triangle a probe may touch
is split into n² congruent triangles, n = ⌈longest edge / spacing⌉ with the spacing a
fraction of the probe's radius (:data:`SPACING`), and each new point is skinned by the
blend of its corners' bones: point ``Σ_c b_c v_c`` (barycentric b on the rest triangle)
has weight ``Σ_c b_c w_ck`` on bone k, the largest :data:`~contact.CONTACT_INFLUENCES`
kept and renormalised.  That is the surface the display's linear blend skinning draws
between the vertices to first order, so the probe presses the surface the user sees, with
a patch of its own size.

Every point has an id that depends only on where it lies, so a candidate set built anew
(a moved probe, a restored simulation) names the same points the same way and a probe's
friction state (its sticking points, by id) carries over:

- ``v`` < V: the mesh's own vertex v;
- the point at ``i / n`` along edge ``e`` (its lower-numbered end first, the fraction in
  lowest terms): ``V + (e·B + n)·B + i``;
- the point ``(n − i − j, i, j) / n`` of triangle ``t`` (its corners' order, lowest
  terms): ``V + E·B² + ((t·B + n)·B + i)·B + j``,

with B = :data:`BASE`, E the number of edges.  Each point's data is computed from its id.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BASE", "SPACING", "ContactSurface"]

#: The sample spacing as a fraction of the probe's radius: the probe then sinks at most
#: (h / √3)² / (2 R) ≈ R / 54 between samples.
SPACING = 1.0 / 3.0
#: Radix of the ids; a triangle is split into at most (BASE − 1)² parts.
BASE = 64


def _lattice(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j) of the points of an n-split triangle, and its n² triangles as rows of them."""
    ij = np.array([(i, j) for j in range(n + 1) for i in range(n + 1 - j)], dtype=np.int64)
    where = {(int(i), int(j)): r for r, (i, j) in enumerate(ij)}
    tris = []
    for j in range(n):
        for i in range(n - j):
            tris.append((where[i, j], where[i + 1, j], where[i, j + 1]))
            if i + j < n - 1:
                tris.append((where[i + 1, j], where[i + 1, j + 1], where[i, j + 1]))
    return ij[:, 0], ij[:, 1], np.array(tris, dtype=np.int64)


class ContactSurface:
    """The reduced mesh as the probes see it.

    Parameters
    ----------
    vertices : (V, 3) rest positions of the reduced mesh's vertices, m.
    faces : (F, 3) its triangles.
    bones, weights : (V, K) each vertex's skinning influences (model order; padding weight 0).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, bones: np.ndarray,
                 weights: np.ndarray) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self.bones = np.asarray(bones, dtype=np.int64)
        self.weights = np.asarray(weights, dtype=np.float64)
        v = self.vertices.shape[0]
        pairs = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        self._edge_keys = np.unique(pairs[:, 0] * v + pairs[:, 1])
        self._edges = np.stack([self._edge_keys // v, self._edge_keys % v], axis=1)
        corners = self.vertices[self.faces]
        self._longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
        self._interior = v + len(self._edge_keys) * BASE * BASE
        self._lattices: dict[int, tuple] = {}

    def splits(self, triangles: np.ndarray, spacing: float) -> np.ndarray:
        """(T,) the n each of ``triangles`` is split by for samples ``spacing`` apart."""
        n = np.ceil(self._longest[triangles] / spacing)
        return np.clip(n, 1, BASE - 1).astype(np.int64)

    def patch(self, triangles: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """The points and triangles that cover ``triangles`` (face indices) at ``spacing`` (m).

        Returns ``ids`` (sorted, unique) and ``faces`` (C, 3) of ids, each a part of one of
        ``triangles`` with its orientation."""
        triangles = np.asarray(triangles, dtype=np.int64)
        if triangles.size == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.int64)
        splits = self.splits(triangles, spacing)
        ids, parts = [], []
        for n in np.unique(splits):
            group = triangles[splits == n]
            i, j, tris = self._lattice(int(n))
            point = self._ids(group, int(n), i, j)  # (T, L)
            ids.append(point.ravel())
            parts.append(point[:, tris].reshape(-1, 3))
        return np.unique(np.concatenate(ids)), np.concatenate(parts)

    def _lattice(self, n: int):
        if n not in self._lattices:
            self._lattices[n] = _lattice(n)
        return self._lattices[n]

    def _ids(self, triangles: np.ndarray, n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """(T, L) the id of lattice point (i, j) of each of ``triangles`` split by n."""
        v = self.vertices.shape[0]
        c = self.faces[triangles]  # (T, 3)
        out = np.empty((len(triangles), len(i)), dtype=np.int64)
        k = n - i - j
        g = np.gcd(np.gcd(i, j), n)
        out[:] = self._interior + ((triangles[:, None] * BASE + n // g) * BASE + i // g) * BASE + j // g
        for first, second, along, third in ((0, 1, i, j), (1, 2, j, k), (2, 0, k, i)):
            # the edge from corner ``first`` to ``second``: the lattice points whose third
            # corner's barycentric coordinate is 0, ``along`` n-ths of the way from ``first``
            on = (third == 0) & (along > 0) & (along < n)
            if not on.any():
                continue
            a, b = c[:, first], c[:, second]
            low = np.minimum(a, b)
            key = low * v + np.maximum(a, b)
            e = np.searchsorted(self._edge_keys, key)
            step = np.where(a[:, None] == low[:, None], along[on][None, :], n - along[on][None, :])
            gg = np.gcd(step, n)
            out[:, on] = v + (e[:, None] * BASE + n // gg) * BASE + step // gg
        for corner, (ci, cj) in enumerate(((0, 0), (n, 0), (0, n))):
            at = (i == ci) & (j == cj)
            out[:, at] = c[:, corner][:, None]
        return out

    def samples(self, ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rest points (n, 3), bones (n, k) (model order) and weights (n, k) of ``ids``."""
        ids = np.asarray(ids, dtype=np.int64)
        if ids.size == 0:
            return np.zeros((0, 3)), np.zeros((0, k), dtype=np.int64), np.zeros((0, k))
        v = self.vertices.shape[0]
        corners = np.zeros((len(ids), 3), dtype=np.int64)
        bary = np.zeros((len(ids), 3))
        own = ids < v
        corners[own, 0] = ids[own]
        bary[own, 0] = 1.0
        edge = (ids >= v) & (ids < self._interior)
        rel = ids[edge] - v
        e, n, step = rel // (BASE * BASE), (rel // BASE) % BASE, rel % BASE
        corners[edge, 0], corners[edge, 1] = self._edges[e, 0], self._edges[e, 1]
        bary[edge, 1] = step / n
        bary[edge, 0] = 1.0 - bary[edge, 1]
        inner = ids >= self._interior
        rel = ids[inner] - self._interior
        t, n = rel // BASE ** 3, (rel // (BASE * BASE)) % BASE
        i, j = (rel // BASE) % BASE, rel % BASE
        corners[inner] = self.faces[t]
        bary[inner] = np.stack([(n - i - j) / n, i / n, j / n], axis=1)
        points = np.einsum("nc,nci->ni", bary, self.vertices[corners])
        bones = self.bones[corners].reshape(len(ids), -1)
        shares = (bary[:, :, None] * self.weights[corners]).reshape(len(ids), -1)
        order = np.argsort(bones, axis=1, kind="stable")
        bones = np.take_along_axis(bones, order, axis=1)
        shares = np.take_along_axis(shares, order, axis=1)
        for col in range(1, bones.shape[1]):  # each bone's total at the last of its run
            same = bones[:, col] == bones[:, col - 1]
            shares[same, col] += shares[same, col - 1]
            shares[same, col - 1] = 0.0
        order = np.argsort(-shares, axis=1, kind="stable")[:, :k]
        bones = np.take_along_axis(bones, order, axis=1)
        shares = np.take_along_axis(shares, order, axis=1)
        shares /= shares.sum(axis=1, keepdims=True)
        bones[shares == 0.0] = 0
        return points, bones, shares
