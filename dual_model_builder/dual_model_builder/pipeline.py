"""The whole build: a binary volume -> a dual model (paper, section 3).

Stages: graph reduction (map f), marching cubes (map g), mesh reduction (map h),
skinning weights.  Every stage works in the local frame (``ijk * spacing``, metres);
the finished model is mapped once into the model frame of the volume
(:func:`assemble`).  A cut rebuilds part of a model through the same stage functions:
:func:`particles_and_edges` re-derives the graph of a clustering and :func:`assemble`
makes the model.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from scipy import ndimage

from msgs_py.model_file import DualModel, validate

from . import graph, labels, mesh_reduce, surface, weights
from .volume import Volume, keep_components

__all__ = ["build_dual_model", "particles_and_edges", "skin_weights", "assemble", "voxel_bounds",
           "GRAPH_METHODS", "REDUCERS", "STAGES"]

Progress = Callable[[str, float, str], None]

GRAPH_METHODS = ("matching", "greedy")
REDUCERS = ("shortest", "quadric")
STAGES = ("prepare", "graph", "marching_cubes", "mesh_reduction", "weights")


def build_dual_model(volume: Volume, *, particles: int = 2100, edge_factor: float = 1.9,
                     reducer: str = "shortest", graph_method: str = "matching", seed: int = 0,
                     min_component_voxels: int | None = None,
                     progress: Progress | None = None) -> DualModel:
    """Build the dual model of ``volume``.

    Parameters
    ----------
    volume : Volume
        Binary foreground ``mask`` (X, Y, Z) with spacing/origin/direction in metres.
    particles : int
        Target number of graph particles (paper: 2100).
    edge_factor : float
        The reduced mesh's edges end longer than ``edge_factor`` x the initial
        mean edge length (paper: 1.9).
    reducer : {"shortest", "quadric"}
        Mesh reduction: the paper's shortest-edge rule or quadric error.
    graph_method : {"matching", "greedy"}
        Graph reduction: fast matching rounds (default) or the exact greedy rule.
    seed : int
        Seed of the random tie-breaking.
    min_component_voxels : int, optional
        Drop 6-connected foreground pieces smaller than this before building
        (:func:`volume.keep_components`; the largest piece always stays). ``None``
        (default) keeps the mask as given: :func:`volume.load_volume` has already
        applied its threshold. Dropped sizes go to ``build_report["dropped_components"]``.
    progress : callable, optional
        ``progress(stage, fraction, message)`` after each stage.

    Returns
    -------
    DualModel
        Positions in the model frame; ``build_report["stages"]`` holds stage times (s),
        ``build_report["mesh_threshold"]`` the edge length the mesh reduction stopped
        at (``edge_factor`` x the initial mean edge length, metres), and
        ``build_params["min_component_voxels"]`` the size below which pieces were
        dropped by the load or the build (``None``: neither filtered), which a cut
        applies to the pieces it splits off.
    """
    if graph_method not in GRAPH_METHODS:
        raise ValueError(f"graph_method must be one of {GRAPH_METHODS}, got {graph_method!r}")
    if reducer not in REDUCERS:
        raise ValueError(f"reducer must be one of {REDUCERS}, got {reducer!r}")
    if isinstance(particles, bool) or not isinstance(particles, (int, np.integer)) or particles < 1:
        raise ValueError(f"particles must be an integer >= 1, got {particles!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if isinstance(edge_factor, bool) or not isinstance(edge_factor, (int, float, np.integer, np.floating)) \
            or not (np.isfinite(edge_factor) and edge_factor > 0):
        raise ValueError(f"edge_factor must be a finite number > 0, got {edge_factor!r}")
    mask = np.asarray(volume.mask, dtype=bool)
    if mask.ndim != 3:
        raise ValueError(f"the mask must be 3-D, got shape {mask.shape}")
    spacing = np.asarray(volume.spacing, dtype=np.float64)
    if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise ValueError(f"spacing must be three finite values > 0, got {volume.spacing}")
    stages: dict[str, float] = {}
    notify = progress or (lambda stage, fraction, message: None)
    clock = _StageClock(stages, notify)

    with clock("prepare", 0.05):
        dropped: list[int] = []
        if min_component_voxels is not None:
            mask, dropped = keep_components(mask, min_voxels=min_component_voxels)
        foreground = np.flatnonzero(mask)
        if foreground.size == 0:
            raise ValueError(f"{volume.source}: the mask has no foreground voxels")
        i, j, k = np.unravel_index(foreground, mask.shape)  # C order, so i is sorted
        voxels = np.empty((foreground.shape[0], 3), dtype=np.int32)
        voxels[:, 0], voxels[:, 1], voxels[:, 2] = i, j, k
        n_voxels = int(voxels.shape[0])
        if particles > n_voxels:
            raise ValueError(f"{volume.source}: the target of {particles} particles exceeds the "
                             f"{n_voxels} foreground voxels")
        crop = mask[i[0]:i[-1] + 1, j.min():j.max() + 1, k.min():k.max() + 1]
        n_components = int(ndimage.label(crop)[1])  # 6-connected, like the graph's edges
        if particles < n_components:
            raise ValueError(f"{volume.source}: the target of {particles} particles is below the "
                             f"{n_components} connected components (each needs one particle)")
        clock.message = (f"{n_voxels} foreground voxels in {n_components} component(s)"
                         + (f", dropped {len(dropped)} smaller than {min_component_voxels}" if dropped else ""))

    report: dict[str, Any] = {"stages": stages, "source": volume.source, "foreground_voxels": n_voxels,
                              "components": n_components, "dropped_components": dropped,
                              "volume": dict(volume.report)}

    voxel_label = None if volume.label_map is None else volume.label_map[voxels[:, 0], voxels[:, 1], voxels[:, 2]]
    # One structure (a single label chosen) needs no label-aware clustering: the same model, faster.
    several = voxel_label is not None and bool(np.any(voxel_label != voxel_label[0]))
    # Maps g and h do not depend on map f: the surface is made in a second thread while the
    # graph is reduced (their kernels release the interpreter lock), and its stages are
    # reported after the graph's, in the usual order.  Measured on MM-WHS 1002 label 205:
    # 1.00-1.10 s one after the other, 0.62-0.79 s side by side on two cores.
    surface_progress: list[tuple[str, float, str]] = []  # told after the graph's, in order
    surface_clock = _StageClock({}, lambda *call: surface_progress.append(call))
    wall_start = time.perf_counter()
    with ThreadPoolExecutor(1, thread_name_prefix="build-surface") as pool:
        made = pool.submit(_surface_stages, surface_clock, mask, spacing, voxels, reducer, edge_factor, seed)
        with clock("graph", 0.25):
            reduction = graph.reduce_graph(voxels, spacing, particles, method=graph_method, seed=seed,
                                           labels=voxel_label if several else None)
            if several:  # the edges between structures too (reduce_graph kept only those within)
                reduction = particles_and_edges(voxels, reduction.voxel_particle, spacing,
                                                method=graph_method, rounds=reduction.rounds)
            clock.message = f"{n_voxels} voxels -> {reduction.particles.shape[0]} particles"
        mesh0, vertex_voxel, reduced = made.result()
    stages.update(surface_clock.stages)
    for call in surface_progress:
        notify(*call)
    report["graph_and_surface_wall_seconds"] = time.perf_counter() - wall_start
    with clock("weights", 1.0):
        skin = skin_weights(reduction, reduced, vertex_voxel)
        clock.message = f"{skin[1].shape[0]} nonzero weights"

    # the stages' wall time: the graph and the surface stages overlap
    overlap = stages["graph"] + stages["marching_cubes"] + stages["mesh_reduction"] \
        - report["graph_and_surface_wall_seconds"]
    report.update(initial_faces=int(mesh0.faces.shape[0]),
                  total_seconds=float(sum(report["stages"].values()) - max(0.0, overlap)))
    params = {"particles": int(particles), "edge_factor": float(edge_factor), "reducer": reducer,
              "graph_method": graph_method, "seed": int(seed), "labels": list(volume.labels),
              "min_component_voxels": _component_threshold(volume, min_component_voxels)}
    model = assemble(voxels, reduction, reduced, vertex_voxel, skin, spacing=spacing, origin=volume.origin,
                     direction=volume.direction, shape=mask.shape, build_params=params, build_report=report,
                     voxel_label=voxel_label, structures=volume.structures)
    validate(model)
    return model


def _surface_stages(clock: "_StageClock", mask: np.ndarray, spacing: np.ndarray, voxels: np.ndarray,
                    reducer: str, edge_factor: float, seed: int):
    """Marching cubes (map g) and the mesh reduction (map h), timed into ``clock``."""
    with clock("marching_cubes", 0.45):
        mesh0 = surface.extract_surface(mask, spacing)
        vertex_voxel = _voxel_rows(voxels, mesh0.vertex_voxel_ijk, mask.shape)
        clock.message = f"{mesh0.vertices.shape[0]} vertices, {mesh0.faces.shape[0]} triangles"
    with clock("mesh_reduction", 0.8):
        reduced = mesh_reduce.reduce_mesh(mesh0.vertices, mesh0.faces, method=reducer,
                                          edge_factor=edge_factor, seed=seed)
        clock.message = f"{reduced.vertices.shape[0]} vertices, {reduced.faces.shape[0]} triangles"
    return mesh0, vertex_voxel, reduced


def particles_and_edges(voxels: np.ndarray, voxel_particle: np.ndarray, spacing: np.ndarray, *,
                        search: np.ndarray | None = None, known_edges: np.ndarray | None = None,
                        method: str = "matching", rounds: int = 0) -> graph.GraphReduction:
    """The graph stage's result for a given clustering of the voxels.

    What :func:`graph.reduce_graph` makes of its own clusters, for any clusters (a cut
    re-clusters part of a model): particles numbered by their first voxel (C order),
    each at the mean of its voxels' centres, two joined when any of their voxels are
    6-neighbours.  For the clusters of a ``reduce_graph`` result it returns that result.

    Parameters
    ----------
    voxels : (N, 3) int
        Unique voxel indices in C order (as ``DualModel.voxels``).
    voxel_particle : (N,) int
        The cluster of each voxel: labels ``0..P-1``, each used, numbered in any order.
    spacing : (3,) float
        Voxel size along i, j, k, metres.
    search : (M,) int, optional
        Rows of ``voxels`` whose 6-neighbours are looked up for the edges (default: all
        rows).  With fewer rows, ``known_edges`` must hold every pair of clusters that
        two 6-neighbour voxels outside ``search`` join.
    known_edges : (K, 2) int, optional
        Pairs of cluster labels (of ``voxel_particle``) known to be joined.
    method : str
        What made the clusters, recorded in the result.
    rounds : int
        Recorded in the result.

    Returns
    -------
    graph.GraphReduction
        ``particles (P, 3) float64`` local metres (``ijk * spacing``), ``edges (E, 2)
        int32`` unique, lower end first, sorted, ``voxel_particle (N,) int32`` (map f,
        renumbered), ``counts (P,) int64``.

    Raises
    ------
    ValueError
        On malformed input, voxels not unique and in C order, labels that skip a
        number, or search rows or known edges out of range.
    """
    voxels = np.asarray(voxels)
    f = np.asarray(voxel_particle)
    if voxels.ndim != 2 or voxels.shape[1] != 3 or voxels.shape[0] == 0 \
            or not np.issubdtype(voxels.dtype, np.integer):
        raise ValueError(f"voxels must be a non-empty (N, 3) integer array, got {voxels.dtype} {voxels.shape}")
    n = voxels.shape[0]
    if f.shape != (n,) or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"voxel_particle must be an ({n},) integer array, got {f.dtype} {f.shape}")
    if f.min() < 0:
        raise ValueError("voxel_particle has negative labels")
    f = f.astype(np.int64, copy=False)
    p = int(f.max()) + 1
    counts = np.bincount(f, minlength=p)
    if np.any(counts == 0):
        raise ValueError("voxel_particle labels are not contiguous 0..P-1")
    spacing = np.asarray(spacing, dtype=np.float64)
    if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise ValueError(f"spacing must be three finite values > 0, got {spacing!r}")
    lo, hi = voxel_bounds(voxels)
    ext = hi - lo + 1
    strides = np.array([ext[1] * ext[2], ext[2], 1], dtype=np.int64)
    keys = ((voxels[:, 0].astype(np.int64) - lo[0]) * strides[0] + (voxels[:, 1].astype(np.int64) - lo[1]) * strides[1]
            + (voxels[:, 2].astype(np.int64) - lo[2]))
    if np.any(keys[1:] <= keys[:-1]):
        raise ValueError("voxels must be unique and in C order")

    # Number particles by their first voxel (C order), as graph.reduce_graph does.
    first = np.full(p, n, dtype=np.int64)
    np.minimum.at(first, f, np.arange(n))
    order = np.argsort(first, kind="stable")  # new label -> given label
    rank = np.empty(p, dtype=np.int64)
    rank[order] = np.arange(p)
    f = rank[f]
    counts = counts[order]
    particles = np.empty((p, 3), dtype=np.float64)
    for k in range(3):
        # Integer sums are exact in float64 (far below 2**53): the same means as the graph's.
        particles[:, k] = np.bincount(f, weights=voxels[:, k].astype(np.float64), minlength=p) * spacing[k] / counts

    if search is None:
        pairs = [f[graph.voxel_edges(voxels)]]
    else:
        rows = np.asarray(search)
        if rows.ndim != 1 or not np.issubdtype(rows.dtype, np.integer) \
                or (rows.size and (rows.min() < 0 or rows.max() >= n)):
            raise ValueError(f"search must be a 1-D array of rows in [0, {n})")
        pairs = []
        ijk = voxels[rows].astype(np.int64) - lo
        for axis in range(3):
            for sign in (-1, 1):
                nb = ijk[:, axis] + sign
                inside = rows[(nb >= 0) & (nb < ext[axis])]
                key = keys[inside] + sign * strides[axis]
                pos = np.minimum(np.searchsorted(keys, key), n - 1)
                hit = keys[pos] == key
                pairs.append(np.stack([f[inside[hit]], f[pos[hit]]], axis=1))
    if known_edges is not None:
        known = np.asarray(known_edges)
        if known.ndim != 2 or known.shape[1] != 2 or not np.issubdtype(known.dtype, np.integer) \
                or (known.size and (known.min() < 0 or known.max() >= p)):
            raise ValueError(f"known_edges must be a (K, 2) integer array of labels in [0, {p})")
        pairs.append(rank[known])
    pe = np.concatenate(pairs).astype(np.int64)
    pe = pe[pe[:, 0] != pe[:, 1]]
    key = np.unique(np.minimum(pe[:, 0], pe[:, 1]) * p + np.maximum(pe[:, 0], pe[:, 1]))
    edges = np.stack([key // p, key % p], axis=1).astype(np.int32)
    return graph.GraphReduction(particles=particles, edges=edges, voxel_particle=f.astype(np.int32),
                                counts=counts.astype(np.int64), method=method, rounds=int(rounds))


def skin_weights(reduction: graph.GraphReduction, mesh: mesh_reduce.MeshReduction,
                     vertex_voxel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The weights stage: :func:`weights.skinning_weights` through maps h, g and f.

    Parameters
    ----------
    reduction : graph.GraphReduction
        The graph; ``voxel_particle`` is map f.
    mesh : mesh_reduce.MeshReduction
        The reduced surface; ``vertex_map`` is the inverse of map h.
    vertex_voxel : (V0,) int
        Map g: the voxel row each initial vertex faces.

    Returns
    -------
    indptr : (V + 1,) int64
    indices : (nnz,) int32
    data : (nnz,) float64
        CSR weights, V rows (reduced vertices), P columns (particles); rows sum to 1.
    """
    return weights.skinning_weights(mesh.vertex_map, reduction.voxel_particle[vertex_voxel],
                                    mesh.vertices.shape[0], reduction.particles.shape[0])


def assemble(voxels: np.ndarray, reduction: graph.GraphReduction, mesh: mesh_reduce.MeshReduction,
             vertex_voxel: np.ndarray, skin: tuple[np.ndarray, np.ndarray, np.ndarray], *,
             spacing: np.ndarray, origin: np.ndarray, direction: np.ndarray, shape,
             build_params: dict[str, Any], build_report: dict[str, Any],
             cut_history: list | None = None, voxel_label: np.ndarray | None = None,
             structures: list | None = None) -> DualModel:
    """The dual model of the stages' results, mapped into the model frame.

    Parameters
    ----------
    voxels : (N, 3) int
        Foreground voxel indices in C order.
    reduction : graph.GraphReduction
        Particles in local metres (``ijk * spacing``), edges and map f over ``voxels``.
    mesh : mesh_reduce.MeshReduction
        Reduced surface in local metres, counter-clockwise seen from outside there;
        ``vertex_map`` (the inverse of h) and ``report["threshold"]`` (the edge length
        the reduction stopped at, metres).
    vertex_voxel : (V0,) int
        Map g: the row of ``voxels`` each initial vertex faces.
    skin : (indptr, indices, data)
        Skinning weights, :func:`skin_weights`.
    spacing : (3,) float
        Voxel size, metres.
    origin : (3,) float
        Model-frame position of voxel (0, 0, 0), metres.
    direction : (3, 3) float
        Columns are the model-frame directions of the i, j, k axes.
    shape : (3,) int
        Shape of the voxel array the indices refer to.
    build_params, build_report : dict
        How the model was built and what the build found; the report gets the counts
        (``particles``, ``edges``, ``vertices``, ``faces``, ``initial_vertices``,
        ``foreground_voxels``) and ``mesh_threshold``.
    cut_history : list, optional
        The cuts applied since the initial build.
    voxel_label : (N,) int, optional
        The structure label of each voxel: the model then carries labels (format 2), each
        particle and reduced vertex taking the majority label of its voxels
        (:func:`labels.model_labels`).
    structures : list of dict, optional
        Name and colour of each label; labels it does not name get a default palette entry.

    Returns
    -------
    DualModel
        Not yet validated (:func:`msgs_py.model_file.validate`).
    """
    direction = np.asarray(direction, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    faces = mesh.faces
    if np.linalg.det(direction) < 0:  # a mirroring frame turns outward winding inward
        faces = faces[:, ::-1]
    h_indptr, h_indices = mesh_reduce.map_to_csr(mesh.vertex_map, mesh.vertices.shape[0])
    report = dict(build_report)
    report.update(particles=int(reduction.particles.shape[0]), edges=int(reduction.edges.shape[0]),
                  vertices=int(mesh.vertices.shape[0]), faces=int(faces.shape[0]),
                  initial_vertices=int(mesh.vertex_map.shape[0]), foreground_voxels=int(voxels.shape[0]),
                  mesh_threshold=float(mesh.report["threshold"]))
    w_indptr, w_indices, w_data = skin
    label_arrays: dict[str, Any] = {}
    if voxel_label is not None:
        voxel_label = np.asarray(voxel_label, dtype=np.int32)
        particle_label, vertex_label = labels.model_labels(voxel_label, reduction.voxel_particle,
                                                           reduction.particles.shape[0], vertex_voxel,
                                                           h_indptr, h_indices)
        named = {entry["label"]: entry for entry in (structures or [])}
        used = sorted(set(np.unique(particle_label).tolist()) | set(np.unique(vertex_label).tolist()))
        palette = {entry["label"]: entry for entry in labels.default_structures(used)}
        label_arrays = dict(voxel_label=voxel_label, particle_label=particle_label, vertex_label=vertex_label,
                            structures=[named.get(value, palette[value]) for value in used])
    return DualModel(
        particles=origin + reduction.particles @ direction.T, edges=reduction.edges,
        vertices=origin + mesh.vertices @ direction.T, faces=np.ascontiguousarray(faces),
        weights_indptr=w_indptr, weights_indices=w_indices, weights_data=w_data, voxels=voxels,
        voxel_particle=reduction.voxel_particle, vertex_voxel=vertex_voxel, reduced_vertex_indptr=h_indptr,
        reduced_vertex_indices=h_indices, spacing=np.asarray(spacing, dtype=np.float64), origin=origin,
        direction=direction, shape=np.asarray(shape, dtype=np.int64), build_params=build_params,
        build_report=report, cut_history=list(cut_history or []), **label_arrays)


def voxel_bounds(voxels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest and the largest index along each axis of a voxel set.

    Parameters
    ----------
    voxels : (N, 3) int
        Voxel indices, N >= 1.

    Returns
    -------
    lo, hi : (3,) int64
        Inclusive bounds: every voxel lies in ``[lo, hi]``.
    """
    voxels = np.asarray(voxels)
    if voxels.ndim != 2 or voxels.shape[1] != 3 or voxels.shape[0] == 0 \
            or not np.issubdtype(voxels.dtype, np.integer):
        raise ValueError(f"voxels must be a non-empty (N, 3) integer array, got {voxels.dtype} {voxels.shape}")
    # Column by column: numpy reduces a C-ordered (N, 3) array along axis 0 some 20x slower
    # (60 ms against 3 ms for a million voxels, measured here).
    lo = np.array([voxels[:, k].min() for k in range(3)], dtype=np.int64)
    hi = np.array([voxels[:, k].max() for k in range(3)], dtype=np.int64)
    return lo, hi


def _component_threshold(volume: Volume, min_component_voxels: int | None) -> int | None:
    """The size below which pieces were dropped on the way to this model, or ``None``.

    The larger of the loader's threshold (``volume.report["components"]["min_voxels"]``,
    the number ``load_volume`` applied, default rule included) and the build's own
    ``min_component_voxels``: a piece smaller than either is not in the model, so a
    cut drops the pieces it splits off by the same rule.  ``None`` when neither
    filtered (a mask built in memory, the phantom): the cut then applies the default
    rule of :func:`volume.keep_components`.
    """
    found = []
    components = volume.report.get("components") if isinstance(volume.report, dict) else None
    loaded = components.get("min_voxels") if isinstance(components, dict) else None
    if isinstance(loaded, (int, np.integer)) and not isinstance(loaded, bool):
        found.append(int(loaded))
    if min_component_voxels is not None:
        found.append(int(min_component_voxels))
    return max(found) if found else None


def _voxel_rows(voxels: np.ndarray, ijk: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Rows of ``voxels`` (C-ordered) holding the voxel indices ``ijk`` (map g to rows)."""
    linear = np.ravel_multi_index(voxels.T, shape)
    wanted = np.ravel_multi_index(np.asarray(ijk, dtype=np.int64).T, shape)
    rows = np.searchsorted(linear, wanted)
    rows = np.minimum(rows, linear.shape[0] - 1)
    if not np.array_equal(linear[rows], wanted):
        raise ValueError("marching cubes produced a vertex whose facing voxel is not foreground")
    return rows.astype(np.int32)


class _StageClock:
    """Times named stages into ``stages`` and reports each to ``notify``."""

    def __init__(self, stages: dict[str, float], notify: Progress) -> None:
        self.stages, self.notify, self.message = stages, notify, ""
        self._stage, self._fraction, self._start = "", 0.0, 0.0

    def __call__(self, stage: str, fraction: float) -> "_StageClock":
        self._stage, self._fraction, self.message = stage, fraction, ""
        return self

    def __enter__(self) -> "_StageClock":
        self._start = time.perf_counter()
        return self

    def __exit__(self, kind, error, trace) -> None:
        if kind is None:
            elapsed = time.perf_counter() - self._start
            self.stages[self._stage] = elapsed
            self.notify(self._stage, self._fraction, f"{self.message} ({elapsed:.2f} s)")
