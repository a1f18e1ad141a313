"""Simulation graph: voxels -> particles by shortest-edge collapse (paper, section 3.1).

A particle is placed at every foreground voxel centre and joined to its
6-neighbours.  The graph is reduced by collapsing the shortest edge, the length
being the distance between the *current* particle positions, until the particle
count reaches the target.  A merged particle sits at the mean of all voxels
merged into it.  The map f (voxel -> particle) is kept.

Two reducers share these rules:

``"greedy"``
    The exact rule: a binary heap of edges with lazy deletion, one collapse at a
    time, always the globally shortest edge.  It is the reference.
``"matching"`` (default)
    Rounds of mutual-nearest-neighbour matching: in each round every particle
    picks its shortest incident edge and every edge picked by both of its ends
    is a candidate (these are disjoint, and each is the shortest edge around
    both of its particles, so the exact rule would also collapse it next in its
    neighbourhood).  Only three quarters of a round's candidates collapse: those
    that make the smallest merged particles (then the shortest, then by tie key).
    The rest wait for the next round, by which time their neighbourhood may
    hold shorter edges.  Preferring small merges keeps the cluster sizes at
    least as even as the exact rule's, at a compactness within a few per cent
    of it.  The last round takes only the pairs still needed, so the target is
    met exactly.  It is more than ten times faster than the greedy reference
    (see ``docs/graph.md``).

Ties.  Edge lengths are compared as squared distances computed from exact
integer sums of voxel indices: per axis the offset of two means is one
correctly rounded division of exact integers, so geometrically equal offsets
(the many equal edges of a voxel grid, anywhere in the volume, between
particles of any sizes) give bit-equal lengths.  Equal lengths are ordered by
a key drawn per particle pair from the seed (a bijective 64-bit hash of the
pair of representative voxel indices), so the order is a seeded random choice
that does not depend on the order in which edges are visited.  A particle's
representative is the smallest voxel index in it; particles are numbered by
increasing representative.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["GraphReduction", "reduce_graph", "cluster_quality", "voxel_edges", "count_components"]

_METHODS = ("matching", "greedy")
_MASK64 = (1 << 64) - 1
# Fraction of a round's mutual pairs (those making the smallest particles) that
# collapse.  Smaller needs more rounds for slightly more even sizes; at 1.0 the
# size spread exceeds the exact rule's (docs/graph.md).
_ROUND_FRACTION = 0.75


@dataclass(frozen=True, eq=False)
class GraphReduction:
    """A reduced simulation graph and the map f.

    Attributes
    ----------
    particles : (P, 3) float64
        Particle positions in local metres (``ijk * spacing``): the mean of the
        centres of the voxels merged into each particle.
    edges : (E, 2) int32
        Unique undirected edges, ``edges[:, 0] < edges[:, 1]``, sorted
        lexicographically; two particles are adjacent iff any of their voxels
        are 6-neighbours.
    voxel_particle : (N,) int32
        Map f: the particle each voxel (row of the input) was merged into.
    counts : (P,) int64
        Number of voxels in each particle.
    method : str
        The reducer used.
    rounds : int
        Matching rounds (``"matching"``) or heap pops (``"greedy"``).
    """

    particles: np.ndarray
    edges: np.ndarray
    voxel_particle: np.ndarray
    counts: np.ndarray
    method: str
    rounds: int


# ----------------------------------------------------------------------------
# Tie keys: a bijective 64-bit mix, so distinct pairs always get distinct keys.


@njit(cache=True, nogil=True, inline="always")
def _splitmix64(x: np.uint64) -> np.uint64:
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@njit(cache=True, nogil=True, inline="always")
def _pair_key(salt: np.uint64, lo: np.int64, hi: np.int64) -> np.uint64:
    return _splitmix64(salt ^ ((np.uint64(lo) << np.uint64(32)) | np.uint64(hi)))


def _salt(seed: int) -> np.uint64:
    """Per-seed salt of the tie keys (pure Python, matches the kernels)."""
    x = (seed + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return np.uint64(x ^ (x >> 31))


@njit(cache=True, nogil=True, inline="always")
def _less(d_a: float, k_a: np.uint64, d_b: float, k_b: np.uint64) -> bool:
    return d_a < d_b or (d_a == d_b and k_a < k_b)


@njit(cache=True, nogil=True, inline="always")
def _dist2(isum: np.ndarray, count: np.ndarray, spacing: np.ndarray, a: np.int64,
           b: np.int64) -> float:
    # Squared distance of the two means.  Per axis the difference of means is the
    # exact integer isum_a * n_b - isum_b * n_a over the exact integer n_a * n_b,
    # rounded once by the division, so it depends only on the true value: equal
    # geometric offsets give bit-equal lengths whatever the clusters' sizes or
    # place, and ties reach the seeded keys.
    na = count[a]
    nb = count[b]
    nn = np.float64(na * nb)
    dx = spacing[0] * (np.float64(isum[a, 0] * nb - isum[b, 0] * na) / nn)
    dy = spacing[1] * (np.float64(isum[a, 1] * nb - isum[b, 1] * na) / nn)
    dz = spacing[2] * (np.float64(isum[a, 2] * nb - isum[b, 2] * na) / nn)
    return dx * dx + dy * dy + dz * dz


# ----------------------------------------------------------------------------
# Initial graph.


@njit(cache=True, nogil=True)
def _neighbour_edges(keys: np.ndarray, strides: np.ndarray, ext: np.ndarray,
                     ijk: np.ndarray) -> np.ndarray:
    """6-neighbour pairs of sorted linear keys, by one two-pointer sweep per axis."""
    n = keys.shape[0]
    out = np.empty((3 * n, 2), dtype=np.int32)
    m = 0
    for axis in range(3):
        s = strides[axis]
        q = 0
        for p in range(n):
            if ijk[p, axis] + 1 >= ext[axis]:
                continue
            want = keys[p] + s
            while q < n and keys[q] < want:
                q += 1
            if q == n:
                break
            if keys[q] == want:
                out[m, 0] = p
                out[m, 1] = q
                m += 1
    return out[:m]


def _validate_voxels(voxels: np.ndarray) -> np.ndarray:
    voxels = np.asarray(voxels)
    if voxels.ndim != 2 or voxels.shape[1] != 3:
        raise ValueError(f"voxels must have shape (N, 3), got {voxels.shape}")
    if voxels.shape[0] == 0:
        raise ValueError("voxels is empty: there is no foreground voxel")
    if not np.issubdtype(voxels.dtype, np.integer):
        raise ValueError(f"voxels must be integer voxel indices, got dtype {voxels.dtype}")
    if voxels.shape[0] >= 2**31:
        raise ValueError(f"too many voxels ({voxels.shape[0]}); at most 2**31 - 1")
    return voxels.astype(np.int64, copy=False)


def _validate_spacing(spacing) -> np.ndarray:
    spacing = np.asarray(spacing, dtype=np.float64)
    if spacing.shape != (3,):
        raise ValueError(f"spacing must have shape (3,), got {spacing.shape}")
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise ValueError(f"spacing must be finite and positive, got {spacing}")
    return spacing


def _linear_keys(voxels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    lo = voxels.min(axis=0)
    ext = voxels.max(axis=0) - lo + 1
    if float(ext[0]) * float(ext[1]) * float(ext[2]) >= 2.0**62:
        raise ValueError("voxel index range too large")
    strides = np.array([ext[1] * ext[2], ext[2], 1], dtype=np.int64)
    rel = voxels - lo
    keys = rel @ strides
    return keys, strides, ext.astype(np.int64), rel


def voxel_edges(voxels: np.ndarray) -> np.ndarray:
    """6-neighbour pairs of a voxel set.

    Parameters
    ----------
    voxels : (N, 3) int
        Unique voxel indices.

    Returns
    -------
    edges : (E, 2) int32
        Row pairs ``(a, b)`` of ``voxels`` that differ by one along one axis,
        ``a < b`` not guaranteed unless the input is in C order.
    """
    voxels = _validate_voxels(voxels)
    keys, strides, ext, rel = _linear_keys(voxels)
    order = None
    if keys.shape[0] > 1 and np.any(keys[1:] <= keys[:-1]):
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        rel = rel[order]
        if np.any(keys[1:] == keys[:-1]):
            raise ValueError("voxels contains duplicate indices")
    pairs = _neighbour_edges(keys, strides, ext, np.ascontiguousarray(rel))
    if order is not None:
        pairs = order[pairs].astype(np.int32)
    return pairs


@njit(cache=True, nogil=True)
def _find(parent: np.ndarray, x: np.int64) -> np.int64:
    while parent[x] != x:
        parent[x] = parent[parent[x]]  # path halving
        x = parent[x]
    return x


@njit(cache=True, nogil=True)
def _count_components(n: int, edges: np.ndarray) -> int:
    parent = np.arange(n, dtype=np.int64)
    comps = n
    for e in range(edges.shape[0]):
        a = _find(parent, edges[e, 0])
        b = _find(parent, edges[e, 1])
        if a != b:
            if a < b:
                parent[b] = a
            else:
                parent[a] = b
            comps -= 1
    return comps


def count_components(voxels: np.ndarray) -> int:
    """Number of 6-connected components of a voxel set (the graph's connectivity).

    Parameters
    ----------
    voxels : (N, 3) int
        Unique voxel indices, in any order.

    Returns
    -------
    int
        Components of the 6-neighbour voxel graph; a target of
        :func:`reduce_graph` must be at least this.

    Raises
    ------
    ValueError
        On malformed or duplicate voxels.
    """
    voxels = _validate_voxels(voxels)
    return int(_count_components(voxels.shape[0], voxel_edges(voxels)))


# ----------------------------------------------------------------------------
# Exact greedy reference: binary heap with lazy deletion.


@njit(cache=True, nogil=True, inline="always")
def _heap_less(hd, hk, i, j) -> bool:
    return hd[i] < hd[j] or (hd[i] == hd[j] and hk[i] < hk[j])


@njit(cache=True, nogil=True)
def _heap_swap(hd, hk, ha, hb, hsa, hsb, i, j) -> None:
    hd[i], hd[j] = hd[j], hd[i]
    hk[i], hk[j] = hk[j], hk[i]
    ha[i], ha[j] = ha[j], ha[i]
    hb[i], hb[j] = hb[j], hb[i]
    hsa[i], hsa[j] = hsa[j], hsa[i]
    hsb[i], hsb[j] = hsb[j], hsb[i]


@njit(cache=True, nogil=True)
def _greedy_kernel(ijk: np.ndarray, spacing: np.ndarray, edges: np.ndarray, target: int,
                   salt: np.uint64) -> tuple[np.ndarray, int]:
    n = ijk.shape[0]
    n_e = edges.shape[0]
    isum = ijk.copy()
    count = np.ones(n, dtype=np.int64)
    parent = np.arange(n, dtype=np.int64)
    stamp = np.zeros(n, dtype=np.int64)

    # Cluster neighbour lists as linked lists of voxel indices (resolved through
    # union-find when walked); merging two clusters concatenates their lists.
    nxt = np.full(2 * n_e, -1, dtype=np.int64)
    nb = np.empty(2 * n_e, dtype=np.int64)
    head = np.full(n, -1, dtype=np.int64)
    tail = np.full(n, -1, dtype=np.int64)
    for e in range(n_e):
        for side in range(2):
            a = edges[e, side]
            b = edges[e, 1 - side]
            slot = 2 * e + side
            nb[slot] = b
            if head[a] == -1:
                head[a] = slot
            else:
                nxt[tail[a]] = slot
            tail[a] = slot

    # Heap entries: (squared length, tie key, a, b, stamp a, stamp b), a < b.
    cap = max(16, 2 * n_e)
    hd = np.empty(cap, dtype=np.float64)
    hk = np.empty(cap, dtype=np.uint64)
    ha = np.empty(cap, dtype=np.int64)
    hb = np.empty(cap, dtype=np.int64)
    hsa = np.empty(cap, dtype=np.int64)
    hsb = np.empty(cap, dtype=np.int64)
    size = 0
    for e in range(n_e):
        a = min(edges[e, 0], edges[e, 1])
        b = max(edges[e, 0], edges[e, 1])
        hd[size] = _dist2(isum, count, spacing, a, b)
        hk[size] = _pair_key(salt, a, b)
        ha[size] = a
        hb[size] = b
        hsa[size] = 0
        hsb[size] = 0
        size += 1
    for i in range(size // 2 - 1, -1, -1):  # heapify
        j = i
        while True:
            l = 2 * j + 1
            if l >= size:
                break
            m = l
            if l + 1 < size and _heap_less(hd, hk, l + 1, l):
                m = l + 1
            if _heap_less(hd, hk, m, j):
                _heap_swap(hd, hk, ha, hb, hsa, hsb, m, j)
                j = m
            else:
                break

    mark = np.full(n, -1, dtype=np.int64)
    alive = n
    pops = 0
    while alive > target and size > 0:
        a = ha[0]
        b = hb[0]
        sa = hsa[0]
        sb = hsb[0]
        # pop the root
        size -= 1
        if size > 0:
            _heap_swap(hd, hk, ha, hb, hsa, hsb, 0, size)
            j = 0
            while True:
                l = 2 * j + 1
                if l >= size:
                    break
                m = l
                if l + 1 < size and _heap_less(hd, hk, l + 1, l):
                    m = l + 1
                if _heap_less(hd, hk, m, j):
                    _heap_swap(hd, hk, ha, hb, hsa, hsb, m, j)
                    j = m
                else:
                    break
        pops += 1
        if parent[a] != a or parent[b] != b or stamp[a] != sa or stamp[b] != sb:
            continue  # stale: an end has moved since this entry was pushed
        # Collapse b into a (a < b keeps the smallest voxel index as representative).
        parent[b] = a
        count[a] += count[b]
        for k in range(3):
            isum[a, k] += isum[b, k]
        stamp[a] += 1
        alive -= 1
        if head[b] != -1:
            if head[a] == -1:
                head[a] = head[b]
            else:
                nxt[tail[a]] = head[b]
            tail[a] = tail[b]
        # Walk a's list: resolve, drop self-loops and duplicates, push fresh entries.
        prev = -1
        slot = head[a]
        while slot != -1:
            following = nxt[slot]
            c = _find(parent, nb[slot])
            if c == a or mark[c] == pops:
                if prev == -1:
                    head[a] = following
                else:
                    nxt[prev] = following
            else:
                mark[c] = pops
                nb[slot] = c
                prev = slot
                lo = min(a, c)
                hi = max(a, c)
                if size == cap:
                    cap *= 2
                    hd = _grow(hd, cap)
                    hk = _grow(hk, cap)
                    ha = _grow(ha, cap)
                    hb = _grow(hb, cap)
                    hsa = _grow(hsa, cap)
                    hsb = _grow(hsb, cap)
                hd[size] = _dist2(isum, count, spacing, lo, hi)
                hk[size] = _pair_key(salt, lo, hi)
                ha[size] = lo
                hb[size] = hi
                hsa[size] = stamp[lo]
                hsb[size] = stamp[hi]
                j = size
                size += 1
                while j > 0:
                    p = (j - 1) // 2
                    if _heap_less(hd, hk, j, p):
                        _heap_swap(hd, hk, ha, hb, hsa, hsb, j, p)
                        j = p
                    else:
                        break
            slot = following
        tail[a] = prev
        if prev != -1:
            nxt[prev] = -1
        else:
            head[a] = -1

    root = np.empty(n, dtype=np.int64)
    for v in range(n):
        root[v] = _find(parent, v)
    return root, pops


@njit(cache=True, nogil=True)
def _grow(arr: np.ndarray, cap: int) -> np.ndarray:
    out = np.empty(cap, dtype=arr.dtype)
    out[: arr.shape[0]] = arr
    return out


# ----------------------------------------------------------------------------
# Fast reducer: rounds of mutual-nearest-neighbour matching.


@njit(cache=True, nogil=True, inline="always")
def _pair_less(s: np.ndarray, d: np.ndarray, k: np.ndarray, a: np.int64, b: np.int64) -> bool:
    """Order of a round's pairs: merged size, then squared length, then tie key."""
    if s[a] != s[b]:
        return s[a] < s[b]
    return _less(d[a], k[a], d[b], k[b])


@njit(cache=True, nogil=True)
def _smallest(s: np.ndarray, d: np.ndarray, k: np.ndarray, n: int, take: int) -> np.ndarray:
    """Indices of the ``take`` smallest of ``n`` (s, d, k) triples, in no order (keys unique).

    Quickselect (Wirth) instead of a sort: only the set matters, the pairs are disjoint.
    """
    idx = np.arange(n)
    lo = 0
    hi = n - 1
    kth = take - 1
    while lo < hi:
        mid = (lo + hi) // 2
        # median of three as the pivot, so presorted input stays linear
        a, b, c = idx[lo], idx[mid], idx[hi]
        if _pair_less(s, d, k, a, b):
            if _pair_less(s, d, k, b, c):
                piv = b
            elif _pair_less(s, d, k, a, c):
                piv = c
            else:
                piv = a
        else:
            if _pair_less(s, d, k, a, c):
                piv = a
            elif _pair_less(s, d, k, b, c):
                piv = c
            else:
                piv = b
        i = lo
        j = hi
        while i <= j:
            while _pair_less(s, d, k, idx[i], piv):
                i += 1
            while _pair_less(s, d, k, piv, idx[j]):
                j -= 1
            if i <= j:
                idx[i], idx[j] = idx[j], idx[i]
                i += 1
                j -= 1
        if kth <= j:
            hi = j
        elif kth >= i:
            lo = i
        else:
            break
    return idx[:take]


@njit(cache=True, nogil=True)
def _matching_kernel(ijk: np.ndarray, spacing: np.ndarray, edges: np.ndarray, target: int,
                     salt: np.uint64, fraction: float):
    n = ijk.shape[0]
    # Live clusters get compact ids 0..n_live-1 in increasing order of their
    # representative voxel; renumbering each round keeps the arrays dense.
    rep = np.arange(n, dtype=np.int64)
    isum = ijk.copy()
    count = np.ones(n, dtype=np.int64)
    parent = np.arange(n, dtype=np.int64)  # over voxel indices, for f

    # Unique cluster edges (lo < hi), rebuilt without duplicates every round.
    m = edges.shape[0]
    eu = np.empty(m, dtype=np.int64)
    ev = np.empty(m, dtype=np.int64)
    for e in range(m):
        eu[e] = min(edges[e, 0], edges[e, 1])
        ev[e] = max(edges[e, 0], edges[e, 1])
    row = np.empty(m, dtype=np.int64)
    best_d = np.empty(n, dtype=np.float64)
    best_k = np.zeros(n, dtype=np.uint64)
    best_nb = np.empty(n, dtype=np.int64)
    into = np.full(n, -1, dtype=np.int64)
    newid = np.empty(n, dtype=np.int64)
    start = np.zeros(n + 1, dtype=np.int64)
    mark = np.empty(n, dtype=np.int64)
    half = n // 2 + 1
    pair_a = np.empty(half, dtype=np.int64)
    pair_b = np.empty(half, dtype=np.int64)
    pair_s = np.empty(half, dtype=np.int64)
    pair_d = np.empty(half, dtype=np.float64)
    pair_k = np.empty(half, dtype=np.uint64)
    n_live = n
    rounds = 0
    while n_live > target and m > 0:
        rounds += 1
        for c in range(n_live):
            best_d[c] = np.inf
            best_nb[c] = -1
        # Each cluster's shortest incident edge, ordered by (length, key).
        for e in range(m):
            a = eu[e]
            b = ev[e]
            d = _dist2(isum, count, spacing, a, b)
            if d > best_d[a] and d > best_d[b]:
                continue  # cannot win at either end; skip the hash
            key = _pair_key(salt, rep[a], rep[b])
            if _less(d, key, best_d[a], best_k[a]):
                best_d[a] = d
                best_k[a] = key
                best_nb[a] = b
            if _less(d, key, best_d[b], best_k[b]):
                best_d[b] = d
                best_k[b] = key
                best_nb[b] = a
        n_pairs = 0
        for c in range(n_live):
            o = best_nb[c]
            if o > c and best_nb[o] == c:
                pair_a[n_pairs] = c
                pair_b[n_pairs] = o
                pair_s[n_pairs] = count[c] + count[o]
                pair_d[n_pairs] = best_d[c]
                pair_k[n_pairs] = best_k[c]
                n_pairs += 1
        take = n_pairs
        if n_pairs > 1:
            take = max(1, int(math.ceil(fraction * n_pairs)))
        take = min(take, n_live - target)
        if take < n_pairs:
            sel = _smallest(pair_s, pair_d, pair_k, n_pairs, take)
        else:
            sel = np.arange(n_pairs)
        for t in range(take):
            i = sel[t]
            a = pair_a[i]
            b = pair_b[i]
            count[a] += count[b]
            for k in range(3):
                isum[a, k] += isum[b, k]
            parent[rep[b]] = rep[a]
            into[b] = a
        # Renumber the survivors in order (in place: slot w <= c is already consumed).
        w = 0
        for c in range(n_live):
            if into[c] == -1:
                newid[c] = w
                rep[w] = rep[c]
                count[w] = count[c]
                for k in range(3):
                    isum[w, k] = isum[c, k]
                w += 1
        for c in range(n_live):
            if into[c] != -1:
                newid[c] = newid[into[c]]
                into[c] = -1
        n_live = w
        # Relabel the edges, drop the collapsed ones, and remove duplicates by a
        # counting sort on the lower end.  Renumbering can swap the ends of an
        # edge (both ends merged into others), so re-order them.
        for c in range(n_live + 1):
            start[c] = 0
        w = 0
        for e in range(m):
            a = newid[eu[e]]
            b = newid[ev[e]]
            if a > b:
                a, b = b, a
            if a != b:
                eu[w] = a
                ev[w] = b
                start[a + 1] += 1
                w += 1
        m = w
        for c in range(n_live):
            start[c + 1] += start[c]
            mark[c] = -1
        for e in range(m):
            a = eu[e]
            row[start[a]] = ev[e]
            start[a] += 1
        w = 0
        first = 0
        for a in range(n_live):
            last = start[a]  # start[a] now ends row a
            for j in range(first, last):
                b = row[j]
                if mark[b] != a:
                    mark[b] = a
                    eu[w] = a
                    ev[w] = b
                    w += 1
            first = last
        m = w

    idmap = np.empty(n, dtype=np.int64)
    for c in range(n_live):
        idmap[rep[c]] = c
    labels = np.empty(n, dtype=np.int32)
    for v in range(n):
        labels[v] = idmap[_find(parent, v)]
    return labels, eu[:m].copy(), ev[:m].copy(), rounds


# ----------------------------------------------------------------------------
# Public API.


def _particles(voxels: np.ndarray, spacing: np.ndarray, f: np.ndarray,
               p: int) -> tuple[np.ndarray, np.ndarray]:
    """Means of the voxel centres of each particle, and the voxel counts."""
    counts = np.bincount(f, minlength=p).astype(np.int64)
    particles = np.empty((p, 3), dtype=np.float64)
    for k in range(3):
        # Integer sums are exact in float64 (far below 2**53).
        isum = np.bincount(f, weights=voxels[:, k].astype(np.float64), minlength=p)
        particles[:, k] = isum * spacing[k] / counts
    return particles, counts


def _finish(voxels: np.ndarray, spacing: np.ndarray, edges: np.ndarray, root: np.ndarray,
            method: str, rounds: int) -> GraphReduction:
    n = voxels.shape[0]
    is_rep = root == np.arange(n)
    reps = np.flatnonzero(is_rep)
    label = np.full(n, -1, dtype=np.int64)
    label[reps] = np.arange(reps.shape[0])
    f = label[root].astype(np.int32)
    p = reps.shape[0]
    particles, counts = _particles(voxels, spacing, f, p)
    pe = f[edges]
    pe = pe[pe[:, 0] != pe[:, 1]]
    lo = np.minimum(pe[:, 0], pe[:, 1]).astype(np.int64)
    hi = np.maximum(pe[:, 0], pe[:, 1]).astype(np.int64)
    key = np.unique(lo * p + hi)
    out_edges = np.stack([key // p, key % p], axis=1).astype(np.int32)
    return GraphReduction(particles=particles, edges=out_edges, voxel_particle=f, counts=counts,
                          method=method, rounds=int(rounds))


def reduce_graph(voxels: np.ndarray, spacing, target: int = 2100, *, method: str = "matching",
                 labels: np.ndarray | None = None,
                 seed: int = 0) -> GraphReduction:
    """Reduce the 6-neighbour voxel graph to ``target`` particles.

    Parameters
    ----------
    voxels : (N, 3) int
        Unique foreground voxel indices (i, j, k).
    spacing : (3,) float
        Voxel size along i, j, k in metres.
    target : int
        Number of particles wanted, ``1 <= target <= N``.  It must be at least
        the number of connected components of the voxel graph.
    method : {"matching", "greedy"}
        ``"greedy"`` collapses the globally shortest edge one at a time (the
        exact rule, the reference); ``"matching"`` collapses rounds of
        mutually shortest edges, smallest merges first (same positions and tie
        keys, clusters as compact and as even, much faster).
    labels : (N,) int, optional
        The structure label of each voxel: edges between voxels of two labels are never
        collapsed, so every particle lies within one structure.  The returned ``edges``
        then join only particles of one label; :func:`pipeline.particles_and_edges`
        adds the edges between structures.
    seed : int
        Seed of the tie-breaking keys.

    Returns
    -------
    GraphReduction
        Particles (P, 3) float64 local metres, edges (E, 2) int32 and the map
        voxel_particle (N,) int32, with ``P == target``.

    Raises
    ------
    ValueError
        On malformed input, duplicate voxels, ``target`` out of range or below
        the number of connected components, or an unknown method.
    """
    voxels = _validate_voxels(voxels)
    spacing = _validate_spacing(spacing)
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if isinstance(target, bool) or not isinstance(target, (int, np.integer)):
        raise ValueError(f"target must be an integer, got {target!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    n = voxels.shape[0]
    target = int(target)
    if target < 1 or target > n:
        raise ValueError(f"target must be in [1, {n}] (the number of voxels), got {target}")
    edges = voxel_edges(voxels)
    if labels is not None:  # collapse only within a structure: no particle straddles two labels
        labels = np.asarray(labels)
        if labels.shape != (n,):
            raise ValueError(f"labels must have one entry per voxel ({n}), got shape {labels.shape}")
        edges = np.ascontiguousarray(edges[labels[edges[:, 0]] == labels[edges[:, 1]]])
    n_comp = _count_components(n, edges)
    if n_comp > target:
        raise ValueError(f"the voxels form {n_comp} connected components, more than the "
                         f"target of {target} particles")
    salt = _salt(int(seed) & _MASK64)
    # Kernels work on indices relative to the bounding box: the exact length
    # numerators stay small and results do not depend on where the mask sits.
    rel = np.ascontiguousarray(voxels - voxels.min(axis=0), dtype=np.int64)
    if float(n) ** 2 * float(rel.max() + 1) >= 2.0**62:
        raise ValueError(f"{n} voxels over an index range of {rel.max() + 1} are too many "
                         "for exact integer lengths")
    if method == "greedy":
        root, pops = _greedy_kernel(rel, spacing, edges, target, salt)
        return _finish(voxels, spacing, edges, root, method, pops)
    f, lo, hi, rounds = _matching_kernel(rel, spacing, edges, target, salt, _ROUND_FRACTION)
    order = np.lexsort((hi, lo))
    out_edges = np.stack([lo[order], hi[order]], axis=1).astype(np.int32)
    particles, counts = _particles(voxels, spacing, f, target)
    return GraphReduction(particles=particles, edges=out_edges, voxel_particle=f, counts=counts,
                          method=method, rounds=int(rounds))


def cluster_quality(voxels: np.ndarray, spacing, voxel_particle: np.ndarray) -> dict:
    """Compactness and size spread of a voxel clustering.

    Parameters
    ----------
    voxels : (N, 3) int
        Voxel indices.
    spacing : (3,) float
        Voxel size in metres.
    voxel_particle : (N,) int
        Cluster of each voxel, labels ``0..P-1``.

    Returns
    -------
    dict
        ``mean_rms`` (mean over clusters of the RMS distance, metres, of its
        voxel centres to their mean), ``size_mean``, ``size_std``, ``size_cv``
        (std / mean), ``size_max``, ``size_min``, ``n_particles``.
    """
    voxels = _validate_voxels(voxels)
    spacing = _validate_spacing(spacing)
    f = np.asarray(voxel_particle)
    if f.shape != (voxels.shape[0],) or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"voxel_particle must be an (N,) integer array, got {f.shape} {f.dtype}")
    if f.min() < 0:
        raise ValueError("voxel_particle has negative labels")
    p = int(f.max()) + 1
    counts = np.bincount(f, minlength=p).astype(np.float64)
    if np.any(counts == 0):
        raise ValueError("voxel_particle labels are not contiguous 0..P-1")
    x = voxels * spacing
    ms = np.zeros(p)
    for k in range(3):
        mean_k = np.bincount(f, weights=x[:, k], minlength=p) / counts
        ms += np.bincount(f, weights=(x[:, k] - mean_k[f]) ** 2, minlength=p)
    rms = np.sqrt(ms / counts)
    std = float(counts.std())
    mean = float(counts.mean())
    return {
        "mean_rms": float(rms.mean()),
        "size_mean": mean,
        "size_std": std,
        "size_cv": std / mean,
        "size_max": int(counts.max()),
        "size_min": int(counts.min()),
        "n_particles": p,
    }
