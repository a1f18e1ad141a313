"""The heart held as the body holds it (issue 21, item 1): a 10 mm pull on the ventricle's wall.

For each volume and each ``anchor`` mode (auto, auto without the pericardium, none, tether),
measured in the same run: what
the rule anchored, how far the heart's centroid (mass-weighted) moved, how far the grabbed
patch moved (the wall under the finger follows the pull), the finger's force, the anchors'
total reaction, and, after letting go, how far the centroid stays from rest.  The pull is a
touch (``touch_particles`` 4) on the surface vertex of the left ventricle's wall farthest from
the right ventricle's centre (the free wall; without labels, the farthest from the centroid),
moved 10 mm outwards in 0.5 s and held 2 s; then released for 2 s.

Prints a table and writes JSON to bench/results/anchors.json.

    .venv/bin/python bench/anchors.py            # MM-WHS 1002 all labels and 205, HVSMR pat0, phantom
    .venv/bin/python bench/anchors.py --particles 600
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from dual_model_builder.phantom import make_phantom  # noqa: E402
from dual_model_builder.pipeline import build_dual_model  # noqa: E402
from dual_model_builder.volume import load_volume  # noqa: E402
from dual_model_sim.params import SolverParams  # noqa: E402
from dual_model_sim.solver import Simulation  # noqa: E402

MM = 1e-3
DATA = Path(os.environ.get("PALPATE_DATA", ROOT.parent / "shared" / "data"))
MMWHS = DATA / "mmwhs" / "ct_train_1002_label.nii.gz"
#: name -> (volume reader, LV wall label, RV label)
CASES = {
    "MM-WHS 1002, all labels": (lambda: load_volume(MMWHS, labels=[205, 420, 500, 550, 600, 820, 850]), 205, 600),
    "MM-WHS 1002, label 205": (lambda: load_volume(MMWHS, labels=[205]), 205, None),
    "HVSMR pat0": (lambda: load_volume(DATA / "hvsmr2016" / "pat0-label.nii.gz", labels=[1, 2]), 1, None),
    "phantom": (lambda: make_phantom(), 1, 2),
}
MODES = {"auto": {"anchor": "auto"}, "auto, no pericardium": {"anchor": "auto", "pericardium_stiffness": 0.0},
         "none": {"anchor": "none"}, "tether": {"anchor": "tether"}}


def free_wall(model, lv: int | None, rv: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(surface point, outward direction) of the pull."""
    labels = model.particle_label
    lv_particles = model.particles if labels is None else model.particles[labels == lv]
    centre = lv_particles.mean(axis=0)
    if rv is not None and labels is not None and np.any(labels == rv):
        direction = centre - model.particles[labels == rv].mean(axis=0)
    else:
        direction = centre - model.particles.mean(axis=0)
    if np.linalg.norm(direction) < 1e-6:
        direction = np.array([1.0, 0.0, 0.0])
    direction /= np.linalg.norm(direction)
    vertices = np.arange(model.n_vertices) if model.vertex_label is None else np.flatnonzero(model.vertex_label == lv)
    vertex = vertices[np.argmax((model.vertices[vertices] - centre) @ direction)]
    return model.vertices[vertex], direction


def pull(model, mode: str, point: np.ndarray, direction: np.ndarray) -> dict:
    sim = Simulation(model, SolverParams(**MODES[mode]))
    mass = sim.masses

    def centroid() -> float:
        return float(np.linalg.norm(mass @ (sim.positions - model.particles)) / mass.sum())

    grabbed = sim.touch_begin("finger", point).particles
    start = sim.positions[grabbed].mean(axis=0)
    for n in range(1, 151):
        sim.touch_move("finger", point + direction * 10 * MM * min(1.0, n / 30))
        sim.step()
    forces = sim.forces()
    row = {"mode": mode, "anchors": {k: sim.anchor_reasons().get(k, "") for k in sim.anchors},
           "anchored_particles": int(sum(len(a.particles) for a in sim.anchors.values())),
           "centroid_mm": centroid() / MM,
           "under_finger_mm": float(np.linalg.norm(sim.positions[grabbed].mean(axis=0) - start)) / MM,
           "finger_mN": float(np.linalg.norm(forces["finger"])) * 1e3,
           "anchors_mN": float(np.linalg.norm(sum((forces[k] for k in sim.anchors), np.zeros(3)))) * 1e3,
           "pericardium_mN": float(np.linalg.norm(forces.get("pericardium", np.zeros(3)))) * 1e3}
    sim.touch_end("finger")
    for _ in range(120):
        sim.step()
    row["after_release_mm"] = centroid() / MM
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--particles", type=int, default=2100)
    args = parser.parse_args(argv)
    rows = []
    print("| volume | anchor | anchors (particles) | centroid moved mm | under the finger mm | finger mN "
          "| anchors mN | pericardium mN | 2 s after letting go mm |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, (read, lv, rv) in CASES.items():
        try:
            volume = read()
        except (OSError, ValueError) as error:
            print(f"| {name} | skipped: {error} |")
            continue
        model = build_dual_model(volume, particles=args.particles, seed=0)
        point, direction = free_wall(model, lv, rv)
        for mode in MODES:
            row = {"volume": name, "particles": model.n_particles, **pull(model, mode, point, direction)}
            rows.append(row)
            print(f"| {name} | {mode} | {len(row['anchors'])} ({row['anchored_particles']}) | {row['centroid_mm']:.2f} "
                  f"| {row['under_finger_mm']:.2f} | {row['finger_mN']:.0f} | {row['anchors_mN']:.0f} | {row['pericardium_mN']:.0f} "
                  f"| {row['after_release_mm']:.2f} |", flush=True)
    out = ROOT / "bench" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "anchors.json").write_text(json.dumps({"particles": args.particles, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
