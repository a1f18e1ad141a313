"""Sim node with real Fast DDS, in-process: poses at the set rate, touch, pins, model swaps,
run-time parameters, and every kind of bad input on the wire."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ros_helpers import FakeSimulation, ros, simulation_factory, subscribe  # noqa: F401
from sim_models import small_model

pytestmark = pytest.mark.ros

from rcl_interfaces.msg import ParameterType  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402
from std_msgs.msg import UInt8MultiArray  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from visualization_msgs.msg import InteractiveMarkerFeedback  # noqa: E402

from msgs_py import model_file  # noqa: E402
from dual_model_sim.sim_node import SimNode  # noqa: E402
from msgs_py import codecs, names, qos  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "config"


def make_sim(ros, *, rate_hz: float = 30.0, factory=None, **overrides):
    # No pins file unless a test asks for one: another test's sim on the same model
    # version must not pick it up.
    overrides.setdefault("state_dir", "")
    # These tests drive the node's mechanics on a 14 mm blob; where the node anchors a heart by
    # default (solver.anchor auto) is tests/test_anchors.py's: here it floats unless a test says.
    overrides.setdefault("solver.anchor", "none")
    params = [Parameter("rate_hz", value=float(rate_hz))]
    params += [Parameter(k, value=v) for k, v in overrides.items()]
    node = SimNode(context=ros.context, parameter_overrides=params,
                   simulation_factory=factory or simulation_factory())
    return ros.add(node)


class Wire:
    """The probe's side of the sim's topics."""

    def __init__(self, ros):
        self.ros = ros
        self.model_pub = ros.node.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
        self.touch_pub = ros.node.create_publisher(InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
        self.poses = subscribe(ros, PointCloud2, names.PARTICLE_POSES, qos.POSES_SUBSCRIBER)
        self.rest: np.ndarray | None = None  # rest particles of the last model published

    def publish_model(self, model):
        self.rest = np.asarray(model.particles)
        self.model_pub.publish(codecs.model_to_msg(model))

    def touch(self, kind, touch_id, point=None, **kw):
        self.touch_pub.publish(codecs.touch_to_msg(kind, touch_id, point, **kw))

    def publish_and_wait(self, model):
        """Publish ``model`` and spin until the sim's first frame of it; that frame."""
        self.publish_model(model)
        return self.frame(version=model.version)

    def frame(self, *, version=None, after=0):
        """Spin until a poses frame (of ``version``) arrives after index ``after``; decoded."""
        def ready():
            for msg in self.poses.messages[after:]:
                frame = codecs.poses_from_msg(msg)
                if version is None or frame.model_version == version:
                    return frame
            return None
        return self.ros.spin_until(ready, what=f"poses of model version {version}")

    def frames_after(self, count, *, version=None):
        start = len(self.poses)
        self.ros.spin_until(lambda: len(self.poses) >= start + count, what=f"{count} pose frames")
        frames = [codecs.poses_from_msg(m) for m in self.poses.messages[start:]]
        return [f for f in frames if version is None or f.model_version == version]


def surface_point(model) -> np.ndarray:
    """A surface vertex far out along +x (the bump side)."""
    return np.asarray(model.vertices[int(np.argmax(model.vertices[:, 0]))], dtype=np.float64)


def wait_moved(wire, point, displacement, *, version, tol=0.5, node=None):
    """Spin until the particle nearest ``point`` has moved by most of ``displacement``."""
    goal = float(np.linalg.norm(displacement))

    def moved():
        if not wire.poses.messages:
            return None
        frame = codecs.poses_from_msg(wire.poses.last)
        if frame.model_version != version:
            return None
        rest = wire.rest
        index = int(np.argmin(np.linalg.norm(rest - point, axis=1)))
        shift = frame.positions[index] - rest[index]
        return frame if np.dot(shift, displacement) / goal > tol * goal else None
    def detail():
        last = codecs.poses_from_msg(wire.poses.last) if wire.poses.messages else None
        index = int(np.argmin(np.linalg.norm(wire.rest - point, axis=1)))
        shift = None if last is None else (last.positions[index] - wire.rest[index]).tolist()
        return f"frames {len(wire.poses)}, last version {getattr(last, 'model_version', None)}, " \
               f"shift {shift}, node {node.stats() if node is not None else '?'}"
    return wire.ros.spin_until(moved, what="the touched particle to follow the finger", detail=detail)


# --------------------------------------------------------------------------- parameters


def test_params_file_loads_and_every_parameter_is_documented(ros):
    node = ros.add(SimNode(context=ros.context, cli_args=["--ros-args", "--params-file", str(CONFIG / "sim.yaml"),
                                                          "-p", "solver.damping:=4.5"],
                           simulation_factory=FakeSimulation))
    assert node.get_parameter("rate_hz").value == 60.0
    assert node.get_parameter("solver.damping").value == 4.5  # the command line wins over the file
    assert list(node.get_parameter("solver.gravity").value) == [0.0, 0.0, 0.0]
    for name, parameter in node._parameters.items():
        if name == "use_sim_time":
            continue
        descriptor = node.describe_parameter(name)
        assert descriptor.description, name
        if descriptor.type in (ParameterType.PARAMETER_INTEGER, ParameterType.PARAMETER_DOUBLE) \
                and name not in ("solver.tether_compliance",):
            assert descriptor.integer_range or descriptor.floating_point_range, name


def test_run_time_parameters_validated(ros):
    node = make_sim(ros, factory=FakeSimulation)
    ok = node.set_parameters([Parameter("solver.damping", value=7.0)])[0]
    assert ok.successful
    refused = node.set_parameters([Parameter("solver.damping", value=-1.0)])[0]
    assert not refused.successful and "damping" in refused.reason
    refused = node.set_parameters([Parameter("solver.time_step", value=0.0)])[0]
    assert not refused.successful and "time_step" in refused.reason
    refused = node.set_parameters([Parameter("solver.iterations", value=0)])[0]
    assert not refused.successful
    refused = node.set_parameters([Parameter("rate_hz", value=5000.0)])[0]
    assert not refused.successful
    assert node.set_parameters([Parameter("rate_hz", value=40.0)])[0].successful
    assert node.get_parameter("solver.damping").value == 7.0
    assert node._params.damping == 7.0


# --------------------------------------------------------------------------- poses, touch, pins


@pytest.mark.parametrize("clock", ["thread", "timer"])
def test_poses_at_the_set_rate(ros, clock):
    # The stand-in solver steps in microseconds, so the stamps show the timer's period
    # even on a busy machine; the real solver's cost is bench/wire.py's business.
    model = small_model()
    node = make_sim(ros, rate_hz=30.0, factory=FakeSimulation, step_clock=clock)
    assert node.stats()["step_clock"] == clock
    assert node.step_period_s == pytest.approx(1 / 30.0)
    wire = Wire(ros)
    frame = wire.publish_and_wait(model)
    assert frame.positions.shape == (model.n_particles, 3)
    assert frame.frame_id == names.DEFAULT_FRAME_ID
    frames = wire.frames_after(16, version=model.version)
    stamps = np.array([f.stamp.sec + 1e-9 * f.stamp.nanosec for f in frames])
    # The median interval between stamps is the period (robust to a few late frames).
    assert np.median(np.diff(stamps)) == pytest.approx(1 / 30.0, rel=0.25)
    assert node.set_parameters([Parameter("rate_hz", value=20.0)])[0].successful
    assert node.step_period_s == pytest.approx(1 / 20.0)


def test_touch_moves_particles(ros):
    model = small_model()
    node = make_sim(ros, rate_hz=30.0)
    wire = Wire(ros)
    wire.publish_and_wait(model)
    point = surface_point(model)
    displacement = np.array([0.004, 0.0, 0.0])
    wire.touch("begin", "finger", point)
    wire.touch("move", "finger", point + displacement)
    wait_moved(wire, point, displacement, version=model.version, node=node)


def test_pin_survives_mouse_up_and_clear_pins_releases(ros):
    model = small_model()
    # A tether to the rest pose keeps the body in place once the pin lets go.
    node = make_sim(ros, rate_hz=30.0, **{"solver.tether": True, "solver.tether_compliance": 1e-3})
    wire = Wire(ros)
    wire.publish_and_wait(model)
    point = surface_point(model)
    displacement = np.array([0.0, 0.0, 0.004])
    wire.touch("begin", "f1", point)
    wire.touch("move", "f1", point + displacement)
    wire.touch("pin", "f1")
    wait_moved(wire, point, displacement, version=model.version, node=node)
    wire.touch("end", "f1")
    ros.spin_until(lambda: not node.stats()["touches"], what="the touch to end")
    # Still held after MOUSE_UP: several frames later the particle is displaced.
    for frame in wire.frames_after(10, version=model.version)[-3:]:
        index = int(np.argmin(np.linalg.norm(wire.rest - point, axis=1)))
        assert (frame.positions[index] - wire.rest[index])[2] > 0.002
    assert node.stats()["pins"] == 1
    client = ros.node.create_client(Trigger, names.private_service(names.SIM_NODE, names.CLEAR_PINS))
    response = ros.call(client, Trigger.Request())
    assert response.success and "1 pin" in response.message

    def released():
        frame = codecs.poses_from_msg(wire.poses.last)
        index = int(np.argmin(np.linalg.norm(wire.rest - point, axis=1)))
        return abs((frame.positions[index] - wire.rest[index])[2]) < 0.001
    ros.spin_until(released, what="the pinned particle to return after clear_pins")
    reset = ros.node.create_client(Trigger, names.private_service(names.SIM_NODE, names.RESET))
    assert ros.call(reset, Trigger.Request()).success


def test_new_model_version_replaces_old_cleanly(ros):
    first, second = small_model(0), small_model(1)
    assert first.version != second.version
    node = make_sim(ros, rate_hz=30.0)
    wire = Wire(ros)
    wire.publish_and_wait(first)
    point = surface_point(first)
    wire.touch("begin", "kept", point)
    wire.touch("pin", "kept")
    far = np.asarray(first.vertices[int(np.argmin(first.vertices[:, 0]))])
    wire.touch("begin", "active", far)
    ros.spin_until(lambda: node.stats()["touches"] == 2, what="two touches")
    wire.frames_after(2)
    # A shifted copy of the model: the pins' particles are gone from it.
    shifted = first.replace(particles=first.particles + [0.5, 0.0, 0.0], vertices=first.vertices + [0.5, 0.0, 0.0])
    wire.publish_model(second)
    ros.spin_until(lambda: node.stats()["model_version"] == second.version, what="the swap")
    assert node.pin_report == {"kept": ["kept"], "dropped": []}
    assert node.stats()["touches"] == 0 and node.stats()["pins"] == 1
    frames = wire.frames_after(5)
    versions = [f.model_version for f in frames]
    # Once the new version shows up, the old one never comes back.
    first_new = versions.index(second.version)
    assert all(v == second.version for v in versions[first_new:])
    assert all(f.positions.shape == (second.n_particles, 3) for f in frames[first_new:])

    wire.publish_model(shifted)
    ros.spin_until(lambda: node.stats()["model_version"] == shifted.version, what="the second swap")
    assert node.pin_report == {"kept": [], "dropped": ["kept"]}
    assert node.stats()["pins"] == 0
    # A touch that names the gone model version is refused.
    wire.touch("begin", "late", point, model_version=first.version)
    ros.spin_until(lambda: node.stats().get("bad_input.stale_model_version", 0) == 1, what="stale touch refused")


# --------------------------------------------------------------------------- bad input on the wire


def _newer_format_payload(model) -> bytes:
    source = zipfile.ZipFile(io.BytesIO(model_file.to_bytes(model)))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as target:
        for item in source.infolist():
            data = source.read(item)
            if item.filename == "format_version.npy":
                buffer = io.BytesIO()
                np.save(buffer, np.array(model_file.FORMAT_VERSION + 1, dtype=np.int64))
                data = buffer.getvalue()
            target.writestr(item, data)
    return out.getvalue()


def test_every_bad_input_is_counted_logged_once_and_ignored(ros):
    model = small_model()
    node = make_sim(ros, rate_hz=30.0)
    lines = []
    node._bad._warn = lines.append
    wire = Wire(ros)

    # Malformed, truncated and newer-format /dual_model payloads before any good one.
    # (depth-1 latched topic: wait for each before sending the next)
    ros.spin_until(lambda: wire.model_pub.get_subscription_count() >= 1, what="sim subscription")
    garbage = UInt8MultiArray()
    garbage.data = bytes(range(256)) * 4
    wire.model_pub.publish(garbage)
    ros.spin_until(lambda: node.stats().get("bad_input.malformed_model", 0) >= 1, what="garbage counted")
    good = codecs.model_to_msg(model)
    truncated = codecs.model_to_msg(model)
    truncated.data = good.data[: len(good.data) // 2]
    wire.model_pub.publish(truncated)
    ros.spin_until(lambda: node.stats().get("bad_input.malformed_model", 0) >= 2, what="truncated counted")
    newer = UInt8MultiArray()
    newer.data = _newer_format_payload(model)
    wire.model_pub.publish(newer)
    ros.spin_until(lambda: node.stats().get("bad_input.model_newer_format", 0) >= 1, what="newer counted")
    assert node.stats()["model_version"] == "none"

    wire.publish_and_wait(model)
    point = surface_point(model)
    nan = np.array([np.nan, 0.0, 0.0])
    wire.touch("end", "ghost")                          # unknown touch id
    wire.touch("move", "early", point)                  # MOVE before BEGIN
    bad = codecs.touch_to_msg("begin", "nan", point)
    bad.mouse_point.x = float("nan")                   # NaN coordinates
    wire.touch_pub.publish(bad)
    inf = codecs.touch_to_msg("move", "nan", point)
    inf.pose.position.y = float("inf")
    wire.touch_pub.publish(inf)
    wire.touch("begin", "old", point, model_version=(model.version + 1) % 2**32)  # gone model version
    kinds = ("unknown_touch_id", "move_before_begin", "non_finite_touch", "stale_model_version")
    ros.spin_until(lambda: all(node.stats().get(f"bad_input.{k}", 0) >= 1 for k in kinds),
                   what="each bad touch counted")
    del nan
    # A second round of the same: counted, not logged again (rate limit per kind).
    wire.touch("end", "ghost")
    wire.touch("move", "early", point)
    ros.spin_until(lambda: node.stats()["bad_input.unknown_touch_id"] >= 2
                   and node.stats()["bad_input.move_before_begin"] >= 2, what="repeat counted")
    for kind in kinds + ("malformed_model", "model_newer_format"):
        assert sum(f"[{kind}]" in line for line in lines) == 1, (kind, lines)
    # The node still runs on the good model.
    assert node.stats()["model_version"] == model.version
    frames = wire.frames_after(3, version=model.version)
    assert frames and all(np.all(np.isfinite(f.positions)) for f in frames)


def test_touch_flood_keeps_queue_bounded_and_rate(ros):
    model = small_model()
    node = make_sim(ros, rate_hz=30.0, queue_size=8, factory=FakeSimulation)
    wire = Wire(ros)
    wire.publish_and_wait(model)
    point = surface_point(model)
    fingers = [f"f{i}" for i in range(20)]  # more fingers than queue slots
    for finger in fingers:
        wire.touch("begin", finger, point)
    # Moves as fast as this process can publish them, while the same executor serves the
    # node: the queue must stay bounded and the step timer must keep its turn.
    start = node.stats()["frames"]
    published = 0
    while node.stats()["frames"] < start + 10:
        for finger in fingers:
            wire.touch("move", finger, point + [0.0, 0.0, 1e-4 * (published % 20)])
            published += 1
        for _ in range(len(fingers)):
            ros.executor.spin_once(timeout_sec=0.0)
    stats = node.stats()
    assert stats["queue_high_water"] <= 8
    assert published > 2 * (stats["frames"] - start)  # a flood: many events per step
    # Every begin was either admitted or refused with a count; nothing vanished silently.
    assert 1 <= stats["touches"] <= len(fingers)
    if stats["touches"] < len(fingers):
        assert stats["bad_input.queue_full"] >= len(fingers) - stats["touches"]


# --------------------------------------------------------------------------- touch time-out, persisted pins


def test_a_touch_not_heard_of_times_out_keep_alive_holds_it_pins_never(ros):
    model = small_model()
    node = make_sim(ros, rate_hz=30.0, touch_timeout_s=0.6, factory=FakeSimulation)
    wire = Wire(ros)
    wire.publish_and_wait(model)
    point = surface_point(model)
    wire.touch("begin", "held", point)
    wire.touch("begin", "pinned", point)
    wire.touch("pin", "pinned")
    ros.spin_until(lambda: node.stats()["touches"] == 2, what="two touches")
    # KEEP_ALIVE (what the bridge and RViz send while a finger rests) keeps "held" going.
    for _ in range(8):
        wire.touch("keep_alive", "held")
        wire.touch("keep_alive", "someone_elses_marker")  # an unknown id: ignored, not an error
        ros.spin_for(0.2)
    stats = node.stats()
    assert stats["touches"] == 2 and stats["touches_timed_out"] == 0 and stats["bad_input_total"] == 0
    # Silence: the unpinned touch ends as if MOUSE_UP had come; the pinned one stays.
    ros.spin_until(lambda: node.stats()["touches_timed_out"] == 1, timeout_s=5.0, what="the time-out")
    ros.spin_for(1.0)
    stats = node.stats()
    assert stats["touches"] == 1 and stats["pins"] == 1 and stats["touches_timed_out"] == 1
    assert "held" not in node.session.simulation.touches and "pinned" in node.session.simulation.touches


def test_touch_timeout_zero_never_ends_a_touch(ros):
    model = small_model()
    node = make_sim(ros, rate_hz=30.0, touch_timeout_s=0.0, factory=FakeSimulation)
    wire = Wire(ros)
    wire.publish_and_wait(model)
    wire.touch("begin", "f", surface_point(model))
    ros.spin_until(lambda: node.stats()["touches"] == 1, what="the touch")
    ros.spin_for(1.0)
    assert node.stats()["touches"] == 1 and node.stats()["touches_timed_out"] == 0


def test_pins_file_round_trip_and_refusals():
    from dual_model_sim.session import pins_from_json, pins_to_json

    pins = {"a": (np.array([0.0, 1e-3, 2.0]), np.array([1.0, 2.0, 3.0])), "b": (np.zeros(3), np.ones(3))}
    back = pins_from_json(pins_to_json(7, pins), 7)
    assert set(back) == {"a", "b"}
    for key in pins:
        assert np.array_equal(back[key][0], pins[key][0]) and np.array_equal(back[key][1], pins[key][1])
    with pytest.raises(ValueError, match="model version"):
        pins_from_json(pins_to_json(7, pins), 8)
    bad = [b"", b"[]", b'{"format": 1, "model_version": 7, "pins": {}}',
           b'{"format": 1, "model_version": 7, "pins": [{"id": "", "anchor_rest": [0,0,0], "target": [0,0,0]}]}',
           b'{"format": 1, "model_version": 7, "pins": [{"id": "a", "anchor_rest": [0,0], "target": [0,0,0]}]}',
           b'{"format": 1, "model_version": 7, "pins": [{"id": "a", "anchor_rest": [0,0,NaN], "target": [0,0,0]}]}',
           b"\xff\xfe"]
    for data in bad:
        with pytest.raises(ValueError, match="pins file"):
            pins_from_json(data, 7)


def test_pins_persist_and_come_back_after_a_crash(ros, tmp_path):
    import shutil

    model = small_model()
    node = make_sim(ros, rate_hz=30.0, state_dir=str(tmp_path / "state"))
    wire = Wire(ros)
    wire.publish_and_wait(model)
    point = surface_point(model)
    displacement = np.array([0.0, 0.0, 0.004])
    wire.touch("begin", "f1", point)
    wire.touch("move", "f1", point + displacement)
    wire.touch("pin", "f1")
    wire.touch("end", "f1")
    wait_moved(wire, point, displacement, version=model.version, node=node)
    path = tmp_path / "state" / f"palpate_sim-pins-{model.version}.json"
    ros.spin_until(path.is_file, what="the pins file")
    from dual_model_sim.session import pins_from_json

    saved = pins_from_json(path.read_bytes(), model.version)
    assert set(saved) == {"f1"} and np.allclose(saved["f1"][1], point + displacement)
    assert not [p for p in path.parent.iterdir() if p != path], "no temporary file left"
    crashed = tmp_path / "crashed.json"
    shutil.copy(path, crashed)  # what a SIGKILL leaves behind
    ros.nodes.remove(node)
    ros.executor.remove_node(node)
    node.destroy_node()
    assert not path.exists(), "a clean stop removes the pins file"
    shutil.copy(crashed, path)

    restarted = make_sim(ros, rate_hz=30.0, state_dir=str(tmp_path / "state"))
    wire.publish_model(model)  # the latched model, as after a restart
    ros.spin_until(lambda: restarted.stats()["pins"] == 1, what="the restored pin")
    assert restarted.stats()["pins_restored"] == 1 and restarted.stats()["touches"] == 0
    wait_moved(wire, point, displacement, version=model.version, node=restarted)
    # An unpin is persisted too (rate-limited, from the step).
    wire.touch("unpin", "f1")
    ros.spin_until(lambda: path.is_file() and not pins_from_json(path.read_bytes(), model.version),
                   what="the unpin in the pins file")


def test_state_dir_that_is_a_file_is_refused(ros, tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="state_dir"):
        SimNode(context=ros.context, parameter_overrides=[Parameter("state_dir", value=str(tmp_path / "file"))])


def _hold_model_decoding(monkeypatch):
    """Make the sim's model decoding wait for the returned event; the names of the
    threads it ran in are collected in the returned list."""
    import threading

    from dual_model_sim import sim_node

    gate, threads, real = threading.Event(), [], codecs.model_from_msg

    def held(msg):
        threads.append(threading.current_thread().name)
        gate.wait(30.0)
        return real(msg)

    monkeypatch.setattr(sim_node.codecs, "model_from_msg", held)
    return gate, threads


def _running_on_the_first_of_two_models(ros):
    first, second = small_model(0), small_model(1)
    node = make_sim(ros, rate_hz=30.0)
    wire = Wire(ros)
    wire.publish_and_wait(first)
    return node, wire, first, second


def test_a_new_model_is_decoded_off_the_executor_and_touches_for_it_wait(ros, monkeypatch):
    node, wire, first, second = _running_on_the_first_of_two_models(ros)
    gate, threads = _hold_model_decoding(monkeypatch)
    wire.publish_model(second)
    ros.spin_until(lambda: threads, what="the decoding of the new model")
    # While it decodes, this executor (the test's) keeps running the sim: frames of the
    # old model keep coming, and a touch for the new version waits instead of being refused.
    assert all(f.model_version == first.version for f in wire.frames_after(3))
    wire.touch("begin", "early", surface_point(second), model_version=second.version)
    ros.spin_until(lambda: node.stats()["touches_waiting_for_model"] == 1, what="the touch waiting for its model")
    gate.set()
    ros.spin_until(lambda: node.stats()["model_version"] == second.version and node.stats()["touches"] == 1,
                   what="the new model with the early touch")
    assert node.stats().get("bad_input.stale_model_version", 0) == 0
    assert node.stats()["touches_waiting_for_model"] == 0
    assert threads == ["sim-prepare"]


def test_a_model_that_fails_to_decode_refuses_the_touches_waiting_for_it(ros, monkeypatch):
    node, wire, first, second = _running_on_the_first_of_two_models(ros)
    wire.touch("begin", "held", surface_point(first))
    ros.spin_until(lambda: node.stats()["touches"] == 1, what="a touch on the first model")
    gate, threads = _hold_model_decoding(monkeypatch)
    broken = codecs.model_to_msg(second)
    broken.data = broken.data[:200]  # the label still announces the second version
    wire.model_pub.publish(broken)
    ros.spin_until(lambda: threads, what="the decoding of the broken model")
    wire.touch("begin", "early", surface_point(second), model_version=second.version)
    ros.spin_until(lambda: node.stats()["touches_waiting_for_model"] == 1, what="the touch waiting for its model")
    gate.set()
    ros.spin_until(lambda: node.stats().get("bad_input.stale_model_version", 0) == 1, what="the waiting touch refused")
    stats = node.stats()
    assert stats.get("bad_input.malformed_model", 0) == 1
    assert stats["model_version"] == first.version and stats["touches"] == 1, "the old model and its touch stay"
    assert all(f.model_version == first.version for f in wire.frames_after(3))
