"""Probes through the sim node over real Fast DDS, in-process: a sphere marker presses the
model and its force points into the tissue, a retract brings the force to zero, a DELETE ends
the probe; a new model keeps the probes, a reset ends them; every bad probe marker is refused
with its reason, the running probe and the model untouched."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ros_helpers import ros, simulation_factory, subscribe  # noqa: F401
from sim_models import small_model

pytestmark = pytest.mark.ros

from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import String, UInt8MultiArray  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from dual_model_sim.contact import MAX_PROBES  # noqa: E402
from dual_model_sim.sim_node import SimNode  # noqa: E402
from msgs_py import codecs, names, probes, qos  # noqa: E402
from msgs_py.values import PROBE_ADD, PROBE_DELETE, PROBE_DELETE_ALL, ProbeCommand  # noqa: E402

RADIUS = 2e-3
#: The tip's centre above the surface point: hovering 1 mm off it, pressing 1 mm into it.
HOVER, PRESS = RADIUS + 1e-3, RADIUS - 1e-3


def make_sim(ros):
    # A tether holds the free body in place: a probe pushes, and an unheld body would drift away.
    # (The node's default anchors would hold this 14 mm blob by its bump, where the probe presses.)
    node = SimNode(context=ros.context, simulation_factory=simulation_factory(), parameter_overrides=[
        Parameter("rate_hz", value=30.0), Parameter("state_dir", value=""), Parameter("solver.anchor", value="none"),
        Parameter("solver.tether", value=True), Parameter("solver.tether_compliance", value=1e-3)])
    return ros.add(node)


class ProbeWire:
    """The probe publisher's side: markers out, the sim's probe forces and applied records in."""

    def __init__(self, ros, model):
        self.ros, self.model = ros, model
        self.markers = ros.node.create_publisher(MarkerArray, names.PROBES, qos.PROBES)
        self.forces = subscribe(ros, WrenchStamped, names.probe_force_topic(), qos.PROBE_FORCE)
        self.applied = subscribe(ros, String, f"/{names.SIM_NODE}/{names.APPLIED[2:]}", qos.APPLIED)
        self.poses = subscribe(ros, PointCloud2, names.PARTICLE_POSES, qos.POSES_SUBSCRIBER)
        index = int(np.argmax(model.vertices[:, 0]))  # the bump side: outward normal ~ +x
        self.point = np.asarray(model.vertices[index], dtype=np.float64)
        self.normal = np.array([1.0, 0.0, 0.0])

    def publish(self, *items):
        """Publish commands and raw markers as one MarkerArray."""
        markers = [probes.probe_to_marker(item) if isinstance(item, ProbeCommand) else item for item in items]
        self.ros.spin_until(lambda: self.markers.get_subscription_count() >= 1, what="the sim's /probes subscription")
        self.markers.publish(MarkerArray(markers=markers))

    def sphere(self, ns="press", marker_id=0, offset=HOVER, **kw):
        return ProbeCommand(PROBE_ADD, ns, marker_id, centre=self.point + offset * self.normal,
                            radius=kw.pop("radius", RADIUS), **kw)

    def force(self, probe, *, after=0, until=lambda f: True, what="a probe force"):
        """Spin until a force of ``probe`` received after message ``after`` satisfies ``until``."""
        def ready():
            for msg in self.forces.messages[after:]:
                name, force = probes.probe_force_from_msg(msg)
                if name == probe and until(force):
                    return (force,)
            return None
        # 30 s: the first probe of a process loads (or compiles) the contact kernels.
        return self.ros.spin_until(ready, timeout_s=30.0, what=what)[0]

    def calls(self):
        return [call for msg in self.applied.messages for call in json.loads(msg.data)["calls"]]


def start(ros, model=None):
    model = model or small_model()
    node = make_sim(ros)
    wire = ProbeWire(ros, model)
    pub = ros.node.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
    pub.publish(codecs.model_to_msg(model))
    ros.spin_until(lambda: node.session.version == model.version and len(wire.poses) > 0,
                   what="the sim's first frame of the model")
    return node, wire, pub


def pressing(force) -> bool:
    """The force on the heart points into the tissue (-x here) and is clearly there."""
    return force[0] < -1e-3 and abs(force[0]) > 2.0 * np.linalg.norm(force[1:])


def test_a_probe_presses_into_the_tissue_leaves_it_on_retract_and_ends_on_delete(ros):
    node, wire, _ = start(ros)
    wire.publish(wire.sphere(offset=HOVER))
    hover = wire.force("press/0", what="the hovering probe's first force")
    assert np.linalg.norm(hover) == 0.0  # 1 mm off the surface: nothing touched
    start_at = len(wire.forces)
    wire.publish(wire.sphere(offset=PRESS))
    pressed = wire.force("press/0", after=start_at, until=pressing, what="a force pointing into the tissue")
    assert np.linalg.norm(pressed) < 1.0  # a 1 mm press of a 14 mm blob: tens of mN, not newtons
    assert node.stats()["probes"] == 1
    # Retract: a probe does not adhere, so the force goes to zero (a grab would pull the tissue out).
    start_at = len(wire.forces)
    wire.publish(wire.sphere(offset=HOVER + 1e-3))
    wire.force("press/0", after=start_at, until=lambda f: np.linalg.norm(f) == 0.0, what="zero after the retract")
    start_at = len(wire.forces)
    wire.publish(ProbeCommand(PROBE_DELETE, "press", 0))
    ros.spin_until(lambda: node.stats()["probes"] == 0, what="the probe to end")
    wire.force("press/0", after=start_at, until=lambda f: np.linalg.norm(f) == 0.0, what="the last zero")
    # what was published up to the delete may still be on its way (the retract's zeros came every
    # frame, and one of them can satisfy the wait above): let two frames pass, then count
    frames = node.stats()["frames"]
    ros.spin_until(lambda: node.stats()["frames"] >= frames + 2, what="two frames")
    last = [force for name, force in map(probes.probe_force_from_msg, wire.forces.messages) if name == "press/0"][-1]
    assert np.linalg.norm(last) == 0.0
    count = len(wire.forces)
    frames = node.stats()["frames"]
    ros.spin_until(lambda: node.stats()["frames"] >= frames + 3, what="three more frames")
    assert len(wire.forces) == count  # an ended probe publishes nothing more
    calls = [c[0] for c in wire.calls() if c[0].startswith("probe_")]
    assert calls[0] == "probe_begin" and calls[-1] == "probe_end" and "probe_move" in calls


def test_a_pressing_capsule_pushes_with_its_tip(ros):
    _, wire, _ = start(ros)
    # The shaft points out of the surface (+x), so only the tip's hemisphere can touch.
    rod = ProbeCommand(PROBE_ADD, "rod", 1, centre=wire.point + PRESS * wire.normal, axis=wire.normal,
                       radius=RADIUS, length=0.02, friction=0.2)
    marker = probes.probe_to_marker(rod)
    assert marker.type == Marker.CYLINDER and marker.pose.position.x == pytest.approx(rod.centre[0] + 0.01)
    wire.publish(rod)
    wire.force("rod/1", until=pressing, what="the capsule's tip pressing into the tissue")
    begin = ros.spin_until(lambda: next((c for c in wire.calls() if c[0] == "probe_begin"), None),
                           what="the begin in the applied record")
    assert begin[1] == "rod/1" and begin[3] == RADIUS and begin[5] == 0.02 and begin[6] == 0.2
    np.testing.assert_allclose(begin[2], rod.centre, atol=1e-15)


def test_a_new_model_keeps_the_probes_and_a_reset_ends_them(ros):
    node, wire, pub = start(ros)
    wire.publish(wire.sphere(offset=PRESS))
    wire.force("press/0", until=pressing, what="the probe pressing")
    second = small_model(1)
    pub.publish(codecs.model_to_msg(second))
    ros.spin_until(lambda: node.session.version == second.version, what="the new model")
    assert node.stats()["probes"] == 1 and node.stats()["probes_kept_on_last_swap"] == 1
    calls = wire.calls()
    model_at = max(i for i, c in enumerate(calls) if c[0] == "model")
    ros.spin_until(lambda: any(c[0] == "probe_begin" for c in wire.calls()[model_at:]),
                   what="the probe begun again on the new simulation")
    start_at = len(wire.forces)
    reset = ros.node.create_client(Trigger, names.private_service(names.SIM_NODE, names.RESET))
    assert ros.call(reset, Trigger.Request()).success
    ros.spin_until(lambda: node.stats()["probes"] == 0, what="the reset to end the probe")
    wire.force("press/0", after=start_at, until=lambda f: np.linalg.norm(f) == 0.0, what="the last zero")
    # The reset forgot the probe on the handlers' side too: its DELETE is now an unknown id.
    wire.publish(ProbeCommand(PROBE_DELETE, "press", 0))
    ros.spin_until(lambda: node.stats().get("bad_input.unknown_probe_id", 0) == 1, what="the DELETE refused")


def test_delete_all_ends_the_probes_of_its_namespace(ros):
    node, wire, _ = start(ros)
    wire.publish(wire.sphere("a", 0), wire.sphere("a", 1, offset=HOVER + 2e-3), wire.sphere("b", 0))
    ros.spin_until(lambda: node.stats()["probes"] == 3, what="three probes")
    wire.publish(ProbeCommand(PROBE_DELETE_ALL, "a", 0))
    ros.spin_until(lambda: node.stats()["probes"] == 1, what="the probes of 'a' to end")
    assert list(node.session.probes.probes) == ["b/0"]
    wire.publish(ProbeCommand(PROBE_DELETE_ALL, "", 0))
    ros.spin_until(lambda: node.stats()["probes"] == 0, what="every probe to end")


def test_a_probe_whose_lifetime_passes_without_a_new_marker_ends(ros):
    node, wire, _ = start(ros)
    wire.publish(wire.sphere("once", 0, lifetime_s=0.3), wire.sphere("static", 0, offset=HOVER + 5e-3))
    ros.spin_until(lambda: node.stats()["probes"] == 2, what="two probes")
    # A streamed one (a device re-sending its pose) stays while its markers keep coming.
    for _ in range(8):
        wire.publish(wire.sphere("streamed", 0, offset=HOVER + 10e-3, lifetime_s=0.3))
        ros.spin_for(0.1)
    stats = node.stats()
    assert stats["probes_expired"] == 1 and set(node.session.probes.probes) == {"static/0", "streamed/0"}
    ros.spin_until(lambda: node.stats()["probes_expired"] == 2, what="the streamed one to end once it stops")
    assert list(node.session.probes.probes) == ["static/0"]  # lifetime 0: until deleted


# --------------------------------------------------------------------------- bad input


def _bad_marker(wire, case):
    """One bad marker of each kind (and the bad-input kind it must be counted as)."""
    good = probes.probe_to_marker(wire.sphere("bad", 0))
    capsule = probes.probe_to_marker(ProbeCommand(PROBE_ADD, "bad", 0, centre=wire.point + 0.01 * wire.normal,
                                                  axis=wire.normal, radius=RADIUS, length=0.01))
    if case == "non_finite":
        good.pose.position.y = float("nan")
        return good, "non_finite_probe"
    if case == "radius":
        good.scale.x = good.scale.y = good.scale.z = 0.0
        return good, "malformed_probe"
    if case == "length":
        capsule.scale.z = -0.01
        return capsule, "malformed_probe"
    if case == "axis":
        capsule.pose.orientation.x = capsule.pose.orientation.y = 0.0
        capsule.pose.orientation.z = capsule.pose.orientation.w = 0.0
        return capsule, "malformed_probe"
    if case == "friction":
        good.text = "mu=-0.3"
        return good, "malformed_probe"
    if case == "type":
        good.type = Marker.ARROW
        return good, "malformed_probe"
    if case == "frame":
        good.header.frame_id = "elsewhere"
        return good, "probe_wrong_frame"
    if case == "unknown_delete":
        return probes.probe_to_marker(ProbeCommand(PROBE_DELETE, "never", 3)), "unknown_probe_id"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["non_finite", "radius", "length", "axis", "friction", "type", "frame",
                                  "unknown_delete"])
def test_a_bad_probe_marker_is_refused_with_its_reason_and_disturbs_nothing(ros, case):
    node, wire, _ = start(ros)
    lines = []
    node._bad._warn = lines.append
    wire.publish(wire.sphere("keep", 0, offset=PRESS))
    wire.force("keep/0", until=pressing, what="the running probe pressing")
    marker, kind = _bad_marker(wire, case)
    # The bad marker shares its array with a good move of the running probe: that move still applies.
    moved = wire.sphere("keep", 0, offset=PRESS - 0.2e-3)
    wire.publish(marker, moved)
    ros.spin_until(lambda: node.stats().get(f"bad_input.{kind}", 0) == 1, what=f"the {kind} refusal",
                   detail=lambda: {k: v for k, v in node.stats().items() if k.startswith("bad_input")})
    ros.spin_until(lambda: np.allclose(node.session.probes.probes["keep/0"].centre, moved.centre),
                   what="the good move in the same array")
    stats = node.stats()
    assert stats["bad_input_total"] == 1 and stats["probes"] == 1 and stats["probes_rejected_by_solver"] == 0
    assert sum(f"[{kind}]" in line for line in lines) == 1, lines
    start_at = len(wire.forces)
    wire.force("keep/0", after=start_at, until=pressing, what="the running probe still pressing")
    frame = codecs.poses_from_msg(wire.poses.last)
    assert frame.model_version == wire.model.version and np.all(np.isfinite(frame.positions))
    # The same again: counted, not logged again (the rate limit per kind).
    wire.publish(marker)
    ros.spin_until(lambda: node.stats().get(f"bad_input.{kind}", 0) == 2, what="the repeat counted")
    assert sum(f"[{kind}]" in line for line in lines) == 1


def test_more_probes_than_the_limit_are_refused(ros):
    node, wire, _ = start(ros)
    far = [wire.sphere("many", i, offset=0.01 + 0.004 * i) for i in range(MAX_PROBES + 1)]
    wire.publish(*far)
    ros.spin_until(lambda: node.stats().get("bad_input.too_many_probes", 0) == 1, what="the 17th refused")
    ros.spin_until(lambda: node.stats()["probes"] == MAX_PROBES, what="the first 16 begun")
    assert f"many/{MAX_PROBES}" not in node.session.probes.probes
    # Ending one makes room again.
    wire.publish(ProbeCommand(PROBE_DELETE, "many", 0), far[-1])
    ros.spin_until(lambda: f"many/{MAX_PROBES}" in node.session.probes.probes, what="the 17th begun once room is made")
    assert node.stats()["bad_input.too_many_probes"] == 1
