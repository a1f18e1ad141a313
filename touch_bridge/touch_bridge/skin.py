"""Skinning on the bridge side: the runtime skinner, the page's weights, a numpy reference.

The bridge skins the surface with the simulation's own
``dual_model_sim.skinning.Skinner`` (linear blend skinning, particles as bones,
k largest weights), and takes the page's weights and the rest normals from the same
module, so the top-k selection and the vertex normals exist once.
:class:`NumpySkinner` is the textbook sum in numpy over those same weights: the
reference the mapping tests drive, and the peer in ``bench/bridge.py``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from dual_model_sim import skinning
from dual_model_sim.skinning import Skinner, vertex_normals

__all__ = ["SkinnerLike", "preload", "top_k_weights", "quat_rotate", "vertex_normals", "NumpySkinner",
           "make_skinner"]


def preload() -> None:
    """Load the kernel of the page's weights (:func:`top_k_weights`): the first call in a process
    takes ~2 s here (numba's start and its cache), and the model frame waits for it.  The bridge
    node calls this on a thread at its start, so that its first model reaches the page at once."""
    skinning.top_k_weights(np.array([0, 1]), np.array([0]), np.array([1.0], dtype=np.float32), 4)


class SkinnerLike(Protocol):
    def skin(self, positions: np.ndarray, orientations: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def top_k_weights(model, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` largest skinning weights of every vertex, renormalised.

    Parameters
    ----------
    model : DualModel
    k : int
        Bones per vertex, in [1, 64] (three.js skinning takes 4).

    Returns
    -------
    indices : (V, k) int32
        Particle indices by descending weight (ties: the lower index), padded with 0.
    weights : (V, k) float32
        Rows sum to 1 (padding has weight 0).

    Raises
    ------
    ValueError
        As ``dual_model_sim.skinning.top_k_weights``.
    """
    indices, weights, _ = skinning.top_k_weights(*model.weights_csr(), k)
    return indices, weights


def quat_rotate(quaternions: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (N, 3) vectors by (N, 4) unit quaternions ``(x, y, z, w)``."""
    q = quaternions[..., :3]
    w = quaternions[..., 3:4]
    t = 2.0 * np.cross(q, vectors)
    return vectors + w * t + np.cross(q, t)


class NumpySkinner:
    """Linear blend skinning with particles as bones (rest orientation = identity), in numpy.

    ``v = sum_j w_j (R(q_j) (v0 - x0_j) + x_j)`` over the ``k`` largest weights, in
    float64; the normals are :func:`vertex_normals` of the result.
    """

    def __init__(self, model, k: int = 8) -> None:
        self.model = model
        self.indices, self.weights = top_k_weights(model, k)
        self._offsets = model.vertices[:, None, :] - model.particles[self.indices]  # (V, k, 3)

    def skin(self, positions: np.ndarray, orientations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        positions = np.asarray(positions, dtype=np.float64)
        orientations = np.asarray(orientations, dtype=np.float64)
        q = orientations[self.indices]
        moved = quat_rotate(q, self._offsets) + positions[self.indices]
        vertices = np.einsum("vk,vkc->vc", self.weights.astype(np.float64), moved)
        return vertices.astype(np.float32), vertex_normals(vertices, self.model.faces)


def make_skinner(model, k: int = 8, *, threads: int = 1) -> SkinnerLike:
    """The simulation's ``Skinner`` of ``model`` with ``k`` influences per vertex, on
    ``threads`` threads (0: auto, by the mesh's size and timing)."""
    return Skinner(model, k=k, threads=threads)
