"""The shipped parameter files state the same defaults as the code they configure."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from dual_model_sim.params import SolverParams

CONFIG = Path(__file__).resolve().parents[1] / "config"


def _parameters(name: str, node: str) -> dict:
    document = yaml.safe_load((CONFIG / name).read_text(encoding="utf-8"))
    return document[node]["ros__parameters"]


def test_sim_yaml_solver_values_are_the_solver_defaults():
    from dual_model_sim.sim_node import NODE_SOLVER_DEFAULTS

    values = _parameters("sim.yaml", "palpate_sim")
    defaults = SolverParams(**NODE_SOLVER_DEFAULTS)  # the node's: it anchors the heart (the library floats)
    for field in dataclasses.fields(SolverParams):
        if field.name == "materials":
            continue  # not one parameter: materials.<key>.youngs_modulus, one per structure
        key = f"solver.{field.name}"
        assert key in values, f"config/sim.yaml lacks {key}"
        expected = getattr(defaults, field.name)
        if isinstance(expected, tuple):
            expected = list(expected)
        assert values[key] == expected or (
            isinstance(expected, list) and [float(v) for v in values[key]] == [float(v) for v in expected]
        ), f"config/sim.yaml {key} = {values[key]!r}, SolverParams default {expected!r}"


def test_every_config_file_names_its_node():
    for name, node in (("builder.yaml", "palpate_builder"), ("sim.yaml", "palpate_sim"),
                       ("bridge.yaml", "palpate_bridge")):
        assert _parameters(name, node), f"config/{name} has no parameters for {node}"
