"""Solver parameters: one frozen dataclass, its documented ranges and a pure validator.

Every field has a unit and a range in :data:`PARAMETER_SPECS`; the sim node declares
its ROS parameters from that table (description, range, default), so the table is the
single place where a parameter's meaning is written down.

The material is physical by default: ``youngs_modulus`` (Pa) sets every shape-matching
group's stiffness through the calibration law of ``solver.shape_stiffness`` (from each
particle's own volume and its group's size), and a touch's links are a fixed multiple
of the stiffness of the particles they hold, so a force in newtons needs the same
displacement at any particle count (docs/simulation.md, "Material").

The expert path, ``use_compliances``, sets the stiffness in solver units instead.
Compliances are *specific* (per unit of particle mass, unit s²): a constraint with
compliance ``alpha`` acts on a particle of mass ``m`` as a spring of stiffness
``m / alpha`` (N/m), so one particle alone on it would oscillate at ``1 / sqrt(alpha)``
rad/s; the same compliance is softer, per newton, the finer the model.  Compliance 0
means a hard constraint (internally floored at :data:`MIN_COMPLIANCE`).  The tether is
always specific.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

#: Compliances below this are treated as this value: hard, but still a finite weight.
MIN_COMPLIANCE = 1e-12

#: Default Young's modulus, Pa: passive (healthy) left-ventricular myocardium, 18 ± 2 kPa by
#: atomic-force microindentation (Berry et al., "Mesenchymal stem cell injection after
#: myocardial infarction improves myocardial compliance", Am J Physiol Heart Circ Physiol
#: 290:H2196–H2203, 2006; infarct scar: 55 ± 15 kPa).
MYOCARDIUM_YOUNGS_MODULUS = 18e3

#: Default Poisson's ratio: soft tissue is nearly incompressible (0.45–0.49; myocardium is
#: commonly modelled at 0.45–0.49, see docs/simulation.md, "Poisson's ratio").
DEFAULT_POISSON_RATIO = 0.45

#: Default stiffness of the pericardium's springs, Pa/m (0.3 kPa per mm the surface moves along its
#: normal): with it a 10 mm pull on the left-ventricle free wall moves the heart's centroid less than
#: 1 mm on MM-WHS 1002 (all labels and label 205), HVSMR pat0 and the phantom, where 1e5 Pa/m
#: leaves 0.4-1.8 mm (docs/simulation.md, "Anchors").
DEFAULT_PERICARDIUM_STIFFNESS = 3e5


@dataclass(frozen=True)
class ParameterSpec:
    """Unit, range and description of one :class:`SolverParams` field."""

    unit: str
    low: float | None
    high: float | None
    description: str
    low_open: bool = False  # True: the value must be strictly above ``low``


PARAMETER_SPECS: dict[str, ParameterSpec] = {
    "time_step": ParameterSpec(
        "s", 0.0, 0.1, "simulated time advanced by one step() (one frame)", low_open=True),
    "substeps": ParameterSpec(
        "1", 1, 64, "sub-steps per step(); each sub-step predicts, projects and updates velocities"),
    "iterations": ParameterSpec(
        "1", 1, 200, "shape-matching iterations per sub-step (Jacobi: all groups, then all particles)"),
    "rotation_iterations": ParameterSpec(
        "1", 1, 20, "iterations of the rotation extraction per group and solver iteration "
        "(warm-started from the previous rotation)"),
    "youngs_modulus": ParameterSpec(
        "Pa", 0.0, 1e9, "Young's modulus of the material (default: passive myocardium, 18 kPa); "
        "sets the shape stiffness unless use_compliances", low_open=True),
    "use_compliances": ParameterSpec(
        "bool", None, None, "expert: take the stiffness from shape_compliance and touch_compliance "
        "(solver units, per kg) instead of youngs_modulus"),
    "shape_compliance": ParameterSpec(
        "s^2", 0.0, 10.0, "use_compliances only: specific compliance of every shape-matching group "
        "member to its goal; 0 = rigid groups, larger = softer (stiffness per kg = 1 / compliance)"),
    "damping": ParameterSpec(
        "1/s", 0.0, 1000.0, "velocity damping rate: without forces, speeds decay as exp(-damping * t)"),
    "touch_compliance": ParameterSpec(
        "s^2", 0.0, 10.0, "use_compliances only: specific compliance of the zero-length links between "
        "a touch's virtual particle and its model particles; 0 = hard"),
    "touch_particles": ParameterSpec(
        "1", 1, 64, "number of model particles (nearest to the touched point) a touch is tied to "
        "when touch_radius is 0"),
    "touch_radius": ParameterSpec(
        "m", 0.0, 1.0, "0: a touch ties the touch_particles nearest particles; > 0: it grabs the "
        "material within this radius of the touched point (the same patch at any particle count)"),
    "poisson_ratio": ParameterSpec(
        "1", 0.0, 0.49, "Poisson's ratio of the material (default 0.45: soft tissue is nearly "
        "incompressible); a volumetric term per shape-matching group resists volume change "
        "(not used with use_compliances)"),
    "anchor": ParameterSpec(
        "auto|tether|none", None, None, "where the heart is held: 'auto' = as the body holds it, by the vessels' cut "
        "ends or else the open base (dual_model_sim.anchors; the anchors are pins 'anchor0', ...); "
        "'tether' = every particle softly tied to its rest position (as tether: true); 'none' = "
        "nothing (the paper's model floats)"),
    "pericardium_stiffness": ParameterSpec(
        "Pa/m", 0.0, 1e9, "anchor auto: the pericardium and the organs around the heart, as springs "
        "along the surface normal per unit area (the heart slides along them); 0 = none"),
    "tether": ParameterSpec(
        "bool", None, None, "tie every particle to its rest position with a soft spring"),
    "tether_compliance": ParameterSpec(
        "s^2", 0.0, 1e6, "specific compliance of the rest-pose tether (used when tether is true)",
        low_open=True),
    "gravity": ParameterSpec(
        "m/s^2", -1000.0, 1000.0, "gravity vector in the model frame (each component)"),
    "max_speed": ParameterSpec(
        "m/s", 0.0, 1000.0, "particle speed limit; displacements per sub-step are clamped to it",
        low_open=True),
    "max_angular_speed": ParameterSpec(
        "rad/s", 0.0, 10000.0, "particle angular speed limit", low_open=True),
    "materials": ParameterSpec(
        "Pa", 0.0, 1e9, "Young's modulus per structure, {key: E}: a key is a label value as 'label_205' or a "
        "structure name as a token ('aorta'); structures not named get youngs_modulus "
        "(dual_model_sim.materials)", low_open=True),
    "divergence_factor": ParameterSpec(
        "1", 1.0, 1e6, "a step whose particles leave a sphere of this many model radii around "
        "the rest centroid (or that produces NaN/inf) is undone", low_open=True),
}


def _spec_field(name: str, *, default: Any) -> Any:
    """A dataclass field whose metadata carries the spec (read by the sim node's descriptors)."""
    spec = PARAMETER_SPECS[name]
    metadata: dict[str, Any] = {"description": spec.description, "unit": spec.unit}
    if spec.low is not None and spec.high is not None:
        metadata["range"] = (spec.low, spec.high)
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class SolverParams:
    """Parameters of :class:`dual_model_sim.solver.Simulation` (units in ``PARAMETER_SPECS``).

    The defaults give passive myocardium at 60 frames per second; see
    ``docs/simulation.md`` for what each one trades.
    """

    time_step: float = _spec_field("time_step", default=1.0 / 60.0)
    substeps: int = _spec_field("substeps", default=1)
    iterations: int = _spec_field("iterations", default=4)
    rotation_iterations: int = _spec_field("rotation_iterations", default=1)
    youngs_modulus: float = _spec_field("youngs_modulus", default=MYOCARDIUM_YOUNGS_MODULUS)
    poisson_ratio: float = _spec_field("poisson_ratio", default=DEFAULT_POISSON_RATIO)
    use_compliances: bool = _spec_field("use_compliances", default=False)
    shape_compliance: float = _spec_field("shape_compliance", default=2e-4)
    damping: float = _spec_field("damping", default=3.0)
    touch_compliance: float = _spec_field("touch_compliance", default=1e-5)
    touch_particles: int = _spec_field("touch_particles", default=4)
    touch_radius: float = _spec_field("touch_radius", default=0.0)
    anchor: str = _spec_field("anchor", default="none")
    pericardium_stiffness: float = _spec_field("pericardium_stiffness", default=DEFAULT_PERICARDIUM_STIFFNESS)
    tether: bool = _spec_field("tether", default=False)
    tether_compliance: float = _spec_field("tether_compliance", default=1e-2)
    gravity: tuple[float, float, float] = _spec_field("gravity", default=(0.0, 0.0, 0.0))
    max_speed: float = _spec_field("max_speed", default=5.0)
    max_angular_speed: float = _spec_field("max_angular_speed", default=200.0)
    divergence_factor: float = _spec_field("divergence_factor", default=20.0)
    materials: tuple[tuple[str, float], ...] = _spec_field("materials", default=())

    def __post_init__(self) -> None:
        # A mapping (or pairs) becomes sorted (key, E) pairs, so equal tables compare equal;
        # a value that is neither is kept as given for validate() to name.
        table = self.materials
        if isinstance(table, Mapping):
            table = table.items()
        try:
            pairs = tuple(sorted((str(key), value) for key, value in table))
        except (TypeError, ValueError):
            return
        object.__setattr__(self, "materials", pairs)

    def replace(self, **changes: Any) -> "SolverParams":
        """A copy with ``changes`` applied (not validated; call :func:`validate`)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return SolverParams(**values)


_INTS = ("substeps", "iterations", "rotation_iterations", "touch_particles")
_BOOLS = ("tether", "use_compliances")
#: Fields that take one of a few words.
CHOICES = {"anchor": ("auto", "tether", "none")}


def validate(params: SolverParams) -> list[str]:
    """Return one message per invalid field of ``params`` (empty list: valid).

    Pure function, no exceptions: the sim node wires it to its parameter callback.
    """
    if not isinstance(params, SolverParams):
        return [f"expected SolverParams, got {type(params).__name__}"]
    problems: list[str] = []
    for f in fields(params):
        name, value = f.name, getattr(params, f.name)
        spec = PARAMETER_SPECS[name]
        if name == "materials":
            problems.extend(_materials_problems(value, spec))
            continue
        if name in CHOICES:
            if value not in CHOICES[name]:
                problems.append(f"{name} must be one of {', '.join(CHOICES[name])}, got {value!r}")
            continue
        if name in _BOOLS:
            if not isinstance(value, bool):
                problems.append(f"{name} must be a bool, got {value!r}")
            continue
        if name == "gravity":
            try:
                components = [float(c) for c in value]
            except (TypeError, ValueError):
                problems.append(f"gravity must be 3 numbers, got {value!r}")
                continue
            if len(components) != 3:
                problems.append(f"gravity must have 3 components, got {len(components)}")
                continue
            for c in components:
                problem = _range_problem(name, c, spec)
                if problem:
                    problems.append(problem)
                    break
            continue
        if name in _INTS:
            if isinstance(value, bool) or not isinstance(value, int):
                problems.append(f"{name} must be an integer, got {value!r}")
                continue
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"{name} must be a number, got {value!r}")
            continue
        problem = _range_problem(name, float(value), spec)
        if problem:
            problems.append(problem)
    return problems


#: A material key: a label value or a structure name token (also a ROS parameter-name token).
_MATERIAL_KEY = re.compile(r"[a-z_][a-z0-9_]*")


def _materials_problems(table: Any, spec: ParameterSpec) -> list[str]:
    if not isinstance(table, tuple) or not all(isinstance(p, tuple) and len(p) == 2 for p in table):
        return [f"materials must be a mapping of structure keys to Young's moduli, got {table!r}"]
    problems = []
    for key, value in table:
        if not _MATERIAL_KEY.fullmatch(key):
            problems.append(f"materials: key {key!r} must be label_<value> or a structure name token "
                            f"(lower-case letters, digits and '_', not starting with a digit)")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"materials.{key}.youngs_modulus must be a number, got {value!r}")
        else:
            problem = _range_problem(f"materials.{key}.youngs_modulus", float(value), spec)
            if problem:
                problems.append(problem)
    return problems


def _range_problem(name: str, value: float, spec: ParameterSpec) -> str | None:
    if not math.isfinite(value):
        return f"{name} must be finite, got {value}"
    if spec.low is not None and (value < spec.low or (spec.low_open and value == spec.low)):
        bound = ">" if spec.low_open else ">="
        return f"{name} must be {bound} {spec.low} {spec.unit}, got {value}"
    if spec.high is not None and value > spec.high:
        return f"{name} must be <= {spec.high} {spec.unit}, got {value}"
    return None
