"""``palpate palpate``: a stiffness map of a wall, written as a table and shown on its surface.

    palpate palpate phantom --inclusion-mm 3.5 [--radius 3 --depth 1 --pitch 3 --half-width 6] -o map.csv [--rrd map.rrd]
    palpate palpate MODEL.npz --centre X,Y,Z --direction DX,DY,DZ --hold-axes 1,2 -o map.csv

``phantom`` builds the heart phantom (``--phantom-scale``, default 2: at 1 the inclusion is
four slices tall), cuts the left ventricle's free wall out of it around the wall's centre
at the equator (:func:`wall_piece`: a box ``--piece-half-width`` across the wall, the whole
wall thick), builds its dual model and holds it where the box cut it (pins on the cut faces).
The raster (:func:`dual_model_sim.palpation.surface_raster`) is centred on the wall's centre
(``--offset`` moves it) unless ``--centre`` is given.  With ``--inclusion-mm`` the lump is
``--inclusion-factor`` (10) times myocardium's modulus (``materials``: label 7).

A model file is pressed as it is: give the raster's centre and direction (mm, model frame)
and what holds it (``--hold-axes``: the voxel grid's first and last slices along those axes are
pinned, for a model of a piece cut out of a volume).

Writes the table (CSV: :data:`dual_model_sim.palpation.CSV_COLUMNS`), prints the peak, the
median and the contrast, and with ``--rrd`` / ``--spawn`` logs the map to Rerun: the surface
coloured by stiffness (each vertex the Gaussian-weighted mean of the presses within 1.5
pitches; grey beyond) and the pressed points.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dual_model_builder.phantom import INCLUSION_LABEL, STRUCTURES, make_phantom
from dual_model_builder.pipeline import build_dual_model
from dual_model_builder.volume import Volume
from dual_model_sim import palpation
from dual_model_sim.params import MYOCARDIUM_YOUNGS_MODULUS, SolverParams
from msgs_py import model_file
from msgs_py.model_file import DualModel

from .options import add_labels_option

__all__ = ["WallPiece", "main", "phantom_wall", "wall_piece", "log_map", "map_colours"]

LV_MYOCARDIUM_LABEL = 1
#: Phantom defaults: the grid of the paper's Case A (0.4 x 0.4 x 1 mm), a piece 40 mm across.
PHANTOM_SCALE = 2.0
PIECE_HALF_WIDTH_M = 20e-3
#: The piece reaches this far outside the wall's surface and this far in (the whole wall: 8.8 mm
#: thick, and at 20 mm to the side the LV's 30 mm radius bends it 8 mm further in).
PIECE_OUTSIDE_M = 2e-3
PIECE_INSIDE_M = 26e-3
#: Colour of vertices no press reaches, and the map's colour ramp (low -> high stiffness).
UNMAPPED_RGB = (150, 150, 150)
RAMP_RGB = np.array([[48, 18, 59], [70, 134, 251], [27, 229, 181], [164, 252, 60], [251, 185, 56],
                     [202, 42, 4]], dtype=np.float64)  # turbo-like


@dataclass(frozen=True)
class WallPiece:
    """A piece of wall cut out of a volume (:func:`wall_piece`).

    Attributes
    ----------
    volume : Volume
        Its voxels, labels kept, the box's frame (origin at its first voxel).
    cut_axes : tuple of int
        The grid axes whose box faces cut the wall (hold them: :func:`boundary_particles`).
    point : (3,) float64
        The wall's surface point the piece is centred on, metres.
    inward : (3,) float64
        Unit, into the wall there.
    inclusion : dict or None
        The phantom's ``report["inclusion"]`` (metres: ``centre_m``, ``surface_m`` the
        point of the surface above it, ...), None for a wall without one.
    """

    volume: Volume
    cut_axes: tuple
    point: np.ndarray
    inward: np.ndarray
    inclusion: dict | None = None


def wall_piece(volume: Volume, point, outward, *, half_width: float = PIECE_HALF_WIDTH_M,
               outside: float = PIECE_OUTSIDE_M, inside: float = PIECE_INSIDE_M,
               labels: Sequence[int] | None = None) -> WallPiece:
    """The piece of wall under ``point``: a box of the voxels, the piece connected to the wall there.

    Parameters
    ----------
    volume : Volume
        Identity ``direction`` (the box is in the grid's axes).
    point : (3,) float
        A point of the wall's outer surface, metres.
    outward : (3,) float
        The wall's outward normal there, within 45 degrees of a grid axis (the box's depth axis).
    half_width : float
        Half the box's side along the two other axes, metres.
    outside, inside : float
        How far the box reaches outside the surface and into the wall, metres.
    labels : sequence of int, optional
        Keep only the voxels of these structures (``volume.label_map``); default all.
    """
    if not np.allclose(volume.direction, np.eye(3)):
        raise ValueError("wall_piece needs a volume in its grid's axes (identity direction)")
    point = np.asarray(point, dtype=np.float64)
    outward = np.asarray(outward, dtype=np.float64)
    outward = outward / np.linalg.norm(outward)
    axis = int(np.argmax(np.abs(outward)))
    if abs(outward[axis]) < np.sqrt(0.5):
        raise ValueError(f"the outward normal {outward.tolist()} is not within 45 degrees of a grid axis")
    for name, value in (("half_width", half_width), ("outside", outside), ("inside", inside)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    ijk = np.round((point - volume.origin) / volume.spacing).astype(int)
    half = np.ceil(half_width / volume.spacing).astype(int)
    lo, hi = ijk - half, ijk + half + 1
    sign = 1 if outward[axis] > 0 else -1
    reach_out = int(np.ceil(outside / volume.spacing[axis]))
    reach_in = int(np.ceil(inside / volume.spacing[axis]))
    lo[axis], hi[axis] = (ijk[axis] - reach_in, ijk[axis] + reach_out + 1) if sign > 0 else \
        (ijk[axis] - reach_out, ijk[axis] + reach_in + 1)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, volume.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    mask = volume.mask[box].copy()
    keep = labels
    labels = (volume.label_map[box] if volume.label_map is not None else mask.astype(np.int32)).copy()
    if keep is not None:
        mask &= np.isin(labels, np.asarray(list(keep)))
    seed = ijk - lo - np.round(outward * 1.5e-3 / volume.spacing).astype(int)  # 1.5 mm inside the wall
    if not mask[tuple(seed)]:
        raise ValueError(f"no wall 1.5 mm under the point {point.tolist()}")
    mask = _component(mask, tuple(seed))
    labels[~mask] = 0
    used = set(np.unique(labels[mask]).tolist())
    structures = [s for s in (volume.structures or STRUCTURES) if s["label"] in used]
    piece = Volume(mask=mask, spacing=volume.spacing, origin=volume.origin + lo * volume.spacing,
                   direction=np.eye(3), source=f"{volume.source}: wall piece at {np.round(point * 1e3, 2).tolist()} mm",
                   labels=(1,), label_map=labels.astype(np.int32), structures=structures)
    cut = tuple(a for a in range(3) if a != axis)
    return WallPiece(volume=piece, cut_axes=cut, point=point, inward=-outward)


def _component(mask: np.ndarray, seed: tuple) -> np.ndarray:
    """The 6-connected piece of ``mask`` holding voxel ``seed`` (grown one voxel a round)."""
    region = np.zeros_like(mask)
    region[seed] = True
    while True:
        grown = region.copy()
        for axis in range(3):
            lead = [slice(None)] * 3
            trail = [slice(None)] * 3
            lead[axis], trail[axis] = slice(1, None), slice(None, -1)
            grown[tuple(lead)] |= region[tuple(trail)]
            grown[tuple(trail)] |= region[tuple(lead)]
        grown &= mask
        if np.array_equal(grown, region):
            return region
        region = grown


def phantom_wall(*, inclusion_mm: float = 0.0, scale: float = PHANTOM_SCALE,
                 half_width: float = PIECE_HALF_WIDTH_M) -> WallPiece:
    """The phantom's left-ventricle free wall around its centre at the equator (:func:`wall_piece`).

    The centre is where the ray from the LV's centre along -x (away from the right ventricle)
    leaves the wall: the point above the inclusion when there is one (its
    ``report["inclusion"]["surface_m"]``, to the voxel).  Only the LV myocardium and the
    inclusion are kept (the atrium and the aorta touch the box's top).
    """
    volume = make_phantom(scale=scale, inclusion_mm=inclusion_mm)
    centre = np.array(volume.report["landmarks_ijk"]["left_ventricle"])
    row = volume.mask[:centre[0] + 1, centre[1], centre[2]]
    outer = int(np.flatnonzero(row)[0])  # the first wall voxel from -x
    point = volume.origin + (np.array([outer, centre[1], centre[2]]) - [0.5, 0.0, 0.0]) * volume.spacing
    piece = wall_piece(volume, point, [-1.0, 0.0, 0.0], half_width=half_width,
                       labels=(LV_MYOCARDIUM_LABEL, INCLUSION_LABEL))
    return dataclasses.replace(piece, inclusion=volume.report.get("inclusion"))


# ---------------------------------------------------------------------- the map on the surface


def map_colours(values: np.ndarray) -> np.ndarray:
    """(V, 3) uint8: ``values`` (NaN: unmapped, grey) on a ramp from their minimum to their maximum."""
    values = np.asarray(values, dtype=np.float64)
    out = np.tile(np.array(UNMAPPED_RGB, dtype=np.uint8), (len(values), 1))
    known = np.isfinite(values)
    if not known.any():
        return out
    low, high = float(values[known].min()), float(values[known].max())
    t = (values[known] - low) / (high - low) if high > low else np.full(int(known.sum()), 0.5)
    position = t * (len(RAMP_RGB) - 1)
    below = np.minimum(position.astype(int), len(RAMP_RGB) - 2)
    share = (position - below)[:, None]
    out[known] = np.rint((1 - share) * RAMP_RGB[below] + share * RAMP_RGB[below + 1]).astype(np.uint8)
    return out


def log_map(recording, model: DualModel, result: palpation.StiffnessMap, *, pitch: float) -> None:
    """Log ``result`` to the Rerun ``recording``: ``map/surface`` (Mesh3D coloured by stiffness),
    ``map/presses`` (Points3D, labelled N/m), ``map/summary`` (TextDocument); all static."""
    import rerun as rr

    vertices = np.asarray(model.vertices, dtype=np.float32)
    values = palpation.vertex_values(vertices, result.points, result.stiffness, reach=1.5 * pitch)
    faces = np.ascontiguousarray(model.faces, dtype=np.uint32)
    recording.log("map/surface", rr.Mesh3D(vertex_positions=vertices, triangle_indices=faces,
                                           vertex_colors=map_colours(values)), static=True)
    recording.log("map/presses", rr.Points3D(result.points.astype(np.float32), colors=map_colours(result.stiffness),
                                             radii=rr.Radius.ui_points(6.0),
                                             labels=[f"{k:.1f} N/m" for k in result.stiffness]), static=True)
    recording.log("map/summary", rr.TextDocument(summary(result), media_type="text/markdown"), static=True)


def summary(result: palpation.StiffnessMap) -> str:
    peak = result.peak
    p = result.points[peak] * 1e3
    unsettled = int((~result.settled).sum())
    return (f"{len(result)} presses, probe radius {result.radius * 1e3:g} mm, depth {result.depth * 1e3:g} mm: "
            f"peak {result.stiffness[peak]:.2f} N/m at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) mm, "
            f"median {result.median:.2f} N/m, contrast {result.contrast:.3f}, "
            f"range {result.stiffness.min():.2f}-{result.stiffness.max():.2f} N/m; {result.seconds:.1f} s"
            + (f"; {unsettled} presses did not settle" if unsettled else ""))


# ---------------------------------------------------------------------- the verb


def _vector(text: str) -> np.ndarray:
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
    return np.array(values)


def _axes(text: str) -> tuple[int, ...]:
    try:
        axes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected grid axes (0, 1, 2) separated by commas, got {text!r}") from None
    if not axes or any(a not in (0, 1, 2) for a in axes):
        raise argparse.ArgumentTypeError(f"grid axes must be among 0, 1, 2, got {text!r}")
    return axes


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="palpate palpate", description=__doc__.split("\n\n")[0])
    p.add_argument("input", help="MODEL.npz, or 'phantom' (the phantom's LV free wall)")
    p.add_argument("-o", "--output", required=True, help="the table to write (CSV)")
    p.add_argument("--rrd", default=None, help="also save the map as a Rerun recording")
    p.add_argument("--spawn", action="store_true", help="also show the map in the Rerun viewer")
    p.add_argument("--radius", type=float, default=3.0, help="probe sphere radius, mm (default 3)")
    p.add_argument("--depth", type=float, default=2.0, help="press depth from first touch, mm (default 2)")
    p.add_argument("--pitch", type=float, default=3.0, help="raster pitch, mm (default 3)")
    p.add_argument("--half-width", type=float, default=6.0, help="raster half width, mm (default 6: 5 x 5 presses)")
    p.add_argument("--centre", type=_vector, default=None, help="raster centre X,Y,Z, mm, model frame")
    p.add_argument("--direction", type=_vector, default=None, help="press direction DX,DY,DZ, into the tissue")
    p.add_argument("--offset", type=_vector, default=None,
                   help="phantom: move the raster's centre U,V mm along the wall (its y and z)")
    add_labels_option(p, help="press only the surface of these structures")
    p.add_argument("--hold-axes", type=_axes, default=None,
                   help="model file: pin the particles on the voxel grid's first and last slices along "
                        "these axes, e.g. 1,2 (a piece cut out of a volume); phantom: its cut faces")
    p.add_argument("--youngs-modulus", type=float, default=None, help="kPa (default the solver's, 18)")
    p.add_argument("--inclusion-mm", type=float, default=0.0, help="phantom: a stiff inclusion of this radius")
    p.add_argument("--inclusion-factor", type=float, default=10.0,
                   help="the inclusion's modulus over the myocardium's (default 10)")
    p.add_argument("--phantom-scale", type=float, default=PHANTOM_SCALE, help="phantom grid scale (default 2)")
    p.add_argument("--piece-half-width", type=float, default=PIECE_HALF_WIDTH_M * 1e3,
                   help="phantom: half the side of the wall piece, mm (default 20)")
    p.add_argument("--particles", type=int, default=5000, help="phantom: particles of its model (default 5000)")
    p.add_argument("--edge-factor", type=float, default=1.0,
                   help="phantom: the mesh's edge factor (default 1.0: ~1 mm edges, finer than the probe)")
    p.add_argument("--save-model", default=None, help="phantom: also save the wall piece's dual model")
    return p


def main(argv: Sequence[str]) -> int:
    args = parser().parse_args(list(argv))
    try:
        return run(args)
    except (ValueError, RuntimeError) as error:
        print(f"palpate palpate: error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        print(f"palpate palpate: error: {error.strerror or error}: {error.filename or ''}", file=sys.stderr)
        return 1


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    modulus = MYOCARDIUM_YOUNGS_MODULUS if args.youngs_modulus is None else args.youngs_modulus * 1e3
    table: dict[str, float] = {}
    if args.input == "phantom":
        wall = phantom_wall(inclusion_mm=args.inclusion_mm, scale=args.phantom_scale,
                            half_width=args.piece_half_width * 1e-3)
        model = build_dual_model(wall.volume, particles=args.particles, edge_factor=args.edge_factor, seed=0)
        if args.save_model:
            model_file.save(model, args.save_model)
        hold = wall.cut_axes if args.hold_axes is None else args.hold_axes
        centre = wall.point if args.centre is None else _point_mm(args.centre, "--centre")
        if args.offset is not None:
            if args.offset.shape != (2,):
                raise ValueError(f"--offset takes two numbers (mm along the wall), got {args.offset.tolist()}")
            centre = centre + args.offset[0] * 1e-3 * np.eye(3)[1] + args.offset[1] * 1e-3 * np.eye(3)[2]
        direction = wall.inward if args.direction is None else _direction(args.direction)
        if args.inclusion_mm > 0:
            table[f"label_{INCLUSION_LABEL}"] = args.inclusion_factor * modulus
    else:
        model = model_file.load(args.input)
        if args.centre is None or args.direction is None:
            raise ValueError("a model file needs --centre X,Y,Z (mm) and --direction DX,DY,DZ")
        if args.hold_axes is None:
            raise ValueError("a model file needs --hold-axes: without pins the probe pushes the whole model away")
        centre, direction, hold = _point_mm(args.centre, "--centre"), _direction(args.direction), args.hold_axes
    params = SolverParams(youngs_modulus=modulus, damping=palpation.PRESS_DAMPING, materials=table)
    points = palpation.surface_raster(model, centre, direction, half_width=args.half_width * 1e-3,
                                      pitch=args.pitch * 1e-3, labels=args.labels)
    prepared = time.perf_counter() - started

    def progress(i: int, n: int, press: palpation.Press) -> None:
        print(f"press {i + 1}/{n}: {press.stiffness:.2f} N/m ({press.frames} frames"
              + ("" if press.settled else ", not settled") + ")", file=sys.stderr, flush=True)

    result = palpation.stiffness_map(model, points, radius=args.radius * 1e-3, depth=args.depth * 1e-3,
                                     params=params, pins=palpation.boundary_particles(model, hold),
                                     progress=progress)
    result.write_csv(args.output)
    if args.rrd or args.spawn:
        _log(model, result, pitch=args.pitch * 1e-3, rrd=args.rrd, spawn=args.spawn)
    print(f"{args.output}: {summary(result)} (model and raster {prepared:.1f} s)")
    print(json.dumps({"presses": len(result), "peak_n_per_m": float(result.stiffness[result.peak]),
                      "peak_mm": (result.points[result.peak] * 1e3).round(3).tolist(),
                      "median_n_per_m": result.median, "contrast": result.contrast,
                      "seconds": round(result.seconds, 2)}))
    return 0


def _point_mm(value: np.ndarray, name: str) -> np.ndarray:
    if value.shape != (3,):
        raise ValueError(f"{name} takes three numbers (mm), got {value.tolist()}")
    return value * 1e-3


def _direction(value: np.ndarray) -> np.ndarray:
    if value.shape != (3,) or not np.linalg.norm(value) > 0:
        raise ValueError(f"--direction takes three numbers, not all zero, got {value.tolist()}")
    return value / np.linalg.norm(value)


def _log(model: DualModel, result: palpation.StiffnessMap, *, pitch: float, rrd: str | None, spawn: bool) -> None:
    import uuid

    import rerun as rr

    from touch_bridge.rerun_view import rerun_executable

    recording = rr.RecordingStream("palpate-palpation", recording_id=uuid.uuid4())
    sinks = []
    if rrd:
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(rrd)))
    if spawn:
        port = 9876
        rr.spawn(port=port, connect=False, executable_path=rerun_executable(), hide_welcome_screen=True)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
    recording.set_sinks(*sinks)
    log_map(recording, model, result, pitch=pitch)
    recording.flush(timeout_sec=5.0)
    recording.disconnect()
