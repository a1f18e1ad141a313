"""msgs_py.probes: probe markers and probe forces round-trip, the capsule's tip where the
docstring says, and every malformed marker raises ValueError naming the problem."""

from __future__ import annotations

import numpy as np
import pytest

import ros_helpers  # noqa: F401  (imports rosidl outside filterwarnings=error)

from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from msgs_py import names, probes, qos  # noqa: E402
from msgs_py.codecs import NonFiniteError  # noqa: E402
from msgs_py.values import PROBE_ADD, PROBE_DELETE, PROBE_DELETE_ALL, ProbeCommand, probe_id  # noqa: E402


def _wire(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def _capsule(rng) -> ProbeCommand:
    axis = rng.normal(size=3)
    return ProbeCommand(PROBE_ADD, "tool", 7, centre=rng.normal(size=3) * 0.05, axis=axis / np.linalg.norm(axis),
                        radius=0.0025, length=0.04, friction=0.3, lifetime_s=0.5)


def test_sphere_and_capsule_round_trip_through_serialization():
    rng = np.random.default_rng(5)
    sphere = ProbeCommand(PROBE_ADD, "haptic0", 0, centre=np.array([0.01, -0.02, 0.03]), radius=0.003)
    capsules = [_capsule(rng) for _ in range(20)]
    ends = [ProbeCommand(PROBE_DELETE, "tool", 7), ProbeCommand(PROBE_DELETE_ALL, "", 0)]
    back = probes.probes_from_msg(_wire(probes.probes_to_msg([sphere, *capsules, *ends])))
    assert [c.kind for c in back] == [PROBE_ADD] * 21 + [PROBE_DELETE, PROBE_DELETE_ALL]
    assert back[0].probe_id == "haptic0/0" and back[0].length == 0.0 and back[0].friction == 0.0
    np.testing.assert_array_equal(back[0].centre, sphere.centre)
    assert back[0].radius == sphere.radius
    for given, got in zip(capsules, back[1:21]):
        assert got.probe_id == "tool/7" and got.shape == pytest.approx(given.shape, rel=1e-15)
        np.testing.assert_allclose(got.centre, given.centre, atol=1e-15)
        np.testing.assert_allclose(got.axis, given.axis, atol=1e-15)
        assert got.frame_id == names.DEFAULT_FRAME_ID and got.lifetime_s == 0.5
    assert back[-2].probe_id == "tool/7" and back[-1].ns == ""


def test_the_capsule_tip_is_the_position_minus_half_the_length_along_z():
    marker = Marker(ns="rod", id=1, type=Marker.CYLINDER, action=Marker.ADD)
    marker.header.frame_id = names.DEFAULT_FRAME_ID
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = 0.1, 0.2, 0.3
    # A quarter turn about +Y turns +Z onto +X.
    marker.pose.orientation.y = marker.pose.orientation.w = np.sqrt(0.5)
    marker.scale.x = marker.scale.y = 0.004
    marker.scale.z = 0.02
    command = probes.probe_from_marker(marker)
    np.testing.assert_allclose(command.axis, [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(command.centre, [0.09, 0.2, 0.3], atol=1e-15)  # 10 mm back along -Z
    assert (command.radius, command.length) == (0.002, 0.02)
    # A shaft pointing straight down (-Z, the tip up) needs the half turn, not a shortest arc.
    down = probes.probe_to_marker(ProbeCommand(PROBE_ADD, "rod", 2, centre=np.zeros(3),
                                               axis=np.array([0.0, 0.0, -1.0]), radius=0.001, length=0.01))
    assert down.pose.position.z == pytest.approx(-0.005)
    np.testing.assert_allclose(probes.probe_from_marker(down).axis, [0.0, 0.0, -1.0], atol=1e-15)


def test_encoded_markers_are_what_rviz_draws():
    marker = probes.probe_to_marker(ProbeCommand(PROBE_ADD, "p", 3, centre=np.zeros(3), radius=0.002, friction=0.25))
    assert (marker.type, marker.action) == (Marker.SPHERE, Marker.ADD)
    assert (marker.scale.x, marker.scale.y, marker.scale.z) == (0.004, 0.004, 0.004)
    assert marker.color.a > 0.0 and marker.text == "mu=0.25"
    assert probes.probe_from_marker(marker).friction == 0.25


def _sphere(**changes) -> Marker:
    marker = Marker(ns="p", id=1, type=Marker.SPHERE, action=Marker.ADD)
    marker.scale.x = marker.scale.y = marker.scale.z = 0.004
    for name, value in changes.items():
        target, field = (marker, name) if "." not in name else (
            {"position": marker.pose.position, "orientation": marker.pose.orientation,
             "scale": marker.scale, "lifetime": marker.lifetime}[name.split(".")[0]], name.split(".")[1])
        setattr(target, field, value)
    return marker


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("changes, error, message", [
    ({"position.x": NAN}, NonFiniteError, "position"),
    ({"orientation.z": INF}, NonFiniteError, "orientation"),
    ({"scale.x": NAN}, NonFiniteError, "scale"),
    ({"scale.x": 0.0, "scale.y": 0.0, "scale.z": 0.0}, ValueError, "diameter .* > 0"),
    ({"scale.x": -0.004, "scale.y": -0.004, "scale.z": -0.004}, ValueError, "diameter .* > 0"),
    ({"scale.z": 0.006}, ValueError, r"SPHERE's scale must be \(d, d, d\)"),
    ({"orientation.w": 0.0}, ValueError, "zero quaternion"),
    ({"text": "mu=-0.1"}, ValueError, "friction .* >= 0"),
    ({"text": "mu=nan"}, NonFiniteError, "friction"),
    ({"text": "mu=lots"}, ValueError, "no number"),
    ({"text": "hello"}, ValueError, "text must be empty or mu="),
    ({"type": Marker.ARROW}, ValueError, "is not SPHERE"),
    ({"action": 1}, ValueError, "action 1 is not ADD"),
    ({"ns": "x" * 300}, ValueError, "longer than"),
    ({"lifetime.sec": -1}, ValueError, "lifetime must be >= 0"),
])
def test_a_malformed_sphere_marker_raises(changes, error, message):
    with pytest.raises(error, match=message):
        probes.probe_from_marker(_sphere(**changes))


@pytest.mark.parametrize("scale, message", [
    ((0.004, 0.004, 0.0), r"shaft length .* > 0"),
    ((0.004, 0.004, -0.01), r"shaft length .* > 0"),
    ((0.004, 0.002, 0.01), "must agree"),
])
def test_a_malformed_capsule_marker_raises(scale, message):
    marker = _sphere(type=Marker.CYLINDER)
    marker.scale.x, marker.scale.y, marker.scale.z = scale
    with pytest.raises(ValueError, match=message):
        probes.probe_from_marker(marker)


def test_a_bad_marker_in_an_array_is_named_by_its_index():
    msg = MarkerArray(markers=[_sphere(), _sphere(**{"position.y": NAN})])
    with pytest.raises(NonFiniteError, match=r"markers\[1\]"):
        probes.probes_from_msg(msg)


@pytest.mark.parametrize("command, message", [
    (ProbeCommand(PROBE_ADD, "p", 0, centre=np.zeros(3), radius=0.0), "radius must be > 0"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=np.zeros(3), radius=-1.0), "radius must be > 0"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=np.zeros(3), radius=INF), "radius must be finite"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=np.zeros(3), radius=0.001, length=-0.01), "length must be >= 0"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=np.zeros(3), radius=0.001, friction=-0.5), "friction must be >= 0"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=np.zeros(3), radius=0.001, axis=np.zeros(3)), "axis is zero"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=[0.0, NAN, 0.0], radius=0.001), "centre contains NaN"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=None, radius=0.001), "centre must be 3 numbers"),
    (ProbeCommand(PROBE_ADD, "p", 0, centre=np.zeros(3), radius=0.001, lifetime_s=-1.0), "lifetime must be >= 0"),
    (ProbeCommand("poke", "p", 0), "kind must be one of"),
    (ProbeCommand(PROBE_DELETE, "p", 2**31), "int32"),
])
def test_the_encoder_refuses_what_the_decoder_would(command, message):
    with pytest.raises(ValueError, match=message):
        probes.probe_to_marker(command)


def test_probe_force_round_trip_names_the_probe_in_its_frame():
    msg = _wire(probes.probe_force_to_msg("haptic0/0", [0.0, 0.0, -0.25]))
    assert isinstance(msg, WrenchStamped)
    assert msg.header.frame_id == "palpate_model/probe/haptic0/0"
    probe, force = probes.probe_force_from_msg(msg)
    assert probe == probe_id("haptic0", 0) and force.tolist() == [0.0, 0.0, -0.25]
    with pytest.raises(ValueError, match="is not 'palpate_model/probe/'"):
        probes.probe_force_from_msg(probes.probe_force_to_msg("a/1", [0.0, 0.0, 0.0], frame_id="elsewhere"))
    bad = probes.probe_force_to_msg("a/1", [0.0, 0.0, 0.0])
    bad.wrench.force.x = NAN
    with pytest.raises(NonFiniteError):
        probes.probe_force_from_msg(bad)


def test_the_force_topic_holds_four_frames_of_the_most_probes():
    from dual_model_sim.contact import MAX_PROBES

    assert qos.PROBE_FORCE.depth >= 4 * MAX_PROBES
    assert names.probe_force_topic() == "/palpate_sim/probe_force"
    assert names.probe_force_topic("sim2", "/lab") == "/lab/sim2/probe_force"
