"""Anchors: the heart held where the body holds it (``SolverParams.anchor``).

The rule (``dual_model_sim.anchors``) on synthetic volumes whose answer is known -- a vessel
leaving the image, a vessel whose labels stop, a closed ball, an open cup -- and on the real
volumes the issue names; the simulation's anchors as pins (held, their reaction force, kept
by clear_pins and reset, refused to touches, snapshots); the sim node's ``/palpate_sim/anchors``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from conftest import data_file
from ros_helpers import ros, subscribe  # noqa: F401 - the ros fixture
from dual_model_builder.pipeline import build_dual_model
from dual_model_builder.volume import Volume, load_volume
from dual_model_sim.anchors import BASE_SLAB_M, CUT_DEPTH_M, find_anchors
from dual_model_sim.params import SolverParams, validate
from dual_model_sim.solver import Simulation

MM = 1e-3


def _grid(shape):
    return np.indices(shape).astype(np.float64) + 0.5  # voxel centres, mm (1 mm voxels)


def _heart_with_vessel(top: int, height: int) -> np.ndarray:
    """A ball (R 12 mm) and a vessel (r 4.5 mm) rising from it to slice ``top`` (exclusive)."""
    i, j, k = _grid((36, 36, height))
    ball = (i - 18) ** 2 + (j - 18) ** 2 + (k - 16) ** 2 <= 12 ** 2
    vessel = ((i - 18) ** 2 + (j - 18) ** 2 <= 4.5 ** 2) & (k >= 16) & (k < top)
    return ball | vessel


@lru_cache(maxsize=None)
def _model(kind: str, particles: int = 400):
    if kind == "vessel to the border":
        mask = _heart_with_vessel(top=44, height=44)
    elif kind == "vessel that stops":
        mask = _heart_with_vessel(top=40, height=48)
    elif kind == "ball":
        i, j, k = _grid((32, 32, 32))
        mask = (i - 16) ** 2 + (j - 16) ** 2 + (k - 16) ** 2 <= 13 ** 2
    elif kind == "cup":  # a ventricle: a shell open at the top (+k), its apex at the bottom, the
        i, j, k = _grid((36, 36, 44))  # rim oblique as a valve plane (not a crop's flat face)
        r2 = (i - 18) ** 2 + (j - 18) ** 2
        d2 = r2 + (k - 16) ** 2
        shell = (d2 <= 14 ** 2) & (d2 >= 9 ** 2) & (k <= 16)
        wall = (r2 <= 14 ** 2) & (r2 >= 9 ** 2) & (k > 16) & (k <= 34 + 0.12 * (i - 18))
        mask = shell | wall
    else:
        raise KeyError(kind)
    volume = Volume(mask=mask, spacing=np.full(3, MM), origin=np.zeros(3), direction=np.eye(3),
                    source=f"test_anchors {kind}", labels=(1,))
    return build_dual_model(volume, particles=particles, seed=0)


def _voxel_z(model):
    return model.origin[2] + model.voxels[:, 2] * model.spacing[2]


def test_a_vessel_leaving_the_image_is_held_at_its_cut_end():
    model = _model("vessel to the border")
    anchors = find_anchors(model)
    assert len(anchors) == 1 and "image's border (+k)" in anchors[0].why
    area = float(anchors[0].why.rsplit(", ", 1)[1].split()[0])
    assert area == pytest.approx(np.pi * 4.5 ** 2, rel=0.15)  # the vessel's cross-section, mm²
    # exactly the particles that own a voxel within CUT_DEPTH_M of the top slice
    top = model.voxels[:, 2] >= model.shape[2] - round(CUT_DEPTH_M / model.spacing[2])
    expected = np.unique(model.voxel_particle[top])
    np.testing.assert_array_equal(anchors[0].particles, expected)


def test_a_vessel_whose_labels_stop_is_held_there_and_a_rounded_end_is_not():
    anchors = find_anchors(_model("vessel that stops"))
    assert [a.why.split(",")[0] for a in anchors] == ["cut end where the labels stop (+k)"]
    ball = find_anchors(_model("ball"))  # six rounded ends, no cut end: the open base rule
    assert len(ball) == 1 and ball[0].why.startswith("open base")


def test_an_open_cup_is_held_by_its_open_base_not_its_apex():
    model = _model("cup")
    anchors = find_anchors(model)
    assert len(anchors) == 1 and anchors[0].why.startswith("open base")
    z = model.particles[anchors[0].particles, 2]
    top = _voxel_z(model).max()
    assert z.min() >= top - BASE_SLAB_M - 4 * MM  # the rim at the top (the long axis tilts with it)
    assert z.min() > model.particles[:, 2].min() + 15 * MM and len(z) >= 8  # none at the apex


# -- the simulation --------------------------------------------------------------------------------


def _pull(sim, point, direction, distance=5 * MM, steps=90):
    """Pull the surface at ``point`` by ``distance`` along ``direction`` in 0.5 s, hold; the grabbed particles."""
    grabbed = sim.touch_begin("finger", point).particles
    for n in range(1, steps + 1):
        sim.touch_move("finger", point + direction * distance * min(1.0, n / 30))
        sim.step()
    return grabbed


def _side_point(model):
    """The surface vertex farthest along +x (the ball's side, away from the vessel)."""
    v = int(np.argmax(model.vertices[:, 0]))
    return model.vertices[v], np.array([1.0, 0.0, 0.0])


def test_the_anchors_hold_their_particles_and_take_the_pull():
    model = _model("vessel to the border")
    point, direction = _side_point(model)
    held = Simulation(model, SolverParams(anchor="auto"))
    floating = Simulation(model, SolverParams(anchor="none"))
    assert sorted(held.anchors) == ["anchor0"] and not floating.anchors and not held.pins
    anchored = held.anchors["anchor0"].particles
    for sim in (held, floating):
        _pull(sim, point, direction, steps=150)
    moved = np.linalg.norm(held.positions[anchored] - model.particles[anchored], axis=1)
    assert moved.max() < 0.05 * MM  # held where they were
    forces = held.forces()
    finger, anchor, pericardium = forces["finger"], forces["anchor0"], forces["pericardium"]
    assert finger @ direction > 0.01  # N: the finger pulls the tissue outwards
    # settled: what the finger applies, the anchor and the pericardium take back (reactions, as a pin's)
    assert np.linalg.norm(finger + anchor + pericardium) < 0.05 * np.linalg.norm(finger)
    assert anchor @ direction < 0 and pericardium @ direction < 0
    assert np.linalg.norm(floating.forces()["finger"]) < 0.2 * np.linalg.norm(finger)  # nothing to pull against

    def centroid(s):
        return float(np.linalg.norm(s.masses @ (s.positions - model.particles)) / s.masses.sum())

    pulled = {"held": centroid(held), "floating": centroid(floating)}
    # held in place (what moves is the pulled side of this small ball); the floating one is carried
    assert pulled["held"] < 0.5 * pulled["floating"]
    for sim in (held, floating):  # let go: the held heart comes back, the floating one stays where it was left
        sim.touch_end("finger")
        for _ in range(240):
            sim.step()
    assert centroid(held) < 0.1 * pulled["held"]  # back where it was
    assert centroid(floating) > 0.8 * pulled["floating"]


@pytest.mark.parametrize("touch_radius", [0.0, 4 * MM])
def test_a_grab_at_the_cut_end_takes_the_free_tissue_beside_the_anchor(touch_radius):
    # an anchor is a hard pin: a grab of its particles would pull against it and read kN
    model = _model("vessel to the border")
    sim = Simulation(model, SolverParams(anchor="auto", touch_particles=4, touch_radius=touch_radius))
    anchored = sim.anchors["anchor0"].particles
    top = model.vertices[np.argmax(model.vertices[:, 2])]  # on the vessel's cut face
    nearest = np.argsort(np.linalg.norm(model.particles - top, axis=1))[:4]
    assert np.isin(nearest, anchored).any()  # without the guard the grab takes anchored particles
    grabbed = _pull(sim, top, np.array([1.0, 0.0, 0.0]), distance=2 * MM, steps=60)
    assert grabbed.size and not np.isin(grabbed, anchored).any()
    assert np.linalg.norm(sim.forces()["finger"]) < 2.0  # N: stiff beside the anchor, not kN
    # the particles held stay where they are
    assert np.abs(sim.positions[anchored] - model.particles[anchored]).max() < 0.05 * MM


def test_the_pericardium_lets_the_surface_slide_and_holds_it_along_its_normal():
    model = _model("ball")
    centre = model.particles.mean(axis=0)
    angle = 0.02  # rad about z through the ball's centre: the surface slides along itself
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    turned = centre + (model.particles - centre) @ rotation.T
    shift = np.array([0.0, 0.0, float(np.median(np.linalg.norm(turned - model.particles, axis=1)))])
    force = {}
    for name, positions in (("slid", turned), ("shifted", model.particles + shift)):
        # a step of 1 µs: the springs' goals are set for the state given, which the step hardly moves
        sim = Simulation(model, SolverParams(anchor="auto", time_step=1e-6))
        sim.set_state(positions, np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))
        sim.step()
        force[name] = np.linalg.norm(sim.forces()["pericardium"])
        assert set(sim.pins) == set() and sim.pericardium is not None
    assert force["slid"] < 0.1 * force["shifted"]
    total_area = float(np.sum(_surface_area(model)))
    # the springs along the normal: ∫ k (d·n) n dA over a sphere moved by d is k d A / 3
    assert force["shifted"] == pytest.approx(SolverParams().pericardium_stiffness * shift[2] * total_area / 3,
                                             rel=0.1)
    sim = Simulation(model, SolverParams(anchor="auto", pericardium_stiffness=0.0))
    assert sim.pericardium is None and "pericardium" not in sim.forces()


def _surface_area(model):
    v, f = model.vertices, model.faces
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def test_anchors_are_not_the_users_pins():
    model = _model("vessel to the border")
    sim = Simulation(model, SolverParams(anchor="auto"))
    sim.touch_begin("p", model.vertices[0])
    sim.pin("p")
    sim.touch_end("p")
    assert set(sim.pins) == {"p"} and set(sim.anchors) == {"anchor0"}
    assert sim.clear_pins() == 1 and set(sim.anchors) == {"anchor0"}
    for call in (lambda: sim.touch_begin("anchor0", model.vertices[0]), lambda: sim.pin("anchor0"),
                 lambda: sim.touch_begin("pericardium", model.vertices[0]), lambda: sim.unpin("pericardium"),
                 lambda: sim.unpin("anchor0"), lambda: sim.touch_end("anchor0"),
                 lambda: sim.touch_move("anchor12", model.vertices[0])):
        with pytest.raises(ValueError, match="reserved for the anchors"):
            call()
    sim.reset()
    assert set(sim.anchors) == {"anchor0"} and "anchor0" in sim.forces()
    assert sim.anchor_reasons()["anchor0"].startswith("cut end at the image's border")


def test_the_anchor_parameter_switches_anchors_and_the_tether():
    model = _model("vessel to the border")
    sim = Simulation(model, SolverParams(anchor="none"))
    assert not sim.anchors
    sim.set_params(sim.params.replace(anchor="auto"))
    assert set(sim.anchors) == {"anchor0"}
    sim.set_params(sim.params.replace(anchor="tether"))
    assert not sim.anchors
    # the tether pulls a displaced model home; without it, it stays displaced
    shift = np.array([2 * MM, 0.0, 0.0])
    results = {}
    for mode in ("tether", "none"):
        s = Simulation(model, SolverParams(anchor=mode, tether_compliance=1e-3))
        s.set_state(model.particles + shift, np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))
        for _ in range(120):
            s.step()
        results[mode] = float(np.mean(s.positions[:, 0] - model.particles[:, 0]))
    assert abs(results["tether"]) < 0.1 * MM and results["none"] == pytest.approx(2 * MM, rel=0.05)
    problems = validate(SolverParams(anchor="sideways"))
    assert problems == ["anchor must be one of auto, tether, none, got 'sideways'"]
    with pytest.raises(ValueError, match="anchor must be one of"):
        sim.set_params(sim.params.replace(anchor="sideways"))
    assert sim.params.anchor == "tether"  # the old parameters kept


def test_a_snapshot_with_anchors_continues_bitwise():
    model = _model("vessel to the border")
    sim = Simulation(model, SolverParams(anchor="auto"))
    point, direction = _side_point(model)
    _pull(sim, point, direction, steps=20)
    snap = sim.snapshot()
    other = Simulation(model, SolverParams(anchor="none"))
    other.restore(snap)
    assert set(other.anchors) == {"anchor0"}
    for s in (sim, other):
        for _ in range(10):
            s.step()
    np.testing.assert_array_equal(sim.positions, other.positions)
    np.testing.assert_array_equal(sim.forces()["anchor0"], other.forces()["anchor0"])


# -- the real volumes ------------------------------------------------------------------------------

MMWHS = "mmwhs/ct_train_1002_label.nii.gz"
MMWHS_LABELS = (205, 420, 500, 550, 600, 820, 850)


@lru_cache(maxsize=None)
def _real(relative: str, labels: tuple[int, ...]):
    path = data_file(relative)
    if not path.is_file():
        pytest.skip(f"{path} not present (see ../shared/data/README.md)")
    return build_dual_model(load_volume(path, labels=list(labels)), particles=600, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("relative, labels, expected", [
    (MMWHS, MMWHS_LABELS, "cut end at the image's border (+k)"),
    (MMWHS, (205,), "open base"),
    ("hvsmr2016/pat0-label.nii.gz", (1, 2), "cut end at the image's border (-k)"),
])
def test_the_rule_on_the_real_volumes(relative, labels, expected):
    model = _real(relative, labels)
    anchors = find_anchors(model)
    assert anchors and all(a.why.startswith(expected) for a in anchors), [a.why for a in anchors]
    if expected == "open base":  # the LV's base is towards its atrium, the apex away from it
        atrium = load_volume(data_file(MMWHS), labels=[420])
        la = atrium.index_to_physical(np.argwhere(atrium.mask)[::97]).mean(axis=0)
        base = model.particles[anchors[0].particles].mean(axis=0)
        centre = model.particles.mean(axis=0)
        assert (base - centre) @ (la - centre) > 0


def test_the_rule_on_the_phantom():
    from dual_model_builder.phantom import make_phantom

    model = build_dual_model(make_phantom(scale=0.5), particles=600, seed=0)
    anchors = find_anchors(model)  # its vessels end rounded inside the image: the base
    assert len(anchors) == 1 and anchors[0].why.startswith("open base")


# -- the sim node ----------------------------------------------------------------------------------


@pytest.mark.ros
def test_the_node_anchors_by_default_and_publishes_the_anchors_and_their_force(ros):  # noqa: F811
    from geometry_msgs.msg import WrenchStamped
    from rclpy.parameter import Parameter
    from visualization_msgs.msg import MarkerArray

    from dual_model_sim.sim_node import SimNode
    from msgs_py import codecs, names, qos
    from msgs_py.anchors import anchors_from_msg
    from test_sim_node import Wire

    model = _model("vessel to the border")
    node = ros.add(SimNode(context=ros.context, parameter_overrides=[  # the node's defaults, but no pins file
        Parameter("rate_hz", value=30.0), Parameter("state_dir", value="")]))
    assert node.get_parameter("solver.anchor").value == "auto"
    anchors = subscribe(ros, MarkerArray, names.anchors_topic(), qos.ANCHORS)
    force = subscribe(ros, WrenchStamped, names.touch_force_topic("anchor0"), qos.FORCE)
    wire = Wire(ros)
    wire.publish_and_wait(model)
    ros.spin_until(lambda: len(anchors) >= 1, what="the anchors")
    version, markers = anchors_from_msg(anchors.messages[-1])
    expected = find_anchors(model)
    assert version == model.version and [m.anchor_id for m in markers] == ["anchor0"]
    np.testing.assert_allclose(markers[0].points, model.particles[expected[0].particles])
    assert markers[0].why == expected[0].why
    point, direction = _side_point(model)
    wire.touch("begin", "finger", point)
    for n in range(1, 20):
        wire.touch("move", "finger", point + direction * 0.2 * MM * n)
        wire.frames_after(1)
    ros.spin_until(lambda: any(codecs.wrench_from_msg(m)[0] @ direction < -1e-3 for m in force.messages),
                   what="the anchor's reaction to the pull")
    # anchor: none at run time: the anchors go (a DELETEALL alone for the model)
    node.set_parameters([Parameter("solver.anchor", value="none")])
    ros.spin_until(lambda: not anchors_from_msg(anchors.messages[-1])[1], what="no anchors")
    assert not node.set_parameters([Parameter("solver.anchor", value="glued")])[0].successful


@pytest.mark.slow
def test_a_10_mm_pull_on_the_lv_free_wall_moves_the_ct_heart_less_than_1_mm():
    path = data_file(MMWHS)
    model = build_dual_model(load_volume(path, labels=list(MMWHS_LABELS)), particles=2100, seed=0)
    lv, rv = model.particle_label == 205, model.particle_label == 600
    direction = model.particles[lv].mean(axis=0) - model.particles[rv].mean(axis=0)
    direction /= np.linalg.norm(direction)  # from the RV to the LV: the LV's free wall faces along it
    wall = np.flatnonzero(model.vertex_label == 205)
    point = model.vertices[wall[np.argmax(model.vertices[wall] @ direction)]]
    moved = {}
    for mode in ("auto", "none"):
        sim = Simulation(model, SolverParams(anchor=mode))
        grabbed = _pull(sim, point, direction, distance=10 * MM, steps=150)
        centroid = sim.masses @ (sim.positions - model.particles) / sim.masses.sum()
        under = np.mean(sim.positions[grabbed] - model.particles[grabbed], axis=0)
        moved[mode] = (float(np.linalg.norm(centroid)), float(under @ direction))
    assert moved["auto"][0] < 1 * MM and moved["auto"][1] > 9 * MM  # the heart stays; the wall follows
    assert moved["none"][0] > 8 * MM  # floating, the pull carries it
