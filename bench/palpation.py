"""Palpation against finite-element contact, and what probes cost a frame (issue 20).

Prints two tables and writes JSON to bench/results/palpation.json:

1. case x radius x depth x nu x particle count: the simulated probe force (N), FE contact's
   (tests/contact_cases.py, frictionless rigid sphere by an active set), their ratio, and each
   case's spread over the particle counts whose mean spacing is at most the radius;
2. the 2 100-particle frame (step, process CPU time) with 0, 1 and 4 probes pressing, and with
   today's press (the grab, ``touch_radius`` 2.5 mm, 1 mm down: a deformed block costs more to
   step than one at rest), measured in the same run, alternating, best of rounds.

    .venv/bin/python bench/palpation.py                 # block, R 3/5/8 mm, 1 and 2 mm, nu 0.45/0.49
    .venv/bin/python bench/palpation.py --quick         # block, R 5 mm, 1 mm, nu 0.45
    .venv/bin/python bench/palpation.py --heart         # the MM-WHS 1002 LV wall too (needs ../shared/data)
    .venv/bin/python bench/palpation.py --lump          # and the phantom's lump map against FE (item 4)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import contact_cases  # noqa: E402
from dual_model_builder.pipeline import build_dual_model  # noqa: E402
from dual_model_sim.params import SolverParams  # noqa: E402
from dual_model_sim.solver import Simulation  # noqa: E402

MM = 1e-3
COUNTS = (600, 2100, 6000)


def _held(case, particles: int, nu: float) -> Simulation:
    model = build_dual_model(case.volume, particles=particles, seed=0)
    sim = Simulation(model, SolverParams(touch_particles=1, poisson_ratio=nu))
    held = case.held_voxels(model.voxel_positions())
    for j in np.unique(model.voxel_particle[held]):
        sim.touch_begin(f"pin{j}", model.particles[j])
        sim.pin(f"pin{j}")
        sim.touch_end(f"pin{j}")
    return sim


def simulated_force(case, particles: int, radius: float, depth: float, nu: float,
                    *, max_frames: int = 3000) -> tuple[float, int]:
    """Settled probe force along the press direction, N, and the frames it took."""
    sim = _held(case, particles, nu)
    d = case.press_direction
    start = case.sphere_start(radius)
    sim.probe_begin("p", start, radius)
    previous = None
    for frame in range(1, max_frames + 1):
        sim.probe_move("p", start + min(1.0, frame / 30) * depth * d)
        if sim.step().diverged:
            raise RuntimeError(f"{case.name}: diverged at frame {frame}")
        if frame >= 60 and frame % 50 == 0:
            force = float(sim.probe_force("p") @ d)
            if previous is not None and abs(force - previous) <= 1e-4 * abs(force):
                return force, frame
            previous = force
    return float(sim.probe_force("p") @ d), max_frames


def spacing(case, particles: int) -> float:
    return float((case.mask.sum() * np.prod(case.spacing) / particles) ** (1 / 3))


def frame_times(rounds: int = 9, frames: int = 60) -> dict:
    """2 100-particle block: step CPU time with 0, 1, 4 probes (R 3 mm) pressing 1 mm (alternating
    rounds, the best of each)."""
    case = contact_cases.block()
    sims = {}
    # today's press, the peer: the grab (touch_radius 2.5 mm) at the top face's centre, 1 mm down
    grab = _held(case, 2100, 0.45)
    grab.set_params(grab.params.replace(touch_radius=2.5 * MM))
    top = case.sphere_start(3 * MM) - 3 * MM * case.press_direction
    grab.touch_begin("grab", top)
    grab.touch_move("grab", top + 1 * MM * case.press_direction)
    for _ in range(40):
        grab.step()
    sims["grab"] = grab
    for n_probes in (0, 1, 4):
        sim = _held(case, 2100, 0.45)
        for k in range(n_probes):
            offset = np.array([[-8, 0, 0], [8, 0, 0], [0, -8, 0], [0, 8, 0]][k]) * MM
            start = case.sphere_start(3 * MM) + offset
            sim.probe_begin(f"p{k}", start, 3 * MM)
            sim.probe_move(f"p{k}", start + 1 * MM * case.press_direction)
        for _ in range(40):
            sim.step()
        sims[n_probes] = sim
    best = {k: [] for k in sims}
    for _ in range(rounds):
        for k, sim in sims.items():
            t = time.process_time()  # CPU time: another process's load inflates wall times unevenly
            for _ in range(frames):
                sim.step()
            best[k].append((time.process_time() - t) / frames * 1e3)
    return {k: float(np.min(v)) for k, v in best.items()}


def lump_table() -> dict:
    """The phantom's lump map (tests/palpation_map.py) against FE contact at its peak and controls."""
    import palpation_map
    lump = palpation_map.lump_rows()
    print(f"\nlump map ({lump['presses']} presses, {lump['particles']} particles, R {lump['radius_mm']:.0f} mm, "
          f"{lump['depth_mm']:.0f} mm deep, {lump['seconds_per_press']:.1f} s a press):")
    print(f"  peak {lump['sim_peak_n_per_m']:.2f} N/m, {lump['peak_offset_mm']:.2f} mm from the inclusion's "
          f"projection (target <= 3 mm); FE at the peak {lump['fe_peak_n_per_m']:.2f} N/m")
    print(f"  contrast sim {lump['sim_contrast']:.3f}, FE {lump['fe_contrast']:.3f}: "
          f"ratio {lump['contrast_ratio']:.3f} (target 0.8-1.2); without the inclusion's material "
          f"{lump['sim_contrast_fe_points_without_material']:.3f}")
    return lump


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--heart", action="store_true")
    parser.add_argument("--lump", action="store_true", help="the lump map against FE contact too (minutes)")
    parser.add_argument("--no-frames", action="store_true", help="skip the frame-time table")
    args = parser.parse_args()
    radii, depths, nus = ((5,), (1,), (0.45,)) if args.quick else ((3, 5, 8), (1, 2), (0.45, 0.49))
    cases = [contact_cases.block()]
    if args.heart and contact_cases.heart_wall() is not None:
        cases.append(contact_cases.heart_wall())
    rows = []
    print(f"{'case':10s} {'R mm':>5s} {'d mm':>5s} {'nu':>5s} {'P':>5s} {'spacing':>8s} "
          f"{'sim mN':>8s} {'FE mN':>8s} {'ratio':>6s} {'frames':>6s}")
    for case in cases:
        for radius in radii:
            for depth in depths:
                for nu in nus:
                    fe = case.fem_force(radius * MM, depth * MM, nu).force
                    for particles in COUNTS:
                        s = spacing(case, particles)
                        force, frames = simulated_force(case, particles, radius * MM, depth * MM, nu)
                        row = dict(case=case.name, radius_mm=radius, depth_mm=depth, nu=nu, particles=particles,
                                   spacing_mm=s / MM, sim_N=force, fe_N=fe, ratio=force / fe, frames=frames,
                                   in_scope=bool(s <= radius * MM))
                        rows.append(row)
                        mark = "" if row["in_scope"] else "  (spacing > R)"
                        print(f"{case.name:10s} {radius:5.0f} {depth:5.0f} {nu:5.2f} {particles:5d} {s / MM:8.2f} "
                              f"{force * 1e3:8.2f} {fe * 1e3:8.2f} {force / fe:6.2f} {frames:6d}{mark}", flush=True)
    result = {"rows": rows}
    if args.lump:
        result["lump"] = lump_table()
    if not args.no_frames:
        times = result["frame_ms"] = frame_times()
        print("\n2 100-particle block, step CPU ms (best of 9 rounds x 60, alternating):")
        for k, ms in times.items():
            name = "the grab's press" if k == "grab" else f"{k} probes"
            print(f"  {name:16s} {ms:6.3f} ms  ({ms / times[0]:.2f}x no probe, {ms / times['grab']:.2f}x the grab)")
    out = ROOT / "bench" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "palpation.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
