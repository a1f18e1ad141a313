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
    """Candidate vertices of one step (those near a probe), C may be 0."""

    particle: np.ndarray  # (C, K) uint32 bones (internal particle order; padding has weight 0)
    weight: np.ndarray    # (C, K) float64 skinning weights, rows sum to 1
    offset: np.ndarray    # (C, K, 3) rest offset of the vertex from each bone, m
    normal: np.ndarray    # (C, 3) rest outward normal (turned by the first bone when needed)
    probe: np.ndarray     # (C,) uint32 the probe it may touch
    stick: np.ndarray     # (C, 3) friction: its point on the probe, relative to the tip (in/out)
    sticking: np.ndarray  # (C,) uint8 friction: 1 while it holds ``stick`` (in/out)
    touching: np.ndarray  # (C,) uint8 out: 1 if it touched in the last iteration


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


@njit(cache=True)
def _project_contacts(x: np.ndarray, q: np.ndarray, mass: np.ndarray, centre: np.ndarray,
                      weight_sum: np.ndarray, touch_weight: np.ndarray, inertia_weight: float,
                      tether_weight: float, contacts: Contacts, probes: Probes,
                      terms_out: np.ndarray) -> None:
    """Push every candidate vertex inside its probe onto the probe's surface (in place).

    ``x`` (P, 3) the particle update's positions, moved here; ``q`` their orientations;
    ``terms_out[j, 9:]`` = m_j (x_j − centre) kept in step for the next group matching.
    ``probes.force`` receives each probe's force on the body (N) and
    ``contacts.touching`` which vertices touched.  Serial: vertices share particles.
    """
    probes.force[:] = 0.0
    k_max = contacts.particle.shape[1]
    for c in range(contacts.particle.shape[0]):
        contacts.touching[c] = 0
        p = contacts.probe[c]
        radius = probes.radius[p]
        # the vertex where the skinning puts it
        vx = 0.0
        vy = 0.0
        vz = 0.0
        spread = 0.0
        for k in range(k_max):
            w = contacts.weight[c, k]
            if w == 0.0:
                continue
            j = contacts.particle[c, k]
            r = quat_matrix(q[j, 0], q[j, 1], q[j, 2], q[j, 3])
            dx, dy, dz = contacts.offset[c, k, 0], contacts.offset[c, k, 1], contacts.offset[c, k, 2]
            vx += w * (x[j, 0] + r[0] * dx + r[1] * dy + r[2] * dz)
            vy += w * (x[j, 1] + r[3] * dx + r[4] * dy + r[5] * dz)
            vz += w * (x[j, 2] + r[6] * dx + r[7] * dy + r[8] * dz)
            m_w = mass[j] * (inertia_weight + weight_sum[j] + tether_weight + touch_weight[j])
            spread += w * w / m_w
        sx, sy, sz = _closest_on_segment(vx, vy, vz, probes.tip[p], probes.end[p])
        nx, ny, nz = vx - sx, vy - sy, vz - sz
        distance = np.sqrt(nx * nx + ny * ny + nz * nz)
        if distance >= radius:
            contacts.sticking[c] = 0
            continue
        if distance > 1e-12 * radius:
            nx, ny, nz = nx / distance, ny / distance, nz / distance
        else:  # on the axis: push it in, along its own inward normal
            j = contacts.particle[c, 0]
            r = quat_matrix(q[j, 0], q[j, 1], q[j, 2], q[j, 3])
            ox, oy, oz = contacts.normal[c, 0], contacts.normal[c, 1], contacts.normal[c, 2]
            nx = -(r[0] * ox + r[1] * oy + r[2] * oz)
            ny = -(r[3] * ox + r[4] * oy + r[5] * oz)
            nz = -(r[6] * ox + r[7] * oy + r[8] * oz)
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
                    s = limit / slip
                    tx, ty, tz = tx * s, ty * s, tz * s
                cx, cy, cz = cx + tx, cy + ty, cz + tz
                lx, ly, lz = lx + tx, ly + ty, lz + tz
            contacts.stick[c, 0], contacts.stick[c, 1], contacts.stick[c, 2] = lx, ly, lz
            contacts.sticking[c] = 1
        contacts.touching[c] = 1
        scale = 1.0 / spread
        probes.force[p, 0] += cx * scale
        probes.force[p, 1] += cy * scale
        probes.force[p, 2] += cz * scale
        for k in range(k_max):
            w = contacts.weight[c, k]
            if w == 0.0:
                continue
            j = contacts.particle[c, k]
            m_w = mass[j] * (inertia_weight + weight_sum[j] + tether_weight + touch_weight[j])
            share = w / m_w * scale
            x[j, 0] += share * cx
            x[j, 1] += share * cy
            x[j, 2] += share * cz
            m = mass[j]
            for d in range(3):
                terms_out[j, 9 + d] = m * (x[j, d] - centre[d])
