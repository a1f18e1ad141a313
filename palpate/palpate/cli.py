"""``palpate``: build, inspect, export and cut dual models; start the node set.

    palpate build INPUT -o MODEL.npz [--labels 205] [--particles 2100] ...
    palpate build phantom -o MODEL.npz [--phantom-scale 1.0]
    palpate info MODEL.npz | RECORDING.mcap | BAG_FOLDER
    palpate export MODEL.npz -o SURFACE.stl|.ply|.glb|.obj
    palpate cut MODEL.npz --stroke STROKE.json -o CUT.npz
    palpate up [--input FILE --labels ...]
    palpate demo [--input FILE --labels ...] [--save demo.rrd] [--device]
    palpate record OUT.mcap [--duration S]
    palpate replay IN.mcap [--from SECONDS | --from-step N] [--rrd OUT.rrd | --publish]
    palpate device [--ros-args ...]
    palpate palpate MODEL.npz|phantom [--inclusion-mm 3.5] -o MAP.csv [--rrd MAP.rrd]
    palpate warm
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from .options import add_labels_option

PHANTOM = "phantom"

# Each verb imports what it needs when it runs (the imports inside the functions below):
# `palpate info` should not wait for numba, scikit-image and rclpy to load, and
# `palpate build` should not load rclpy.


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # These verbs own their options; hand them the rest of the line untouched.
    if argv and argv[0] in ("up", "demo", "record", "replay", "device", "palpate"):
        return _run_nodes(argv[0], argv[1:])
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "handler"):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except ValueError as error:
        print(f"palpate {args.command}: error: {error}", file=sys.stderr)
        return 1
    except OSError as error:  # e.g. an output folder that is not writable
        print(f"palpate {args.command}: error: {error.strerror or error}: {error.filename or ''}",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"palpate {args.command}: interrupted", file=sys.stderr)
        return 130


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="palpate", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    build = commands.add_parser("build", help="build a dual model from a segmented volume")
    build.add_argument("input", help=f"NIfTI/NRRD/MHA/MHD/NPY/NPZ file, DICOM folder, or '{PHANTOM}'")
    build.add_argument("-o", "--output", required=True, help="the dual-model .npz to write")
    add_labels_option(build, help="foreground label values (a binary mask needs none)")
    build.add_argument("--particles", type=int, default=2100, help="target particle count (default 2100)")
    build.add_argument("--edge-factor", type=float, default=1.9,
                       help="reduced edges end longer than this x the initial mean edge (default 1.9)")
    build.add_argument("--reducer", choices=("shortest", "quadric"), default="shortest",
                       help="mesh reduction: the paper's shortest-edge rule or quadric error")
    build.add_argument("--graph-method", choices=("matching", "greedy"), default="matching",
                       help="graph reduction: matching rounds (fast, default) or the exact greedy rule")
    build.add_argument("--seed", type=int, default=0, help="seed of the random tie-breaking")
    build.add_argument("--spacing", type=_float_list, default=None,
                       help="voxel size in mm for .npy/.npz input, e.g. 0.5,0.5,1.0")
    build.add_argument("--min-component", type=int, default=None,
                       help="drop connected components smaller than this many voxels "
                            "(default: max(64, 0.1%% of the largest component))")
    build.add_argument("--max-voxels", type=int, default=None,
                       help="refuse input volumes with more voxels than this")
    build.add_argument("--phantom-scale", type=float, default=1.0,
                       help=f"size of the '{PHANTOM}' input: 1.0 = 256x256x70 voxels (~130 k foreground), "
                            f"2.0 = the paper's 512x512x139 (~970 k)")
    build.add_argument("--export", action="append", default=[], metavar="SURFACE",
                       help="also write the reduced surface (.stl/.ply/.glb/.obj); repeatable")
    build.set_defaults(handler=_build)

    info = commands.add_parser("info", help="describe a dual-model file (.npz) or a recording (.mcap)")
    info.add_argument("model", help="MODEL.npz, RECORDING.mcap or a rosbag2 bag folder")
    info.add_argument("--json", action="store_true", help="print machine-readable JSON")
    info.set_defaults(handler=_info)

    export = commands.add_parser("export", help="write the reduced surface for mesh tools")
    export.add_argument("model")
    export.add_argument("-o", "--output", required=True, help=".stl, .ply, .glb or .obj")
    export.set_defaults(handler=_export)

    cut = commands.add_parser("cut", help="cut a dual model along a stroke and rebuild it")
    cut.add_argument("model")
    cut.add_argument("--stroke", required=True, help="JSON: {\"points\": [[x,y,z],...], \"directions\": ...}")
    cut.add_argument("-o", "--output", required=True)
    cut.add_argument("--radius-mm", type=float, default=None, help="brush radius in millimetres")
    cut.set_defaults(handler=_cut)

    warm = commands.add_parser("warm", help="compile every numba kernel ahead (`make setup` runs it)")
    warm.add_argument("--phantom-scale", type=float, default=1.0,
                      help="size of the phantom the kernels are driven with (default 1.0, the demo's)")
    warm.set_defaults(handler=_warm)

    commands.add_parser("up", help="start the node set (builder, sim, bridge) as processes")
    commands.add_parser("demo", help="run the demo: build, simulate, play a scripted pull/pin/cut")
    commands.add_parser("record", help="record the node set's topics as a ROS 2 MCAP file")
    commands.add_parser("replay", help="re-simulate a recording and compare every pose frame")
    commands.add_parser("device", help="a simulated haptic device: scripted press, grab and pin at 1 kHz")
    commands.add_parser("palpate", help="a stiffness map: a raster of probe presses, as a table and in Rerun")
    return parser


def _float_list(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers, got {text!r}")
    return values


class _StageLog:
    """Prints each stage's time and counts (stderr); on a terminal with a progress bar."""

    def __init__(self, stream=None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.live = self.stream.isatty()

    def __call__(self, stage: str, fraction: float, message: str) -> None:
        prefix = f"[{'#' * round(20 * fraction):<20}] {round(100 * fraction):3d}% " if self.live else "  "
        self.stream.write(f"{prefix}{stage:<15} {message}\n")
        self.stream.flush()


def _build(args: argparse.Namespace) -> int:
    from .warm import compile_notices

    with compile_notices(sys.stderr):
        return _build_model(args)


def _build_model(args: argparse.Namespace) -> int:
    import numpy as np

    from dual_model_builder import phantom, pipeline, volume
    from msgs_py import model_file

    log = _StageLog()
    start = time.perf_counter()
    if args.input == PHANTOM:
        vol = phantom.make_phantom(scale=args.phantom_scale, seed=args.seed)
    else:
        options = {}
        if args.min_component is not None:
            options["min_component_voxels"] = args.min_component
        if args.max_voxels is not None:
            options["max_voxels"] = args.max_voxels
        vol = volume.load_volume(args.input, labels=args.labels, spacing=args.spacing, **options)
    load_seconds = time.perf_counter() - start
    dropped = vol.report.get("components", {}).get("dropped_sizes", [])
    log("load", 0.05, f"{'x'.join(map(str, vol.mask.shape))} voxels of "
                      f"{'x'.join(f'{s * 1e3:.4g}' for s in vol.spacing)} mm, labels {list(vol.labels)}, "
                      f"{int(np.count_nonzero(vol.mask))} foreground"
                      + (f", dropped {len(dropped)} components smaller than "
                         f"{vol.report['components']['min_voxels']} voxels ({sum(dropped)} voxels)"
                         if dropped else "")
                      + f" ({load_seconds:.2f} s)")
    model = pipeline.build_dual_model(vol, particles=args.particles, edge_factor=args.edge_factor,
                                      reducer=args.reducer, graph_method=args.graph_method,
                                      seed=args.seed, progress=log)
    start = time.perf_counter()
    output = Path(args.output)
    if not output.parent.is_dir():
        raise ValueError(f"cannot write {output}: folder {output.parent} does not exist")
    model_file.save(model, output)
    for target in args.export:
        export_surface(model, target)
    log("write", 1.0, f"{args.output}" + "".join(f", {t}" for t in args.export)
        + f" ({time.perf_counter() - start:.2f} s)")
    total = load_seconds + model.build_report["total_seconds"] + (time.perf_counter() - start)
    print(f"built {args.output}: {model.n_particles} particles, {model.edges.shape[0]} edges, "
          f"{model.n_vertices} vertices, {model.faces.shape[0]} triangles, version {model.version:08x}, "
          f"{total:.2f} s")
    return 0


def _warm(args: argparse.Namespace) -> int:
    from .warm import warm

    start = time.perf_counter()
    report = warm(phantom_scale=args.phantom_scale, progress=lambda line: print(f"  {line}", flush=True))
    print(f"warm: {len(report.compiled)} kernels compiled ({report.compile_seconds:.1f} s), the rest "
          f"loaded from the cache; {time.perf_counter() - start:.1f} s in all")
    if report.unreached:
        print(f"palpate warm: warning: {len(report.unreached)} kernels not reached, they will compile on "
              f"first use: {', '.join(report.unreached)}", file=sys.stderr)
    return 0


def describe(model) -> dict:
    """A JSON-compatible summary of a model (what ``palpate info`` prints)."""
    extent = model.particles.max(axis=0) - model.particles.min(axis=0)
    return {"version": f"{model.version:08x}", "particles": model.n_particles,
            "edges": int(model.edges.shape[0]), "vertices": model.n_vertices,
            "faces": int(model.faces.shape[0]), "voxels": int(model.voxels.shape[0]),
            "initial_vertices": int(model.vertex_voxel.shape[0]),
            "volume_shape": model.shape.tolist(), "spacing_mm": (model.spacing * 1e3).tolist(),
            "extent_mm": (extent * 1e3).round(3).tolist(), "cuts": len(model.cut_history),
            "source": model.build_report.get("source", ""),
            "dropped_components": _dropped(model.build_report),
            "build_params": model.build_params,
            "stages_s": _ordered_stages(model.build_report.get("stages", {}))}


def _dropped(report: dict) -> list[int]:
    """Sizes of the components dropped on load and in the pipeline."""
    on_load = report.get("volume", {}).get("components", {}).get("dropped_sizes", [])
    return sorted([int(n) for n in on_load] + [int(n) for n in report.get("dropped_components", [])],
                  reverse=True)


def _ordered_stages(stages: dict) -> dict:
    order = ("load_volume", "prepare", "graph", "marching_cubes", "mesh_reduction", "weights")
    known = {k: round(float(stages[k]), 4) for k in order if k in stages}
    return {**known, **{k: round(float(v), 4) for k, v in stages.items() if k not in known}}


def _info(args: argparse.Namespace) -> int:
    if Path(args.model).suffix.lower() == ".mcap" or Path(args.model).is_dir():  # a bag folder too
        from .replay import info

        print(info(args.model))
        return 0
    from msgs_py import model_file

    summary = describe(model_file.load(args.model))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for key, value in summary.items():
            print(f"{key:<18} {value}")
    return 0


def export_surface(model, path: str | Path) -> Path:
    """Write the reduced surface with trimesh; the suffix picks the format."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in (".stl", ".ply", ".glb", ".obj"):
        raise ValueError(f"cannot export to {path.name}: use .stl, .ply, .glb or .obj")
    mesh = trimesh.Trimesh(model.vertices, model.faces, process=False)
    from msgs_py.model_file import atomic_write_bytes

    atomic_write_bytes(path, mesh.export(file_type=path.suffix.lower().lstrip(".")))
    return path


def _export(args: argparse.Namespace) -> int:
    from msgs_py import model_file

    export_surface(model_file.load(args.model), args.output)
    print(f"wrote {args.output}")
    return 0


def _cut(args: argparse.Namespace) -> int:
    from dual_model_builder import cut
    from msgs_py import model_file
    from msgs_py.values import load_stroke

    model = model_file.load(args.model)
    stroke = load_stroke(args.stroke)
    options = {} if args.radius_mm is None else {"radius": args.radius_mm * 1e-3}
    result = cut.cut_model(model, stroke, **options)
    model_file.save(result.model, args.output)
    print(f"cut {args.model} -> {args.output}: {result.summary()}")
    return 0


def _run_nodes(command: str, argv: list[str]) -> int:
    if command == "up":
        from .launch import up

        return up(argv)
    if command == "record":
        from .record import record

        return record(argv)
    if command == "replay":
        from .replay import replay

        return replay(argv)
    if command == "palpate":
        from .palpation_cli import main as palpate_map

        return palpate_map(argv)
    if command == "device":
        from touch_bridge.sim_device_node import main as device

        device(["palpate-device", *argv])
        return 0
    from .demo import demo

    return demo(argv)


if __name__ == "__main__":
    sys.exit(main())
