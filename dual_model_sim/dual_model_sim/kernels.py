"""Numba kernels of the solver and the skinning (private; call them through solver/skinning).

Conventions: quaternions are ``(x, y, z, w)``; a particle's orientation is its rotation
*relative to its rest pose* (identity at rest).  A ``prange`` marks a loop whose
iterations write only their own index (it could run in parallel).  All kernels are
compiled serial: the targets are for one core, a 2 100-particle step is about a
millisecond, and on a loaded machine a parallel region's barrier waits for a
descheduled worker, which cost far more than it saved (measured: 5x slower tests).
Results are bitwise reproducible.  The skinning kernels may fuse multiply-adds
(``fastmath={"contract"}``, ~18 % faster; zero bones still give exactly zero
displacement) and release the interpreter lock (``nogil``): a process that skins
on one thread (the haptic node, the bridge) keeps its other threads running meanwhile.
Each kernel has a slow numpy twin in ``tests/naive_sim.py``.
"""

from __future__ import annotations

import types
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from .contact_kernels import _probe_poses, _project_contacts
from .quat_kernels import quat_matrix as _quat_matrix
from .weight_kernels import _top_k_weights  # noqa: F401  (kernels._top_k_weights, as before)

#: False in this module; True in the parallel twins (:data:`parallel`), whose scatters run
#: in the blocks of a :class:`Partition` (a compile-time constant: the serial kernels
#: carry none of the blocks' tests).
_TWIN = False

# --------------------------------------------------------------------------- quaternions


@njit(cache=True, inline="always")
def _quat_to_matrix(qx: float, qy: float, qz: float, qw: float, out: np.ndarray) -> None:
    r = _quat_matrix(qx, qy, qz, qw)
    out[0, 0], out[0, 1], out[0, 2] = r[0], r[1], r[2]
    out[1, 0], out[1, 1], out[1, 2] = r[3], r[4], r[5]
    out[2, 0], out[2, 1], out[2, 2] = r[6], r[7], r[8]


@njit(cache=True)
def _quats_to_matrices(q: np.ndarray, out: np.ndarray) -> None:
    """(P, 4) xyzw -> (P, 3, 3) rotation matrices."""
    for i in prange(q.shape[0]):
        _quat_to_matrix(q[i, 0], q[i, 1], q[i, 2], q[i, 3], out[i])


@njit(cache=True, inline="always")
def _rotate_quat_by_vector(omega_x: float, omega_y: float, omega_z: float,
                           q: np.ndarray, out: np.ndarray) -> None:
    """out = exp(omega) * q: rotate q by the rotation vector omega (angle = |omega|), normalised."""
    angle = np.sqrt(omega_x * omega_x + omega_y * omega_y + omega_z * omega_z)
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    if angle < 1e-300:
        out[0], out[1], out[2], out[3] = qx, qy, qz, qw
        return
    if angle < 0.05:
        # sin(a/2)/a and cos(a/2) by their series: the next terms are below 1e-17 here,
        # and the usual per-frame angle h|ω| is far below 0.05 (sin/cos cost ~30 ns)
        a2 = angle * angle
        s = 0.5 + a2 * (-1.0 / 48.0 + a2 * (1.0 / 3840.0 - a2 * (1.0 / 645120.0)))
        aw = 1.0 + a2 * (-0.125 + a2 * (1.0 / 384.0 - a2 * (1.0 / 46080.0)))
    else:
        s = np.sin(0.5 * angle) / angle
        aw = np.cos(0.5 * angle)
    ax, ay, az = omega_x * s, omega_y * s, omega_z * s
    rx = aw * qx + qw * ax + (ay * qz - az * qy)
    ry = aw * qy + qw * ay + (az * qx - ax * qz)
    rz = aw * qz + qw * az + (ax * qy - ay * qx)
    rw = aw * qw - (ax * qx + ay * qy + az * qz)
    n = 1.0 / np.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
    out[0], out[1], out[2], out[3] = rx * n, ry * n, rz * n, rw * n


@njit(cache=True, inline="always")
def _extract_rotation(a00: float, a01: float, a02: float, a10: float, a11: float, a12: float,
                      a20: float, a21: float, a22: float, q: np.ndarray, iterations: int,
                      rot: np.ndarray, have_rot: bool) -> None:
    """Rotational part of the 3x3 matrix ``a``, warm-started from quaternion ``q`` (updated).

    ``have_rot``: ``rot`` already holds the matrix of ``q`` on entry (bitwise, from the
    previous solver iteration), so the first sweep reuses it instead of rebuilding it.

    Müller, Bender, Chentanez, Macklin 2016, "A robust method to extract the rotational
    part of deformations": q <- exp(omega) q with omega = sum_k r_k x a_k / |sum_k r_k . a_k|
    (r_k, a_k: columns), exp taken to first order and renormalised.  Never fails on
    degenerate or inverted ``a`` (it only stops improving); ``rot`` receives the matrix of
    the result.
    """
    # |a|_1 (cheap, no sqrt) makes the regulariser scale-free; ω itself is a ratio
    size = (abs(a00) + abs(a01) + abs(a02) + abs(a10) + abs(a11) + abs(a12)
            + abs(a20) + abs(a21) + abs(a22))
    if size > 0.0:
        eps = 1e-9 * size
        for sweep in range(iterations):
            if sweep == 0 and have_rot:
                r = (rot[0, 0], rot[0, 1], rot[0, 2], rot[1, 0], rot[1, 1], rot[1, 2],
                     rot[2, 0], rot[2, 1], rot[2, 2])
            else:
                r = _quat_matrix(q[0], q[1], q[2], q[3])
            # column c of r is (r[c], r[3 + c], r[6 + c])
            ox = ((r[3] * a20 - r[6] * a10) + (r[4] * a21 - r[7] * a11) + (r[5] * a22 - r[8] * a12))
            oy = ((r[6] * a00 - r[0] * a20) + (r[7] * a01 - r[1] * a21) + (r[8] * a02 - r[2] * a22))
            oz = ((r[0] * a10 - r[3] * a00) + (r[1] * a11 - r[4] * a01) + (r[2] * a12 - r[5] * a02))
            dot = (r[0] * a00 + r[3] * a10 + r[6] * a20 + r[1] * a01 + r[4] * a11 + r[7] * a21
                   + r[2] * a02 + r[5] * a12 + r[8] * a22)
            scale = 1.0 / (abs(dot) + eps)
            ox *= scale
            oy *= scale
            oz *= scale
            # |ω| < 1e-14 rad is round-off (the rest pose's A is symmetric to ~1e-16 only);
            # stiff groups would realise it every frame and spin the rest pose slowly
            if ox * ox + oy * oy + oz * oz < 1e-28:
                break
            # q <- normalise(q + ½ (ω, 0) q): the first-order exp(ω) q, no sin/cos; it is a
            # rotation by 2 atan(|ω|/2) about ω, so it moves toward the same fixed point
            qx, qy, qz, qw = q[0], q[1], q[2], q[3]
            rx = qx + 0.5 * (qw * ox + (oy * qz - oz * qy))
            ry = qy + 0.5 * (qw * oy + (oz * qx - ox * qz))
            rz = qz + 0.5 * (qw * oz + (ox * qy - oy * qx))
            rw = qw - 0.5 * (ox * qx + oy * qy + oz * qz)
            n = 1.0 / np.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
            q[0], q[1], q[2], q[3] = rx * n, ry * n, rz * n, rw * n
    _quat_to_matrix(q[0], q[1], q[2], q[3], rot)


# --------------------------------------------------------------------------- solver


@njit(cache=True)
def _group_rest(rest: np.ndarray, mass: np.ndarray, centre: np.ndarray, group_ptr: np.ndarray,
                group_idx: np.ndarray, centroid: np.ndarray, offsets: np.ndarray,
                group_mass: np.ndarray) -> None:
    """Rest centroid, total mass and member offsets ``rest[j] - centroid[i]`` of every group.

    The centroid is ``centre + Σ m_j (rest_j - centre) / M_i``, summed in exactly the
    order and form :func:`_member_terms`, :func:`_project_particles` and
    :func:`_match_groups` use, so at rest the current and rest centroids agree bitwise
    and the rest pose is a fixed point to round-off.
    """
    for i in range(group_ptr.shape[0] - 1):
        total = 0.0
        cx = 0.0
        cy = 0.0
        cz = 0.0
        for e in range(group_ptr[i], group_ptr[i + 1]):
            j = group_idx[e]
            m = mass[j]
            total += m
            cx += m * (rest[j, 0] - centre[0])
            cy += m * (rest[j, 1] - centre[1])
            cz += m * (rest[j, 2] - centre[2])
        centroid[i, 0] = centre[0] + cx / total
        centroid[i, 1] = centre[1] + cy / total
        centroid[i, 2] = centre[2] + cz / total
        group_mass[i] = total
        for e in range(group_ptr[i], group_ptr[i + 1]):
            j = group_idx[e]
            for d in range(3):
                offsets[e, d] = rest[j, d] - centroid[i, d]


@njit(cache=True)
def _predict(x: np.ndarray, v: np.ndarray, q: np.ndarray, w: np.ndarray, gravity: np.ndarray,
             h: float, x_pred: np.ndarray, q_pred: np.ndarray) -> None:
    """Inertial prediction: x + h v + h² g, and q rotated by h ω (ω in the model frame)."""
    for i in prange(x.shape[0]):
        for d in range(3):
            x_pred[i, d] = x[i, d] + h * v[i, d] + h * h * gravity[d]
        _rotate_quat_by_vector(h * w[i, 0], h * w[i, 1], h * w[i, 2], q[i], q_pred[i])


@njit(cache=True)
def _member_terms(q: np.ndarray, x: np.ndarray, mass: np.ndarray, moments: np.ndarray,
                  centre: np.ndarray, out: np.ndarray) -> None:
    """out[j] (12,) = [m_j Q_j C_j (row major, 9) | m_j (x_j - centre) (3)].

    Everything member j brings to the moment matrix and centroid of a group, in one
    contiguous row (the group walk gathers one row per member).  ``moments`` (P, 3, 3) are
    the rest second moments per unit mass (C_j, model frame); for a solid ellipsoid with
    semi-axes a, b, c this is R0 diag(a², b², c²)/5 R0ᵀ.  ``centre`` (3,) is any fixed
    point near the model (the rest centroid): positions relative to it keep the sums
    well conditioned wherever the model sits in its frame.
    """
    for j in prange(q.shape[0]):
        r = _quat_matrix(q[j, 0], q[j, 1], q[j, 2], q[j, 3])
        m = mass[j]
        c = moments[j]
        for row in range(3):
            r0, r1, r2 = r[3 * row], r[3 * row + 1], r[3 * row + 2]
            for col in range(3):
                out[j, 3 * row + col] = m * (r0 * c[0, col] + r1 * c[1, col] + r2 * c[2, col])
        for d in range(3):
            out[j, 9 + d] = m * (x[j, d] - centre[d])


@njit(cache=True, fastmath={"contract"})
def _match_groups(terms: np.ndarray, mass: np.ndarray, moments: np.ndarray, centre: np.ndarray,
                  group_ptr: np.ndarray, group_idx: np.ndarray, offsets: np.ndarray,
                  group_mass: np.ndarray, q_in: np.ndarray, rotation_iterations: int,
                  have_rot: bool, q_out: np.ndarray, rot: np.ndarray, centroid_out: np.ndarray,
                  terms_out: np.ndarray, goal_sum: np.ndarray, split: Partition,
                  frame_out: np.ndarray, group_weight=None, volume=None) -> None:
    """Generalised shape matching (Müller & Chentanez 2011) of every group.

    A_i = Σ_j [m_j Q_j C_j + m_j (x_j - c_i)(x̄_j - c̄_i)ᵀ] over the group's members j,
    with ``terms[j]`` from :func:`_member_terms` (m_j Q_j C_j and m_j (x_j - s), s =
    ``centre``).  Because Σ_j m_j (x̄_j - c̄_i) = 0, x_j - c_i may be replaced by x_j - s:
    one gather of each member's row gives both the centroid c_i = s + Σ m_j (x_j - s) / M_i
    and A_i.  The rotational part of A_i (warm-started from ``q_in[i]``; ``have_rot``:
    ``rot[i]`` already is its matrix) is the group rotation, particle i's new orientation
    ``q_out[i]`` and ``rot[i]`` (overwritten); ``terms_out[i, :9]`` = m_i R_i C_i is
    particle i's term for the next iteration (``terms_out[i, 9:]`` is left to
    :func:`_project_particles`).  Each member j's goal in group i, R_i (x̄_j - c̄_i) + c_i,
    is added to ``goal_sum[j]`` (zeroed here), so the particle update needs no second
    walk over the groups.

    The groups run in the blocks of ``split`` (one block: serial), one thread each, in
    increasing i, and scatter to ``split.targets``.  A member of groups in two blocks
    (``split.boundary``) is scattered to its block's spare row of ``goal_sum`` (P + B, 3)
    instead; its groups (``split.left_out``) write ``frame_out[i]`` (12,) = [k_i R_i (row
    major) | k_i c_i], and :func:`_gather_goals` sums its goals afterwards.  Either way a
    member's goals are summed in increasing i, so the result is bitwise the same for any
    partition (with one block nothing is left out: ``frame_out`` may be empty).

    ``group_weight`` (P,), optional: group i's stiffness per unit member mass k_i (s⁻²);
    its goals are added as k_i g_ij (the weighted sum the particle update divides by
    Σ_i k_i).  Omitted: every group weighs 1 (a separate compiled variant, no cost).

    ``volume`` (:class:`Volume`), optional: the Poisson term.  Group i's volumetric strain
    e_i = tr(R_iᵀ B_i) − base_i with B_i = Σ_j m_j (x_j − s) u_ijᵀ (u_ij = M_i⁻¹ r_j, the
    regularised rest moment; gathered with A_i), its multiplier relaxes towards K_i e_i,
    π_i ← π_i + gain_i (K_i e_i − π_i) (``volume.pressure``, updated in place: group i
    writes only its own), and each member's goal sum gets −π_i R_i u_ij, the force per
    unit mass of the energy ½ K_i e_i² (the particle update divides it by Σ_i k_i like a
    goal; it adds no weight).  Then ``frame_out[i]`` (21,) also holds π_i R_i.  Omitted:
    no volumetric term (ν = 0; a separate compiled variant).
    """
    goal_sum[:] = 0.0
    sx, sy, sz = centre[0], centre[1], centre[2]
    target, left_out, blocks = split.targets, split.left_out, split.blocks
    if volume is not None:  # bound once, outside the parallel loop: the twin lost writes made
        # through the tuple's attributes inside it (numba 0.68 parfors)
        last_dilation, pressure = volume.strain, volume.pressure
    for b in prange(blocks.shape[0] - 1):
        for i in range(blocks[b], blocks[b + 1]):
            start = group_ptr[i]
            stop = group_ptr[i + 1]
            cx = 0.0
            cy = 0.0
            cz = 0.0
            a00 = a01 = a02 = a10 = a11 = a12 = a20 = a21 = a22 = 0.0
            b00 = b01 = b02 = b10 = b11 = b12 = b20 = b21 = b22 = 0.0
            for e in range(start, stop):
                j = group_idx[e]
                px = terms[j, 9]
                py = terms[j, 10]
                pz = terms[j, 11]
                cx += px
                cy += py
                cz += pz
                ox, oy, oz = offsets[e, 0], offsets[e, 1], offsets[e, 2]
                a00 += terms[j, 0] + px * ox
                a01 += terms[j, 1] + px * oy
                a02 += terms[j, 2] + px * oz
                a10 += terms[j, 3] + py * ox
                a11 += terms[j, 4] + py * oy
                a12 += terms[j, 5] + py * oz
                a20 += terms[j, 6] + pz * ox
                a21 += terms[j, 7] + pz * oy
                a22 += terms[j, 8] + pz * oz
                if volume is not None:
                    ux, uy, uz = volume.u[e, 0], volume.u[e, 1], volume.u[e, 2]
                    b00 += px * ux
                    b01 += px * uy
                    b02 += px * uz
                    b10 += py * ux
                    b11 += py * uy
                    b12 += py * uz
                    b20 += pz * ux
                    b21 += pz * uy
                    b22 += pz * uz
            total = group_mass[i]
            quat = q_out[i]
            for d in range(4):
                quat[d] = q_in[i, d]
            r = rot[i]
            _extract_rotation(a00, a01, a02, a10, a11, a12, a20, a21, a22, quat,
                              rotation_iterations, r, have_rot)
            gx0 = sx + cx / total
            gy0 = sy + cy / total
            gz0 = sz + cz / total
            centroid_out[i, 0] = gx0
            centroid_out[i, 1] = gy0
            centroid_out[i, 2] = gz0
            m = mass[i]
            c = moments[i]
            for row in range(3):
                for col in range(3):
                    terms_out[i, 3 * row + col] = m * (r[row, 0] * c[0, col] + r[row, 1] * c[1, col]
                                                       + r[row, 2] * c[2, col])
            # k_i scales R_i and c_i once per group, so a member's goal costs no more
            k = 1.0 if group_weight is None else group_weight[i]
            r00, r01, r02 = k * r[0, 0], k * r[0, 1], k * r[0, 2]
            r10, r11, r12 = k * r[1, 0], k * r[1, 1], k * r[1, 2]
            r20, r21, r22 = k * r[2, 0], k * r[2, 1], k * r[2, 2]
            gx0 *= k
            gy0 *= k
            gz0 *= k
            if volume is None:
                for e in range(start, stop):
                    j = target[e]  # the member, or its block's spare row (no branch to mispredict)
                    ox, oy, oz = offsets[e, 0], offsets[e, 1], offsets[e, 2]
                    # c_i first: with contraction each component is three fused multiply-adds
                    goal_sum[j, 0] += gx0 + r00 * ox + r01 * oy + r02 * oz
                    goal_sum[j, 1] += gy0 + r10 * ox + r11 * oy + r12 * oz
                    goal_sum[j, 2] += gz0 + r20 * ox + r21 * oy + r22 * oz
            else:
                dilation = (r[0, 0] * b00 + r[0, 1] * b01 + r[0, 2] * b02 + r[1, 0] * b10 + r[1, 1] * b11
                          + r[1, 2] * b12 + r[2, 0] * b20 + r[2, 1] * b21 + r[2, 2] * b22) - volume.base[i]
                pi = pressure[i]
                # the target is K_i e_i plus a damping of e_i's change since the last
                # iteration (zero once settled): without it the multiplier's lag pumps energy
                aim = volume.stiffness[i] * (dilation + volume.damping * (dilation - last_dilation[i]))
                last_dilation[i] = dilation
                pi += volume.gain[i] * (aim - pi)
                pressure[i] = pi
                p00, p01, p02 = pi * r[0, 0], pi * r[0, 1], pi * r[0, 2]
                p10, p11, p12 = pi * r[1, 0], pi * r[1, 1], pi * r[1, 2]
                p20, p21, p22 = pi * r[2, 0], pi * r[2, 1], pi * r[2, 2]
                u = volume.u
                for e in range(start, stop):
                    j = target[e]
                    ox, oy, oz = offsets[e, 0], offsets[e, 1], offsets[e, 2]
                    ux, uy, uz = u[e, 0], u[e, 1], u[e, 2]
                    goal_sum[j, 0] += (gx0 + r00 * ox + r01 * oy + r02 * oz) - (p00 * ux + p01 * uy + p02 * uz)
                    goal_sum[j, 1] += (gy0 + r10 * ox + r11 * oy + r12 * oz) - (p10 * ux + p11 * uy + p12 * uz)
                    goal_sum[j, 2] += (gz0 + r20 * ox + r21 * oy + r22 * oz) - (p20 * ux + p21 * uy + p22 * uz)
            if left_out[i]:  # a member for _gather_goals
                f = frame_out[i]
                f[0], f[1], f[2], f[3], f[4], f[5] = r00, r01, r02, r10, r11, r12
                f[6], f[7], f[8], f[9], f[10], f[11] = r20, r21, r22, gx0, gy0, gz0
                if volume is not None:
                    f[12], f[13], f[14], f[15], f[16], f[17] = p00, p01, p02, p10, p11, p12
                    f[18], f[19], f[20] = p20, p21, p22


@njit(cache=True, fastmath={"contract"})
def _gather_goals(offsets: np.ndarray, split: Partition, frame: np.ndarray,
                  goal_sum: np.ndarray, volume=None) -> None:
    """goal_sum[j] = Σ_i k_i (R_i (x̄_j - c̄_i) + c_i) for the members j that
    :func:`_match_groups` left out (``split.columns``): over their entries (i, j) in
    increasing i, the scatter's order; ``frame`` from :func:`_match_groups` (with
    ``volume``, less π_i R_i u_ij as there)."""
    for k in prange(split.columns.shape[0]):
        gx = 0.0
        gy = 0.0
        gz = 0.0
        for n in range(split.ptr[k], split.ptr[k + 1]):
            f = frame[split.rows[n]]
            e = split.entries[n]
            ox, oy, oz = offsets[e, 0], offsets[e, 1], offsets[e, 2]
            # the scatter's expression: with contraction, three fused multiply-adds each
            if volume is None:
                gx += f[9] + f[0] * ox + f[1] * oy + f[2] * oz
                gy += f[10] + f[3] * ox + f[4] * oy + f[5] * oz
                gz += f[11] + f[6] * ox + f[7] * oy + f[8] * oz
            else:
                ux, uy, uz = volume.u[e, 0], volume.u[e, 1], volume.u[e, 2]
                gx += (f[9] + f[0] * ox + f[1] * oy + f[2] * oz) - (f[12] * ux + f[13] * uy + f[14] * uz)
                gy += (f[10] + f[3] * ox + f[4] * oy + f[5] * oz) - (f[15] * ux + f[16] * uy + f[17] * uz)
                gz += (f[11] + f[6] * ox + f[7] * oy + f[8] * oz) - (f[18] * ux + f[19] * uy + f[20] * uz)
        j = split.columns[k]
        goal_sum[j, 0] = gx
        goal_sum[j, 1] = gy
        goal_sum[j, 2] = gz


@njit(cache=True)
def _project_particles(x_pred: np.ndarray, goal_sum: np.ndarray, weight_sum: np.ndarray,
                       rest: np.ndarray, inertia_weight: float, shape_weight: float,
                       tether_weight: float, touch_weight: np.ndarray, touch_target: np.ndarray,
                       mass: np.ndarray, centre: np.ndarray, x_out: np.ndarray,
                       terms_out: np.ndarray) -> None:
    """Move every particle to the minimiser of its local energy, goals held fixed.

    Particle j sits in the groups of itself and its neighbours (groups are symmetric); its
    goals g_ij, each times its group's weight k_i, are summed in ``goal_sum[j]`` by
    :func:`_gather_goals`, and ``weight_sum[j]`` = Σ_i k_i over those groups (with unit
    weights: the group count).  Per unit mass its energy is ½ a |x - x̃|²
    + ½ k_s Σ_i k_i |x - g_ij|² + ½ k_t |x - x̄_j|² + ½ Σ_touch k |x - anchor|² (a = 1/h²,
    k_s = ``shape_weight``, k = 1/compliance), minimised in closed form;
    ``touch_weight[j]`` = Σ k and ``touch_target[j]`` = Σ k·anchor over the links on j.
    Also writes ``terms_out[j, 9:]`` = m_j (x_j - centre) for the next group matching.
    """
    for j in prange(x_pred.shape[0]):
        inv = 1.0 / (inertia_weight + shape_weight * weight_sum[j] + tether_weight
                     + touch_weight[j])
        m = mass[j]
        for d in range(3):
            value = (inertia_weight * x_pred[j, d] + shape_weight * goal_sum[j, d]
                     + tether_weight * rest[j, d] + touch_target[j, d]) * inv
            x_out[j, d] = value
            terms_out[j, 9 + d] = m * (value - centre[d])


@njit(cache=True)
def _update_velocities(x_start: np.ndarray, x: np.ndarray, q_start: np.ndarray, q: np.ndarray,
                       h: float, decay: float, max_speed: float, max_angular_speed: float,
                       v_out: np.ndarray, w_out: np.ndarray, speed_out: np.ndarray,
                       angular_speed_out: np.ndarray) -> None:
    """v = (x - x_start)/h and ω from q q_startᵀ, damped by ``decay`` and clamped.

    A clamped particle's position is pulled back to x_start + h v, so no particle moves
    faster than ``max_speed`` whatever its constraints ask (health: velocities bounded).
    """
    for i in prange(x.shape[0]):
        vx = (x[i, 0] - x_start[i, 0]) / h
        vy = (x[i, 1] - x_start[i, 1]) / h
        vz = (x[i, 2] - x_start[i, 2]) / h
        speed = np.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > max_speed:
            s = max_speed / speed
            vx *= s
            vy *= s
            vz *= s
            x[i, 0] = x_start[i, 0] + h * vx
            x[i, 1] = x_start[i, 1] + h * vy
            x[i, 2] = x_start[i, 2] + h * vz
            speed = max_speed
        v_out[i, 0] = vx * decay
        v_out[i, 1] = vy * decay
        v_out[i, 2] = vz * decay
        speed_out[i] = speed
        # dq = q * conj(q_start); the rotation vector of dq over h is the angular velocity
        ax, ay, az, aw = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        bx, by, bz, bw = -q_start[i, 0], -q_start[i, 1], -q_start[i, 2], q_start[i, 3]
        dx = aw * bx + bw * ax + (ay * bz - az * by)
        dy = aw * by + bw * ay + (az * bx - ax * bz)
        dz = aw * bz + bw * az + (ax * by - ay * bx)
        dw = aw * bw - (ax * bx + ay * by + az * bz)
        if dw < 0.0:
            dx, dy, dz, dw = -dx, -dy, -dz, -dw
        sin_half = np.sqrt(dx * dx + dy * dy + dz * dz)
        if sin_half < 1e-300:
            w_out[i, 0] = 0.0
            w_out[i, 1] = 0.0
            w_out[i, 2] = 0.0
            angular_speed_out[i] = 0.0
            continue
        if sin_half < 0.01 * dw:
            # atan(t) by its series (t = sin_half/dw < 0.01: the next term is < 1e-18 t);
            # the usual per-frame rotation is this small, and arctan2 costs ~20 ns
            t = sin_half / dw
            t2 = t * t
            angle = 2.0 * t * (1.0 - t2 * (1.0 / 3.0 - t2 * (0.2 - t2 * (1.0 / 7.0))))
        else:
            angle = 2.0 * np.arctan2(sin_half, dw)
        rate = angle / h
        if rate > max_angular_speed:
            rate = max_angular_speed
        k = rate / sin_half
        w_out[i, 0] = dx * k * decay
        w_out[i, 1] = dy * k * decay
        w_out[i, 2] = dz * k * decay
        angular_speed_out[i] = rate


@njit(cache=True)
def _touch_terms(q: np.ndarray, link_particle: np.ndarray, link_offset: np.ndarray,
                 link_target: np.ndarray, link_weight: np.ndarray, weight_out: np.ndarray,
                 target_out: np.ndarray) -> None:
    """Sum the touch links on each particle: weight_out[j] = Σ k, target_out[j] = Σ k·goal.

    Link l ties the point ``x_j + R_j d_l`` of particle j (d_l = ``link_offset[l]``, in
    the particle's rest frame) to its virtual particle at ``link_target[l]`` with a
    zero-length constraint of weight k = ``link_weight[l]``; with R_j held, the goal of
    x_j is ``target - R_j d_l``.  Serial: several links may share a particle.
    """
    weight_out[:] = 0.0
    target_out[:] = 0.0
    for link in range(link_particle.shape[0]):
        j = link_particle[link]
        r = _quat_matrix(q[j, 0], q[j, 1], q[j, 2], q[j, 3])
        dx, dy, dz = link_offset[link, 0], link_offset[link, 1], link_offset[link, 2]
        k = link_weight[link]
        weight_out[j] += k
        target_out[j, 0] += k * (link_target[link, 0] - (r[0] * dx + r[1] * dy + r[2] * dz))
        target_out[j, 1] += k * (link_target[link, 1] - (r[3] * dx + r[4] * dy + r[5] * dz))
        target_out[j, 2] += k * (link_target[link, 2] - (r[6] * dx + r[7] * dy + r[8] * dz))


@njit(cache=True)
def _first_iterate(x_pred: np.ndarray, rest: np.ndarray, inertia_weight: float,
                   tether_weight: float, x_out: np.ndarray) -> None:
    """The Jacobi iterations' start: x̃, or with a tether (a x̃ + k_t x̄) / (a + k_t).

    That is the minimiser of the inertia and tether terms alone.  A rigid motion costs the
    groups nothing, but in the particle update their weight (often ~1000× a = 1/h² for a
    physical material) holds each particle where its neighbours are, so a weak tether
    started from x̃ would move the body by only k_t / (a + Σ k_i) per iteration; started
    here, the body's rigid motion answers the tether in the first iteration.
    """
    if tether_weight == 0.0:
        x_out[:] = x_pred
        return
    inv = 1.0 / (inertia_weight + tether_weight)
    for j in prange(x_pred.shape[0]):
        for d in range(3):
            x_out[j, d] = (inertia_weight * x_pred[j, d] + tether_weight * rest[j, d]) * inv


class Partition(NamedTuple):
    """Rows of a scatter (groups, faces) in blocks, one thread each, and the columns
    (members, corners) that rows of two blocks write: those are gathered instead, in row
    order.  Built by ``dual_model_sim.threads.partition``; one block and no columns is the
    serial scatter."""

    blocks: np.ndarray    # (B + 1,) uint64 row starts of the blocks
    boundary: np.ndarray  # (C,) uint8 1 for a column written from two blocks
    targets: np.ndarray   # (E,) uint32 column of each entry, or C + its block for a boundary one
    left_out: np.ndarray  # (R,) uint8 1 for a row with an entry in a boundary column
    columns: np.ndarray   # (K,) uint32 those columns
    ptr: np.ndarray       # (K + 1,) uint64 CSR of their entries, rows ascending
    rows: np.ndarray      # (M,) uint32 row of each entry
    entries: np.ndarray   # (M,) uint64 position of each entry in the scatter's CSR


class State(NamedTuple):
    """What a step advances, in place (the solver's internal particle order)."""

    x: np.ndarray  # (P, 3) positions, m
    v: np.ndarray  # (P, 3) velocities, m/s
    q: np.ndarray  # (P, 4) orientations relative to rest, xyzw
    w: np.ndarray  # (P, 3) angular velocities, rad/s, model frame


class Groups(NamedTuple):
    """The model's fixed data: rest pose, masses, ellipsoids and the shape-matching groups."""

    rest: np.ndarray        # (P, 3) rest positions, m
    mass: np.ndarray        # (P,) kg
    moments: np.ndarray     # (P, 3, 3) rest ellipsoid moments per unit mass C_j, m²
    centre: np.ndarray      # (3,) fixed reference point (the rest centroid), m
    ptr: np.ndarray         # (P + 1,) uint64 CSR row starts: group i = idx[ptr[i]:ptr[i + 1]]
    idx: np.ndarray         # (E,) uint32 members (particle i and its graph neighbours), sorted
    split: Partition        # the groups' blocks for the threads (one block: serial)
    offsets: np.ndarray     # (E, 3) rest offsets x̄_j - c̄_i of each member, m
    group_mass: np.ndarray  # (P,) total member mass of each group, kg
    weight: np.ndarray      # (P,) group stiffness per unit member mass k_i, s⁻²
    weight_sum: np.ndarray  # (P,) Σ k_i over the groups particle j belongs to, s⁻²


class Links(NamedTuple):
    """The zero-length links of the virtual particles (touches and pins); L may be 0."""

    particle: np.ndarray  # (L,) uint32 model particle of each link (internal order)
    offset: np.ndarray    # (L, 3) linked point in the particle's rest frame, m
    target: np.ndarray    # (L, 3) where the link pulls that point, m
    weight: np.ndarray    # (L,) stiffness per unit particle mass, s⁻²


class Settings(NamedTuple):
    """Scalars of one step (from ``SolverParams``)."""

    gravity: np.ndarray        # (3,) m/s²
    h: float                   # sub-step length, s
    substeps: int
    iterations: int            # Jacobi iterations per sub-step
    rotation_iterations: int
    inertia_weight: float      # 1 / h², s⁻²
    tether_weight: float       # tether stiffness per unit mass, s⁻² (0: no tether)
    decay: float               # velocity factor per sub-step, exp(-damping h)
    max_speed: float           # m/s
    max_angular_speed: float   # rad/s


class Work(NamedTuple):
    """Scratch arrays of a step; ``speed`` and ``angular_speed`` are read afterwards (health)."""

    x_start: np.ndarray       # (P, 3)
    x_pred: np.ndarray        # (P, 3)
    x_next: np.ndarray        # (P, 3)
    touch_target: np.ndarray  # (P, 3) Σ k·goal of the links on each particle
    centroid: np.ndarray      # (P, 3)
    goal_sum: np.ndarray      # (P + B, 3): B spare rows, one per block of groups.split
    frame: np.ndarray         # (P, 21) k R | k c | π R of each group ((0, 21): no boundary)
    q_start: np.ndarray       # (P, 4)
    q_iter: np.ndarray        # (P, 4)
    q_next: np.ndarray        # (P, 4)
    terms_a: np.ndarray       # (P, 12)
    terms_b: np.ndarray       # (P, 12)
    rot: np.ndarray           # (P, 3, 3)
    touch_weight: np.ndarray  # (P,) Σ k of the links on each particle
    speed: np.ndarray         # (P,) m/s after the step
    angular_speed: np.ndarray  # (P,) rad/s after the step


class Volume(NamedTuple):
    """The Poisson term of the groups (see :func:`_match_groups`); absent for ν = 0."""

    u: np.ndarray          # (E, 3) M_i⁻¹ (x̄_j − c̄_i) of each member entry, 1/(kg m)
    base: np.ndarray       # (P,) tr(M_pos,i M_i⁻¹): the rest value of tr(R_iᵀ B_i)
    stiffness: np.ndarray  # (P,) K_i, J: the energy ½ K_i e_i²
    gain: np.ndarray       # (P,) relaxation of π_i per iteration, ω / (1 + K_i S_i)
    pressure: np.ndarray   # (P,) π_i, J (state: read and written in place)
    strain: np.ndarray     # (P,) e_i at the last iteration (state)
    damping: float         # weight of e_i's change since the last iteration in the target


@njit(cache=True)
def _integrate(state: State, groups: Groups, links: Links, settings: Settings, work: Work,
               volume=None, contacts=None, probes=None) -> None:
    """``substeps`` sub-steps of ``iterations`` Jacobi iterations each, ``state`` updated in place.

    One sub-step: predict; member terms of the predicted state; repeat {group matching
    (rotations = new orientations, and their ellipsoid terms; goals weighted by the
    groups' stiffness), touch goals, closed-form particle update (with the members'
    position terms)}; velocities from the motion, damped by ``decay`` and clamped.  The
    same sequence of kernel calls the solver would make one by one, without the Python
    dispatch between them.  Allocates nothing.

    ``volume``: the Poisson term (:class:`Volume`; None for ν = 0).  ``contacts`` and
    ``probes`` (:mod:`dual_model_sim.contact_kernels`; None without probes): after every
    particle update the candidate vertices inside a probe are pushed onto its surface, the
    probes at their pose interpolated over the sub-steps.
    """
    x, v, q, w = state.x, state.v, state.q, state.w
    rest, mass, moments, centre = groups.rest, groups.mass, groups.moments, groups.centre
    group_ptr, group_idx, offsets = groups.ptr, groups.idx, groups.offsets
    group_mass, group_weight, weight_sum = groups.group_mass, groups.weight, groups.weight_sum
    h, decay = settings.h, settings.decay
    x_start, x_pred, x_next = work.x_start, work.x_pred, work.x_next
    touch_target, touch_weight = work.touch_target, work.touch_weight
    centroid, goal_sum, rot = work.centroid, work.goal_sum, work.rot
    q_start, q_iter, q_next = work.q_start, work.q_iter, work.q_next
    has_links = links.particle.shape[0] > 0
    if not has_links:
        touch_weight[:] = 0.0
        touch_target[:] = 0.0
    for sub in range(settings.substeps):
        x_start[:] = x
        q_start[:] = q
        if probes is not None:
            _probe_poses(probes, (sub + 1) / settings.substeps)
        _predict(x, v, q, w, settings.gravity, h, x_pred, q_iter)
        _first_iterate(x_pred, rest, settings.inertia_weight, settings.tether_weight, x)
        _member_terms(q_iter, x, mass, moments, centre, work.terms_a)
        # ping-pong buffers: the iterate alternates between x and x_next
        x_cur, x_new = x, x_next
        q_cur, q_new = q_iter, q_next
        t_cur, t_new = work.terms_a, work.terms_b
        for it in range(settings.iterations):
            # from the 2nd iteration on, rot holds the matrices of q_cur (written last time)
            _match_groups(t_cur, mass, moments, centre, group_ptr, group_idx, offsets,
                          group_mass, q_cur, settings.rotation_iterations, it > 0, q_new, rot,
                          centroid, t_new, goal_sum, groups.split, work.frame, group_weight, volume)
            _gather_goals(offsets, groups.split, work.frame, goal_sum, volume)
            if has_links:
                _touch_terms(q_new, links.particle, links.offset, links.target, links.weight,
                             touch_weight, touch_target)
            _project_particles(x_pred, goal_sum, weight_sum, rest, settings.inertia_weight, 1.0,
                               settings.tether_weight, touch_weight, touch_target, mass, centre,
                               x_new, t_new)
            if contacts is not None:
                _project_contacts(x_new, q_new, mass, centre, weight_sum, touch_weight,
                                  settings.inertia_weight, settings.tether_weight, contacts, probes,
                                  t_new)
            x_cur, x_new = x_new, x_cur
            q_cur, q_new = q_new, q_cur
            t_cur, t_new = t_new, t_cur
        if settings.iterations % 2 == 1:
            x[:] = x_cur
        q[:] = q_cur
        _update_velocities(x_start, x, q_start, q, h, decay, settings.max_speed,
                           settings.max_angular_speed, v, w, work.speed, work.angular_speed)


@njit(cache=True)
def _health(x: np.ndarray, q: np.ndarray, v: np.ndarray, w: np.ndarray, mass: np.ndarray,
            centre: np.ndarray, limit: float, speed: np.ndarray,
            angular_speed: np.ndarray) -> tuple[int, float, float, float]:
    """(code, kinetic energy, max speed, max angular speed) after a step.

    code 1 = a non-finite value, 2 = a particle farther than ``limit`` from ``centre``,
    0 = healthy; kinetic energy ½ Σ m |v|² (J); the maxima of ``speed`` (m/s) and
    ``angular_speed`` (rad/s) (0 for an empty model).
    """
    limit2 = limit * limit
    energy = 0.0
    code = 0
    for i in range(x.shape[0]):
        total = 0.0
        for d in range(3):
            total += x[i, d] + v[i, d] + w[i, d]
        for d in range(4):
            total += q[i, d]
        if not np.isfinite(total):
            return 1, 0.0, 0.0, 0.0
        dx = x[i, 0] - centre[0]
        dy = x[i, 1] - centre[1]
        dz = x[i, 2] - centre[2]
        if dx * dx + dy * dy + dz * dz > limit2:
            code = 2
        energy += 0.5 * mass[i] * (v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2])
    top = 0.0
    top_angular = 0.0
    for i in range(speed.shape[0]):
        top = max(top, speed[i])
        top_angular = max(top_angular, angular_speed[i])
    return code, energy, top, top_angular


# --------------------------------------------------------------------------- skinning


@njit(cache=True, nogil=True)
def _bone_transforms(x: np.ndarray, q: np.ndarray, rest: np.ndarray, out: np.ndarray) -> None:
    """out[j] (3, 4) float32 = [R_j - I | (x_j - x̄_j) - (R_j - I) x̄_j], computed in float64.

    Bone j moves a rest point p by ``out[j] @ (p, 1)``: the *displacement* form of
    R_j (p - x̄_j) + x_j - p.  At the identity pose every entry is exactly 0, so skinning
    the rest pose returns the rest vertices bitwise.
    """
    for j in prange(x.shape[0]):
        r = _quat_matrix(q[j, 0], q[j, 1], q[j, 2], q[j, 3])
        for row in range(3):
            r0, r1, r2 = r[3 * row], r[3 * row + 1], r[3 * row + 2]
            if row == 0:
                r0 -= 1.0
            elif row == 1:
                r1 -= 1.0
            else:
                r2 -= 1.0
            out[j, row, 0] = r0
            out[j, row, 1] = r1
            out[j, row, 2] = r2
            out[j, row, 3] = (x[j, row] - rest[j, row]) - (r0 * rest[j, 0] + r1 * rest[j, 1]
                                                           + r2 * rest[j, 2])


@njit(cache=True, nogil=True, fastmath={"contract"})
def _skin_vertices_split(rest: np.ndarray, single_vertex: np.ndarray, single_bone: np.ndarray,
                         multi_vertex: np.ndarray, ptr: np.ndarray, idx: np.ndarray, w: np.ndarray,
                         bones: np.ndarray, out: np.ndarray) -> None:
    """Linear blend skinning, out[v] = rest[v] + Σ_e w[e] B_idx[e] (rest[v], 1), with the
    one-influence vertices apart.

    Equal to Σ w (R_j (v - x̄_j) + x_j) when a row's weights sum to 1 (``bones`` from
    :func:`_bone_transforms`).  Vertex ``single_vertex[s]`` follows bone ``single_bone[s]``
    alone (weight 1):
    out = rest + B (rest, 1), no weight or row bounds to read.  Vertex ``multi_vertex[r]``
    blends row r of the compact CSR (``ptr`` (R+1,), ``idx``, ``w``).  Real dual models
    skin ~90 % of their vertices to one particle.  The influences are a compact CSR
    without padding (the kernel is memory bound).  float32 throughout.
    """
    for s in prange(single_vertex.shape[0]):
        v = single_vertex[s]
        j = single_bone[s]
        px, py, pz = rest[v, 0], rest[v, 1], rest[v, 2]
        out[v, 0] = px + (bones[j, 0, 0] * px + bones[j, 0, 1] * py + bones[j, 0, 2] * pz + bones[j, 0, 3])
        out[v, 1] = py + (bones[j, 1, 0] * px + bones[j, 1, 1] * py + bones[j, 1, 2] * pz + bones[j, 1, 3])
        out[v, 2] = pz + (bones[j, 2, 0] * px + bones[j, 2, 1] * py + bones[j, 2, 2] * pz + bones[j, 2, 3])
    for r in prange(multi_vertex.shape[0]):
        v = multi_vertex[r]
        px, py, pz = rest[v, 0], rest[v, 1], rest[v, 2]
        dx = np.float32(0.0)
        dy = np.float32(0.0)
        dz = np.float32(0.0)
        for e in range(ptr[r], ptr[r + 1]):
            j = idx[e]
            wt = w[e]
            dx += wt * (bones[j, 0, 0] * px + bones[j, 0, 1] * py + bones[j, 0, 2] * pz + bones[j, 0, 3])
            dy += wt * (bones[j, 1, 0] * px + bones[j, 1, 1] * py + bones[j, 1, 2] * pz + bones[j, 1, 3])
            dz += wt * (bones[j, 2, 0] * px + bones[j, 2, 1] * py + bones[j, 2, 2] * pz + bones[j, 2, 3])
        out[v, 0] = px + dx
        out[v, 1] = py + dy
        out[v, 2] = pz + dz


@njit(cache=True, nogil=True, fastmath={"contract"})
def _skin_vertices_normals(rest: np.ndarray, rest_normals: np.ndarray, ptr: np.ndarray,
                           idx: np.ndarray, w: np.ndarray, bones: np.ndarray, out: np.ndarray,
                           out_normals: np.ndarray) -> None:
    """:func:`_skin_vertices_split` (one CSR for all vertices) plus *skinned* normals
    n' = normalise(n + Σ w (R_j - I) n).

    The blended rotation applied to the rest normal (what GPU skinning does): no pass over
    the faces; equal to the mesh normals at rest and under rigid motions, close to them
    under smooth deformation.
    """
    for v in prange(rest.shape[0]):
        px, py, pz = rest[v, 0], rest[v, 1], rest[v, 2]
        nx, ny, nz = rest_normals[v, 0], rest_normals[v, 1], rest_normals[v, 2]
        dx = np.float32(0.0)
        dy = np.float32(0.0)
        dz = np.float32(0.0)
        mx = np.float32(0.0)
        my = np.float32(0.0)
        mz = np.float32(0.0)
        for e in range(ptr[v], ptr[v + 1]):
            j = idx[e]
            wt = w[e]
            dx += wt * (bones[j, 0, 0] * px + bones[j, 0, 1] * py + bones[j, 0, 2] * pz + bones[j, 0, 3])
            dy += wt * (bones[j, 1, 0] * px + bones[j, 1, 1] * py + bones[j, 1, 2] * pz + bones[j, 1, 3])
            dz += wt * (bones[j, 2, 0] * px + bones[j, 2, 1] * py + bones[j, 2, 2] * pz + bones[j, 2, 3])
            mx += wt * (bones[j, 0, 0] * nx + bones[j, 0, 1] * ny + bones[j, 0, 2] * nz)
            my += wt * (bones[j, 1, 0] * nx + bones[j, 1, 1] * ny + bones[j, 1, 2] * nz)
            mz += wt * (bones[j, 2, 0] * nx + bones[j, 2, 1] * ny + bones[j, 2, 2] * nz)
        out[v, 0] = px + dx
        out[v, 1] = py + dy
        out[v, 2] = pz + dz
        out_normals[v, 0], out_normals[v, 1], out_normals[v, 2] = _unit(mx + nx, my + ny, mz + nz)


@njit(cache=True, inline="always")
def _unit(x, y, z):
    """(x, y, z) scaled to unit length; zeros where the length is 0."""
    length = np.sqrt(x * x + y * y + z * z)
    inv = np.float32(1.0) / length if length > 0.0 else np.float32(0.0)
    return x * inv, y * inv, z * inv


@njit(cache=True, inline="always")
def _face_normal(vertices: np.ndarray, a: int, b: int, c: int):
    """(b - a) x (c - a): the face's unit normal times twice its area."""
    ax, ay, az = vertices[a, 0], vertices[a, 1], vertices[a, 2]
    ux = vertices[b, 0] - ax
    uy = vertices[b, 1] - ay
    uz = vertices[b, 2] - az
    vx = vertices[c, 0] - ax
    vy = vertices[c, 1] - ay
    vz = vertices[c, 2] - az
    return uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx


@njit(cache=True, inline="always")
def _add_face_normals(vertices: np.ndarray, faces: np.ndarray, out: np.ndarray) -> None:
    """Add each face's (b - a) x (c - a), its normal times twice its area, to its corners."""
    for f in range(faces.shape[0]):
        a = faces[f, 0]
        b = faces[f, 1]
        c = faces[f, 2]
        nx, ny, nz = _face_normal(vertices, a, b, c)
        out[a, 0] += nx
        out[a, 1] += ny
        out[a, 2] += nz
        out[b, 0] += nx
        out[b, 1] += ny
        out[b, 2] += nz
        out[c, 0] += nx
        out[c, 1] += ny
        out[c, 2] += nz


@njit(cache=True, inline="always")
def _add_face_normals_in_blocks(vertices: np.ndarray, faces: np.ndarray, split: Partition,
                                face_normals: np.ndarray, out: np.ndarray) -> None:
    """:func:`_add_face_normals` in the blocks of ``split``, one thread each, leaving out the
    corners with faces in two blocks; the normals of their faces go to ``face_normals``."""
    boundary = split.boundary
    blocks = split.blocks
    for block in prange(blocks.shape[0] - 1):
        for f in range(blocks[block], blocks[block + 1]):
            a = faces[f, 0]
            b = faces[f, 1]
            c = faces[f, 2]
            nx, ny, nz = _face_normal(vertices, a, b, c)
            if boundary[a] or boundary[b] or boundary[c]:
                face_normals[f, 0], face_normals[f, 1], face_normals[f, 2] = nx, ny, nz
            if not boundary[a]:
                out[a, 0] += nx
                out[a, 1] += ny
                out[a, 2] += nz
            if not boundary[b]:
                out[b, 0] += nx
                out[b, 1] += ny
                out[b, 2] += nz
            if not boundary[c]:
                out[c, 0] += nx
                out[c, 1] += ny
                out[c, 2] += nz


@njit(cache=True, nogil=True, fastmath={"contract"})
def _vertex_normals(vertices: np.ndarray, faces: np.ndarray, out: np.ndarray) -> None:
    """Area-weighted unit vertex normals (zero where no face has area), float32.

    One pass over the faces (:func:`_add_face_normals`), one over the vertices.  Call it
    through ``skinning.vertex_normals``.  ``dual_model_builder.mesh_kernels._vertex_normals``
    is a deliberate pair: float64 sums, not normalised, for the reducer's no-flip test (the
    builder and the sim are siblings and import neither each other nor numba code from
    msgs_py).
    """
    out[:] = 0.0
    _add_face_normals(vertices, faces, out)
    for v in range(out.shape[0]):
        out[v, 0], out[v, 1], out[v, 2] = _unit(out[v, 0], out[v, 1], out[v, 2])


@njit(cache=True, nogil=True, fastmath={"contract"})
def _mesh_normals(vertices: np.ndarray, faces: np.ndarray, open_vertices: np.ndarray,
                  rigid_vertices: np.ndarray, rigid_bone: np.ndarray, rest_normals: np.ndarray,
                  bones: np.ndarray, out: np.ndarray, split: Partition,
                  face_normals: np.ndarray) -> None:
    """Area-weighted unit vertex normals of the deformed mesh; rigid fans by rotation.

    A vertex whose whole fan (every face around it) has all its corners skinned to one
    bone j alone moves rigidly with its fan, so its area-weighted normal is exactly
    R_j n̄_v: vertex ``rigid_vertices[r]`` gets normalise(n̄ + (R_j - I) n̄) with j =
    ``rigid_bone[r]`` (``bones`` from :func:`_bone_transforms`, n̄ = ``rest_normals``).
    The other vertices, ``open_vertices``, get the normalised sum of (b - a) x (c - a)
    over ``faces``, which must hold every face around them (faces with only rigid-fan
    corners may be left out; what a face adds to a rigid-fan corner is overwritten).
    Two branch-free lists: whether a vertex is in a rigid fan is not predictable.
    Equal to :func:`_vertex_normals` over all faces up to float32 rounding.

    The faces are scattered in the blocks of ``split`` (one block: serial), one thread
    each (in the parallel twin; the serial kernel scatters them in order).  A corner with
    faces in two blocks (``split.boundary``) is not scattered to: each face then writes
    its normal to ``face_normals`` (F, 3), and those corners sum their faces' in face
    order afterwards, the scatter's order, so the result is bitwise the same for any
    partition (the serial kernel reads neither ``split`` nor ``face_normals``).
    """
    for k in prange(open_vertices.shape[0]):
        v = open_vertices[k]
        out[v, 0] = 0.0
        out[v, 1] = 0.0
        out[v, 2] = 0.0
    if _TWIN:
        _add_face_normals_in_blocks(vertices, faces, split, face_normals, out)
    else:
        _add_face_normals(vertices, faces, out)
    for k in prange(split.columns.shape[0]):
        v = split.columns[k]
        nx = np.float32(0.0)
        ny = np.float32(0.0)
        nz = np.float32(0.0)
        for n in range(split.ptr[k], split.ptr[k + 1]):
            f = split.rows[n]
            nx += face_normals[f, 0]
            ny += face_normals[f, 1]
            nz += face_normals[f, 2]
        out[v, 0], out[v, 1], out[v, 2] = nx, ny, nz
    for k in prange(open_vertices.shape[0]):
        v = open_vertices[k]
        out[v, 0], out[v, 1], out[v, 2] = _unit(out[v, 0], out[v, 1], out[v, 2])
    for k in prange(rigid_vertices.shape[0]):
        v = rigid_vertices[k]
        j = rigid_bone[k]
        px, py, pz = rest_normals[v, 0], rest_normals[v, 1], rest_normals[v, 2]
        out[v, 0], out[v, 1], out[v, 2] = _unit(
            px + (bones[j, 0, 0] * px + bones[j, 0, 1] * py + bones[j, 0, 2] * pz),
            py + (bones[j, 1, 0] * px + bones[j, 1, 1] * py + bones[j, 1, 2] * pz),
            pz + (bones[j, 2, 0] * px + bones[j, 2, 1] * py + bones[j, 2, 2] * pz))


# --------------------------------------------------------------------------- parallel twins

#: The kernels with twins: those with ``prange`` loops and ``_integrate``, which calls them
#: (its own array copies run in parallel too) and ``_touch_terms`` (its zeroing).
_PARALLEL = ("_predict", "_first_iterate", "_member_terms", "_match_groups", "_gather_goals",
             "_project_particles", "_update_velocities", "_bone_transforms",
             "_skin_vertices_split", "_skin_vertices_normals", "_mesh_normals", "_integrate",
             "_touch_terms")


def _parallel_twins() -> SimpleNamespace:
    """The kernels of :data:`_PARALLEL` compiled with ``parallel=True``, calling each other.

    Each twin is the same code with its own globals and its own name (``*_parallel``: its
    own entry in numba's cache).  No iteration of a parallel loop writes what another
    one writes or reads (the scatters run in the blocks of a :class:`Partition`), so the
    twins' results do not depend on the number of threads and equal the serial kernels'
    bitwise.  Call them with ``numba.set_num_threads`` set in the calling thread.
    """
    namespace = dict(globals())
    namespace["_TWIN"] = True
    twins = {}
    for name in _PARALLEL:
        kernel = globals()[name]
        f = kernel.py_func
        copy = types.FunctionType(f.__code__, namespace, f.__name__, f.__defaults__, f.__closure__)
        copy.__qualname__ = f"{f.__qualname__}_parallel"
        copy.__doc__ = f.__doc__
        options = dict(kernel.targetoptions, parallel=True)
        options.pop("nopython", None)  # implied by njit
        twins[name] = njit(cache=True, **options)(copy)
    namespace.update(twins)
    return SimpleNamespace(**twins)


#: Parallel twins of the kernels (``parallel._integrate``, ``parallel._mesh_normals``, ...).
parallel = _parallel_twins()
