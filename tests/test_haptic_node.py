"""The haptic node over real Fast DDS: a scripted device presses with its probe, grabs and
pins the sim's heart and feels its force; the probe's force is rendered, other probes' are
not; bad device input is refused and zeroes the force; a stop sends a zero wrench last."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ros_helpers import ros, subscribe  # noqa: F401
from sim_models import small_model

pytestmark = pytest.mark.ros

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped, WrenchStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Joy  # noqa: E402
from std_msgs.msg import UInt8MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402
from visualization_msgs.msg import InteractiveMarkerFeedback, MarkerArray  # noqa: E402

from dual_model_sim.sim_node import SimNode  # noqa: E402
from msgs_py import codecs, diagnostics, names, probes, qos  # noqa: E402
from msgs_py.values import PROBE_ADD, PROBE_DELETE  # noqa: E402
from touch_bridge.haptic_node import HapticNode  # noqa: E402
from touch_bridge.haptics import Surface  # noqa: E402
from touch_bridge.sim_device_node import HOLD_S, SimulatedDevice, surface_target  # noqa: E402

POSE, JOY, FORCE = "/test_device/pose", "/test_device/joy", "/test_device/force_command"


def _haptic(ros, **overrides):
    values = {"device.pose_topic": POSE, "device.button_topic": JOY, "device.force_topic": FORCE,
              "device.force_on_start": True, **overrides}
    return ros.add(HapticNode(context=ros.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()]))


def _sim_with_model(ros, model):
    # A tether holds the body where it is: a probe only pushes, and an unheld body would drift away.
    sim = ros.add(SimNode(context=ros.context, parameter_overrides=[
        Parameter("state_dir", value=""), Parameter("solver.tether", value=True),
        Parameter("solver.tether_compliance", value=1e-3)]))
    pub = ros.node.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
    pub.publish(codecs.model_to_msg(model))
    ros.spin_until(lambda: sim.session.version == model.version, what="the sim to take the model")
    return sim, pub


def test_a_scripted_device_presses_grabs_and_pins_and_feels_the_heart(ros):
    model = small_model(0, particles=300)
    sim, _ = _sim_with_model(ros, model)
    haptic = _haptic(ros)
    touches = subscribe(ros, InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
    markers = subscribe(ros, MarkerArray, names.PROBES, qos.PROBES)
    probe_forces = subscribe(ros, WrenchStamped, names.probe_force_topic(), qos.PROBE_FORCE)
    device = ros.add(SimulatedDevice(context=ros.context, parameter_overrides=[
        Parameter("pose_topic", value=POSE), Parameter("button_topic", value=JOY),
        Parameter("force_topic", value=FORCE), Parameter("frame_id", value="")]))
    # What the node sends, sampled from its 1 kHz output as the script plays (one busy executor
    # here takes only a few dozen of the device's 1 kHz wrenches a second, whichever it reaches).
    sent: list[tuple[float, str | None, np.ndarray]] = []

    def played():
        sent.append((time.time(), haptic.touch.mode, haptic.renderer.output.copy()))
        return device.done.is_set()

    ros.spin_until(played, timeout_s=30.0, what="the device's script")
    kinds = [codecs.touch_from_msg(m).kind for m in touches.messages]
    assert "begin" in kinds and "pin" in kinds and "unpin" in kinds and "end" in kinds
    # The free tool is a probe of the tool's radius, centred on the tool; the grab ends it.
    commands = [c for m in markers.messages for c in probes.probes_from_msg(m)]
    assert {c.probe_id for c in commands} == {"haptic0/0"}
    adds = [c for c in commands if c.kind == PROBE_ADD]
    assert len(adds) > 20 and all(c.radius == haptic.params.tool_radius for c in adds)  # (one busy executor)
    assert any(c.kind == PROBE_DELETE for c in commands)
    # Pressing 2 mm in, the probe pushes into the tissue, and the device is pushed out of it, never
    # pulled in (until the slide, which meets the surface elsewhere).
    pressed = [probes.probe_force_from_msg(m)[1] for m in probe_forces.messages]
    assert min(float(f @ device.normal) for f in pressed) < -1e-3
    start = device.loop_starts[0]
    probing = [(t - start, out @ device.normal) for t, mode, out in sent if mode == "contact" and t < start + 2.5]
    assert max(along for _, along in probing) > 1e-3  # (on a loaded machine the press may show late)
    assert min((along for t, along in probing if t < HOLD_S[1]), default=0.0) > -1e-6
    stamps = np.array([t for t, _ in device.received])
    forces = np.array([f for _, f in device.received])
    assert forces.shape[0] > 50  # in one process and executor with the sim: the rate is bench/haptics.py's
    outputs = np.linalg.norm([out for _, _, out in sent], axis=1)
    assert outputs.max() <= 3.0 + 1e-9 and np.linalg.norm(forces, axis=1).max() <= 3.0 + 1e-9  # the clamp
    # The rate limit, 0.1 N per ms of the adapter's clock (a busy executor drops some messages).
    order = np.argsort(stamps)
    steps = np.linalg.norm(np.diff(forces[order], axis=0), axis=1)
    elapsed_ms = np.diff(stamps[order]) * 1e3
    # (stamps are taken just after each tick: allow one period of offset between the two clocks)
    bad = steps > 0.1 * (elapsed_ms + 1.0) + 1e-9
    assert not bad.any(), list(zip(steps[bad], elapsed_ms[bad]))[:5]
    point, normal = surface_target(model)
    assert np.isclose(np.linalg.norm(normal), 1.0)


def _device_publishers(ros):
    return (ros.node.create_publisher(PoseStamped, POSE, 100), ros.node.create_publisher(Joy, JOY, 100))


def _pose(x, y, z, *, frame="", w=1.0):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    msg.pose.orientation.w = w
    return msg


@pytest.mark.parametrize("bad, kind", [
    (lambda: _pose(float("nan"), 0.0, 0.0), "bad_pose"),
    (lambda: _pose(0.0, 0.0, 0.0, w=0.0), "bad_pose"),
    (lambda: _pose(0.0, 0.0, 0.0, frame="elsewhere"), "wrong_frame"),
    (lambda: Joy(buttons=[1]), "few_buttons"),
])
def test_bad_device_input_is_refused_counted_and_zeroes_the_force(ros, bad, kind):
    haptic = _haptic(ros, **{"device.frame_id": "" if kind != "wrong_frame" else "base"})
    pose_pub, joy_pub = _device_publishers(ros)
    diag = subscribe(ros, DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)
    _render(haptic, [0.0, 0.0, 1.0])  # a force being rendered, as if the sim had sent one
    message = bad()
    ros.spin_until(lambda: pose_pub.get_subscription_count() and joy_pub.get_subscription_count(),
                   what="the haptic node's subscriptions")
    (joy_pub if isinstance(message, Joy) else pose_pub).publish(message)
    ros.spin_until(lambda: haptic.bad.counts.get(kind, 0) >= 1, what=f"the {kind} refusal")
    assert haptic.renderer.target(time.monotonic()).tolist() == [0.0, 0.0, 0.0]

    def reported():
        for msg in diag.messages:
            for status in msg.status:
                if status.name.startswith("palpate_haptic") and \
                        diagnostics.values_of(status).get(f"refused_{kind}") == "1":
                    return True
        return False

    ros.spin_until(reported, timeout_s=5.0, what="the refusal on /diagnostics")


def test_bursts_above_5_khz_are_refused(ros):
    haptic = _haptic(ros)
    pose_pub, _ = _device_publishers(ros)
    ros.spin_until(lambda: pose_pub.get_subscription_count(), what="the haptic node's subscription")
    for i in range(2000):  # a stream stamped 0.1 ms apart: 10 kHz (the node reads the newest pose)
        msg = _pose(0.0, 0.0, 0.05)
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1000, 100_000 * i
        pose_pub.publish(msg)
        if i % 20 == 0:
            ros.executor.spin_once(timeout_sec=0.0)
    ros.spin_until(lambda: haptic.bad.counts.get("burst", 0) > 0, what="the burst refusal")


def test_a_1_khz_stream_is_not_a_burst(ros):
    haptic = _haptic(ros)
    pose_pub, _ = _device_publishers(ros)
    ros.spin_until(lambda: pose_pub.get_subscription_count(), what="the haptic node's subscription")
    for i in range(400):  # stamped 1 ms apart, published back to back: most are dropped by depth 1
        msg = _pose(0.0, 0.0, 0.05)
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1000, 1_000_000 * i
        pose_pub.publish(msg)
        if i % 20 == 0:
            ros.executor.spin_once(timeout_sec=0.0)
    ros.spin_until(lambda: haptic._poses_in > 5, what="poses taken")
    assert haptic.bad.counts.get("burst", 0) == 0


def test_enable_force_turns_the_output_off_and_on(ros):
    haptic = _haptic(ros, **{"device.force_on_start": False})
    assert not haptic.renderer.enabled
    client = ros.node.create_client(SetBool, "/palpate_haptic/enable_force")
    response = ros.call(client, SetBool.Request(data=True))
    assert response.success and haptic.renderer.enabled
    assert ros.call(client, SetBool.Request(data=False)).success and not haptic.renderer.enabled


def _render(haptic, force):
    """Put the node's renderer in the state of a touch whose sim force is ``force``."""
    with haptic._lock:
        haptic.renderer.touch_changed("haptic0")
        haptic.renderer.on_model_version(1)
        haptic._model_version = 1
        haptic.renderer.on_sim_force(np.asarray(force, dtype=np.float64), 1, time.monotonic() + 60.0)


def test_stopping_sends_a_zero_wrench_last(ros):
    haptic = _haptic(ros)
    wrenches = subscribe(ros, WrenchStamped, FORCE, 1000)
    _render(haptic, [0.0, 0.0, 2.0])
    ros.spin_until(lambda: wrenches.messages and abs(wrenches.last.wrench.force.z) > 1.9,
                   what="the rendered force")
    haptic.stop_force()
    ros.spin_for(0.3)
    forces = [codecs.wrench_from_msg(m)[0] for m in wrenches.messages]
    assert np.linalg.norm(forces[-1]) == 0.0 and np.linalg.norm(forces[-2]) > 1.0


@pytest.mark.slow
def test_sigterm_stops_the_node_process_cleanly(tmp_path, palpate_domain):
    """The haptic node in its own process: SIGTERM ends it with status 0, the wrenches having
    flowed at about 1 kHz, the last one zero."""
    env = {**os.environ, "ROS_DOMAIN_ID": str(palpate_domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    listener = subprocess.Popen([sys.executable, "-c", _LISTEN, str(tmp_path / "last.txt")], env=env)
    node = subprocess.Popen([sys.executable, "-m", "touch_bridge.haptic_node", "--ros-args",
                             "-p", f"device.force_topic:={FORCE}", "-p", f"device.pose_topic:={POSE}",
                             "-p", "device.force_on_start:=true"], env=env)
    try:
        time.sleep(6.0)  # start-up, discovery, a few thousand wrenches
        node.send_signal(signal.SIGTERM)
        assert node.wait(timeout=10) == 0
        time.sleep(1.0)
    finally:
        listener.send_signal(signal.SIGINT)
        listener.wait(timeout=10)
        if node.poll() is None:
            node.kill()
    count, last = (tmp_path / "last.txt").read_text(encoding="utf-8").split()
    assert int(count) > 50 and float(last) == 0.0  # the rate itself: bench/haptics.py


_LISTEN = """
import signal, sys, rclpy
from rclpy.node import Node
from geometry_msgs.msg import WrenchStamped
rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
node = Node("listener")
seen = [0, None]
def on(msg):
    seen[0] += 1
    seen[1] = abs(msg.wrench.force.x) + abs(msg.wrench.force.y) + abs(msg.wrench.force.z)
node.create_subscription(WrenchStamped, "%s", on, 1000)
stop = []
signal.signal(signal.SIGINT, lambda *a: stop.append(1))
while not stop:
    rclpy.spin_once(node, timeout_sec=0.05)
open(sys.argv[1], "w").write(f"{seen[0]} {seen[1]}")
""" % FORCE


def test_the_pose_to_force_latency_is_measured_and_reported(ros):
    haptic = _haptic(ros)
    pose_pub, _ = _device_publishers(ros)
    diag = subscribe(ros, DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)
    ros.spin_until(lambda: pose_pub.get_subscription_count(), what="the haptic node's subscription")
    for i in range(20):
        msg = _pose(0.0, 0.0, 0.05 + 1e-4 * i)
        msg.header.stamp = ros.node.get_clock().now().to_msg()  # the device's clock is the system clock
        pose_pub.publish(msg)
        ros.spin_until(lambda: haptic._poses_in > i, what="the pose to arrive")

    def reported():
        for msg in diag.messages:
            for status in msg.status:
                values = diagnostics.values_of(status)
                if status.name.startswith("palpate_haptic") and "pose_to_force_ms_p99" in values:
                    return values
        return None

    values = ros.spin_until(reported, timeout_s=5.0, what="the latency on /diagnostics")
    p50, p99 = float(values["pose_to_force_ms_p50"]), float(values["pose_to_force_ms_p99"])
    assert 0.0 < p50 <= p99 < 1000.0  # a pose is rendered after it is stamped, and soon
    # at most one sample per pose: the first tick after it (two poses within one tick: the later)
    assert 0 < len(haptic._latency_ms) <= 20


def test_the_tools_probe_force_is_rendered_and_other_probes_are_not(ros):
    haptic = _haptic(ros, **{"device.sim_timeout_s": 5.0})  # no time-out while the test spins
    force_pub = ros.node.create_publisher(WrenchStamped, names.probe_force_topic(), qos.PROBE_FORCE)
    seen = subscribe(ros, WrenchStamped, names.probe_force_topic(), qos.PROBE_FORCE)
    with haptic._lock:  # a model, and the free tool above a surface: its probe begins
        haptic._model_version = 1
        haptic.renderer.on_model_version(1)
        haptic.touch.update(np.array([0.0, 0.0, 0.01]), (False, False),
                            Surface(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])), 0.0)
        haptic._changed_touch()
    assert haptic.touch.mode == "contact" and haptic.touch.active == "haptic0/0"
    ros.spin_until(lambda: force_pub.get_subscription_count() >= 2, what="the probe-force subscriptions")
    force_pub.publish(probes.probe_force_to_msg("haptic0/0", [0.0, 0.0, -0.5]))  # the heart pushed down
    ros.spin_until(lambda: haptic.renderer.target(time.monotonic())[2] > 0.4, what="the probe's force rendered")
    np.testing.assert_allclose(haptic.renderer.target(time.monotonic()), [0.0, 0.0, 0.5])  # the tool is pushed up
    force_pub.publish(probes.probe_force_to_msg("someone/0", [0.0, 0.0, -2.0]))  # another probe's
    ros.spin_until(lambda: len(seen) == 2, what="the other probe's force")
    ros.spin_for(0.1)
    np.testing.assert_allclose(haptic.renderer.target(time.monotonic()), [0.0, 0.0, 0.5])
    force_pub.publish(probes.probe_force_to_msg("haptic0/0", [0.0, 0.0, 0.0]))  # the probe left the surface
    ros.spin_until(lambda: not haptic.renderer.target(time.monotonic()).any(), what="zero once it touches nothing")
    assert haptic.renderer.reason == "the probe touches nothing"
