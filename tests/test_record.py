"""Recording a run as ROS 2 MCAP and replaying it exactly: every pose frame, bit for bit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ros_helpers import ros  # noqa: F401
from sim_models import small_model

pytestmark = pytest.mark.ros

from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import String, UInt8MultiArray  # noqa: E402
from visualization_msgs.msg import InteractiveMarkerFeedback  # noqa: E402

from dual_model_sim.sim_node import SimNode  # noqa: E402
from msgs_py import codecs, names, qos  # noqa: E402
from palpate import recording  # noqa: E402
from palpate.record import Recorder  # noqa: E402
from palpate.replay import APPLIED_TOPIC, TOLERANCE_M, info, replay, replay_recording  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _scripted_run(ros, path: Path) -> None:
    """A pull, a pin, a second model version (what a cut publishes) and a pull on it, recorded."""
    sim = ros.add(SimNode(context=ros.context, parameter_overrides=[
        Parameter("rate_hz", value=60.0), Parameter("state_dir", value="")]))
    recorder = ros.add(Recorder(path, context=ros.context))
    model_pub = ros.node.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
    touch_pub = ros.node.create_publisher(InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
    first, second = small_model(0, particles=200), small_model(1, particles=200)
    ros.spin_until(lambda: recorder.count_publishers(names.PARTICLE_POSES) > 0, what="the recorder to see the sim")
    # the recorder takes the sim's own topics as it discovers them: wait for it, so that it holds step 0
    ros.spin_until(lambda: sim.count_subscribers(APPLIED_TOPIC) > 0, what="the recorder to take the applied events")
    model_pub.publish(codecs.model_to_msg(first))
    ros.spin_until(lambda: recorder.writer.counts[APPLIED_TOPIC] > 5, what="recorded steps")
    point = first.particles[np.argmax(first.particles[:, 2])]

    def touch(kind, touch_id, at=None, version=None):
        touch_pub.publish(codecs.touch_to_msg(kind, touch_id, at, model_version=version))
        ros.spin_for(0.05)

    touch("begin", "pull", point, first.version)
    for i in range(1, 8):
        touch("move", "pull", point + [0.0, 0.0, 0.6e-3 * i])
    touch("pin", "pull")
    touch("end", "pull")
    ros.spin_for(0.2)
    model_pub.publish(codecs.model_to_msg(second))  # the pin is carried over to the new version
    ros.spin_until(lambda: sim.session.version == second.version, what="the second model")
    other = second.particles[np.argmin(second.particles[:, 0])]
    touch("begin", "b", other, second.version)
    for i in range(1, 6):
        touch("move", "b", other - [0.5e-3 * i, 0.0, 0.0])
    touch("end", "b")
    ros.spin_for(0.3)
    recorder.close()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from ros_helpers import Ros, release_domain_id, test_domain_id

    path = tmp_path_factory.mktemp("record") / "run.mcap"
    domain = test_domain_id()
    session = Ros(domain)
    try:
        _scripted_run(session, path)
    finally:
        session.close()
        release_domain_id(domain)
    return path


def test_the_recording_holds_the_contract_topics_with_their_schemas(recorded):
    summary = recording.read_info(recorded)
    assert not summary.truncated
    topics = summary.topics
    assert topics[names.DUAL_MODEL] == ("std_msgs/msg/UInt8MultiArray", 2)
    assert topics[names.PARTICLE_POSES][0] == "sensor_msgs/msg/PointCloud2"
    assert topics[names.TOUCH][1] == 1 + 7 + 2 + 1 + 5 + 1
    assert topics[APPLIED_TOPIC][1] >= topics[names.PARTICLE_POSES][1] * 0.9
    # The schemas are rosbag2's ros2msg text: a generic decoder reads every message back.
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(recorded, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        decoded = {channel.topic: message for _, channel, _, message in reader.iter_decoded_messages()}
    assert decoded[names.PARTICLE_POSES].fields[0].name == "x"
    assert decoded[names.TOUCH].marker_name == "b"


def test_replay_reproduces_every_frame(recorded):
    result = replay_recording(recorded)
    assert result.frames_compared > 60 and result.frames_unmatched <= 2
    assert result.max_deviation_m <= TOLERANCE_M
    assert result.max_deviation_m == 0.0  # one solver thread: bit-identical


def _rewrite(source: Path, target: Path, edit) -> None:
    """Copy a recording, passing each applied record through ``edit(record) -> record``."""
    writer = recording.McapWriter(target)
    for message in recording.read_messages(source):
        writer.add_topic(message.topic, message.type_name)
        data = message.data
        if message.topic == APPLIED_TOPIC:
            record = edit(json.loads(deserialize_message(data, String).data))
            data = serialize_message(String(data=json.dumps(record)))
        writer.write(message.topic, data, log_time=message.log_time, publish_time=message.publish_time)
    writer.close()


def _moves(path: Path) -> list[int]:
    steps = []
    for message in recording.read_messages(path, topics={APPLIED_TOPIC}):
        record = json.loads(deserialize_message(message.data, String).data)
        if any(call[0] == "move" for call in record["calls"]):
            steps.append(record["step"])
    return steps


def test_a_dropped_or_shifted_event_is_caught(recorded, tmp_path):
    step = _moves(recorded)[2]

    def drop(record):
        if record["step"] == step:
            record["calls"] = [c for c in record["calls"] if c[0] != "move"]
        return record

    held = {}

    def shift(record):  # the same move, one step later
        if record["step"] == step:
            held["calls"] = [c for c in record["calls"] if c[0] == "move"]
            record["calls"] = [c for c in record["calls"] if c[0] != "move"]
        elif record["step"] == step + 1:
            record["calls"] = held["calls"] + record["calls"]
        return record

    for name, edit in (("dropped", drop), ("shifted", shift)):
        changed = tmp_path / f"{name}.mcap"
        _rewrite(recorded, changed, edit)
        result = replay_recording(changed)
        assert result.max_deviation_m > TOLERANCE_M, name


def test_replay_cli_prints_the_comparison_last_and_info_lists_the_run(recorded, capsys):
    assert replay([str(recorded)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("compared ") and last.endswith(" m") and "max deviation 0 m" in last
    text = info(recorded)
    # begin 3, pin 2: the pin is re-attached to the second model (begin, move, pin, end)
    assert "/particle_poses" in text and "model 2" in text and "begin 3" in text and "pin 2" in text


def test_replay_renders_an_rrd(recorded, tmp_path):
    output = tmp_path / "replay.rrd"
    assert replay([str(recorded), "--rrd", str(output)]) == 0
    assert output.is_file() and output.stat().st_size > 10_000
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40), "no messages"),
    (lambda p: p.write_bytes(b"definitely not mcap"), "not an MCAP file"),
    (lambda p: None, "does not exist"),
])
def test_bad_recordings_are_refused_with_the_reason(tmp_path, make, message):
    path = tmp_path / "bad.mcap"
    make(path)
    with pytest.raises(ValueError, match=message):
        replay_recording(path)


def test_a_recording_without_the_applied_topic_is_refused(recorded, tmp_path):
    stripped = tmp_path / "stripped.mcap"
    writer = recording.McapWriter(stripped)
    for message in recording.read_messages(recorded):
        if message.topic != APPLIED_TOPIC:
            writer.add_topic(message.topic, message.type_name)
            writer.write(message.topic, message.data, log_time=message.log_time, publish_time=message.publish_time)
    writer.close()
    with pytest.raises(ValueError, match=r"no messages on \['/palpate_sim/applied'\]"):
        replay_recording(stripped)


def test_a_model_failing_validation_is_refused(recorded, tmp_path):
    broken = tmp_path / "broken.mcap"
    writer = recording.McapWriter(broken)
    for message in recording.read_messages(recorded):
        writer.add_topic(message.topic, message.type_name)
        data = message.data
        if message.topic == names.DUAL_MODEL:
            msg = deserialize_message(data, UInt8MultiArray)
            msg.data = msg.data[:100]
            msg.layout.dim[0].size = 100
            data = serialize_message(msg)
        writer.write(message.topic, data, log_time=message.log_time, publish_time=message.publish_time)
    writer.close()
    with pytest.raises(ValueError, match="fails validation"):
        replay_recording(broken)


def test_recording_into_a_missing_folder_is_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        recording.McapWriter(tmp_path / "no" / "such" / "run.mcap")


@pytest.mark.slow
def test_a_recorder_killed_with_sigkill_leaves_a_readable_file(tmp_path, palpate_domain):
    """``palpate record`` in its own process, killed mid-run: the file reads up to its last chunk."""
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "ROS_DOMAIN_ID": str(palpate_domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    publisher = subprocess.Popen([sys.executable, "-c", _PUBLISH_DIAGNOSTICS], env=env)
    recorder = subprocess.Popen([sys.executable, "-m", "palpate.cli", "record", str(path)], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 3 * recording.CHUNK_SIZE):
            time.sleep(0.2)
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(timeout=10)
    finally:
        publisher.kill()
        publisher.wait()
    summary = recording.read_info(path)
    assert summary.truncated
    assert summary.topics[names.DIAGNOSTICS][1] > 100


_PUBLISH_DIAGNOSTICS = """
import itertools, os, time, rclpy
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from msgs_py import names, qos
rclpy.init()
node = Node("flood")
pub = node.create_publisher(DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)
# Random text: it does not compress, so the recorder fills chunks quickly.
variants = [[KeyValue(key=f"k{i}", value=os.urandom(100).hex()) for i in range(20)] for _ in range(50)]
for values in itertools.cycle(variants):
    pub.publish(DiagnosticArray(status=[DiagnosticStatus(name="flood", values=values)]))
    time.sleep(0.002)
"""
