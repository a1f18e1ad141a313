"""Numba kernels of the probes' contact (private; :mod:`dual_model_sim.contact` prepares them).

A probe is a rigid sphere or capsule; the contact is with the *skinned* surface, the mesh
the user sees: vertex v sits at ``p_v = Σ_k w_vk (x_k + R_k d_vk)`` (linear blend skinning
with the particles as bones, ``d_vk`` = its rest offset from particle k).  After every
Jacobi particle update, :func:`_project_contacts` moves the particles of each vertex inside
a probe so that the vertex lies on the probe's surface (Gauss–Seidel over the candidate
vertices; a position projection as in position-based dynamics, hard and unilateral).
Vertex v's correction Δ is shared by its bones in proportion to ``w_vk / (m_k W_k)``
(``W_k`` the particle update's weight per unit mass), the least-energy way to move p_v by
Δ; its force on the body is ``Δ / D_v`` with ``D_v = Σ_k w_vk² / (m_k W_k)``: the
particle update's pull-back that the probe holds off, summed over the last iteration.
The vertices are the contact patch.  A triangle whose interior the probe's axis has slipped
behind (a sphere between the vertices of a coarse or stretched surface) is pushed back in
front of it the same way, its point a blend of its corners' bones: no tunnelling.  (Pressing
whole triangles instead made the block's 4 mm triangles act as flat punches: twice FE's force.)
Frictionless, only the normal component is corrected, so the surface slides; with
Coulomb friction μ a vertex keeps its point on the probe while its tangential pull is
within μ times its normal one, else slides back by that much.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .quat_kernels import quat_matrix


class Contacts(NamedTuple):
    """Candidate vertices and triangles of one step (those near a probe); V, C may be 0."""

    particle: np.ndarray  # (V, K) uint32 bones of each candidate vertex (internal order; padding weight 0)
    weight: np.ndarray    # (V, K) float64 skinning weights, rows sum to 1
    offset: np.ndarray    # (V, K, 3) rest offset of the vertex from each bone, m
    probe: np.ndarray     # (V,) uint32 the probe the vertex may touch
    stick: np.ndarray     # (V, 3) friction: its point on the probe, relative to the tip (in/out)
    sticking: np.ndarray  # (V,) uint8 friction: 1 while it holds ``stick`` (in/out)
    touching: np.ndarray  # (V,) uint8 out: 1 if it touched in the last iteration
    gap: np.ndarray       # (V,) float64 out: how far inside the probe it was in the last iteration, m (< 0: outside)
    face: np.ndarray      # (C, 3) uint32 triangles (rows of the vertex arrays, one probe's), CCW from outside
    face_probe: np.ndarray  # (C,) uint32 the probe of each triangle
    bones: np.ndarray     # (3K,) int64 scratch: a contact point's bones
    shares: np.ndarray    # (3K,) float64 scratch: their weights
    rotated: np.ndarray   # (V, K, 3) scratch: each offset turned by its bone (fixed while projecting)
    seen: np.ndarray      # (V, 3) scratch: where each vertex was when visited (after its own push)
    reach: np.ndarray     # (Q,) how far from a probe's axis a corner of a triangle it can slip behind may lie, m


class Probes(NamedTuple):
    """The probes of one step: their pose at its start (0) and end (1), Q may be 0."""

    tip0: np.ndarray      # (Q, 3) tip centre at the start, m
    tip1: np.ndarray      # (Q, 3) at the end
    axis0: np.ndarray     # (Q, 3) unit shaft direction at the start
    axis1: np.ndarray     # (Q, 3) at the end
    length: np.ndarray    # (Q,) shaft length, m (0: a sphere)
    radius0: np.ndarray   # (Q,) radius the contact acts with at the start, m
    radius1: np.ndarray   # (Q,) at the end
    friction: np.ndarray  # (Q,) Coulomb μ
    tip: np.ndarray       # (Q, 3) scratch: the sub-step's tip
    end: np.ndarray       # (Q, 3) scratch: the sub-step's shaft end
    radius: np.ndarray    # (Q,) scratch: the sub-step's radius
    force: np.ndarray     # (Q, 3) out: force on the body in the last iteration, N


@njit(cache=True)
def _probe_poses(probes: Probes, fraction: float) -> None:
    """The sub-step's probe poses: ``fraction`` of the way from the step's start to its end."""
    for p in range(probes.tip0.shape[0]):
        ax = probes.axis0[p, 0] + fraction * (probes.axis1[p, 0] - probes.axis0[p, 0])
        ay = probes.axis0[p, 1] + fraction * (probes.axis1[p, 1] - probes.axis0[p, 1])
        az = probes.axis0[p, 2] + fraction * (probes.axis1[p, 2] - probes.axis0[p, 2])
        norm = np.sqrt(ax * ax + ay * ay + az * az)
        if norm > 0.0:
            ax, ay, az = ax / norm, ay / norm, az / norm
        for d in range(3):
            probes.tip[p, d] = probes.tip0[p, d] + fraction * (probes.tip1[p, d] - probes.tip0[p, d])
        length = probes.length[p]
        probes.end[p, 0] = probes.tip[p, 0] + length * ax
        probes.end[p, 1] = probes.tip[p, 1] + length * ay
        probes.end[p, 2] = probes.tip[p, 2] + length * az
        probes.radius[p] = probes.radius0[p] + fraction * (probes.radius1[p] - probes.radius0[p])


@njit(cache=True, inline="always")
def _closest_on_segment(px: float, py: float, pz: float, a: np.ndarray, b: np.ndarray):
    ex, ey, ez = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    ee = ex * ex + ey * ey + ez * ez
    t = 0.0
    if ee > 0.0:
        t = ((px - a[0]) * ex + (py - a[1]) * ey + (pz - a[2]) * ez) / ee
        t = min(1.0, max(0.0, t))
    return a[0] + t * ex, a[1] + t * ey, a[2] + t * ez


@njit(cache=True, inline="always")
def _skin_vertex(x: np.ndarray, contacts: Contacts, v: int):
    """Vertex v's skinned position from the bones' positions and its turned offsets."""
    px = 0.0
    py = 0.0
    pz = 0.0
    for k in range(contacts.particle.shape[1]):
        w = contacts.weight[v, k]
        if w == 0.0:
            continue
        j = contacts.particle[v, k]
        px += w * (x[j, 0] + contacts.rotated[v, k, 0])
        py += w * (x[j, 1] + contacts.rotated[v, k, 1])
        pz += w * (x[j, 2] + contacts.rotated[v, k, 2])
    return px, py, pz


@njit(cache=True)
def _turn_offsets(q: np.ndarray, contacts: Contacts) -> None:
    """``contacts.rotated`` = R_k d_vk of every candidate vertex's bones (orientations held)."""
    for v in range(contacts.particle.shape[0]):
        for k in range(contacts.particle.shape[1]):
            if contacts.weight[v, k] == 0.0:
                continue
            j = contacts.particle[v, k]
            r = quat_matrix(q[j, 0], q[j, 1], q[j, 2], q[j, 3])
            dx, dy, dz = contacts.offset[v, k, 0], contacts.offset[v, k, 1], contacts.offset[v, k, 2]
            contacts.rotated[v, k, 0] = r[0] * dx + r[1] * dy + r[2] * dz
            contacts.rotated[v, k, 1] = r[3] * dx + r[4] * dy + r[5] * dz
            contacts.rotated[v, k, 2] = r[6] * dx + r[7] * dy + r[8] * dz


@njit(cache=True)
def closest_on_triangle(sx, sy, sz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """Barycentric (u, v, w) of the point of triangle abc closest to s (Ericson, RTCD 5.1.5)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = sx - ax, sy - ay, sz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    bpx, bpy, bpz = sx - bx, sy - by, sz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return 1.0 - t, t, 0.0
    cpx, cpy, cpz = sx - cx, sy - cy, sz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return 1.0 - t, 0.0, t
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - t, t
    denominator = 1.0 / (va + vb + vc)
    v = vb * denominator
    w = vc * denominator
    return 1.0 - v - w, v, w


@njit(cache=True, inline="always")
def _push(x: np.ndarray, mass: np.ndarray, centre: np.ndarray, weight_sum: np.ndarray,
          touch_weight: np.ndarray, inertia_weight: float, tether_weight: float, bones: np.ndarray,
          shares: np.ndarray, n_bones: int, cx: float, cy: float, cz: float, force: np.ndarray,
          terms_out: np.ndarray) -> None:
    """Move a skinned point by (cx, cy, cz), shared by its bones at least energy; add its force."""
    spread = 0.0
    for s_ in range(n_bones):
        j = bones[s_]
        spread += shares[s_] * shares[s_] / (mass[j] * (inertia_weight + weight_sum[j] + tether_weight
                                                        + touch_weight[j]))
    scale = 1.0 / spread
    force[0] += cx * scale
    force[1] += cy * scale
    force[2] += cz * scale
    for s_ in range(n_bones):
        j = bones[s_]
        share = shares[s_] / (mass[j] * (inertia_weight + weight_sum[j] + tether_weight + touch_weight[j])) * scale
        x[j, 0] += share * cx
        x[j, 1] += share * cy
        x[j, 2] += share * cz
        m = mass[j]
        for d in range(3):
            terms_out[j, 9 + d] = m * (x[j, d] - centre[d])


@njit(cache=True)
def _project_contacts(x: np.ndarray, q: np.ndarray, mass: np.ndarray, centre: np.ndarray,
                      weight_sum: np.ndarray, touch_weight: np.ndarray, inertia_weight: float,
                      tether_weight: float, contacts: Contacts, probes: Probes,
                      terms_out: np.ndarray) -> None:
    """Push every candidate vertex inside its probe onto the probe's surface, then every
    triangle whose interior the probe's axis has slipped behind back in front of it.

    The vertices are the contact patch (its force); the triangles only keep a sphere from
    slipping through a surface between its vertices (a point of a triangle is a skinned point
    with the blend ``Σ_k b_k w_km`` of its corners' bones).  ``x`` (P, 3) the particle
    update's positions, moved here; ``q`` their orientations; ``terms_out[j, 9:]`` =
    m_j (x_j − centre) kept in step.  ``probes.force`` receives each probe's force on the
    body (N), ``contacts.touching`` which vertices touched.  Serial: they share particles.
    """
    probes.force[:] = 0.0
    k_max = contacts.particle.shape[1]
    bones, shares = contacts.bones, contacts.shares
    _turn_offsets(q, contacts)
    for c in range(contacts.particle.shape[0]):
        contacts.touching[c] = 0
        p = contacts.probe[c]
        radius = probes.radius[p]
        vx, vy, vz = _skin_vertex(x, contacts, c)
        sx, sy, sz = _closest_on_segment(vx, vy, vz, probes.tip[p], probes.end[p])
        nx, ny, nz = vx - sx, vy - sy, vz - sz
        distance = np.sqrt(nx * nx + ny * ny + nz * nz)
        contacts.gap[c] = radius - distance
        contacts.seen[c, 0], contacts.seen[c, 1], contacts.seen[c, 2] = vx, vy, vz
        if distance >= radius or distance <= 1e-9 * radius:
            contacts.sticking[c] = 0
            continue
        nx, ny, nz = nx / distance, ny / distance, nz / distance
        depth = radius - distance
        cx, cy, cz = depth * nx, depth * ny, depth * nz
        mu = probes.friction[p]
        if mu > 0.0:
            # where the vertex lands, relative to the tip, against where it sticks
            tip = probes.tip[p]
            lx, ly, lz = vx + cx - tip[0], vy + cy - tip[1], vz + cz - tip[2]
            if contacts.sticking[c] == 1:
                tx = contacts.stick[c, 0] - lx
                ty = contacts.stick[c, 1] - ly
                tz = contacts.stick[c, 2] - lz
                along = tx * nx + ty * ny + tz * nz
                tx, ty, tz = tx - along * nx, ty - along * ny, tz - along * nz
                slip = np.sqrt(tx * tx + ty * ty + tz * tz)
                limit = mu * depth
                if slip > limit:  # kinetic: back by μ·depth, and it sticks where it lands
                    scale_ = limit / slip
                    tx, ty, tz = tx * scale_, ty * scale_, tz * scale_
                cx, cy, cz = cx + tx, cy + ty, cz + tz
                lx, ly, lz = lx + tx, ly + ty, lz + tz
            contacts.stick[c, 0], contacts.stick[c, 1], contacts.stick[c, 2] = lx, ly, lz
            contacts.sticking[c] = 1
        contacts.touching[c] = 1
        contacts.seen[c, 0], contacts.seen[c, 1], contacts.seen[c, 2] = vx + cx, vy + cy, vz + cz
        n_bones = 0
        for k in range(k_max):
            if contacts.weight[c, k] != 0.0:
                bones[n_bones] = contacts.particle[c, k]
                shares[n_bones] = contacts.weight[c, k]
                n_bones += 1
        _push(x, mass, centre, weight_sum, touch_weight, inertia_weight, tether_weight, bones, shares,
              n_bones, cx, cy, cz, probes.force[p], terms_out)
    for c in range(contacts.face.shape[0]):
        p = contacts.face_probe[c]
        radius = probes.radius[p]
        a, b, e = contacts.face[c, 0], contacts.face[c, 1], contacts.face[c, 2]
        # a triangle the axis can be behind has its corners within half a radius plus its size
        # of the axis; where the vertices were when visited tells which cannot (they move less
        # than ``reach``'s allowance after it), so most are skipped without skinning them again
        sx, sy, sz = _closest_on_segment(contacts.seen[a, 0], contacts.seen[a, 1], contacts.seen[a, 2],
                                         probes.tip[p], probes.end[p])
        dx, dy, dz = contacts.seen[a, 0] - sx, contacts.seen[a, 1] - sy, contacts.seen[a, 2] - sz
        if dx * dx + dy * dy + dz * dz > contacts.reach[p] * contacts.reach[p]:
            continue
        ax, ay, az = _skin_vertex(x, contacts, a)
        bx, by, bz = _skin_vertex(x, contacts, b)
        ex, ey, ez = _skin_vertex(x, contacts, e)
        sx, sy, sz = _closest_on_segment((ax + bx + ex) / 3.0, (ay + by + ey) / 3.0, (az + bz + ez) / 3.0,
                                         probes.tip[p], probes.end[p])
        u, v, w = closest_on_triangle(sx, sy, sz, ax, ay, az, bx, by, bz, ex, ey, ez)
        if not (u > 0.0 and v > 0.0 and w > 0.0):
            continue
        px, py, pz = u * ax + v * bx + w * ex, u * ay + v * by + w * ey, u * az + v * bz + w * ez
        fx = (by - ay) * (ez - az) - (bz - az) * (ey - ay)
        fy = (bz - az) * (ex - ax) - (bx - ax) * (ez - az)
        fz = (bx - ax) * (ey - ay) - (by - ay) * (ex - ax)
        norm = np.sqrt(fx * fx + fy * fy + fz * fz)
        if norm == 0.0:
            continue
        fx, fy, fz = fx / norm, fy / norm, fz / norm
        height = (sx - px) * fx + (sy - py) * fy + (sz - pz) * fz  # the axis in front of the face: > 0
        if height >= 0.0 or height < -0.5 * radius:
            continue
        n_bones = 0
        for corner in range(3):
            vertex = contacts.face[c, corner]
            bary = u if corner == 0 else (v if corner == 1 else w)
            for k in range(k_max):
                weight = contacts.weight[vertex, k] * bary
                if weight == 0.0:
                    continue
                j = contacts.particle[vertex, k]
                found = -1
                for s_ in range(n_bones):
                    if bones[s_] == j:
                        found = s_
                        break
                if found < 0:
                    bones[n_bones] = j
                    shares[n_bones] = weight
                    n_bones += 1
                else:
                    shares[found] += weight
        _push(x, mass, centre, weight_sum, touch_weight, inertia_weight, tether_weight, bones, shares,
              n_bones, height * fx, height * fy, height * fz, probes.force[p], terms_out)


@njit(cache=True)
def patch_means(gap: np.ndarray, touching: np.ndarray, probe: np.ndarray, weight: np.ndarray,
                bones: np.ndarray, volume: np.ndarray, moduli: np.ndarray, fade: np.ndarray) -> np.ndarray:
    """(Q, 3) per probe: the sum of its patch's skinning weights, and of them times their
    particles' ``volume`` and ``moduli`` (``bones`` in the order of those, model order).

    The patch: the candidates in contact (weight 1), and those within ``fade[p]`` outside the
    probe with a weight fading to 0 (a point at the rim then moves the sums a little, where
    with 0/1 weights the sub-particle depth and the rim point could take turns, a period-2
    cycle that never settles).  Only candidates of positive weight are summed, in order, so
    any candidate set that holds them gives the same sums, bitwise.
    """
    out = np.zeros((fade.shape[0], 3))
    for c in range(gap.shape[0]):
        p = probe[c]
        share = 1.0 if touching[c] == 1 else min(1.0, max(0.0, 1.0 + gap[c] / fade[p]))
        if share == 0.0:
            continue
        for k in range(weight.shape[1]):
            w = weight[c, k] * share
            if w == 0.0:
                continue
            j = bones[c, k]
            out[p, 0] += w
            out[p, 1] += w * volume[j]
            out[p, 2] += w * moduli[j]
    return out


@njit(cache=True)
def max_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The largest |a_i − b_i| of two (n, 3) arrays (how far the surface moved since a build)."""
    best = 0.0
    for i in range(a.shape[0]):
        dx, dy, dz = a[i, 0] - b[i, 0], a[i, 1] - b[i, 1], a[i, 2] - b[i, 2]
        best = max(best, dx * dx + dy * dy + dz * dz)
    return np.sqrt(best)
