"""Numba kernels of the mesh reduction (private; call them through ``mesh_reduce`` and
``mesh_quadric``).

Both reducers collapse edges with the same primitives: per-vertex corner lists, the
link-condition and normal checks (``_collapse_check``), the merge (``_collapse_commit``)
and the compaction to the reduced arrays with the vertex map (``_compact``).  The
"shortest" driver (``_collapse_shortest``) and the quadric replay (``_replay_checked``)
call them from compiled code, so they all live in this one file: numba's on-disk cache
is keyed on the file of the function compiled and does not notice a change to a kernel
it calls from another file, which would then run stale.
The reducers' kernels and the topology checks are compared with slow references in
``tests/naive_mesh.py``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Reject a collapse that turns a neighbour triangle's normal past ~78 degrees.
_MIN_NORMAL_COS = 0.2
#: (2 * area)^2 of a triangle relative to threshold^4 below which it is degenerate.
_MIN_AREA2_REL = 1e-6


@njit(cache=True, nogil=True)
def _half_edge_mean(pos, tri):
    total = 0.0
    for f in range(tri.shape[0]):
        for k in range(3):
            total += _dist(pos, tri[f, k], tri[f, (k + 1) % 3])
    return total / max(1, 3 * tri.shape[0])


@njit(cache=True, nogil=True)
def _vertex_corners(tri, n):
    """Corner lists per vertex: corners ``3f+k`` of vertex ``v`` as CSR."""
    nf = tri.shape[0]
    start = np.zeros(n + 1, dtype=np.int64)
    for f in range(nf):
        for k in range(3):
            start[tri[f, k] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    corners = np.empty(3 * nf, dtype=np.int64)
    for f in range(nf):
        for k in range(3):
            v = tri[f, k]
            corners[fill[v]] = 3 * f + k
            fill[v] += 1
    return start, corners


@njit(cache=True, nogil=True)
def _check_closed_oriented(tri, n):
    """0 if every directed edge (u, v) occurs once and its reverse (v, u) once."""
    start, corners = _vertex_corners(tri, n)
    n_out = np.zeros(n, dtype=np.int32)  # per vertex v: faces with v -> x
    n_in = np.zeros(n, dtype=np.int32)   # and with x -> v
    status = 0
    for v in range(n):
        lo = start[v]
        hi = start[v + 1]
        for i in range(lo, hi):
            c = corners[i]
            f = c // 3
            n_out[tri[f, (c % 3 + 1) % 3]] += 1
            n_in[tri[f, (c % 3 + 2) % 3]] += 1
        for i in range(lo, hi):
            c = corners[i]
            f = c // 3
            x = tri[f, (c % 3 + 1) % 3]
            y = tri[f, (c % 3 + 2) % 3]
            if n_out[x] != 1 or n_in[x] != 1 or n_out[y] != 1 or n_in[y] != 1:
                status = 1
        for i in range(lo, hi):
            c = corners[i]
            f = c // 3
            n_out[tri[f, (c % 3 + 1) % 3]] = 0
            n_in[tri[f, (c % 3 + 2) % 3]] = 0
        if status:
            return 1
    return 0


@njit(cache=True, nogil=True)
def _count_fans(tri, n):
    """Total number of face fans over all vertices (one per vertex on a manifold)."""
    start, corners = _vertex_corners(tri, n)
    seen = np.zeros(3 * tri.shape[0], dtype=np.bool_)
    fans = 0
    for v in range(n):
        for i in range(start[v], start[v + 1]):
            if seen[i]:
                continue
            fans += 1
            # walk the fan: from face (v, a, b) go to the face whose out-edge is (v, b)
            j = i
            while not seen[j]:
                seen[j] = True
                c = corners[j]
                b = tri[c // 3, (c % 3 + 2) % 3]
                for k in range(start[v], start[v + 1]):
                    ck = corners[k]
                    if tri[ck // 3, (ck % 3 + 1) % 3] == b:
                        j = k
                        break
    return fans


@njit(cache=True, nogil=True)
def _count_components(tri, n):
    parent = np.arange(n)
    for f in range(tri.shape[0]):
        for k in range(2):
            a = tri[f, k]
            b = tri[f, k + 1]
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a != b:
                parent[max(a, b)] = min(a, b)
    used = np.zeros(n, dtype=np.bool_)
    for f in range(tri.shape[0]):
        for k in range(3):
            used[tri[f, k]] = True
    count = 0
    for v in range(n):
        if used[v] and parent[v] == v:
            count += 1
    return count


@njit(cache=True, nogil=True)
def _splitmix(z):
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True)
def _edge_key(length, threshold, a, b, seed):
    """Heap key of a short edge: 28 bits of length (threshold / 2**28 steps; only
    lengths below the threshold are queued), then the 36-bit tie-breaker.

    Ties are broken by a seeded random rank of the block of 256 initial vertex
    indices the edge's lower end lies in, then by the end indices.  Vertex numbers
    from marching cubes follow the scan order, so a block is a small patch of
    surface: equally long edges are taken patch by patch in random patch order,
    which keeps the collapses cache-local (about a quarter faster at paper scale
    than a tie-breaker random per edge) while no direction is favoured.
    """
    q = np.uint64(length / threshold * 268435455.0)
    lo = np.uint64(min(a, b))
    hi = np.uint64(max(a, b))
    rank = _splitmix((lo >> np.uint64(8)) ^ seed) & np.uint64(0xFFF)
    tie = (rank << np.uint64(24)) | ((lo & np.uint64(0xFF)) << np.uint64(16)) | (hi & np.uint64(0xFFFF))
    return (q << np.uint64(36)) | tie


@njit(cache=True, nogil=True)
def _sift_down(hk, hi, i, size):
    # moves a hole instead of swapping: half the writes
    key = hk[i]
    item = hi[i]
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        if child + 1 < size and hk[child + 1] < hk[child]:
            child += 1
        if hk[child] >= key:
            break
        hk[i] = hk[child]
        hi[i] = hi[child]
        i = child
    hk[i] = key
    hi[i] = item


@njit(cache=True, nogil=True)
def _sift_up(hk, hi, i):
    key = hk[i]
    item = hi[i]
    while i > 0:
        p = (i - 1) // 2
        if hk[p] <= key:
            break
        hk[i] = hk[p]
        hi[i] = hi[p]
        i = p
    hk[i] = key
    hi[i] = item


@njit(cache=True, nogil=True)
def _dist(pos, a, b):
    dx = pos[a, 0] - pos[b, 0]
    dy = pos[a, 1] - pos[b, 1]
    dz = pos[a, 2] - pos[b, 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True, nogil=True)
def _normal_ok(pos, p0, p1, p2, moved, mx, my, mz, min_cos, min_area2, rx, ry, rz):
    """Whether moving corner ``moved`` (0..2) of triangle (p0, p1, p2) to m keeps it sane:
    not degenerate, turned by less than ``acos(min_cos)``, and facing the same side
    as the reference normal r (the initial surface around its corners)."""
    ax = pos[p0, 0]
    ay = pos[p0, 1]
    az = pos[p0, 2]
    bx = pos[p1, 0]
    by = pos[p1, 1]
    bz = pos[p1, 2]
    cx = pos[p2, 0]
    cy = pos[p2, 1]
    cz = pos[p2, 2]
    # old normal
    ux = bx - ax
    uy = by - ay
    uz = bz - az
    vx = cx - ax
    vy = cy - ay
    vz = cz - az
    n0x = uy * vz - uz * vy
    n0y = uz * vx - ux * vz
    n0z = ux * vy - uy * vx
    if moved == 0:
        ax, ay, az = mx, my, mz
    elif moved == 1:
        bx, by, bz = mx, my, mz
    else:
        cx, cy, cz = mx, my, mz
    ux = bx - ax
    uy = by - ay
    uz = bz - az
    vx = cx - ax
    vy = cy - ay
    vz = cz - az
    n1x = uy * vz - uz * vy
    n1y = uz * vx - ux * vz
    n1z = ux * vy - uy * vx
    l1 = n1x * n1x + n1y * n1y + n1z * n1z
    if l1 < min_area2:
        return False
    if n1x * rx + n1y * ry + n1z * rz <= 0.0:
        return False
    l0 = n0x * n0x + n0y * n0y + n0z * n0z
    d = n0x * n1x + n0y * n1y + n0z * n1z
    return d > 0.0 and d * d >= min_cos * min_cos * l0 * l1


@njit(cache=True, nogil=True)
def _corner_lists(tri, n):
    """Per-vertex singly linked corner lists (corner c = 3f + k).

    Dead faces are unlinked lazily by ``_collapse_check`` while it walks a list.
    """
    nf = tri.shape[0]
    head = np.full(n, -1, dtype=np.int64)
    nxt = np.full(3 * nf, -1, dtype=np.int64)
    for c in range(3 * nf - 1, -1, -1):
        v = tri[c // 3, c % 3]
        nxt[c] = head[v]
        head[v] = c
    return head, nxt


@njit(cache=True, nogil=True)
def _collapse_check(a, b, mx, my, mz, pos, tri, face_alive, head, nxt, mark, tag,
                    min_cos, min_area2, ref):
    """Whether merging b into a at (mx, my, mz) keeps the mesh a sane closed manifold.

    Link condition (the edge has two faces, the end points share exactly the two
    opposite vertices, the merged vertex keeps >= 3 neighbours) and, for every
    surviving neighbour face, no normal turn past ``acos(min_cos)``, no
    degeneracy and no flip against ``ref`` (per vertex, the summed initial vertex
    normals of the initial vertices merged into it: a face must keep facing the
    side the initial surface faced around its corners, so turns cannot add up to a
    flip over many collapses).  ``mark`` must hold values below ``tag``; uses tags
    ``tag .. tag + 2``.
    """
    tag_a = tag
    tag_ab = tag + 1
    tag_b = tag + 2
    deg_a = 0
    n_ab_faces = 0
    ok = True
    prev = -1
    c = head[a]
    while c >= 0:
        f = c // 3
        cn = nxt[c]
        if not face_alive[f]:
            if prev < 0:
                head[a] = cn
            else:
                nxt[prev] = cn
            c = cn
            continue
        k = c % 3
        p = tri[f, (k + 1) % 3]
        q = tri[f, (k + 2) % 3]
        if mark[p] != tag_a:
            mark[p] = tag_a
            deg_a += 1
        if mark[q] != tag_a:
            mark[q] = tag_a
            deg_a += 1
        if p == b or q == b:
            n_ab_faces += 1
        elif ok:
            ok = _normal_ok(pos, tri[f, 0], tri[f, 1], tri[f, 2], k, mx, my, mz, min_cos, min_area2,
                            ref[a, 0] + ref[b, 0] + ref[p, 0] + ref[q, 0],
                            ref[a, 1] + ref[b, 1] + ref[p, 1] + ref[q, 1],
                            ref[a, 2] + ref[b, 2] + ref[p, 2] + ref[q, 2])
        prev = c
        c = cn
    if n_ab_faces != 2:
        return False
    deg_b = 0
    common = 0
    prev = -1
    c = head[b]
    while c >= 0:
        f = c // 3
        cn = nxt[c]
        if not face_alive[f]:
            if prev < 0:
                head[b] = cn
            else:
                nxt[prev] = cn
            c = cn
            continue
        k = c % 3
        for t in range(1, 3):
            x = tri[f, (k + t) % 3]
            if x == a:
                continue
            mx_ = mark[x]
            if mx_ == tag_a:
                mark[x] = tag_ab
                common += 1
                deg_b += 1
            elif mx_ != tag_ab and mx_ != tag_b:
                mark[x] = tag_b
                deg_b += 1
        p = tri[f, (k + 1) % 3]
        q = tri[f, (k + 2) % 3]
        if ok and p != a and q != a:
            ok = _normal_ok(pos, tri[f, 0], tri[f, 1], tri[f, 2], k, mx, my, mz, min_cos, min_area2,
                            ref[a, 0] + ref[b, 0] + ref[p, 0] + ref[q, 0],
                            ref[a, 1] + ref[b, 1] + ref[p, 1] + ref[q, 1],
                            ref[a, 2] + ref[b, 2] + ref[p, 2] + ref[q, 2])
        prev = c
        c = cn
    deg_b += 1  # a itself
    if common != 2 or deg_a + deg_b - 4 < 3:
        return False
    return ok


@njit(cache=True, nogil=True)
def _collapse_commit(a, b, mx, my, mz, pos, tri, face_alive, head, nxt, alive, parent, ref):
    """Merge b into a at (mx, my, mz): the two faces of edge (a, b) die."""
    pos[a, 0] = mx
    pos[a, 1] = my
    pos[a, 2] = mz
    for t in range(3):
        ref[a, t] += ref[b, t]
    c = head[b]
    last = -1
    while c >= 0:
        f = c // 3
        if face_alive[f]:
            k = c % 3
            if tri[f, (k + 1) % 3] == a or tri[f, (k + 2) % 3] == a:
                face_alive[f] = False
            else:
                tri[f, k] = a
        last = c
        c = nxt[c]
    if last >= 0:
        nxt[last] = head[a]
        head[a] = head[b]
    head[b] = -1
    alive[b] = False
    parent[b] = a


@njit(cache=True, nogil=True)
def _compact(pos, tri, face_alive, alive, parent):
    """Reduced arrays: survivors numbered in order of their initial index."""
    n = pos.shape[0]
    nf = tri.shape[0]
    new_id = np.full(n, -1, dtype=np.int32)
    count = 0
    for v in range(n):
        if alive[v]:
            new_id[v] = count
            count += 1
    new_pos = np.empty((count, 3), dtype=np.float64)
    for v in range(n):
        if alive[v]:
            new_pos[new_id[v]] = pos[v]
    vmap = np.empty(n, dtype=np.int32)
    for v in range(n):
        r = v
        while parent[r] != r:
            r = parent[r]
        w = v  # path compression keeps later look-ups short
        while parent[w] != r:
            nx_ = parent[w]
            parent[w] = r
            w = nx_
        vmap[v] = new_id[r]
    n_faces = 0
    for f in range(nf):
        if face_alive[f]:
            n_faces += 1
    new_faces = np.empty((n_faces, 3), dtype=np.int32)
    j = 0
    for f in range(nf):
        if face_alive[f]:
            for k in range(3):
                new_faces[j, k] = new_id[tri[f, k]]
            j += 1
    return new_pos, new_faces, vmap


@njit(cache=True, nogil=True)
def _collapse_shortest(pos_in, tri_in, threshold, seed, min_cos, min_area2_rel):
    n = pos_in.shape[0]
    nf = tri_in.shape[0]
    pos = pos_in.copy()
    tri = tri_in.copy()
    min_area2 = min_area2_rel * threshold ** 4
    face_alive = np.ones(nf, dtype=np.bool_)
    alive = np.ones(n, dtype=np.bool_)
    stamp = np.zeros(n, dtype=np.int32)
    parent = np.arange(n).astype(np.int32)
    mark = np.zeros(n, dtype=np.int64)
    tag = np.int64(0)
    head, nxt = _corner_lists(tri, n)
    ref = _vertex_normals(pos, tri)

    # Heap of candidate edges: key (length, tie) -> slot in a pool of
    # (a, b, stamp_a, stamp_b); popped slots are recycled through a free stack.
    # A closed mesh has 3F/2 edges and at most one valid entry each, so when the
    # pool is full the stale entries are squeezed out (``_compact_heap``) instead
    # of growing the arrays: arrays reassigned inside the loop would cost an atomic
    # reference-count update on every iteration.
    cap = 3 * nf // 2 + 16
    hk = np.empty(cap, dtype=np.uint64)
    hi = np.empty(cap, dtype=np.int32)
    pool = np.empty((cap, 4), dtype=np.int32)
    scratch = np.empty((cap, 4), dtype=np.int32)
    free = np.empty(cap, dtype=np.int32)
    n_free = 0

    n_alive = n
    # stats: rounds, pops, stale pops, rejected collapses, collapses
    stats = np.zeros(5, dtype=np.int64)
    while True:
        stats[0] += 1
        # (Re)fill: every live edge shorter than the threshold, once (a < b).
        size = 0
        for f in range(nf):
            if not face_alive[f]:
                continue
            for k in range(3):
                a = tri[f, k]
                b = tri[f, (k + 1) % 3]
                if a < b:
                    d = _dist(pos, a, b)
                    if d < threshold:
                        hk[size] = _edge_key(d, threshold, a, b, seed)
                        hi[size] = size
                        pool[size, 0] = a
                        pool[size, 1] = b
                        pool[size, 2] = stamp[a]
                        pool[size, 3] = stamp[b]
                        size += 1
        n_free = 0
        n_pool = size  # slots [0, n_pool) have been handed out
        for i in range(size // 2 - 1, -1, -1):
            _sift_down(hk, hi, i, size)

        collapsed = 0
        while size > 0:
            slot = hi[0]
            a = pool[slot, 0]
            b = pool[slot, 1]
            sa = pool[slot, 2]
            sb = pool[slot, 3]
            free[n_free] = slot
            n_free += 1
            size -= 1
            if size > 0:
                hk[0] = hk[size]
                hi[0] = hi[size]
                _sift_down(hk, hi, 0, size)
            stats[1] += 1
            if not (alive[a] and alive[b] and stamp[a] == sa and stamp[b] == sb):
                stats[2] += 1
                continue  # stale entry
            if n_alive <= 4:
                break
            mx = 0.5 * (pos[a, 0] + pos[b, 0])
            my = 0.5 * (pos[a, 1] + pos[b, 1])
            mz = 0.5 * (pos[a, 2] + pos[b, 2])
            tag += 3
            if not _collapse_check(a, b, mx, my, mz, pos, tri, face_alive, head, nxt, mark, tag,
                                   min_cos, min_area2, ref):
                stats[3] += 1
                continue
            _collapse_commit(a, b, mx, my, mz, pos, tri, face_alive, head, nxt, alive, parent, ref)
            stamp[a] += 1
            n_alive -= 1
            collapsed += 1
            stats[4] += 1

            # ---- push the new edges around a that are still short
            tag += 3
            c = head[a]
            while c >= 0:
                f = c // 3
                if face_alive[f]:
                    k = c % 3
                    for t in range(1, 3):
                        x = tri[f, (k + t) % 3]
                        if mark[x] == tag:
                            continue
                        mark[x] = tag
                        d = _dist(pos, a, x)
                        if d < threshold:
                            if n_free == 0 and n_pool == cap:
                                size = _compact_heap(hk, hi, pool, scratch, size, stamp, alive)
                                n_pool = size
                            if n_free > 0:
                                n_free -= 1
                                slot = free[n_free]
                            else:
                                slot = n_pool
                                n_pool += 1
                            pool[slot, 0] = a
                            pool[slot, 1] = x
                            pool[slot, 2] = stamp[a]
                            pool[slot, 3] = stamp[x]
                            hk[size] = _edge_key(d, threshold, a, x, seed)
                            hi[size] = slot
                            _sift_up(hk, hi, size)
                            size += 1
                c = nxt[c]
        if collapsed == 0 or n_alive <= 4:
            break

    new_pos, new_faces, vmap = _compact(pos, tri, face_alive, alive, parent)
    return new_pos, new_faces, vmap, stats


@njit(cache=True, nogil=True)
def _face_cross(pos, i0, i1, i2):
    """(p1 - p0) x (p2 - p0) of a triangle: twice its area along its normal."""
    ux = pos[i1, 0] - pos[i0, 0]
    uy = pos[i1, 1] - pos[i0, 1]
    uz = pos[i1, 2] - pos[i0, 2]
    vx = pos[i2, 0] - pos[i0, 0]
    vy = pos[i2, 1] - pos[i0, 1]
    vz = pos[i2, 2] - pos[i0, 2]
    return uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx


@njit(cache=True, nogil=True)
def _vertex_normals(pos, tri):
    """Area-weighted vertex normals (sums of face cross products), (V, 3)."""
    ref = np.zeros((pos.shape[0], 3), dtype=np.float64)
    for f in range(tri.shape[0]):
        i0 = tri[f, 0]
        i1 = tri[f, 1]
        i2 = tri[f, 2]
        nx, ny, nz = _face_cross(pos, i0, i1, i2)
        for v in (i0, i1, i2):
            ref[v, 0] += nx
            ref[v, 1] += ny
            ref[v, 2] += nz
    return ref


@njit(cache=True, nogil=True)
def _plane_quadrics(pos, tri):
    """Garland-Heckbert quadric of each vertex: the sum over its faces of the
    plane quadric (a, b, c, d), stored as the 10 upper-triangle entries."""
    q = np.zeros((pos.shape[0], 10), dtype=np.float64)
    for f in range(tri.shape[0]):
        i0 = tri[f, 0]
        i1 = tri[f, 1]
        i2 = tri[f, 2]
        a, b, c = _face_cross(pos, i0, i1, i2)
        norm = np.sqrt(a * a + b * b + c * c)
        if norm > 0.0:
            a /= norm
            b /= norm
            c /= norm
        d = -(a * pos[i0, 0] + b * pos[i0, 1] + c * pos[i0, 2])
        for v in (i0, i1, i2):
            q[v, 0] += a * a
            q[v, 1] += a * b
            q[v, 2] += a * c
            q[v, 3] += a * d
            q[v, 4] += b * b
            q[v, 5] += b * c
            q[v, 6] += b * d
            q[v, 7] += c * c
            q[v, 8] += c * d
            q[v, 9] += d * d
    return q


@njit(cache=True, nogil=True)
def _q_det(m, a11, a12, a13, a21, a22, a23, a31, a32, a33):
    return (m[a11] * m[a22] * m[a33] + m[a13] * m[a21] * m[a32] + m[a12] * m[a23] * m[a31]
            - m[a13] * m[a22] * m[a31] - m[a11] * m[a23] * m[a32] - m[a12] * m[a21] * m[a33])


@njit(cache=True, nogil=True)
def _q_error(m, x, y, z):
    return (m[0] * x * x + 2 * m[1] * x * y + 2 * m[2] * x * z + 2 * m[3] * x + m[4] * y * y
            + 2 * m[5] * y * z + 2 * m[6] * y + m[7] * z * z + 2 * m[8] * z + m[9])


@njit(cache=True, nogil=True)
def _q_optimum(m, pos, a, b):
    """fast-simplification's collapse position for quadric ``m`` of edge (a, b):
    the minimiser when the 3x3 part is invertible, else the best of a, b and the
    midpoint (same formulas, so the replay lands where it did)."""
    det = _q_det(m, 0, 1, 2, 1, 4, 5, 2, 5, 7)
    if det != 0.0:
        x = -1.0 / det * _q_det(m, 1, 2, 3, 4, 5, 6, 5, 7, 8)
        y = 1.0 / det * _q_det(m, 0, 2, 3, 1, 5, 6, 2, 7, 8)
        z = -1.0 / det * _q_det(m, 0, 1, 3, 1, 4, 6, 2, 5, 8)
        return x, y, z
    mx = 0.5 * (pos[a, 0] + pos[b, 0])
    my = 0.5 * (pos[a, 1] + pos[b, 1])
    mz = 0.5 * (pos[a, 2] + pos[b, 2])
    e1 = _q_error(m, pos[a, 0], pos[a, 1], pos[a, 2])
    e2 = _q_error(m, pos[b, 0], pos[b, 1], pos[b, 2])
    e3 = _q_error(m, mx, my, mz)
    e = min(e1, min(e2, e3))
    if e3 == e:
        return mx, my, mz
    if e2 == e:
        return pos[b, 0], pos[b, 1], pos[b, 2]
    return pos[a, 0], pos[a, 1], pos[a, 2]


@njit(cache=True, nogil=True)
def _replay_checked(pos_in, tri_in, collapses, min_cos, min_area2, ref_in):
    """Replay a quadric collapse sequence, skipping collapses that break the mesh.

    ``collapses[i] = (i0, i1)``: i1 merges into i0 (initial vertex ids).  The
    merged vertex goes to the quadric optimum of the two (``_q_optimum``).  A
    collapse whose end points are no longer adjacent (an earlier one was skipped)
    or that fails ``_collapse_check`` is skipped (``ref_in``: its reference
    normals per vertex).  Returns the compacted mesh, the vertex map and the
    number of skipped collapses.
    """
    n = pos_in.shape[0]
    nf = tri_in.shape[0]
    pos = pos_in.copy()
    tri = tri_in.copy()
    quad = _plane_quadrics(pos, tri)
    face_alive = np.ones(nf, dtype=np.bool_)
    alive = np.ones(n, dtype=np.bool_)
    parent = np.arange(n).astype(np.int32)
    mark = np.zeros(n, dtype=np.int64)
    tag = np.int64(0)
    head, nxt = _corner_lists(tri, n)
    ref = ref_in.copy()
    m = np.empty(10, dtype=np.float64)
    skipped = 0
    n_alive = n
    for i in range(collapses.shape[0]):
        a = collapses[i, 0]
        b = collapses[i, 1]
        if a == b or not (alive[a] and alive[b]) or n_alive <= 4:
            skipped += 1
            continue
        for t in range(10):
            m[t] = quad[a, t] + quad[b, t]
        mx, my, mz = _q_optimum(m, pos, a, b)
        tag += 3
        if not _collapse_check(a, b, mx, my, mz, pos, tri, face_alive, head, nxt, mark, tag,
                               min_cos, min_area2, ref):
            skipped += 1
            continue
        _collapse_commit(a, b, mx, my, mz, pos, tri, face_alive, head, nxt, alive, parent, ref)
        for t in range(10):
            quad[a, t] = m[t]
        n_alive -= 1
    new_pos, new_faces, vmap = _compact(pos, tri, face_alive, alive, parent)
    return new_pos, new_faces, vmap, skipped


@njit(cache=True, nogil=True)
def _inverse_map(vertex_map, n):
    """Counting sort: CSR rows of the initial vertices of each reduced vertex."""
    indptr = np.zeros(n + 1, dtype=np.int64)
    for v in range(vertex_map.shape[0]):
        indptr[vertex_map[v] + 1] += 1
    for u in range(n):
        indptr[u + 1] += indptr[u]
    fill = indptr[:-1].copy()
    indices = np.empty(vertex_map.shape[0], dtype=np.int32)
    for v in range(vertex_map.shape[0]):
        u = vertex_map[v]
        indices[fill[u]] = v
        fill[u] += 1
    return indptr, indices


@njit(cache=True, nogil=True)
def _compact_heap(hk, hi, pool, scratch, size, stamp, alive):
    """Drop stale entries, renumber the pool slots 0..k-1, re-heapify; returns k."""
    k = 0
    for i in range(size):
        slot = hi[i]
        a = pool[slot, 0]
        b = pool[slot, 1]
        if alive[a] and alive[b] and stamp[a] == pool[slot, 2] and stamp[b] == pool[slot, 3]:
            for t in range(4):
                scratch[k, t] = pool[slot, t]
            hk[k] = hk[i]
            hi[k] = k
            k += 1
    for j in range(k):
        for t in range(4):
            pool[j, t] = scratch[j, t]
    for i in range(k // 2 - 1, -1, -1):
        _sift_down(hk, hi, i, k)
    return k
