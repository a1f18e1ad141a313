"""Oriented-particles position-based dynamics on the dual model's graph.

Müller & Chentanez 2011, "Solid simulation with oriented particles", on the particles of
a :class:`~msgs_py.model_file.DualModel`:

- every particle has a position, a velocity, an orientation (unit quaternion, xyzw,
  relative to its rest pose) and an angular velocity;
- its rest shape is the solid ellipsoid with the second moments of the voxels merged into
  it (map f): ``A_j = m_j C_j`` with ``C_j = R diag(a²) Rᵀ / 5`` = the voxels' covariance
  plus each voxel's own moment (semi-axes clamped to at least half the smallest voxel side);
- particle i's shape-matching group is i and its graph neighbours; the generalised moment
  matrix ``A_i = Σ_j m_j Q_j C_j + m_j (x_j - c_i)(x̄_j - c̄_i)ᵀ`` uses the members' own
  orientations Q_j and ellipsoid moments; its rotational part is the group rotation and
  particle i's new orientation;
- constraints are solved in a compliance (implicit-Euler / XPBD-equivalent) form: each
  sub-step minimises ½ m/h² |x - x̃|² + Σ_i ½ m k_i |x - goal_i|² by Jacobi iterations
  (group goals, then every particle's closed-form minimiser), so a stiffness means the
  same at any frame rate, sub-step or iteration count once converged;
- the material is physical: group i's stiffness per unit member mass is
  ``k_i = c E V_i / λ_i`` (:func:`shape_stiffness`: Young's modulus E in pascals, V_i
  particle i's volume, λ_i the largest principal second moment of the group's members
  about their centroid, c = :data:`SHAPE_CALIBRATION` fitted once against finite
  elements), so a force in newtons needs the same displacement at any particle count;
  ``SolverParams.use_compliances`` switches to the expert solver-unit compliances;
- virtual particles (touches, pins) are kinematic points tied by zero-length links to
  the touched *material* points carried by model particles (``x_j + R_j d_j``), so
  grabbing never collapses the particles onto the point: the k particles nearest the
  point, or (``touch_radius`` > 0) every particle with voxels within that radius, at the
  centre of those voxels, each held at a fixed offset from the virtual particle so the
  grabbed patch translates without turning; :meth:`Simulation.touch_force` is the force
  in newtons a virtual particle applies to the model.

Health: a step that produces NaN/inf, or moves a particle farther than
``divergence_factor`` model radii from the rest centroid, is undone (the last good state is
restored, velocities zeroed) and reported; speeds are clamped every sub-step.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from msgs_py.model_file import DualModel

from . import kernels, materials, threads as _threads
from msgs_py.values import is_reserved_id as _reserved

from .anchors import ANCHOR_PREFIX, PERICARDIUM_ID, Anchor, SurfaceSupport, find_anchors, is_anchor_id, surface_support
from .contact import ProbeSet
from .groups import (DENSITY_KG_M3, SHAPE_CALIBRATION, _voxel_offsets, build_groups, group_extents,  # noqa: F401
                     group_moduli, particle_mass_and_moments, particle_order, rigid_shape_error,
                     shape_stiffness, volume_offsets)
from .snapshot import Snapshot
from .virtual import ProbeState, TouchState
from .params import MIN_COMPLIANCE, SolverParams, validate

#: A link's stiffness per unit mass, relative to the linked particle's own shape stiffness
#: Σ_i k_i (physical path): a grab acts as a prescribed displacement (ratios 100 and
#: 10 000 give beam stiffnesses within 1 %; at 10 000 a pin holds its point to < 0.1 µm),
#: and the force k δ stays well conditioned (δ is ~1e-8 of the coordinates, not round-off).
TOUCH_STIFFNESS_RATIO = 1e4

#: ω of the Poisson multipliers' relaxation (:meth:`Simulation._update_volume_gain`).
VOLUME_RELAXATION = 1.0
#: Weight of the volumetric strain's change per iteration in the multiplier's target.
VOLUME_DAMPING = 4.0


@dataclass(frozen=True)
class StepReport:
    """What one :meth:`Simulation.step` did.

    Attributes
    ----------
    step_time_s : float
        Wall time of the step, seconds.
    simulated_time_s : float
        Simulated time advanced (``time_step``; 0 when the step was undone).
    diverged : bool
        True when the step was undone and the last good state restored.
    message : str
        Empty when healthy, else why the step was undone.
    max_speed : float
        Largest particle speed after the step, m/s.
    max_angular_speed : float
        Largest particle angular speed after the step, rad/s.
    kinetic_energy : float
        Translational kinetic energy after the step, J.
    touches : int
        Virtual particles acting during the step (touches and pins).
    """

    step_time_s: float
    simulated_time_s: float
    diverged: bool
    message: str
    max_speed: float
    max_angular_speed: float
    kinetic_energy: float
    touches: int


class Simulation:
    """Oriented-particles solver over one dual model.

    Parameters
    ----------
    model : DualModel
        Needs ``particles``, ``edges``, ``voxels``, ``voxel_particle``, ``spacing``,
        ``origin``, ``direction``.
    params : SolverParams, optional
        Validated on entry (``ValueError`` listing every problem).
    threads : int, keyword-only
        Threads of the step: 1 (default) the serial kernels, more their parallel twins
        (bitwise the same result), 0 auto: one on a small model, and on a large one
        whichever of one and all cores it times faster (see :mod:`dual_model_sim.threads`).
        At most the available cores.

    Attributes
    ----------
    positions : (P, 3) float64
        Current particle positions, metres (a copy).
    orientations : (P, 4) float64
        Current orientations relative to rest, xyzw (a copy).
    """

    def __init__(self, model: DualModel, params: SolverParams | None = None, *,
                 threads: int = 1) -> None:
        params = SolverParams() if params is None else params
        _check_params(params)
        self._params = params
        self.model = model
        rest = np.ascontiguousarray(model.particles, dtype=np.float64)
        if rest.ndim != 2 or rest.shape[1] != 3 or rest.shape[0] == 0:
            raise ValueError(f"model particles must be (P, 3) with P > 0, got {rest.shape}")
        if not np.all(np.isfinite(rest)):
            raise ValueError("model particles contain NaN or inf")
        n = rest.shape[0]
        #: The step's threads (and, on auto, their timing).
        self.kernel_threads = _threads.KernelThreads(threads, n, _threads.AUTO_MIN_PARTICLES)
        most = self.kernel_threads.max_threads
        mass, moments = particle_mass_and_moments(model)
        # model order, for the accessors
        self._rest_model = rest
        self._mass_model, self._moments_model = mass, moments
        self._groups_model = build_groups(model.edges, n)[:2]
        # inside, the particles are renumbered for memory locality (see particle_order):
        # internal k is model particle _order[k]; model j is internal _rank[j]
        self._order = particle_order(self._groups_model[0], self._groups_model[1])
        self._rank = np.empty(n, dtype=np.int64)
        self._rank[self._order] = np.arange(n)
        self._rest = np.ascontiguousarray(rest[self._order])
        rest = self._rest
        self._mass = np.ascontiguousarray(mass[self._order])
        self._moments = np.ascontiguousarray(moments[self._order])
        edges = np.asarray(model.edges, dtype=np.int64).reshape(-1, 2)
        self._group_ptr, self._group_idx, _ = build_groups(self._rank[edges] if edges.size else edges, n)
        # the groups' blocks: one (serial), and one per thread for the parallel kernels
        self._splits = {t: _threads.partition(self._group_ptr, self._group_idx, n, t)
                        for t in {1, most}}
        self._offsets = np.empty((self._group_idx.shape[0], 3))
        self._rest_centroid = np.empty((n, 3))
        self._group_mass = np.empty(n)
        self._centre = (self._mass @ rest) / self._mass.sum()
        kernels._group_rest(rest, self._mass, self._centre, self._group_ptr, self._group_idx,
                            self._rest_centroid, self._offsets, self._group_mass)
        self._volume = self._mass / DENSITY_KG_M3
        self._extent = group_extents(self._mass, self._offsets, self._group_ptr, self._group_idx)
        spacing_min = float(np.min(model.spacing)) if np.size(model.spacing) else 1e-3
        self._radius = max(float(np.max(np.linalg.norm(rest - self._centre, axis=1))), spacing_min)
        self._voxels: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # for radius grabs
        # state (arrays updated in place only: the kernels' tuples hold them)
        self._x = rest.copy()
        self._v = np.zeros((n, 3))
        self._q = np.zeros((n, 4))
        self._q[:, 3] = 1.0
        self._w = np.zeros((n, 3))
        self._state = kernels.State(self._x, self._v, self._q, self._w)
        self._work = kernels.Work(
            x_start=np.empty((n, 3)), x_pred=np.empty((n, 3)), x_next=np.empty((n, 3)),
            touch_target=np.zeros((n, 3)), centroid=np.empty((n, 3)),
            goal_sum=np.empty((n + self._splits[most].blocks.shape[0] - 1, 3)),
            frame=np.empty((n if most > 1 else 0, 21)),
            q_start=np.empty((n, 4)), q_iter=np.empty((n, 4)), q_next=np.empty((n, 4)),
            # per particle: m Q C (9) | m (x - centre) (3)
            terms_a=np.empty((n, 12)), terms_b=np.empty((n, 12)), rot=np.empty((n, 3, 3)),
            touch_weight=np.zeros(n), speed=np.zeros(n), angular_speed=np.zeros(n))
        self._touches: dict[str, TouchState] = {}
        self._probe_set = ProbeSet(model, self._rank, self._rest_model)
        #: (P,) each group's volumetric stress, Pa (internal order; the Poisson term's multiplier)
        self._pressure = np.zeros(n)
        self._strain = np.zeros(n)  # e_i at the last iteration (the Poisson term's damping)
        self._volume_shape: tuple[np.ndarray, np.ndarray] | None = None  # (u, base): volume_offsets
        self._apply_material(params)
        self._found_anchors: list[Anchor] | None = None  # find_anchors(model), once
        self._support: SurfaceSupport | None = None  # surface_support(model), once
        self._support_links: tuple[slice, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._install_anchors(params)
        self.time_s = 0.0
        self.steps = 0
        self.diverged_steps = 0

    # ------------------------------------------------------------------ state

    @property
    def n_particles(self) -> int:
        return int(self._rest.shape[0])

    @property
    def threads(self) -> int:
        """Threads the next step runs on (bitwise the same result on any)."""
        return self.kernel_threads.threads

    @property
    def params(self) -> SolverParams:
        return self._params

    @property
    def rest_positions(self) -> np.ndarray:
        """(P, 3) float64 rest positions (read-only view)."""
        view = self._rest_model.view()
        view.flags.writeable = False
        return view

    @property
    def positions(self) -> np.ndarray:
        return np.take(self._x, self._rank, axis=0)  # take: 5x faster than fancy indexing

    @property
    def orientations(self) -> np.ndarray:
        return np.take(self._q, self._rank, axis=0)

    @property
    def velocities(self) -> np.ndarray:
        """(P, 3) float64 m/s (a copy)."""
        return np.take(self._v, self._rank, axis=0)

    @property
    def angular_velocities(self) -> np.ndarray:
        """(P, 3) float64 rad/s, model frame (a copy)."""
        return np.take(self._w, self._rank, axis=0)

    @property
    def masses(self) -> np.ndarray:
        """(P,) float64 kg (a copy)."""
        return self._mass_model.copy()

    @property
    def moments(self) -> np.ndarray:
        """(P, 3, 3) float64 rest second moments per unit mass C_j, m² (a copy)."""
        return self._moments_model.copy()

    @property
    def groups(self) -> tuple[np.ndarray, np.ndarray]:
        """(indptr (P+1,) int64, members int32): group i = i and its graph neighbours, sorted."""
        return self._groups_model[0].copy(), self._groups_model[1].copy()

    @property
    def touches(self) -> dict[str, TouchState]:
        """Active touches (finger down), id -> state (pinned ones included while down)."""
        return {key: t for key, t in self._touches.items() if t.active}

    @property
    def pins(self) -> dict[str, TouchState]:
        """Pins, id -> state (``anchor_rest`` and ``target`` re-create one on another model); the
        anchors are not among them (:attr:`anchors`)."""
        return {key: t for key, t in self._touches.items() if t.pinned and not _reserved(key)}

    @property
    def anchors(self) -> dict[str, TouchState]:
        """The anchors of ``params.anchor`` ``"auto"``, id (``anchor0``, ...) -> state: pins the rule
        of :mod:`dual_model_sim.anchors` placed, each holding its particles at their rest positions."""
        return {key: t for key, t in self._touches.items() if is_anchor_id(key)}

    def anchor_reasons(self) -> dict[str, str]:
        """Anchor id -> what the rule found there (``"cut end at the image's border (+k), 158 mm²"``)."""
        found = self._found_anchors or []
        return {f"{ANCHOR_PREFIX}{n}": a.why for n, a in enumerate(found) if f"{ANCHOR_PREFIX}{n}" in self._touches}

    @property
    def pericardium(self) -> TouchState | None:
        """The pericardium's springs (``anchor`` auto, ``pericardium_stiffness`` > 0), or None: a pin of
        every particle under the surface, each link as stiff as ``pericardium_stiffness`` times its
        share of the surface, its goal moved along the surface each step (``dual_model_sim.anchors``)."""
        return self._touches.get(PERICARDIUM_ID)

    def _install_anchors(self, params: SolverParams) -> None:
        """Replace the anchors and the pericardium by those of ``params`` (``anchor`` ``"auto"``: the
        rule's; otherwise none)."""
        for key in [k for k in self._touches if _reserved(k)]:
            del self._touches[key]
        self._links_dirty = True
        if params.anchor != "auto":
            return
        if params.pericardium_stiffness > 0.0:
            if self._support is None:
                self._support = surface_support(self.model)
            support = self._support
            spring = params.pericardium_stiffness * support.areas  # N/m
            self._rest_pin(PERICARDIUM_ID, support.particles, spring / (
                self._mass_model[support.particles] * self._link_stiffness[self._rank[support.particles]]))
        if self._found_anchors is None:
            self._found_anchors = find_anchors(self.model)
        for n, anchor in enumerate(self._found_anchors):
            self._rest_pin(f"{ANCHOR_PREFIX}{n}", anchor.particles)

    def _anchored(self) -> np.ndarray | None:
        """(P,) bool, model order: the particles an anchor holds (not the pericardium's), or None."""
        anchors = [t.particles for key, t in self._touches.items() if is_anchor_id(key)]
        if not anchors:
            return None
        held = np.zeros(self.n_particles, dtype=bool)
        held[np.concatenate(anchors)] = True
        return held

    def _rest_pin(self, touch_id: str, particles: np.ndarray, shares: np.ndarray | None = None) -> None:
        """A pin holding each of ``particles``' centres at its rest position (links of ``shares``)."""
        rest = self._rest_model[particles]
        centre = rest.mean(axis=0)
        self._touches[touch_id] = TouchState(
            touch_id=touch_id, particles=np.asarray(particles, dtype=np.int32), offsets=np.zeros((len(rest), 3)),
            anchor_rest=centre, target=centre.copy(), active=False, pinned=True, goals=rest - centre, shares=shares)

    def set_state(self, positions: np.ndarray, orientations: np.ndarray, *,
                  velocities: np.ndarray | None = None,
                  angular_velocities: np.ndarray | None = None) -> None:
        """Overwrite the state (tests, restoring a saved state).

        Parameters
        ----------
        positions : (P, 3) float
        orientations : (P, 4) float, xyzw, normalised here
        velocities, angular_velocities : (P, 3) float, optional (default zero)
        """
        n = self.n_particles
        x = _finite_array(positions, (n, 3), "positions")
        q = _finite_array(orientations, (n, 4), "orientations")
        norm = np.linalg.norm(q, axis=1)
        if np.any(norm < 1e-12):
            raise ValueError("orientations contain a zero quaternion")
        v = np.zeros((n, 3)) if velocities is None else _finite_array(velocities, (n, 3), "velocities")
        w = (np.zeros((n, 3)) if angular_velocities is None
             else _finite_array(angular_velocities, (n, 3), "angular_velocities"))
        self._x[:] = x[self._order]
        self._q[:] = (q / norm[:, None])[self._order]
        self._pressure[:] = 0.0
        self._strain[:] = 0.0
        self._v[:] = v[self._order]
        self._w[:] = w[self._order]

    def snapshot(self) -> Snapshot:
        """The complete state (copies): a :meth:`restore` of it makes the next steps bitwise the same."""
        return Snapshot(positions=self.positions, orientations=self.orientations,
                        velocities=self.velocities, angular_velocities=self.angular_velocities,
                        pressures=np.take(self._pressure, self._rank),
                        strains=np.take(self._strain, self._rank),
                        touches=tuple(_copy_touch(t) for t in self._touches.values()),
                        probes=tuple(p.copy() for p in self._probe_set.probes.values()),
                        params=self._params, steps=self.steps, time_s=self.time_s,
                        diverged_steps=self.diverged_steps)

    def restore(self, snapshot: Snapshot) -> None:
        """Take the state of ``snapshot`` (from this model's simulation, or one of the same model).

        ``ValueError`` naming the problem, with nothing changed, when it does not fit: another
        particle count, particles out of range in a touch, invalid parameters.
        """
        n = self.n_particles
        if snapshot.n_particles != n:
            raise ValueError(f"snapshot has {snapshot.n_particles} particles, the model {n}")
        for t in snapshot.touches:
            if t.particles.size and (t.particles.min() < 0 or t.particles.max() >= n):
                raise ValueError(f"snapshot touch {t.touch_id!r} names particles outside 0..{n - 1}")
        pressure = _finite_array(snapshot.pressures, (n,), "pressures")
        strain = _finite_array(snapshot.strains, (n,), "strains")
        _check_params(snapshot.params)
        previous = self.snapshot()
        try:
            self.set_params(snapshot.params)
            self.set_state(snapshot.positions, snapshot.orientations, velocities=snapshot.velocities,
                           angular_velocities=snapshot.angular_velocities)
        except ValueError:
            self.set_params(previous.params)
            self.set_state(previous.positions, previous.orientations, velocities=previous.velocities,
                           angular_velocities=previous.angular_velocities)
            raise
        # orientations are stored as given (set_state normalises: a unit quaternion's norm may
        # differ from 1 in the last bit, and the next step must read the very same bits)
        self._q[:] = np.asarray(snapshot.orientations, dtype=np.float64)[self._order]
        self._pressure[:] = pressure[self._order]
        self._strain[:] = strain[self._order]
        self._touches = {t.touch_id: _copy_touch(t) for t in snapshot.touches}
        if snapshot.probes:
            self._probe_set.restore(snapshot.probes)
        else:
            self._probe_set.clear()
        self._links_dirty = True
        self.steps, self.time_s, self.diverged_steps = snapshot.steps, snapshot.time_s, snapshot.diverged_steps

    def reset(self) -> None:
        """Back to the rest pose at rest; touches and pins are released (the anchors stay)."""
        self._x[:] = self._rest
        self._v[:] = 0.0
        self._q[:] = 0.0
        self._q[:, 3] = 1.0
        self._w[:] = 0.0
        self._pressure[:] = 0.0
        self._strain[:] = 0.0
        self._touches.clear()
        self._probe_set.clear()
        self._install_anchors(self._params)

    def set_params(self, params: SolverParams) -> None:
        """Use ``params`` from the next step (``ValueError`` if invalid, or if its material
        table names a structure the model lacks; state and the old parameters kept).
        Touches keep the particles they grabbed."""
        _check_params(params)
        self._apply_material(params)
        self._params = params
        self._install_anchors(params)  # the material sets the pericardium's shares

    @property
    def group_stiffness(self) -> np.ndarray:
        """(P,) float64 stiffness per unit member mass k_i of each particle's group, s⁻²
        (model order; from ``youngs_modulus``, or 1 / ``shape_compliance``)."""
        return self._groups.weight[self._rank].copy()

    @property
    def youngs_moduli(self) -> np.ndarray:
        """(P,) float64 Young's modulus of each particle (model order), Pa: ``youngs_modulus``,
        or its structure's entry in ``materials``."""
        return materials.particle_moduli(self.model, self._params)

    def _apply_material(self, prm: SolverParams) -> None:
        """Group stiffnesses and link stiffnesses from ``prm`` (``ValueError`` before any
        change when its material table does not fit the model)."""
        n = self.n_particles
        moduli = materials.particle_moduli(self.model, prm)[self._order]
        if np.ptp(moduli) > 0.0:
            moduli = group_moduli(self._volume, moduli, self._group_ptr, self._group_idx)
        nu = 0.0 if prm.use_compliances else float(prm.poisson_ratio)
        if prm.use_compliances:
            weight = np.full(n, 1.0 / max(prm.shape_compliance, MIN_COMPLIANCE))
        else:
            # the shape term is the shear (2 mu = E / (1 + nu)); the Poisson term the rest
            weight = shape_stiffness(self._volume, self._extent, moduli) / (1.0 + nu)
        # groups are symmetric: particle j belongs to the groups of the members of its own
        weight_sum = np.add.reduceat(weight[self._group_idx], self._group_ptr[:-1])
        if prm.use_compliances:
            self._link_stiffness = np.full(n, 1.0 / max(prm.touch_compliance, MIN_COMPLIANCE))
        else:
            self._link_stiffness = TOUCH_STIFFNESS_RATIO * weight_sum
        # unsigned index copies for the kernels: numba skips the negative-index wraparound
        self._groups = kernels.Groups(
            rest=self._rest, mass=self._mass, moments=self._moments, centre=self._centre,
            ptr=self._group_ptr.astype(np.uint64), idx=self._group_idx.astype(np.uint32),
            split=self._splits[1], offsets=self._offsets, group_mass=self._group_mass,
            weight=weight, weight_sum=weight_sum)
        self._groups_by_threads = {t: self._groups._replace(split=split)
                                   for t, split in self._splits.items()}
        self._probe_set.set_material(self._mass_model / DENSITY_KG_M3, materials.particle_moduli(self.model, prm),
                                     nu)
        self._volume_term = None
        if nu > 0.0:
            if self._volume_shape is None:
                self._volume_shape = volume_offsets(self._mass, self._moments, self._offsets,
                                                    self._group_ptr, self._group_idx)
            u, base = self._volume_shape
            modulus = np.broadcast_to(moduli, (n,))
            lame = SHAPE_CALIBRATION * modulus * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
            stiffness = lame * self._volume * 9.0 / np.maximum(base, 1e-3) ** 2
            self._volume_term = kernels.Volume(u=u, base=base, stiffness=stiffness,
                                               gain=np.zeros(n), pressure=self._pressure,
                                               strain=self._strain, damping=VOLUME_DAMPING)
            self._volume_gain_key = None
        self._links_dirty = True

    def _update_volume_gain(self, settings: kernels.Settings) -> None:
        """The Poisson multipliers' relaxation for this sub-step length (cached on it).

        Moving every member of group i by its particle update's response to a change Δπ_i
        changes e_i by −S_i Δπ_i, S_i = Σ_j m_j |u_ij|² / W_j (W_j the particle update's
        weight per unit mass: inertia, shapes, tether); the gain ω / (1 + K_i S_i) is
        XPBD's step for the compliance 1/K_i, under-relaxed by ω = :data:`VOLUME_RELAXATION`
        because the groups around a particle all push it at once (Jacobi).
        """
        key = (settings.h, settings.tether_weight)
        if key == self._volume_gain_key:
            return
        groups, volume = self._groups, self._volume_term
        n = self.n_particles
        w = settings.inertia_weight + groups.weight_sum + settings.tether_weight
        members = self._group_idx.astype(np.int64)
        owner = np.repeat(np.arange(n), np.diff(self._group_ptr))
        scale = np.sqrt(self._mass[members] / w[members])
        cols = (3 * members[:, None] + np.arange(3)).ravel()
        u = sparse.csr_matrix(((volume.u * scale[:, None]).ravel(), (np.repeat(owner, 3), cols)),
                              shape=(n, 3 * n))
        coupling = abs(u @ u.T).sum(axis=1).A1
        volume.gain[:] = VOLUME_RELAXATION / (1.0 + (1.0 + VOLUME_DAMPING) * volume.stiffness * coupling)
        self._volume_gain_key = key

    # ------------------------------------------------------------------ measures

    def kinetic_energy(self) -> float:
        """Translational kinetic energy ½ Σ m |v|², J."""
        return float(0.5 * np.dot(self._mass, np.einsum("ij,ij->i", self._v, self._v)))

    def shape_error(self) -> float:
        """RMS distance (m, mass-weighted) of the particles from the best rigid copy of the rest pose."""
        return rigid_shape_error(self._x, self._rest, self._mass)

    def nearest_particle_distance(self, point_rest: np.ndarray) -> float:
        """Distance (m) from ``point_rest`` (3,) to the nearest *rest* particle."""
        p = _finite_array(point_rest, (3,), "point_rest")
        return float(np.sqrt(np.min(np.einsum("ij,ij->i", self._rest - p, self._rest - p))))

    # ------------------------------------------------------------------ touches

    def touch_begin(self, touch_id: str, point: np.ndarray) -> TouchState:
        """Start touch ``touch_id`` at ``point`` (3,), metres, on the current (deformed) model.

        With ``touch_radius`` 0 the virtual particle is tied to the ``touch_particles``
        particles nearest ``point`` in the current configuration (ties: lower index), each at
        the touched point.  With ``touch_radius`` r > 0 it grabs the material within r of
        ``point``: every particle with voxel centres (current configuration) inside that
        ball, at the centre of those voxels, with a link stiffness in proportion to the
        share of its voxels inside; if no voxel is inside (a point off the model), as with
        radius 0.  Particles an anchor holds are never grabbed (a grab pulling against a hard
        pin reads kN): the grab keeps the others, or, when all it would take are held, takes
        the nearest free ones.  Beginning a pinned touch that has ended grabs that pin again
        (its links and target are kept; ``point`` is ignored).
        """
        touch_id = _check_user_id(touch_id)
        p = _finite_array(point, (3,), "touch point")
        existing = self._touches.get(touch_id)
        if existing is not None:
            if existing.active:
                raise ValueError(f"touch {touch_id!r} has already begun")
            existing.active = True
            return existing
        x = self.positions  # model order: ties go to the lower model index
        d2 = np.einsum("ij,ij->i", x - p, x - p)
        grab = self._grab_ball(p, x, np.sqrt(d2)) if self._params.touch_radius > 0.0 else None
        if grab is None:
            grab = self._grab_nearest(p, x, d2, self.n_particles)
        particles, offsets, goals, shares = grab
        held = self._anchored()
        if held is not None and held[particles].any():
            # an anchor is a hard pin: a grab of its particles would pull against it and read kN
            free = ~held[particles]
            if free.any():
                particles, offsets, goals, shares = particles[free], offsets[free], goals[free], shares[free]
            else:
                d2[held] = np.inf
                if not np.isfinite(d2).any():
                    raise ValueError(f"touch {touch_id!r}: every particle is held by an anchor")
                particles, offsets, goals, shares = self._grab_nearest(p, x, d2, int(np.count_nonzero(~held)))
        anchor_rest = np.mean(self._rest_model[particles] + offsets - goals, axis=0)
        state = TouchState(touch_id=touch_id, particles=particles, offsets=offsets,
                           anchor_rest=anchor_rest, target=p.copy(), goals=goals, shares=shares)
        self._touches[touch_id] = state
        self._links_dirty = True
        return state

    def _grab_nearest(self, p: np.ndarray, x: np.ndarray, d2: np.ndarray, available: int):
        """(particles, offsets, goals, shares) of a grab of the ``touch_particles`` particles
        nearest ``p`` (at most ``available``; ``d2`` their squared distances, ties: lower
        index), each linked at the touched point."""
        k = min(self._params.touch_particles, available)
        order = np.lexsort((np.arange(d2.shape[0]), d2))[:k].astype(np.int32)
        rot = _matrices(self._q[self._rank[order]])
        offsets = np.einsum("kji,kj->ki", rot, p - x[order])  # R_jᵀ (p - x_j)
        return order, offsets, np.zeros((k, 3)), np.ones(k)

    def _grab_ball(self, p: np.ndarray, x: np.ndarray, distance: np.ndarray):
        """(particles, offsets, goals, shares) of a grab of the voxels within
        ``touch_radius`` of ``p`` (``x`` model-order positions, ``distance`` to ``p``), or
        None when no voxel centre is inside."""
        radius = self._params.touch_radius
        if self._voxels is None:
            self._voxels = _voxel_offsets(self.model, self._rest_model)
        rel, ptr, reach = self._voxels
        near = np.flatnonzero(distance <= radius + reach)
        if near.size == 0:
            return None
        near = near[np.lexsort((near, distance[near]))]  # nearest first, ties: lower index
        counts = ptr[near + 1] - ptr[near]
        owner = np.repeat(np.arange(near.size), counts)
        rows = np.arange(counts.sum()) + np.repeat(ptr[near] - (np.cumsum(counts) - counts), counts)
        rot = _matrices(self._q[self._rank[near]])
        current = x[near][owner] + np.einsum("vij,vj->vi", rot[owner], rel[rows])
        inside = np.einsum("ij,ij->i", current - p, current - p) <= radius * radius
        if not inside.any():
            return None
        n_inside = np.bincount(owner[inside], minlength=near.size)
        centres = np.stack([np.bincount(owner[inside], weights=current[inside, d], minlength=near.size)
                            for d in range(3)], axis=1)
        keep = n_inside > 0
        centres = centres[keep] / n_inside[keep, None]
        particles = near[keep].astype(np.int32)
        offsets = np.einsum("kji,kj->ki", rot[keep], centres - x[particles])  # R_jᵀ (c_j - x_j)
        return particles, offsets, centres - p, n_inside[keep] / counts[keep]

    def touch_move(self, touch_id: str, target: np.ndarray) -> None:
        """Move the virtual particle of an active touch to ``target`` (3,), metres."""
        touch_id = _check_user_id(touch_id)
        t = _finite_array(target, (3,), "touch target")
        state = self._touches.get(touch_id)
        if state is None or not state.active:
            raise ValueError(f"move of touch {touch_id!r} that has not begun")
        state.target = t.copy()
        self._links_dirty = True

    def touch_end(self, touch_id: str) -> None:
        """End a touch: its virtual particle goes, unless pinned (then it stays as a pin)."""
        touch_id = _check_user_id(touch_id)
        state = self._touches.get(touch_id)
        if state is None or not state.active:
            raise ValueError(f"end of unknown touch {touch_id!r}")
        state.active = False
        if not state.pinned:
            del self._touches[touch_id]
            self._links_dirty = True

    def pin(self, touch_id: str) -> None:
        """Pin a touch: its virtual particle stays at its target after the touch ends."""
        touch_id = _check_user_id(touch_id)
        state = self._touches.get(touch_id)
        if state is None:
            raise ValueError(f"pin of unknown touch {touch_id!r}")
        state.pinned = True

    def unpin(self, touch_id: str) -> None:
        """Release a pin (a touch still down keeps acting until it ends)."""
        touch_id = _check_user_id(touch_id)
        state = self._touches.get(touch_id)
        if state is None or not state.pinned:
            raise ValueError(f"unpin of touch {touch_id!r} that is not pinned")
        state.pinned = False
        if not state.active:
            del self._touches[touch_id]
            self._links_dirty = True

    def clear_pins(self) -> int:
        """Release every pin; returns how many. Touches still down keep acting; the anchors stay."""
        count = 0
        for key in list(self._touches):
            state = self._touches[key]
            if state.pinned and not _reserved(key):
                count += 1
                state.pinned = False
                if not state.active:
                    del self._touches[key]
        self._links_dirty = True
        return count

    # ------------------------------------------------------------------ probes

    def probe_begin(self, probe_id: str, centre: np.ndarray, radius: float, *, axis: np.ndarray | None = None,
                    length: float = 0.0, friction: float = 0.0) -> ProbeState:
        """Start probe ``probe_id``: a rigid sphere (``length`` 0) or capsule that presses the surface.

        Parameters
        ----------
        probe_id : str
        centre : (3,) float
            The tip's centre, metres, model frame.
        radius : float
            m, > 0.  Meant to be at least the mesh's edge length (a smaller sphere can slip
            between vertices) and to be pressed where the particles are no farther apart
            than it (docs/simulation.md, "Probes").
        axis : (3,) float, optional
            The shaft's direction from the tip (default +z); any non-zero length.
        length : float
            The shaft's length, m, >= 0 (0: a sphere).
        friction : float
            Coulomb coefficient μ >= 0 (0: frictionless, the default).

        It presses the deformed surface from the next step, without adhesion: see
        :mod:`dual_model_sim.contact`.  ``ValueError`` for bad values, a duplicate id or
        more than ``contact.MAX_PROBES`` probes; nothing changes then.
        """
        return self._probe_set.begin(probe_id, centre, radius, axis=axis, length=length, friction=friction,
                                     positions=self.positions, rotations=_matrices(self.orientations))

    def probe_move(self, probe_id: str, centre: np.ndarray, axis: np.ndarray | None = None) -> None:
        """Command probe ``probe_id`` to ``centre`` (and ``axis``); its contact follows at a bounded speed.
        ``KeyError`` for an unknown id, ``ValueError`` for a bad pose (nothing changes)."""
        self._probe_set.move(probe_id, centre, axis)

    def probe_end(self, probe_id: str) -> None:
        """Remove probe ``probe_id`` (``KeyError`` if unknown)."""
        self._probe_set.end(probe_id)

    def probe_force(self, probe_id: str) -> np.ndarray:
        """(3,) float64 N, model frame: the force probe ``probe_id`` applied to the model in the
        last step (zero before its first step and while it touches nothing); ``KeyError`` if unknown."""
        self._probe_set.lag(probe_id)  # KeyError for an unknown id
        return self._probe_set.forces[probe_id].copy()

    @property
    def probes(self) -> dict[str, ProbeState]:
        """Probes, id -> state (copies)."""
        return {key: p.copy() for key, p in self._probe_set.probes.items()}

    def probe_surface_distance(self, probe_id: str) -> float:
        """Signed distance (m) from probe ``probe_id``'s surface to the deformed (skinned) surface
        nearest it: ~0 while it presses (the sub-particle depth: ``probes[id].local_depth``),
        positive once it has let go, negative inside; ``KeyError`` if unknown."""
        return self._probe_set.surface_distance(probe_id, self.positions, _matrices(self.orientations))

    def probe_lag(self, probe_id: str) -> float:
        """How far (m) probe ``probe_id``'s contact trails its commanded pose (a fast move)."""
        return self._probe_set.lag(probe_id)

    def _rebuild_links(self) -> None:
        states = list(self._touches.values())
        if states:
            ranks = self._rank[np.concatenate([s.particles for s in states])]
            self._links = kernels.Links(
                particle=ranks.astype(np.uint32),
                offset=np.ascontiguousarray(np.concatenate([s.offsets for s in states])),
                target=np.ascontiguousarray(np.concatenate([s.target + s.goals for s in states])),
                weight=self._link_stiffness[ranks] * np.concatenate([s.shares for s in states]))
        else:
            ranks = np.zeros(0, dtype=np.int64)
            self._links = kernels.Links(particle=np.zeros(0, dtype=np.uint32), offset=np.zeros((0, 3)),
                                        target=np.zeros((0, 3)), weight=np.zeros(0))
        self._link_rank = ranks
        self._link_ids = [s.touch_id for s in states]
        self._link_start = np.cumsum([0] + [len(s.particles) for s in states[:-1]], dtype=np.int64)
        self._support_links = None
        if PERICARDIUM_ID in self._touches and self._support is not None:
            first = int(self._link_start[self._link_ids.index(PERICARDIUM_ID)])
            support = self._support
            self._support_links = (slice(first, first + len(support.particles)), self._rank[support.particles],
                                   self._rest_model[support.particles], support.normals)
        self._work.touch_weight[:] = 0.0
        self._work.touch_target[:] = 0.0
        self._links_dirty = False

    def touch_force(self, touch_id: str) -> np.ndarray:
        """The force the virtual particle of touch or pin ``touch_id`` applies to the model now.

        Each link pulls its particle's linked point ``x_j + R_j d_l`` towards its goal
        ``target + goals[l]`` with stiffness ``m_j κ_l`` (N/m, κ_l its stiffness per unit
        mass); the force is the sum over the links.  At rest it balances the elastic forces
        (the reaction of the grabbed patch); while a touch moves it includes the inertia of
        what it drags.

        Returns
        -------
        (3,) float64
            Newtons, model frame.

        Raises
        ------
        KeyError
            ``touch_id`` is neither an active touch nor a pin.
        """
        if touch_id not in self._touches:
            raise KeyError(f"no touch or pin {touch_id!r}")
        return self.forces()[touch_id]

    def forces(self) -> dict[str, np.ndarray]:
        """:meth:`touch_force` of every active touch and pin, id -> (3,) float64 newtons."""
        if self._links_dirty:
            self._rebuild_links()
        links = self._links
        if not self._link_ids:
            return {}
        ranks = self._link_rank
        points = self._x[ranks] + np.einsum("kij,kj->ki", _matrices(self._q[ranks]), links.offset)
        pull = (self._mass[ranks] * links.weight)[:, None] * (links.target - points)
        totals = np.add.reduceat(pull, self._link_start, axis=0)
        return {touch_id: totals[n].copy() for n, touch_id in enumerate(self._link_ids)}

    # ------------------------------------------------------------------ the step

    def step(self) -> StepReport:
        """Advance ``time_step`` seconds in ``substeps`` sub-steps of ``iterations`` each."""
        start = time.perf_counter()
        prm = self._params
        if self._links_dirty:
            self._rebuild_links()
        if self._support_links is not None:  # the pericardium's goals slide to where the surface is
            rows, ranks, rest, normals = self._support_links
            x = self._x[ranks]
            self._links.target[rows] = x - np.einsum("ij,ij->i", x - rest, normals)[:, None] * normals
        work = self._work
        # one sub-step: the kernel's own x_start/q_start hold the state before the step
        saved = (work.x_start, work.q_start) if prm.substeps == 1 else (self._x.copy(), self._q.copy())
        saved_pressure = (self._pressure.copy(), self._strain.copy()) if self._volume_term is not None else None
        h = prm.time_step / prm.substeps
        settings = kernels.Settings(
            gravity=np.asarray(prm.gravity, dtype=np.float64), h=h, substeps=prm.substeps,
            iterations=prm.iterations, rotation_iterations=prm.rotation_iterations,
            inertia_weight=1.0 / (h * h),
            tether_weight=(1.0 / max(prm.tether_compliance, MIN_COMPLIANCE)
                           if prm.tether or prm.anchor == "tether" else 0.0),
            decay=math.exp(-prm.damping * h), max_speed=float(prm.max_speed),
            max_angular_speed=float(prm.max_angular_speed))
        volume = self._volume_term
        if volume is not None:
            self._update_volume_gain(settings)
        contact = None
        if self._probe_set.probes:
            x = self.positions
            speed = float(np.sqrt(np.max(np.einsum("ij,ij->i", self._v, self._v))))
            contact = self._probe_set.prepare(x, lambda: _matrices(self.orientations), time_step=prm.time_step,
                                              substeps=prm.substeps, speed=speed)
        with self.kernel_threads.call() as (threads, run):
            run._integrate(self._state, self._groups_by_threads[threads], self._links, settings, work,
                           volume, *(contact or (None, None)))
        if contact is not None:
            self._probe_set.finish(*contact)
        limit = self._params.divergence_factor * self._radius
        code, energy, max_speed, max_angular_speed = kernels._health(
            self._x, self._q, self._v, self._w, self._mass, self._centre, limit, work.speed,
            work.angular_speed)
        diverged = code != 0
        message = ""
        if diverged:
            message = ("the step produced NaN or inf" if code == 1 else
                       f"a particle left the sphere of {limit:.3g} m around the rest centroid")
            message += "; the last good state was restored"
            self._x[:], self._q[:] = saved[0], saved[1]
            if saved_pressure is not None:
                self._pressure[:], self._strain[:] = saved_pressure
            self._v[:] = 0.0
            self._w[:] = 0.0
            work.speed[:] = 0.0
            work.angular_speed[:] = 0.0
            energy = max_speed = max_angular_speed = 0.0
            self.diverged_steps += 1
        else:
            self.time_s += prm.time_step
        self.steps += 1
        return StepReport(step_time_s=time.perf_counter() - start,
                          simulated_time_s=0.0 if diverged else prm.time_step, diverged=diverged,
                          message=message, max_speed=max_speed,
                          max_angular_speed=max_angular_speed,
                          kinetic_energy=energy, touches=len(self._touches))


# ---------------------------------------------------------------------- model preparation


def warm_up() -> float:
    """Load the kernels that a model's simulation, a touch and a step use (from numba's
    cache; compiled where it has none) on a three-particle body; the seconds it took.

    The sim node calls it while it waits for its first model: loading them took 0.5 s of
    the first phantom model's start-up on a 2-core machine.
    """
    start = time.perf_counter()
    x = np.array([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0], [2e-3, 0.0, 0.0]])
    empty = np.zeros(0)
    model = DualModel(particles=x, edges=[[0, 1], [1, 2]], vertices=np.zeros((0, 3)), faces=np.zeros((0, 3)),
                      weights_indptr=np.zeros(1), weights_indices=empty, weights_data=empty,
                      voxels=[[0, 0, 0], [1, 0, 0], [2, 0, 0]], voxel_particle=[0, 1, 2], vertex_voxel=empty,
                      reduced_vertex_indptr=np.zeros(1), reduced_vertex_indices=empty,
                      spacing=np.full(3, 1e-3), origin=np.zeros(3), direction=np.eye(3), shape=[3, 1, 1])
    for radius in (0.0, 1e-3):  # nearest particles, and a radius grab
        sim = Simulation(model, SolverParams(touch_radius=radius))
        sim.touch_begin("warm", x[2])
        sim.touch_move("warm", x[2] + 1e-4)
        sim.step()
        sim.forces()
    return time.perf_counter() - start


# ---------------------------------------------------------------------- helpers


def _check_params(params: SolverParams) -> None:
    problems = validate(params)
    if problems:
        raise ValueError("invalid solver parameters: " + "; ".join(problems))


def _check_user_id(touch_id: str) -> str:
    """``_check_id``, and not an anchor's or the pericardium's id (those are the rule's)."""
    touch_id = _check_id(touch_id)
    if _reserved(touch_id):
        raise ValueError(f"touch id {touch_id!r} is reserved for the anchors (anchor + digits, pericardium)")
    return touch_id


def _check_id(touch_id: str) -> str:
    if not isinstance(touch_id, str) or not touch_id:
        raise ValueError(f"touch id must be a non-empty string, got {touch_id!r}")
    return touch_id


def _finite_array(value: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be numbers of shape {shape}: {error}") from None
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf")
    return array


def _copy_touch(t: TouchState) -> TouchState:
    return dataclasses.replace(t, particles=t.particles.copy(), offsets=t.offsets.copy(),
                               anchor_rest=t.anchor_rest.copy(), target=t.target.copy(),
                               goals=t.goals.copy(), shares=t.shares.copy())


def _matrices(q: np.ndarray) -> np.ndarray:
    out = np.empty((q.shape[0], 3, 3))
    kernels._quats_to_matrices(np.ascontiguousarray(q), out)
    return out
