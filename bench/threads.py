"""Two cores for big models (issue 16, item 4): the frame (step + skinning) on one thread
and on the parallel kernels, in the same run.

    .venv/bin/python bench/threads.py [--rounds 5] [--frames 15] [--busy N] [--quick] [--out FILE]

For each model a simulation and a skinner are built on one thread, on two, and on auto
(``threads=0``); then, ``--rounds`` times, each runs ``--frames`` frames (step, then
skinning with mesh normals) in turn, so all see the same machine.  Per model it prints
the median frame wall time of each, the ratio one / two threads per round and its
median, the best round of each (the least disturbed), the process CPU time per frame,
the load average, and what auto ran on.  The states are compared after the run: they
must be bitwise equal.  ``--busy N`` keeps N other processes spinning meanwhile: a
machine whose cores are not all free.

Models: the MM-WHS CT 1002 heart (all labels, 20 000 particles, its whole 276 k-vertex
surface: the issue's case) and HVSMR pat0 at 2 100 particles when ``../shared/data`` is
there, and synthetic ellipsoids from 2 000 to 50 000 particles (what the auto threshold
is chosen from).  Writes ``bench/results/threads.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
sys.path.insert(0, str(ROOT / "bench"))
for package in ("dual_model_builder", "dual_model_sim", "msgs_py"):
    sys.path.insert(0, str(ROOT / package))

#: the frame ratio the issue asks of two threads on the 20 000-particle CT heart
TARGET_RATIO = 1.7


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5, help="alternations of the two variants")
    parser.add_argument("--frames", type=int, default=15, help="frames per variant and round")
    parser.add_argument("--threads", type=int, default=2, help="threads of the parallel variant")
    parser.add_argument("--quick", action="store_true", help="small synthetic models only")
    parser.add_argument("--real-only", action="store_true", help="the real-volume models only")
    parser.add_argument("--busy", type=int, default=0, help="other processes spinning during the run")
    parser.add_argument("--out", type=Path, default=RESULTS / "threads.json")
    return parser.parse_args()


class Variant:
    """A simulation and a skinner of one model on ``threads`` threads, touched and deformed."""

    def __init__(self, model, threads: int) -> None:
        import numpy as np

        from dual_model_sim.skinning import Skinner
        from dual_model_sim.solver import Simulation

        self.sim = Simulation(model, threads=threads)
        self.skinner = Skinner(model, k=8, threads=threads)
        self.threads = self.sim.threads
        self.out = (np.empty((model.n_vertices, 3), np.float32), np.empty((model.n_vertices, 3), np.float32))
        grab = model.particles[int(np.argmax(model.particles[:, 0]))]
        self.sim.touch_begin("bench", grab)
        self.sim.touch_move("bench", grab + np.array([5e-3, 2e-3, 0.0]))
        for _ in range(3):
            self.frame()

    def frame(self) -> None:
        self.sim.step()
        self.skinner.skin(self.sim.positions, self.sim.orientations, out=self.out)

    def run(self, frames: int) -> tuple[float, float]:
        """Median wall seconds of a frame, and process CPU seconds per frame."""
        walls = []
        cpu = time.process_time()
        for _ in range(frames):
            start = time.perf_counter()
            self.frame()
            walls.append(time.perf_counter() - start)
        return statistics.median(walls), (time.process_time() - cpu) / frames


def measure(model, name: str, *, rounds: int, frames: int, threads: int) -> dict:
    import numpy as np

    variants = {"1": Variant(model, 1), "N": Variant(model, threads), "auto": Variant(model, 0)}
    walls: dict[str, list[float]] = {key: [] for key in variants}
    cpus: dict[str, list[float]] = {key: [] for key in variants}
    ratios, loads = [], []
    for _ in range(rounds):
        loads.append(os.getloadavg()[0])
        for key, variant in variants.items():
            wall, cpu = variant.run(frames)
            walls[key].append(wall)
            cpus[key].append(cpu)
        ratios.append(walls["1"][-1] / walls["N"][-1])
    one, auto = variants["1"], variants["auto"]
    same = all(np.array_equal(one.sim.positions, v.sim.positions)
               and np.array_equal(one.sim.orientations, v.sim.orientations)
               and all(np.array_equal(a, b) for a, b in zip(one.out, v.out)) for v in variants.values())
    chooser = auto.sim.kernel_threads.adaptive
    return {"model": name, "particles": model.n_particles, "vertices": model.n_vertices,
            "threads": variants["N"].threads,
            **{f"{key}_frame_ms": 1e3 * statistics.median(walls[key]) for key in variants},
            **{f"{key}_best_ms": 1e3 * min(walls[key]) for key in variants},
            **{f"{key}_cpu_ms": 1e3 * statistics.median(cpus[key]) for key in variants},
            "ratios": ratios, "ratio": statistics.median(ratios),
            "best_ratio": min(walls["1"]) / min(walls["N"]),
            "load": [min(loads), max(loads)], "bitwise_equal": bool(same),
            "auto_step_threads": "1 (small model)" if chooser is None else chooser.chosen,
            "auto_skin_threads": ("1 (small mesh)" if auto.skinner.kernel_threads.adaptive is None
                                  else auto.skinner.kernel_threads.adaptive.chosen)}


def _spin() -> None:
    while True:
        pass


def models(quick: bool, real_only: bool = False):
    """(name, model) pairs: the real ones when the data is there, then synthetic sizes."""
    from sim import REAL_CASES, real_model, synthetic_model

    if not quick:
        for path, labels, particles, edge_factor, name in (REAL_CASES[2], REAL_CASES[0]):
            model, _, note = real_model(path, labels, particles, edge_factor, name)
            if model is None:
                print(f"  {name}: skipped ({note})", file=sys.stderr)
                continue
            yield note, model
    if real_only:
        return
    sizes = [(2_000, 60_000), (5_000, 120_000)] if quick else [
        (2_000, 60_000), (5_000, 120_000), (10_000, 250_000), (20_000, 500_000), (50_000, 1_000_000)]
    for particles, vertices in sizes:
        yield "synthetic ellipsoid", synthetic_model(particles, vertices)


def main() -> int:
    args = _parse()
    os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))
    import numba

    from dual_model_sim import threads as sim_threads

    cores = sim_threads.available_cores()
    if cores < 2 or numba.config.NUMBA_NUM_THREADS < 2:
        print(f"threads bench: needs two cores, this process has {cores} "
              f"(numba's pool: {numba.config.NUMBA_NUM_THREADS})", file=sys.stderr)
        return 2
    import multiprocessing

    spinners = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(args.busy)]
    for spinner in spinners:
        spinner.start()
    rows = []
    try:
        for name, model in models(args.quick, args.real_only):
            row = measure(model, name, rounds=args.rounds, frames=args.frames, threads=args.threads)
            rows.append(row)
            print(f"  {name}: {row['particles']} particles, ratio {row['ratio']:.2f}", file=sys.stderr)
    finally:
        for spinner in spinners:
            spinner.terminate()
    n = args.threads
    lines = [f"| model | particles | vertices | 1 thread, ms | {n} threads, ms | auto, ms "
             f"| ratio 1 / {n} (median; per round) | best rounds 1 / {n} | CPU ms per frame, 1 / {n} / auto "
             "| load | auto ran (step, skin) | bitwise equal |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        per_round = ", ".join(f"{r:.2f}" for r in row["ratios"])
        lines.append(
            f"| {row['model']} | {row['particles']} | {row['vertices']} | {row['1_frame_ms']:.2f} "
            f"| {row['N_frame_ms']:.2f} | {row['auto_frame_ms']:.2f} | **{row['ratio']:.2f}** ({per_round}) "
            f"| {row['1_best_ms']:.2f} / {row['N_best_ms']:.2f} = {row['best_ratio']:.2f} "
            f"| {row['1_cpu_ms']:.2f} / {row['N_cpu_ms']:.2f} / {row['auto_cpu_ms']:.2f} "
            f"| {row['load'][0]:.1f}–{row['load'][1]:.1f} "
            f"| {row['auto_step_threads']}, {row['auto_skin_threads']} | {row['bitwise_equal']} |")
    print(f"\nthreads bench: frame = step + skinning with mesh normals; {args.rounds} rounds x "
          f"{args.frames} frames per variant; {args.busy} other process(es) spinning; numba "
          f"{numba.__version__} ({numba.threading_layer()} layer), {cores} cores\n")
    print("\n".join(lines))
    result = {"bench": "threads", "rounds": args.rounds, "frames": args.frames, "busy": args.busy,
              "python": platform.python_version(), "numba": numba.__version__,
              "threading_layer": numba.threading_layer(), "cores": cores,
              "auto_min_particles": sim_threads.AUTO_MIN_PARTICLES,
              "auto_min_vertices": sim_threads.AUTO_MIN_VERTICES,
              "target_ratio": TARGET_RATIO, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
