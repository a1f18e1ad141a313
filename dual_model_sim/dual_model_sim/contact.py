"""Probes: rigid spheres and capsules that press, slide and let go of the deformed surface.

A touch *grabs* material (zero-length links, it pulls as well as pushes); a probe only
*pushes*.  Its contact is found on the fine surface the user sees (the reduced mesh,
skinned by the particles) and reaches the particles through the skinning weights, so the
contact patch is the probe's, not a particle's: see :mod:`dual_model_sim.contact_kernels`
for the projection and its force.  Where the mesh's triangles are coarse for the probe, they
are sampled finer (:mod:`dual_model_sim.contact_surface`), so a small probe presses a patch
of its own size rather than the one or two vertices it reaches.

What :class:`ProbeSet` does around each step, for every probe:

- **Follows the commanded pose at a bounded speed.**  The pose the contact acts at
  (``ProbeState.current``) moves towards the commanded one by at most
  :data:`MAX_STEP_FRACTION` of the probe's radius per sub-step, so no surface vertex can
  pass from outside the probe to beyond its axis in one sub-step: a probe moved faster
  than that lags behind the command (``lag_m``) instead of jumping through a wall.
- **Starts where it fits.**  A probe that begins overlapping the surface acts with the
  radius that reaches the nearest surface vertex and grows to its own radius at the same
  bounded rate, pushing the surface aside gradually: nothing is pushed by a jump.  A probe
  whose tip is inside the tissue (the nearest vertex's outward normal faces away from it)
  keeps the radius that fits and grows only once the tip is outside; meanwhile it touches
  the surface around it from inside, as a probe in a cavity does.
- **Picks candidate vertices.**  Those of the particles whose skinned vertices can reach
  the probe during the step (their rest reach, a growth allowance, and the step's motion).

Bad input raises ``ValueError`` (``KeyError`` for an unknown id) and changes nothing.
"""

from __future__ import annotations

import math

import numpy as np

from msgs_py.model_file import DualModel

from .contact_kernels import Contacts, Probes, closest_on_triangle as _closest_on_triangle, max_distance, patch_means
from .contact_surface import SPACING, ContactSurface
from .skinning import top_k_weights, vertex_normals
from .virtual import ProbeState

__all__ = ["MAX_PROBES", "MAX_STEP_FRACTION", "ProbeSet", "validate_probe"]

#: Most probes at once (each costs a candidate search per step).
MAX_PROBES = 16
#: Most a probe's contact pose moves per sub-step, in radii (see the module docstring).
MAX_STEP_FRACTION = 0.5
#: Skinning influences per vertex: the Skinner's default, so the probe meets the surface shown.
CONTACT_INFLUENCES = 8
#: Candidate reach allowance: a vertex's skinned distance from its bone may grow this much.
REACH_SLACK = 1.5
#: Candidate triangles are gathered this many radii farther out and reused until the probe and
#: the surface have moved that much (a Verlet list: the gathering cost 0.8 ms a step).
CANDIDATE_SLACK = 0.25
#: κ of the sub-particle compliance: the particles near a contact indent like a flat punch of
#: radius κ L (L = their size), blended with the contact's own 2a/3 (exponent :data:`BLEND`);
#: fitted once on the block (docs/simulation.md, "Probes").
LOCAL_SPREAD = 1.1
#: Exponent of that blend: the punch's radius is ((κ L)^n + (2a/3)^n)^(1/n).
BLEND = 4.0
#: How far (in radii) a vertex may move after the contact's visit within one iteration, beyond
#: which a triangle can be ruled out of the guard from where its corner was seen (contact_kernels).
REJECT_SLACK = 0.1
#: Share of the gap to the sub-particle depth's new value closed per step (it settles in ~10).
LOCAL_RELAXATION = 0.25


def _vector(value, name: str, probe_id: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"probe {probe_id!r}: {name} must be 3 numbers, got {value!r}") from None
    if v.shape != (3,):
        raise ValueError(f"probe {probe_id!r}: {name} must be 3 numbers, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"probe {probe_id!r}: {name} contains NaN or inf")
    return v


def _axis(axis, probe_id: str) -> np.ndarray:
    a = _vector(axis, "axis", probe_id)
    norm = float(np.linalg.norm(a))
    if norm < 1e-12:
        raise ValueError(f"probe {probe_id!r}: axis must not be zero")
    return a / norm


def validate_probe(probe_id, radius, length, friction) -> tuple[str, float, float, float]:
    """Checked ``(id, radius, length, friction)``; ``ValueError`` naming the first problem."""
    if not isinstance(probe_id, str) or not probe_id:
        raise ValueError(f"probe id must be a non-empty string, got {probe_id!r}")
    values = []
    for name, value, low_open in (("radius", radius, True), ("length", length, False),
                                  ("friction", friction, False)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise ValueError(f"probe {probe_id!r}: {name} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"probe {probe_id!r}: {name} must be finite, got {value}")
        if value < 0.0 or (low_open and value == 0.0):
            bound = "> 0" if low_open else ">= 0"
            raise ValueError(f"probe {probe_id!r}: {name} must be {bound}, got {value}")
        values.append(value)
    return (probe_id, *values)


class ProbeSet:
    """The probes of one simulation and what their contact needs of the model.

    Parameters
    ----------
    model : DualModel
        Its reduced mesh and skinning weights are the contact surface.
    rank : (P,) int64
        Model particle j is the solver's internal particle ``rank[j]``.
    rest : (P, 3) float64
        Rest particle positions, model order.
    """

    def __init__(self, model: DualModel, rank: np.ndarray, rest: np.ndarray) -> None:
        self.probes: dict[str, ProbeState] = {}
        self.forces: dict[str, np.ndarray] = {}
        self._model = model
        self._rank = rank
        self._rest = rest
        self._mesh: tuple | None = None  # built on the first probe
        self._cache: tuple | None = None  # the candidates (:meth:`_build`)
        self._fine: ContactSurface | None = None  # built with the mesh
        self._volume = np.zeros(rest.shape[0])
        self._moduli = np.zeros(rest.shape[0])
        self._poisson = 0.0

    def set_material(self, volume: np.ndarray, moduli: np.ndarray, poisson_ratio: float) -> None:
        """Particle volumes (P,) m³ and Young's moduli (P,) Pa (model order), and ν: what the
        sub-particle compliance reads."""
        self._volume = np.asarray(volume, dtype=np.float64)
        self._moduli = np.broadcast_to(np.asarray(moduli, dtype=np.float64), self._volume.shape)
        self._poisson = float(poisson_ratio)

    # ------------------------------------------------------------------ the surface

    def _surface(self):
        """(bones (V, K) int64 model order, weights (V, K), offsets (V, K, 3), normals (V, 3),
        reach (P,), vertices of each particle as CSR (ptr, idx))."""
        if self._mesh is None:
            m = self._model
            vertices = np.asarray(m.vertices, dtype=np.float64)
            if vertices.shape[0] == 0:
                raise ValueError("the model has no surface mesh for a probe to touch")
            bones, weights, _ = top_k_weights(m.weights_indptr, m.weights_indices, m.weights_data,
                                              CONTACT_INFLUENCES)
            bones = bones.astype(np.int64)
            weights = weights.astype(np.float64)
            offsets = vertices[:, None, :] - self._rest[bones]
            normals = vertex_normals(vertices.astype(np.float32), np.asarray(m.faces, dtype=np.int32))
            used = weights > 0.0
            owner = bones[used]
            distance = np.linalg.norm(offsets[used], axis=1)
            n = self._rest.shape[0]
            reach = np.zeros(n)
            np.maximum.at(reach, owner, distance)
            order = np.argsort(owner, kind="stable")
            ptr = np.zeros(n + 1, dtype=np.int64)
            np.cumsum(np.bincount(owner, minlength=n), out=ptr[1:])
            vertex_of = np.nonzero(used)[0][order]
            faces = np.asarray(m.faces, dtype=np.int64).reshape(-1, 3)
            corner = faces.ravel()
            face_order = np.argsort(corner, kind="stable")
            face_ptr = np.zeros(vertices.shape[0] + 1, dtype=np.int64)
            np.cumsum(np.bincount(corner, minlength=vertices.shape[0]), out=face_ptr[1:])
            face_of = face_order // 3
            self._mesh = (bones, weights, offsets, normals.astype(np.float64), reach, ptr, vertex_of,
                          faces, face_ptr, face_of)
            self._fine = ContactSurface(vertices, faces, bones, weights)
        return self._mesh

    def _patch(self, state: ProbeState, triangles: np.ndarray, positions: np.ndarray,
               rotations: np.ndarray, margin: float, previous: tuple | None = None):
        """The contact surface's points (sorted ids), their triangles (ids), bones (model
        order), weights and rest offsets where ``state`` may touch ``triangles``: the parts of
        them within ``margin`` of the probe's surface now, at its current pose or on its way
        there from ``previous`` (tip, axis)."""
        spacing = SPACING * state.radius
        ids, faces = self._fine.patch(triangles, spacing)
        points, bones, weights = self._fine.samples(ids, CONTACT_INFLUENCES)
        offsets = points[:, None, :] - self._rest[bones]
        if ids.size:
            # the split triangles' edges are at most ``spacing``: a part none of whose corners
            # is within margin + spacing of the probe has no point within margin
            skinned = _skin(bones, weights, offsets, positions, rotations)
            reach = state.radius + margin + spacing
            distance = _segment_distance(skinned, state.current, state.current_axis, state.length)
            if previous is not None:
                tip, axis = previous
                sweep = state.current - tip
                travel = float(np.linalg.norm(sweep))
                distance = np.minimum(distance, _segment_distance(skinned, tip, axis, state.length))
                if travel > 0.0:
                    distance = np.minimum(distance, _segment_distance(skinned, tip, sweep / travel, travel))
            near = distance <= reach
            faces = faces[near[np.searchsorted(ids, faces)].any(axis=1)]
            kept = np.searchsorted(ids, np.unique(faces))
            ids, bones, weights, offsets, points = ids[kept], bones[kept], weights[kept], offsets[kept], points[kept]
        return ids, faces, bones, weights, offsets, points

    def skinned(self, vertices: np.ndarray, positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """(n, 3) skinned positions of ``vertices`` (model order particles and their (P, 3, 3) rotations)."""
        bones, weights, offsets = self._surface()[:3]
        return _skin(bones[vertices], weights[vertices], offsets[vertices], positions, rotations)

    # ------------------------------------------------------------------ begin, move, end

    def begin(self, probe_id: str, centre, radius: float, *, axis=None, length: float = 0.0,
              friction: float = 0.0, positions: np.ndarray, rotations: np.ndarray) -> ProbeState:
        probe_id, radius, length, friction = validate_probe(probe_id, radius, length, friction)
        centre = _vector(centre, "centre", probe_id)
        axis = np.array([0.0, 0.0, 1.0]) if axis is None else _axis(axis, probe_id)
        if probe_id in self.probes:
            raise ValueError(f"probe {probe_id!r} has already begun")
        if len(self.probes) >= MAX_PROBES:
            raise ValueError(f"at most {MAX_PROBES} probes at once (probe {probe_id!r} refused)")
        self._surface()
        state = ProbeState(probe_id=probe_id, radius=radius, length=length, friction=friction,
                           centre=centre, axis=axis, current=centre, current_axis=axis, current_radius=0.0)
        state.current_radius = min(radius, self._clearance(state, positions, rotations, radius))
        self.probes[probe_id] = state
        self.forces[probe_id] = np.zeros(3)
        return state

    def move(self, probe_id: str, centre, axis=None) -> None:
        state = self._get(probe_id)
        centre = _vector(centre, "centre", probe_id)
        axis = state.axis if axis is None else _axis(axis, probe_id)
        state.centre, state.axis = centre, axis

    def end(self, probe_id: str) -> None:
        self._get(probe_id)
        del self.probes[probe_id]
        del self.forces[probe_id]

    def _get(self, probe_id: str) -> ProbeState:
        if probe_id not in self.probes:
            raise KeyError(f"no probe {probe_id!r}")
        return self.probes[probe_id]

    def surface_distance(self, probe_id: str, positions: np.ndarray, rotations: np.ndarray) -> float:
        """Signed distance (m) from the probe's surface (its full radius, where its contact is
        now) to the nearest point of the skinned surface; negative where the surface is inside.
        ``inf`` when no triangle is near."""
        state = self._get(probe_id)
        face_ptr, face_of = self._surface()[8:]
        near = self._faces_of(self._near(state, positions, state.radius), face_ptr, face_of)
        if near.size == 0:
            return float("inf")
        ids, faces, bones, weights, offsets, _ = self._patch(state, near, positions, rotations, state.radius)
        points = _skin(bones, weights, offsets, positions, rotations)
        rows = np.searchsorted(ids, faces)
        best = np.inf
        for a, b, c in rows:
            best = min(best, _triangle_distance(points[a], points[b], points[c], state.current,
                                                state.current_axis, state.length))
        return float(best - state.radius)

    def lag(self, probe_id: str) -> float:
        """How far (m) the contact's pose trails the commanded one."""
        state = self._get(probe_id)
        return float(np.linalg.norm(state.centre - state.current))

    # ------------------------------------------------------------------ the step

    def _near(self, state: ProbeState, positions: np.ndarray, margin: float) -> np.ndarray:
        """Vertices that can come within ``state.radius`` of the probe's swept pose."""
        reach, ptr, vertex_of = self._surface()[4:7]
        ends = np.array([state.current, state.centre, state.current + state.length * state.current_axis,
                         state.centre + state.length * state.axis])
        a = ends.min(axis=0) - state.radius - margin
        b = ends.max(axis=0) + state.radius + margin
        slack = REACH_SLACK * reach
        inside = np.all((positions >= a - slack[:, None]) & (positions <= b + slack[:, None]), axis=1)
        particles = np.nonzero(inside)[0]
        if particles.size == 0:
            return np.zeros(0, dtype=np.int64)
        counts = ptr[particles + 1] - ptr[particles]
        starts = np.repeat(ptr[particles] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        return np.unique(vertex_of[starts])

    def _clearance(self, state: ProbeState, positions: np.ndarray, rotations: np.ndarray, limit: float) -> float:
        """Distance from the probe's current segment to the nearest surface vertex (at most ``limit``)."""
        near = self._near(state, positions, limit)
        if near.size == 0:
            return limit
        points = self.skinned(near, positions, rotations)
        return min(limit, float(np.min(_segment_distance(points, state.current, state.current_axis,
                                                         state.length))))

    def prepare(self, positions: np.ndarray, rotations, *, time_step: float, substeps: int,
                speed: float) -> tuple[Contacts, Probes] | None:
        """The kernel's arrays for the next step (None without probes); advances the contact poses.

        ``rotations``: a function giving the particles' (P, 3, 3) rotations (model order), called
        only while a probe grows; ``speed``: the fastest particle's speed now, m/s (with the
        probe's own bounded move, how far the surface can come towards it during the step)."""
        if not self.probes:
            return None
        states = list(self.probes.values())
        tip0 = np.array([s.current for s in states])
        axis0 = np.array([s.current_axis for s in states])
        radius0 = np.array([s.current_radius for s in states])
        margin = 2.0 * speed * time_step + 0.1 * max(s.radius for s in states)
        steps = []
        for state in states:
            step = MAX_STEP_FRACTION * state.radius * substeps
            move = state.centre - state.current
            distance = math.hypot(*move)
            state.current = state.centre.copy() if distance <= step else state.current + move * (step / distance)
            state.current_axis = state.axis.copy()  # a turn about the tip moves the shaft; bounded by its length
            steps.append(step)
            if state.current_radius < state.radius:
                near = self._near(state, positions, margin + step)
                if not self._inside(state, near, positions, rotations()):
                    state.current_radius = min(state.radius, state.current_radius + step)
        if not self._cache_holds(states, positions):
            self._build(states, positions, rotations(), margin, steps, list(zip(tip0, axis0)))
        contacts, rows, skin = self._cache[-3:]
        q = len(states)
        local = np.array([s.local_depth for s in states])
        radius1 = np.array([s.current_radius for s in states])
        probes = Probes(tip0=tip0, tip1=np.array([s.current for s in states]), axis0=axis0,
                        axis1=np.array([s.current_axis for s in states]),
                        length=np.array([s.length for s in states]),
                        radius0=np.maximum(radius0 - local, 0.25 * radius0),
                        radius1=np.maximum(radius1 - local, 0.25 * radius1),
                        friction=np.array([s.friction for s in states]), tip=np.zeros((q, 3)),
                        end=np.zeros((q, 3)), radius=np.zeros(q), force=np.zeros((q, 3)))
        self._last = (states, rows, skin)
        return contacts, probes

    def _cache_holds(self, states, positions: np.ndarray) -> bool:
        """The candidates built last still cover the step: the same probes, and no probe nor
        surface point has moved more than the slack they were built with."""
        if self._cache is None:
            return False
        ids, built_x, poses, slack = self._cache[:4]
        if ids != [s.probe_id for s in states]:
            return False
        surface = max_distance(positions, built_x)
        for state, (tip, axis, radius), room in zip(states, poses, slack):
            moved = (math.hypot(*(state.current - tip)) + state.length * math.hypot(*(state.current_axis - axis))
                     + max(0.0, state.current_radius - radius))
            if moved + surface > room:
                return False
        return True

    def _build(self, states, positions: np.ndarray, rotations: np.ndarray, margin: float, steps,
               previous) -> None:
        """Candidate vertices and triangles of every probe, with :data:`CANDIDATE_SLACK` radii to
        spare (kept while they hold, :meth:`_cache_holds`).  The kernel visits them in increasing
        order per probe, and a candidate out of reach changes nothing, so a larger set gives the
        same bits as a smaller one (a restored simulation, which builds anew, matches)."""
        face_ptr, face_of = self._surface()[8:]
        slack = [CANDIDATE_SLACK * s.radius for s in states]
        rows, face_rows, parts, sizes, start = [], [], [], [], 0
        for p, (state, step, room, before) in enumerate(zip(states, steps, slack, previous)):
            near = self._near(state, positions, margin + step + room)
            ids, faces, bones, weights, offsets, points = self._patch(
                state, self._faces_of(near, face_ptr, face_of), positions, rotations, margin + room, before)
            local = np.searchsorted(ids, faces)  # the triangles as rows of ``ids``
            corners = points[local]  # (C, 3, 3) rest
            sizes.append(float(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max())
                         if len(faces) else 0.0)  # the longest edge, at rest
            rows.append((p, ids))
            face_rows.append((p, local + start))
            parts.append((bones, weights, offsets))
            start += len(ids)
        bones, weights, offsets = (np.concatenate([part[i] for part in parts]) for i in range(3))
        owner = np.concatenate([np.full(len(r[1]), r[0], dtype=np.uint32) for r in rows])
        stick, sticking = self._sticks(states, rows)
        k = bones.shape[1]
        contacts = Contacts(particle=self._rank[bones].astype(np.uint32),
                            weight=np.ascontiguousarray(weights),
                            offset=np.ascontiguousarray(offsets), probe=owner,
                            stick=stick, sticking=sticking, touching=np.zeros(len(owner), dtype=np.uint8), gap=np.zeros(len(owner)),
                            face=np.ascontiguousarray(np.concatenate([f[1] for f in face_rows]).reshape(-1, 3)
                                                      .astype(np.uint32)),
                            face_probe=np.concatenate([np.full(len(f[1]), f[0], dtype=np.uint32)
                                                       for f in face_rows]),
                            bones=np.zeros(3 * k, dtype=np.int64), shares=np.zeros(3 * k),
                            rotated=np.zeros((len(owner), k, 3)), seen=np.zeros((len(owner), 3)),
                            reach=np.array([(0.5 + REJECT_SLACK) * s.radius + 1.5 * size
                                            for s, size in zip(states, sizes)]))
        poses = [(s.current.copy(), s.current_axis.copy(), s.current_radius) for s in states]
        self._cache = ([s.probe_id for s in states], positions.copy(), poses, slack, contacts, rows,
                       (bones, weights))

    @staticmethod
    def _faces_of(near: np.ndarray, face_ptr: np.ndarray, face_of: np.ndarray) -> np.ndarray:
        """(sorted, unique) triangles with a corner among the vertices ``near``."""
        if near.size == 0:
            return np.zeros(0, dtype=np.int64)
        counts = face_ptr[near + 1] - face_ptr[near]
        starts = np.repeat(face_ptr[near] - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        return np.unique(face_of[starts])

    def _inside(self, state: ProbeState, near: np.ndarray, positions: np.ndarray,
                rotations: np.ndarray) -> bool:
        """The tip is inside the tissue: the nearest surface vertex's outward normal faces away from it."""
        if near.size == 0:
            return False
        points = self.skinned(near, positions, rotations)
        nearest = int(np.argmin(np.linalg.norm(points - state.current, axis=1)))
        bones, normals = self._surface()[0], self._surface()[3]
        normal = rotations[bones[near[nearest], 0]] @ normals[near[nearest]]
        return float(normal @ (state.current - points[nearest])) < 0.0

    def _sticks(self, states, rows) -> tuple[np.ndarray, np.ndarray]:
        parts, flags = [], []
        for p, near in rows:
            state = states[p]
            stick = np.zeros((len(near), 3))
            flag = np.zeros(len(near), dtype=np.uint8)
            if state.friction > 0.0 and state.stick_vertex.size and len(near):
                where = np.searchsorted(near, state.stick_vertex)
                found = (where < len(near)) & (near[np.minimum(where, len(near) - 1)] == state.stick_vertex)
                stick[where[found]] = state.stick_point[found]
                flag[where[found]] = 1
            parts.append(stick)
            flags.append(flag)
        return (np.concatenate(parts) if parts else np.zeros((0, 3)),
                np.concatenate(flags) if flags else np.zeros(0, dtype=np.uint8))

    def finish(self, contacts: Contacts, probes: Probes) -> None:
        """Read the step's forces, the patches' material and the vertices that stick back into the probes."""
        states, rows, (bones, _) = self._last
        fade = np.array([SPACING * s.radius for s in states])
        patch = patch_means(contacts.gap, contacts.touching, contacts.probe, contacts.weight, bones,
                            self._volume, self._moduli, fade)
        start = 0
        for p, near in rows:
            state = states[p]
            self.forces[state.probe_id] = probes.force[p].copy()
            stop = start + len(near)
            target = self._local_depth(state, math.hypot(*probes.force[p]), *patch[p])
            state.local_depth += LOCAL_RELAXATION * (target - state.local_depth)
            if state.friction > 0.0:
                held = np.nonzero(contacts.sticking[start:stop])[0]
                state.stick_vertex = near[held].astype(np.int64)
                state.stick_point = contacts.stick[start:stop][held].copy()
            start = stop

    def _local_depth(self, state: ProbeState, force: float, total: float, volume: float, modulus: float) -> float:
        """The indentation under the probe that the particles cannot show, m (0 without contact).

        A sphere of radius R carrying F on a half-space sinks (Hertz) a²/R = F / ((4/3) E* a),
        a = (3 F R / (4 E*))^(1/3): as much as a flat punch of radius 2a/3 (F / (2 E* b)).
        Particles of size L resolve no deformation finer than themselves: pressed through the
        skinning, the patch under the probe moves like a flat punch of radius b = κ L
        (:data:`LOCAL_SPREAD`) where the contact is smaller than them, and like the contact's
        own 2a/3 where it spans many; between the two, b = ((κ L)^n + (2a/3)^n)^(1/n)
        (n = :data:`BLEND`: a hard switch, max(κ L, 2a/3), put the counts on either side of it
        25-30 % apart).  The difference from Hertz is what the surface gives beyond the
        particles, so the probe acts on the skinned surface that much less deep:
        F / (2 E*) · (3 / (2 a) − 1 / b), E* = E / (1 − ν²) of the particles under the patch,
        L the cube root of their volume (``total``, ``volume``, ``modulus``: the sums of the
        patch's weights, and of them times the particles' volume and modulus,
        :func:`~dual_model_sim.contact_kernels.patch_means`).
        """
        if force <= 0.0 or total <= 0.0:
            return 0.0
        size = (volume / total) ** (1.0 / 3.0)
        modulus = modulus / total
        if not (size > 0.0 and modulus > 0.0):
            return 0.0
        plane = modulus / (1.0 - self._poisson ** 2)
        a = (3.0 * force * state.radius / (4.0 * plane)) ** (1.0 / 3.0)
        punch = ((LOCAL_SPREAD * size) ** BLEND + (2.0 * a / 3.0) ** BLEND) ** (1.0 / BLEND)
        depth = force / (2.0 * plane) * (1.5 / a - 1.0 / punch)
        return min(max(depth, 0.0), 0.5 * state.radius)

    def restore(self, probes) -> None:
        self._surface()
        self._cache = None
        self.probes = {p.probe_id: p.copy() for p in probes}
        self.forces = {p.probe_id: np.zeros(3) for p in probes}

    def clear(self) -> None:
        self._cache = None
        self.probes.clear()
        self.forces.clear()


def _triangle_distance(a, b, c, tip, axis, length) -> float:
    """Distance from the segment tip .. tip + length * axis to triangle abc (as the kernel finds it)."""
    s = np.asarray(tip, dtype=np.float64)
    for _ in range(2 if length > 0.0 else 1):
        u, v, w = _closest_on_triangle(*s, *a, *b, *c)
        point = u * a + v * b + w * c
        t = float(np.clip((point - tip) @ axis, 0.0, length)) if length > 0.0 else 0.0
        s = tip + t * axis
    u, v, w = _closest_on_triangle(*s, *a, *b, *c)
    return float(np.linalg.norm(u * a + v * b + w * c - s))


def _skin(bones, weights, offsets, positions, rotations) -> np.ndarray:
    """(n, 3) linear blend skinning of points with (n, K) bones (model order), weights and
    (n, K, 3) rest offsets, by the particles' (P, 3) positions and (P, 3, 3) rotations."""
    return np.einsum("vk,vki->vi", weights, positions[bones] + np.einsum("vkij,vkj->vki", rotations[bones], offsets))


def _segment_distance(points: np.ndarray, tip: np.ndarray, axis: np.ndarray, length: float) -> np.ndarray:
    """(n,) distance of each point from the segment tip .. tip + length * axis."""
    rel = points - tip
    t = np.clip(rel @ axis, 0.0, length) if length > 0.0 else np.zeros(len(points))
    return np.linalg.norm(rel - t[:, None] * axis, axis=1)
