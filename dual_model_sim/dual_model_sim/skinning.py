"""Linear blend skinning of the reduced surface with the particles as bones (paper, 2 and 3.3).

``v' = Σ_j w_ij (R_j (v - x̄_j) + x_j)`` over the k largest weights of vertex i
(renormalised), then area-weighted vertex normals of the deformed mesh.  Computed in the
displacement form ``v + Σ_j w_ij ((R_j - I)(v - x̄_j) + x_j - x̄_j)``, which is the same
map for weights summing to 1 and returns the rest mesh bitwise at the identity pose.
float32 throughout (the output type; the bone matrices are formed in float64): the
displacements are millimetres, so float32 keeps them to ~1e-10 m.

The top-k selection and the vertex normals are public here, :func:`top_k_weights` and
:func:`vertex_normals`, so that the bridge (the page's weights, the rest normals) uses
them rather than copies; the builder's twins are explained at the kernels.
"""

from __future__ import annotations

import numpy as np

from msgs_py.model_file import DualModel

from . import kernels, threads as _threads

NORMALS = ("mesh", "skinned")
_NO_BONE = np.uint32(0xFFFFFFFF)
#: Mesh normals use the rigid-fan kernel when at most this share of the faces is left open.
RIGID_FAN_MAX_OPEN = 0.8


class Skinner:
    """Skins one dual model's reduced mesh.

    Parameters
    ----------
    model : DualModel
        Needs ``vertices``, ``faces``, ``particles`` and the CSR weights.
    k : int, keyword-only
        Influences kept per vertex (the k largest weights, renormalised; ties: lower
        particle index).  Vertices with fewer weights keep all of theirs.
    normals : {"mesh", "skinned"}, keyword-only
        ``"mesh"`` (default): area-weighted normals of the deformed triangles.
        ``"skinned"``: the rest normals turned by each vertex's blended rotation (no pass
        over the faces; exact at rest and under rigid motions, approximate under bending).
    threads : int, keyword-only
        Threads of the skinning kernels: 1 (default) the serial kernels, more their
        parallel twins (bitwise the same result), 0 auto: one on a small mesh, and on a
        large one whichever of one and all cores it times faster (see
        :mod:`dual_model_sim.threads`).  At most the available cores.

    Attributes
    ----------
    indices : (V, k) int32
        Bone of each influence (padding: 0).
    weights : (V, k) float32
        Weight of each influence, rows sum to 1 (padding: 0).
    counts : (V,) int32
        Real influences per vertex.
    kernel_threads : dual_model_sim.threads.KernelThreads
        Most threads the skinning runs on, and auto's timing (:attr:`threads`: the next one's).
    """

    def __init__(self, model: DualModel, *, k: int = 8, normals: str = "mesh",
                 threads: int = 1) -> None:
        if normals not in NORMALS:
            raise ValueError(f"normals must be one of {NORMALS}, got {normals!r}")
        self.normals_mode = normals
        self._rest_vertices = np.ascontiguousarray(model.vertices, dtype=np.float32)
        self._rest_particles = np.ascontiguousarray(model.particles, dtype=np.float64)
        self.faces = np.ascontiguousarray(model.faces, dtype=np.int32)
        self._kernel_faces = _interleave_faces(self.faces.astype(np.uint32))
        n_vertices = self._rest_vertices.shape[0]
        n_particles = self._rest_particles.shape[0]
        if self._rest_vertices.ndim != 2 or self._rest_vertices.shape[1] != 3:
            raise ValueError(f"model vertices must be (V, 3), got {self._rest_vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"model faces must be (F, 3), got {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= n_vertices):
            raise ValueError("model faces name vertices out of range")
        if np.shape(model.weights_indptr) != (n_vertices + 1,):
            raise ValueError("model weights CSR does not have one row per vertex")
        if np.size(model.weights_indices) and np.max(model.weights_indices) >= n_particles:
            raise ValueError("model weights name particles out of range")
        self.indices, self.weights, self.counts = top_k_weights(
            model.weights_indptr, model.weights_indices, model.weights_data, k)
        self.k = int(k)
        self._bones = np.empty((n_particles, 3, 4), dtype=np.float32)
        # compact copy for the kernel (no padding: skinning is memory bound)
        real = np.arange(self.k)[None, :] < self.counts[:, None]
        self._ptr = np.zeros(n_vertices + 1, dtype=np.uint32)  # unsigned: no index wraparound
        np.cumsum(self.counts, out=self._ptr[1:])
        self._idx = np.ascontiguousarray(self.indices[real]).astype(np.uint32)
        self._w = np.ascontiguousarray(self.weights[real])
        # the same, one-influence vertices apart (no weight or row bounds to read: 20 % faster)
        single = self.counts == 1
        self._single_vertex = np.flatnonzero(single).astype(np.uint32)
        self._single_bone = self.indices[single, 0].astype(np.uint32)
        self._multi_vertex = np.flatnonzero(~single).astype(np.uint32)
        multi_counts = self.counts[~single]
        self._multi_ptr = np.zeros(self._multi_vertex.shape[0] + 1, dtype=np.uint32)
        np.cumsum(multi_counts, out=self._multi_ptr[1:])
        multi_real = np.arange(self.k)[None, :] < multi_counts[:, None]
        self._multi_idx = np.ascontiguousarray(self.indices[~single][multi_real]).astype(np.uint32)
        self._multi_w = np.ascontiguousarray(self.weights[~single][multi_real])
        self._rest_normals = self.normals_of(self._rest_vertices)
        rigid_bone, open_faces = _rigid_fans(self.faces, self.counts, self.indices[:, 0], n_vertices)
        rigid = rigid_bone != _NO_BONE
        # the two-list kernel pays an indirection per vertex: worth it only when rigid fans
        # save a fifth of the faces (real models: a quarter, 6 % faster; below that slower)
        self._use_rigid_fans = open_faces.shape[0] <= RIGID_FAN_MAX_OPEN * self.faces.shape[0]
        self._rigid_vertices = np.flatnonzero(rigid).astype(np.uint32)
        self._rigid_bone = rigid_bone[rigid]
        self._open_vertices = np.flatnonzero(~rigid).astype(np.uint32)
        self._open_faces = _interleave_faces(open_faces)
        #: The skinning's threads (and, on auto, their timing).
        self.kernel_threads = _threads.KernelThreads(threads, n_vertices, _threads.AUTO_MIN_VERTICES)
        most = self.kernel_threads.max_threads
        # the mesh-normal kernel's lists per thread count; the parallel twin runs the
        # rigid-fan kernel with every vertex open where rigid fans are not worth it
        self._normals = {1: (self._open_faces, self._open_vertices, self._rigid_vertices,
                             self._rigid_bone)}
        if most > 1:
            self._normals[most] = self._normals[1] if self._use_rigid_fans else (
                self._kernel_faces, np.arange(n_vertices, dtype=np.uint32),
                np.zeros(0, dtype=np.uint32), np.zeros(0, dtype=np.uint32))
        self._face_normals = {}
        for t, (faces, *_) in self._normals.items():
            split = _threads.partition(np.arange(0, 3 * faces.shape[0] + 1, 3), faces.reshape(-1),
                                       n_vertices, t)
            self._face_normals[t] = (split, np.empty((faces.shape[0] if t > 1 else 0, 3), np.float32))

    @property
    def threads(self) -> int:
        """Threads the next skinning runs on (bitwise the same result on any)."""
        return self.kernel_threads.threads

    @property
    def n_vertices(self) -> int:
        return int(self._rest_vertices.shape[0])

    def skin(self, positions: np.ndarray, orientations: np.ndarray, *,
             out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Deformed vertices and their unit normals.

        Parameters
        ----------
        positions : (P, 3) float64
            Particle positions, metres.
        orientations : (P, 4) float64
            Particle orientations relative to rest, xyzw, unit length.
        out : ((V, 3) float32, (V, 3) float32), optional, keyword-only
            Arrays to write into (saves two allocations per frame).

        Returns
        -------
        vertices : (V, 3) float32
        normals : (V, 3) float32
            Area-weighted, unit length; zero at a vertex whose faces have no area.
        """
        n = self._rest_particles.shape[0]
        x = np.ascontiguousarray(positions, dtype=np.float64)
        q = np.ascontiguousarray(orientations, dtype=np.float64)
        if x.shape != (n, 3):
            raise ValueError(f"positions must have shape ({n}, 3), got {x.shape}")
        if q.shape != (n, 4):
            raise ValueError(f"orientations must have shape ({n}, 4), got {q.shape}")
        if out is None:
            vertices = np.empty((self.n_vertices, 3), dtype=np.float32)
            normals = np.empty((self.n_vertices, 3), dtype=np.float32)
        else:
            vertices = _checked_out(out[0], self.n_vertices, "out vertices")
            normals = _checked_out(out[1], self.n_vertices, "out normals")
        with self.kernel_threads.call() as (threads, run):
            run._bone_transforms(x, q, self._rest_particles, self._bones)
            if self.normals_mode == "skinned":
                run._skin_vertices_normals(self._rest_vertices, self._rest_normals, self._ptr,
                                           self._idx, self._w, self._bones, vertices, normals)
            else:
                run._skin_vertices_split(self._rest_vertices, self._single_vertex, self._single_bone,
                                         self._multi_vertex, self._multi_ptr, self._multi_idx,
                                         self._multi_w, self._bones, vertices)
                if self._use_rigid_fans or threads > 1:
                    run._mesh_normals(vertices, *self._normals[threads], self._rest_normals,
                                      self._bones, normals, *self._face_normals[threads])
                else:
                    kernels._vertex_normals(vertices, self._kernel_faces, normals)
        return vertices, normals

    @property
    def rigid_vertices(self) -> int:
        """Vertices in a rigid fan: their mesh normal is their rest normal turned by one bone."""
        return int(self._rigid_vertices.shape[0])

    def normals_of(self, vertices: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """:func:`vertex_normals` of this mesh with its vertices at ``vertices`` (V, 3)."""
        if np.shape(vertices) != (self.n_vertices, 3):
            raise ValueError(f"vertices must have shape ({self.n_vertices}, 3), got {np.shape(vertices)}")
        return vertex_normals(vertices, self._kernel_faces, out=out)


def top_k_weights(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, k: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``k`` largest skinning weights of every vertex, renormalised.

    Parameters
    ----------
    indptr : (V + 1,) int
    indices : (nnz,) int
        Particle of each weight, >= 0.
    data : (nnz,) float
        The weights, finite and >= 0, read as float32 (the dual-model file's type).  Zero
        weights are never kept.
    k : int
        Influences kept per vertex, in [1, 64].

    Returns
    -------
    indices : (V, k) int32
        Particles by descending weight (ties: the lower particle index first); padding 0.
    weights : (V, k) float32
        Rows sum to 1; padding 0.
    counts : (V,) int32
        Real influences of each vertex: ``min(k, its positive weights)``.

    Raises
    ------
    ValueError
        On ``k`` outside [1, 64], a malformed CSR structure, negative or non-finite
        weights, or a vertex without a positive weight.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= 64:
        raise ValueError(f"k must be an integer in [1, 64], got {k!r}")
    indptr = np.asarray(indptr)
    indices = np.asarray(indices)
    data = np.asarray(data)
    if indptr.ndim != 1 or indptr.size < 1 or not np.issubdtype(indptr.dtype, np.integer):
        raise ValueError("weights indptr must be a non-empty 1-D integer array")
    if indices.ndim != 1 or not np.issubdtype(indices.dtype, np.integer):
        raise ValueError("weights indices must be a 1-D integer array")
    if data.shape != indices.shape or not np.issubdtype(data.dtype, np.floating):
        raise ValueError("weights data must be a float array as long as indices")
    if indptr[0] != 0 or indptr[-1] != indices.size or np.any(indptr[1:] < indptr[:-1]):
        raise ValueError("weights indptr must start at 0, not decrease, and end at len(indices)")
    if indices.size and indices.min() < 0:
        raise ValueError("weights indices must be >= 0")
    data = np.ascontiguousarray(data, dtype=np.float32)
    if not np.all(np.isfinite(data)) or np.any(data < 0):
        raise ValueError("weights must be finite and >= 0")
    n_vertices = indptr.size - 1
    top_indices = np.zeros((n_vertices, int(k)), dtype=np.int32)
    top_weights = np.zeros((n_vertices, int(k)), dtype=np.float32)
    counts = np.zeros(n_vertices, dtype=np.int32)
    bad = kernels._top_k_weights(np.ascontiguousarray(indptr, dtype=np.int64),
                                 np.ascontiguousarray(indices, dtype=np.int32), data, int(k),
                                 top_indices, top_weights, counts)
    if bad >= 0:
        raise ValueError(f"vertex {bad} has no positive skinning weight")
    return top_indices, top_weights, counts


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, *, out: np.ndarray | None = None
                   ) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh.

    Each face adds (b - a) x (c - a), its unit normal times twice its area, to its three
    corners; each vertex's sum is then normalised.

    Parameters
    ----------
    vertices : (V, 3) float
        Positions, metres; computed in float32.
    faces : (F, 3) int
        Corners in ``[0, V)``, counter-clockwise seen from where the normal points.
    out : (V, 3) float32, C-contiguous, optional, keyword-only
        Array to write into.

    Returns
    -------
    normals : (V, 3) float32
        Unit length; zero at a vertex whose faces have no area, or that has no face.

    Raises
    ------
    ValueError
        On arrays of the wrong shape, corners out of range, or an unfit ``out``.
    """
    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an (F, 3) integer array, got {faces.shape} {faces.dtype}")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise ValueError("faces name vertices out of range")
    if out is None:
        out = np.empty(vertices.shape, dtype=np.float32)
    else:
        out = _checked_out(out, vertices.shape[0], "out normals")
    # uint32, as the Skinner's faces: one compiled kernel serves both
    kernels._vertex_normals(vertices, np.ascontiguousarray(faces, dtype=np.uint32), out)
    return out


def _checked_out(array: np.ndarray, n_vertices: int, name: str) -> np.ndarray:
    if (not isinstance(array, np.ndarray) or array.shape != (n_vertices, 3)
            or array.dtype != np.float32 or not array.flags.c_contiguous):
        raise ValueError(f"{name} must be C-contiguous float32 ({n_vertices}, 3)")
    return array


def _interleave_faces(faces: np.ndarray, streams: int = 4) -> np.ndarray:
    """The faces reordered as ``streams`` interleaved runs: f, f + L, f + 2L, ... (L = F/streams).

    Neighbouring faces share corners, so scattering them one after another chains each
    read-modify-write of a corner's sum on the previous one's store; faces a quarter of
    the mesh apart rarely share corners and their updates overlap.  The normals are the
    same up to float32 summation order (measured: 7-8 % faster on a real mesh).
    """
    n = faces.shape[0]
    if n < 2 * streams:
        return np.ascontiguousarray(faces)
    run = -(-n // streams)
    order = np.arange(run * streams).reshape(streams, run).T.reshape(-1)
    return np.ascontiguousarray(faces[order[order < n]])


def _rigid_fans(faces: np.ndarray, counts: np.ndarray, first_bone: np.ndarray,
                n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices whose whole fan moves rigidly with one bone, and the faces still needed.

    A face is rigid when its three corners each have one influence, the same bone.  A
    vertex is in a rigid fan when it has faces and all of them are rigid: its deformed
    fan is then the rest fan moved by that bone, and its area-weighted normal is the rest
    normal turned by the bone's rotation, exactly.  Real dual models skin most vertices
    to one particle (about 1.1 weights per vertex), so this saves part of the scatter.

    Returns
    -------
    rigid_bone : (V,) uint32
        The bone of a rigid-fan vertex, ``2³² - 1`` for the others.
    open_faces : (F', 3) uint32
        The faces with at least one corner outside a rigid fan.
    """
    rigid_bone = np.full(n_vertices, _NO_BONE, dtype=np.uint32)
    if faces.shape[0] == 0:
        return rigid_bone, np.zeros((0, 3), dtype=np.uint32)
    bone = first_bone[faces]
    rigid_face = ((counts[faces] == 1).all(axis=1) & (bone[:, 0] == bone[:, 1])
                  & (bone[:, 0] == bone[:, 2]))
    corners = faces.reshape(-1)
    has_face = np.bincount(corners, minlength=n_vertices) > 0
    open_corner = np.bincount(corners[~np.repeat(rigid_face, 3)], minlength=n_vertices) > 0
    rigid = has_face & ~open_corner
    rigid_bone[rigid] = first_bone[rigid]
    needed = ~rigid[faces].all(axis=1)
    return rigid_bone, np.ascontiguousarray(faces[needed], dtype=np.uint32)
