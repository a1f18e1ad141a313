"""The top-k selection of the skinning weights (a numba kernel, private: call it through
``skinning.top_k_weights``); its own module beside :mod:`dual_model_sim.kernels`."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _top_k_weights(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, k: int,
                   idx_out: np.ndarray, w_out: np.ndarray, count_out: np.ndarray) -> int:
    """Keep the k largest weights of each CSR row (ties: lower particle index), renormalised.

    Returns the first row whose kept weights do not sum to a positive number, or -1.
    Padding is index 0 / weight 0, after the ``count_out[v]`` real entries (sorted by weight).
    Call it through ``skinning.top_k_weights``.  A deliberate pair with
    ``dual_model_builder.weights._top_k`` (same rule): the builder and the sim are siblings
    and import neither each other nor numba code from msgs_py.
    """
    for v in range(indptr.shape[0] - 1):
        start = indptr[v]
        stop = indptr[v + 1]
        n = 0
        for e in range(start, stop):
            wt = data[e]
            if wt <= 0.0:
                continue
            p = indices[e]
            # insertion into the sorted top list (descending weight, ascending index)
            pos = n
            while pos > 0 and (w_out[v, pos - 1] < wt
                               or (w_out[v, pos - 1] == wt and idx_out[v, pos - 1] > p)):
                pos -= 1
            if pos >= k:
                continue
            last = n if n < k else k - 1
            for s in range(last, pos, -1):
                idx_out[v, s] = idx_out[v, s - 1]
                w_out[v, s] = w_out[v, s - 1]
            idx_out[v, pos] = p
            w_out[v, pos] = wt
            if n < k:
                n += 1
        total = 0.0
        for s in range(n):
            total += np.float64(w_out[v, s])
        if not total > 0.0:
            return v
        for s in range(n):
            w_out[v, s] = np.float32(np.float64(w_out[v, s]) / total)
        for s in range(n, k):
            idx_out[v, s] = 0
            w_out[v, s] = 0.0
        count_out[v] = n
    return -1
