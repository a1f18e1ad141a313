"""Keyframes: a recording started at any moment replays exactly, from its first keyframe or a seek.

The ROS part records one run with real rclpy + Fast DDS in-process: the sim runs, a touch
drags the heart, and only then the recorder joins (late, mid-drag); a pin, a second model
version (what a cut publishes) and a pull on it follow.  From that file come the cut ones
(``mcap filter`` semantics), the rosbag2-layout copy and the broken ones.  Every positive
test also checks that the same file without its keyframes is refused: it is the keyframes
that make it replay.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from dual_model_sim.keyframes import (Keyframe, KeyframeClock, KeyframeFormatError, SessionState,
                                      keyframe_from_arrays, keyframe_to_arrays, makes_model)
from dual_model_sim.params import SolverParams
from dual_model_sim.session import SimSession
from dual_model_sim.solver import Simulation
from msgs_py import codecs
from msgs_py.values import TouchEvent
from sim_models import small_model

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import String, UInt8MultiArray  # noqa: E402
from visualization_msgs.msg import InteractiveMarkerFeedback, MarkerArray  # noqa: E402

from dual_model_sim.sim_node import SimNode  # noqa: E402
from msgs_py import names, probes, qos  # noqa: E402
from msgs_py.values import PROBE_ADD, PROBE_DELETE, ProbeCommand  # noqa: E402
from palpate import recording  # noqa: E402
from palpate.record import CONTRACT_TOPICS, Recorder  # noqa: E402
from palpate.replay import APPLIED_TOPIC, KEYFRAME_TOPIC, info, replay, replay_recording  # noqa: E402
from palpate.seek import index_recording, plan_replay  # noqa: E402
from ros_helpers import Ros, ros, subscribe  # noqa: E402, F401

PERIOD_S = 0.3


# --------------------------------------------------------------------------- without ROS


def _touched(sim: Simulation) -> None:
    x = sim.positions
    sim.touch_begin("pin", x[0])
    sim.pin("pin")
    sim.touch_end("pin")
    sim.touch_begin("pull", x[-1])
    for k in range(8):
        sim.touch_move("pull", x[-1] + np.array([0.0, 0.0, 3e-4 * k]))
        sim.step()


def test_a_keyframe_round_trips_through_its_message_and_continues_bitwise():
    model = small_model(0)
    sim = Simulation(model, SolverParams(damping=1.0))
    _touched(sim)
    state = SessionState(41, model.version, 0, {"pull": (np.array([1e-3, 2e-3, 3e-3]), np.array([0.1, 0.2, 0.3]))},
                         ("pin",))
    msg = codecs.keyframe_to_msg(keyframe_to_arrays(Keyframe(sim.snapshot(), state)),
                                 model_version=model.version, step=41)
    payload = codecs.keyframe_from_msg(deserialize_message(serialize_message(msg), UInt8MultiArray))
    assert (payload.model_version, payload.step) == (model.version, 41)
    back = keyframe_from_arrays(payload.arrays)
    assert (back.step, back.model_version, back.session.threads, back.session.pins) == (41, model.version, 0, ("pin",))
    assert np.array_equal(back.session.touch_points["pull"][1], [0.1, 0.2, 0.3])
    fresh = Simulation(model, SolverParams())
    fresh.restore(back.snapshot)
    for k in range(6):
        for s in (sim, fresh):
            s.touch_move("pull", s.positions[-1] * 0 + [1e-3 * k, 0.0, 0.0])
            s.step()
        assert np.array_equal(sim.positions, fresh.positions) and np.array_equal(sim.orientations, fresh.orientations)


def test_the_session_keyframe_holds_its_touch_points_and_pins_and_continues_bitwise():
    model = small_model(0)
    session = SimSession(lambda m, p: Simulation(m, p), SolverParams(), decode_model=lambda m: m)
    assert session.offer_model(model, model.version) and session.prepare_once()
    with pytest.raises(ValueError, match="no step"):
        session.keyframe()
    top = model.particles[np.argmax(model.particles[:, 2])]
    events = [("begin", top), ("move", top + [0, 0, 1e-3]), ("pin", None), ("move", top + [0, 0, 2e-3])]
    for kind, point in events:
        session.on_touch(TouchEvent(kind=kind, touch_id="a", point=point, model_version=model.version))
        session.step()
    keyframe = keyframe_from_arrays({k: v.copy() for k, v in keyframe_to_arrays(session.keyframe()).items()})
    assert keyframe.step == len(events) - 1 and keyframe.session.pins == ("a",)
    assert np.array_equal(keyframe.session.touch_points["a"][1], top + [0, 0, 2e-3])
    fresh = Simulation(model, keyframe.snapshot.params)
    fresh.restore(keyframe.snapshot)
    for k in range(5):
        session.on_touch(TouchEvent(kind="move", touch_id="a", point=top + [k * 1e-4, 0, 0]))
        frame = session.step()
        fresh.touch_move("a", top + [k * 1e-4, 0, 0])
        fresh.step()
        assert np.array_equal(frame.positions, fresh.positions)


def test_the_keyframe_payload_is_an_npz_that_numpy_reads():
    arrays = {"x": np.random.default_rng(0).random((5, 3)), "empty": np.zeros((0, 3)), "scalar": np.float64(3.5),
              "text": np.frombuffer(b'{"a": 1}', dtype=np.uint8), "fortran": np.asfortranarray(np.eye(3)[:, :2]),
              "ints": np.arange(4), "flags": np.array([[True, False]])}
    msg = codecs.keyframe_to_msg(arrays, model_version=1, step=2)
    with np.load(io.BytesIO(bytes(msg.data)), allow_pickle=False) as archive:
        assert sorted(archive.files) == sorted(arrays)
        for name, value in arrays.items():
            got = archive[name]
            assert got.dtype == np.asarray(value).dtype and got.shape == np.shape(value)
            assert np.array_equal(got, value), name
    with pytest.raises(ValueError, match="objects"):
        codecs.keyframe_to_msg({"o": np.array([None])}, model_version=1, step=2)


def _keyframe_msg(step: int = 3) -> UInt8MultiArray:
    sim = Simulation(small_model(0), SolverParams())
    _touched(sim)
    return codecs.keyframe_to_msg(keyframe_to_arrays(Keyframe(sim.snapshot(), SessionState(step, 7))),
                                  model_version=7, step=step)


def _corrupt(msg: UInt8MultiArray) -> UInt8MultiArray:
    data = bytearray(msg.data)
    at = bytes(data).index(b"positions.npy") + 400  # inside the positions array, past its headers
    data[at] ^= 0xFF
    msg.data = bytes(data)
    return msg


def _truncate(msg: UInt8MultiArray) -> UInt8MultiArray:
    msg.data = bytes(msg.data)[:-1000]
    return msg


def _relabel(msg: UInt8MultiArray) -> UInt8MultiArray:
    msg.layout.dim[0].label = "palpate-keyframe:seven:3"
    return msg


@pytest.mark.parametrize("spoil, match", [(_corrupt, "CRC"), (_truncate, "truncated"), (_relabel, "layout label")])
def test_a_spoilt_keyframe_message_is_refused_with_the_reason(spoil, match):
    with pytest.raises(ValueError, match=match):
        codecs.keyframe_from_msg(spoil(_keyframe_msg()))


@pytest.mark.parametrize("name", ["keyframe_format", "snapshot_format"])
def test_a_keyframe_of_another_format_says_so(name):
    arrays = codecs.keyframe_from_msg(_keyframe_msg()).arrays
    arrays[name] = arrays[name] + 1
    with pytest.raises(KeyframeFormatError, match=rf"its {name} is \d+, this palpate reads \d+"):
        keyframe_from_arrays(arrays)


@pytest.mark.parametrize("text, match", [
    ("[]", "JSON object"), ('{"step": -1, "model_version": 0, "threads": 1}', "step"),
    ('{"step": 1, "model_version": 0, "threads": 1, "touch_points": {"a": [[0, 0]]}, "pins": []}', "touch 'a'"),
])
def test_malformed_session_state_is_refused(text, match):
    with pytest.raises(ValueError, match=match):
        SessionState.from_json(text)


def test_the_keyframe_clock_keeps_its_period_and_follows_each_new_model():
    now = [0.0]
    clock = KeyframeClock(1.0, clock=lambda: now[0])
    due = []
    for step in range(40):
        now[0] = step * 0.1
        if clock.due(new_model=step in (0, 13)):
            due.append(step)
    assert due == [0, 10, 13, 23, 33]
    clock.period_s = 0.0
    assert not clock.due(new_model=True)
    with pytest.raises(ValueError):
        clock.period_s = -1.0
    assert makes_model([["model", 3, {}, 1], ["begin", "a", [0, 0, 0]]]) and not makes_model([["end", "a"]])


# --------------------------------------------------------------------------- one recorded run


def _late_run(ros: Ros, path: Path) -> dict:
    """Sim first, a drag under way, then the recorder; a probe pressing, a pin, a new model
    version (the probe and the pin carried over), a pull on it, the probe lifted."""
    sim = ros.add(SimNode(context=ros.context, parameter_overrides=[
        Parameter("rate_hz", value=60.0), Parameter("state_dir", value=""),
        Parameter("keyframe_period_s", value=PERIOD_S)]))
    model_pub = ros.node.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
    touch_pub = ros.node.create_publisher(InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
    probe_pub = ros.node.create_publisher(MarkerArray, names.PROBES, qos.PROBES)
    first, second = small_model(0, particles=200), small_model(1, particles=200)
    ros.spin_until(lambda: sim.count_subscribers(names.DUAL_MODEL) > 0, what="the sim to subscribe")
    model_pub.publish(codecs.model_to_msg(first))
    ros.spin_until(lambda: sim.session.version == first.version, what="the first model")

    def touch(kind, touch_id, at=None, version=None):
        touch_pub.publish(codecs.touch_to_msg(kind, touch_id, at, model_version=version))
        ros.spin_for(0.05)

    top = first.particles[np.argmax(first.particles[:, 2])]
    touch("begin", "pull", top, first.version)
    for i in range(1, 9):
        touch("move", "pull", top + [0.0, 0.0, 0.5e-3 * i])
    recorder = ros.add(Recorder(path, context=ros.context))  # late: the sim is 40+ steps in, mid-drag
    ros.spin_until(lambda: recorder.writer.counts[KEYFRAME_TOPIC] >= 2 and recorder.writer.counts[APPLIED_TOPIC],
                   what="the late recorder's first keyframes")
    side = first.vertices[np.argmax(first.vertices[:, 0])]  # a sphere pressing 1 mm into the bump side

    def probe(kind, depth=0.0):
        command = ProbeCommand(kind, "press", 0, centre=side + [2e-3 - depth, 0.0, 0.0], radius=2e-3)
        probe_pub.publish(MarkerArray(markers=[probes.probe_to_marker(command)]))
        ros.spin_for(0.05)

    ros.spin_until(lambda: probe_pub.get_subscription_count() > 0, what="the sim's /probes subscription")
    probe(PROBE_ADD, 0.5e-3)
    for i in range(9, 14):
        touch("move", "pull", top + [0.0, 0.3e-3 * i, 0.5e-3 * i])
    probe(PROBE_ADD, 1e-3)
    touch("pin", "pull")
    touch("end", "pull")
    ros.spin_for(0.4)
    model_pub.publish(codecs.model_to_msg(second))  # the pin is carried over to the new version
    ros.spin_until(lambda: sim.session.version == second.version, what="the second model")
    side = second.particles[np.argmin(second.particles[:, 0])]
    touch("begin", "b", side, second.version)
    for i in range(1, 7):
        touch("move", "b", side - [0.5e-3 * i, 0.0, 0.0])
    touch("end", "b")
    probe(PROBE_DELETE)
    ros.spin_for(0.7)
    published = sim.stats()["keyframes_published"]
    sim.set_parameters([Parameter("keyframe_period_s", value=0.0)])  # at run time: no more keyframes
    ros.spin_for(2 * PERIOD_S)
    recorder.close()
    return {"first": first, "second": second, "published": published,
            "after_off": sim.stats()["keyframes_published"] - published}


@pytest.fixture(scope="module")
def late(tmp_path_factory):
    from ros_helpers import release_domain_id, test_domain_id

    path = tmp_path_factory.mktemp("keyframes") / "late.mcap"
    domain = test_domain_id()
    session = Ros(domain)
    try:
        facts = _late_run(session, path)
    finally:
        session.close()
        release_domain_id(domain)
    return {"path": path, **facts}


def _applied(path: Path) -> list[dict]:
    return [json.loads(deserialize_message(m.data, String).data)
            for m in recording.read_messages(path, topics={APPLIED_TOPIC})]


def _copy(source: Path, target: Path, *, keep=lambda message: True, keyframe=None) -> int:
    """Copy a recording, leaving out what ``keep`` refuses and passing the n-th keyframe through
    ``keyframe(n, msg) -> msg | None`` (None: unchanged); how many keyframes it changed."""
    writer = recording.McapWriter(target)
    changed = n = 0
    for message in recording.read_messages(source):
        if not keep(message):
            continue
        data = message.data
        if message.topic == KEYFRAME_TOPIC and keyframe is not None:
            edited = keyframe(n, deserialize_message(data, UInt8MultiArray))
            n += 1
            if edited is not None:
                data, changed = serialize_message(edited), changed + 1
        writer.add_topic(message.topic, message.type_name)
        writer.write(message.topic, data, log_time=message.log_time, publish_time=message.publish_time)
    writer.close()
    return changed


def _without_keyframes(source: Path, target: Path) -> Path:
    _copy(source, target, keep=lambda message: message.topic != KEYFRAME_TOPIC)
    return target


def _refused_without_keyframes(path: Path, tmp_path: Path, **seek) -> None:
    stripped = _without_keyframes(path, tmp_path / f"stripped-{path.name}")
    with pytest.raises(ValueError, match="no keyframe"):
        replay_recording(stripped, **seek)


def _exact(result) -> None:
    assert result.frames_compared > 20 and result.frames_unmatched <= 2, result
    assert result.max_deviation_m == 0.0  # one solver thread: bit-identical


def test_the_sim_publishes_keyframes_at_its_period_and_after_each_new_model(late):
    records = _applied(late["path"])
    made = [r["step"] for r in records if any(call[0] == "model" for call in r["calls"])]
    index = index_recording(late["path"])
    steps = [point.step for point in index.keyframes]
    assert made and made[-1] in steps  # at once after the new model
    assert steps == sorted(steps) and len(steps) >= 5
    duration_s = (records[-1]["step"] - records[0]["step"]) / 60.0
    assert len(steps) <= duration_s / PERIOD_S + 3  # never more often than the period (+ the new model)
    assert late["after_off"] == 0  # keyframe_period_s 0 at run time: none


def test_a_recorder_that_starts_late_replays_from_its_first_keyframe(late, tmp_path):
    path = late["path"]
    records = _applied(path)
    calls = {call[0] for record in records for call in record["calls"]}
    assert {"probe_begin", "probe_move", "probe_end", "pin", "model"} <= calls
    assert records[0]["step"] > 10 and not any(c[0] == "model" for c in records[0]["calls"])  # it joined late
    versions = set()
    result = replay_recording(path, on_frame=lambda step, model, x, q: versions.add(model.version))
    index = index_recording(path)
    assert result.from_keyframe and result.start_step == index.starts()[0].step >= records[0]["step"] - 1
    _exact(result)
    assert versions == {late["first"].version, late["second"].version}  # through the new version too
    _refused_without_keyframes(path, tmp_path)


def _mcap_filter(source: Path, target: Path, start_ns: int, end_ns: int, *, last: tuple[str, ...] = ()) -> None:
    """``mcap filter SOURCE -o TARGET --start S --end E -l REGEX...``: the mcap CLI where it is
    installed, else the same in Python (messages logged in [S, E), plus each matching
    channel's last message before S; zstd chunks of 4 MiB, no metadata)."""
    cli = shutil.which("mcap")
    if cli is not None:
        command = [cli, "filter", str(source), "-o", str(target), "--start", str(start_ns), "--end", str(end_ns)]
        subprocess.run(command + [arg for regex in last for arg in ("--last-per-channel-topic-regex", regex)],
                       check=True, capture_output=True, timeout=60)
        return
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(source, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=True))
    before = {}
    for schema, channel, message in messages:
        if message.log_time < start_ns and any(re.fullmatch(regex, channel.topic) for regex in last):
            before[channel.id] = (schema, channel, message)
    kept = sorted(before.values(), key=lambda m: m[2].log_time) + [
        m for m in messages if start_ns <= m[2].log_time < end_ns]
    with open(target, "wb") as stream:
        writer = Writer(stream, chunk_size=4 * 2**20, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="mcap filter (test stand-in)")
        schemas, channels = {}, {}
        for schema, channel, message in kept:
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        writer.finish()
    assert summary is not None


def _times(path: Path) -> tuple[int, int, list[int]]:
    index = index_recording(path)
    return index.start_ns, index.end_ns, sorted(p.log_time for p in index.keyframes)


def test_a_file_cut_in_the_middle_replays_and_spans_the_new_model(late, tmp_path):
    start, end, keyframes = _times(late["path"])
    swap = next(p.log_time for p in index_recording(late["path"]).keyframes
                if p.model_version == late["second"].version)
    cut_start = (keyframes[1] + keyframes[2]) // 2          # between two keyframes, mid-drag
    cut_end = swap + (end - swap) * 2 // 3                  # past the new model version
    cut = tmp_path / "cut.mcap"
    _mcap_filter(late["path"], cut, cut_start, cut_end, last=(names.DUAL_MODEL,))
    versions = set()
    result = replay_recording(cut, on_frame=lambda step, model, x, q: versions.add(model.version))
    assert result.from_keyframe and result.start_s < 1.0
    _exact(result)
    assert versions == {late["first"].version, late["second"].version}
    _refused_without_keyframes(cut, tmp_path)
    # Cut without keeping the latched model: the first keyframe's model is not in the file.
    bare = tmp_path / "bare.mcap"
    _mcap_filter(late["path"], bare, cut_start, cut_end)
    with pytest.raises(ValueError, match=rf"model version {late['first'].version} is not in recording"):
        replay_recording(bare)


def test_seeking_starts_at_the_last_keyframe_before_the_point(late, tmp_path):
    path = late["path"]
    index = index_recording(path)
    starts = index.starts()
    third, fourth = starts[2], starts[3]
    at = index.seconds((third.log_time + fourth.log_time) // 2)
    result = replay_recording(path, from_s=at)
    assert result.start_step == third.step and result.from_keyframe
    _exact(result)
    by_step = replay_recording(path, from_step=fourth.step - 1)
    assert by_step.start_step == third.step and by_step.frames_compared < result.frames_compared + 1
    _exact(by_step)
    after = [p for p in starts if p.model_version == late["second"].version][0]
    seen = []
    on_v2 = replay_recording(path, from_s=index.seconds(after.log_time) + 0.01,
                             on_frame=lambda step, model, x, q: seen.append((step, model.version)))
    assert seen[0] == (after.step, late["second"].version)  # the keyframe's own frame first
    _exact(on_v2)
    with index_recording(path) as again:  # keyframes taken while the probe pressed carry it
        pressed = [p for p in again.starts() if p.keyframe and again.keyframe(p).snapshot.probes]
    assert pressed
    _exact(replay_recording(path, from_step=pressed[len(pressed) // 2].step))
    _refused_without_keyframes(path, tmp_path, from_s=at)


def test_the_cli_seeks_and_renders_from_the_keyframe(late, tmp_path, capsys):
    path = late["path"]
    index = index_recording(path)
    third = index.starts()[2]
    output = tmp_path / "from.rrd"
    assert replay([str(path), "--from", f"{index.seconds(third.log_time) + 0.001:.3f}", "--rrd", str(output)]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip().splitlines()[-1].endswith("max deviation 0 m")
    assert f"from the keyframe of step {third.step}" in captured.err
    assert output.is_file() and output.stat().st_size > 10_000 and not list(tmp_path.glob(".*.tmp"))
    assert replay([str(path), "--from-step", str(third.step)]) == 0
    text = info(path)
    assert f"keyframes  {len(index.keyframes)}" in text
    assert re.search(rf"^\s+{third.step}\s+{index.seconds(third.log_time):.2f}\s+{third.model_version}\s", text, re.M)


def test_publish_from_a_keyframe_sends_its_model_and_its_touches_and_pins(late, ros):
    from palpate.replay_live import publish_recording

    plan = plan_replay(late["path"], from_s=index_recording(late["path"]).duration_s - 0.05)  # after the last input
    assert plan.keyframe.model_version == late["second"].version
    models = subscribe(ros, UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
    touches = subscribe(ros, InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
    done = threading.Event()
    thread = threading.Thread(target=lambda: (publish_recording(late["path"], plan=plan, context=ros.context),
                                              done.set()), daemon=True)
    thread.start()
    ros.spin_until(lambda: done.is_set() and len(touches) >= 4 and len(models), timeout_s=20, what="the inputs")
    thread.join(timeout=5)
    assert codecs.model_version_from_msg(models.last) == late["second"].version
    events = [codecs.touch_from_msg(m) for m in touches.messages]
    assert [(e.kind, e.touch_id) for e in events] == [("begin", "pull"), ("move", "pull"), ("pin", "pull"),
                                                     ("end", "pull")]  # the pin, carried over to version 2
    assert all(e.model_version == late["second"].version for e in events)


def test_publish_from_a_keyframe_with_a_probe_sends_the_probe_at_its_pose(late, ros):
    from palpate.replay_live import publish_recording

    with index_recording(late["path"]) as index:
        pressed = [p for p in index.starts() if p.keyframe and p.model_version == late["second"].version
                   and index.keyframe(p).snapshot.probes]
    plan = plan_replay(late["path"], from_step=pressed[-1].step)
    (state,) = plan.keyframe.snapshot.probes
    markers = subscribe(ros, MarkerArray, names.PROBES, qos.PROBES)
    done = threading.Event()
    thread = threading.Thread(target=lambda: (publish_recording(late["path"], plan=plan, context=ros.context),
                                              done.set()), daemon=True)
    thread.start()
    ros.spin_until(lambda: done.is_set() and len(markers), timeout_s=20, what="the probe")
    thread.join(timeout=5)
    first = probes.probes_from_msg(markers.messages[0])
    assert [(c.kind, c.probe_id) for c in first] == [(PROBE_ADD, state.probe_id)]
    assert np.allclose(first[0].centre, state.centre) and first[0].radius == pytest.approx(state.radius)
    assert probes.probes_from_msg(markers.last)[0].kind == PROBE_DELETE  # then the recorded lift


def test_publish_without_a_start_sends_every_recorded_input(late, ros):
    from palpate.replay_live import publish_recording

    recorded = recording.read_info(late["path"]).topics[names.TOUCH][1]
    touches = subscribe(ros, InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
    ros.spin_until(lambda: ros.node.count_publishers(names.TOUCH) == 0, what="no other publisher")
    done = threading.Event()
    thread = threading.Thread(target=lambda: (publish_recording(late["path"], speed=20.0, context=ros.context),
                                              done.set()), daemon=True)
    thread.start()
    ros.spin_until(lambda: done.is_set() and len(touches) >= recorded, timeout_s=20, what="every input",
                   detail=lambda: f"{len(touches)} of {recorded}")
    thread.join(timeout=5)
    assert len(touches) == recorded


def _as_rosbag2(source: Path, folder: Path) -> Path:
    """The recording as rosbag2's MCAP storage writes it: a bag folder (``metadata.yaml``,
    ``<name>_0.mcap``), messages decoded and encoded again by mcap-ros2-support's own CDR
    reader and writer (not rclpy's), channels with
    ``offered_qos_profiles`` and ``topic_type_hash``, a ``rosbag2`` metadata record,
    uncompressed chunks, sequence 0 and publish time = log time."""
    import yaml
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer as Ros2Writer

    encoded = io.BytesIO()
    ros2 = Ros2Writer(encoded)
    schemas, counts = {}, {}
    with open(source, "rb") as stream:
        for schema, channel, message, decoded in make_reader(
                stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages(log_time_order=True):
            if schema.name not in schemas:
                schemas[schema.name] = ros2.register_msgdef(schema.name, schema.data.decode())
            ros2.write_message(channel.topic, schemas[schema.name], decoded, log_time=message.log_time,
                               publish_time=message.log_time)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    ros2.finish()
    encoded.seek(0)
    folder.mkdir()
    name = f"{folder.name}_0.mcap"
    with open(folder / name, "wb") as stream:
        writer = Writer(stream, chunk_size=768 * 1024, compression=CompressionType.NONE)
        writer.start(profile="ros2", library="rosbag2 layout (test stand-in)")
        ids, times = {}, []
        for schema, channel, message in make_reader(encoded).iter_messages():
            if channel.topic not in ids:
                profile = CONTRACT_TOPICS.get(channel.topic, ("", qos.APPLIED))[1]
                metadata = {"offered_qos_profiles": recording.qos_metadata(
                    reliable=True, transient_local=channel.topic == names.DUAL_MODEL, depth=profile.depth),
                    "topic_type_hash": ""}
                schema_id = writer.register_schema(schema.name, "ros2msg", schema.data)
                ids[channel.topic] = writer.register_channel(channel.topic, "cdr", schema_id, metadata)
            writer.add_message(ids[channel.topic], message.log_time, message.data, message.log_time, 0)
            times.append(message.log_time)
        writer.add_metadata("rosbag2", {"ROS_DISTRO": "jazzy"})
        writer.finish()
    (folder / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "version": 9, "storage_identifier": "mcap", "relative_file_paths": [name],
        "duration": {"nanoseconds": times[-1] - times[0]}, "starting_time": {"nanoseconds_since_epoch": times[0]},
        "message_count": len(times), "compression_format": "", "compression_mode": "",
        "topics_with_message_count": [{"topic_metadata": {"name": t, "serialization_format": "cdr"},
                                       "message_count": n} for t, n in counts.items()]}}))
    return folder


def test_a_bag_in_rosbag2s_own_layout_replays_the_same_way(late, tmp_path, capsys):
    bag = _as_rosbag2(late["path"], tmp_path / "run")
    ours = replay_recording(late["path"])
    theirs = replay_recording(bag)
    assert (theirs.start_step, theirs.steps, theirs.frames_compared) == (ours.start_step, ours.steps,
                                                                          ours.frames_compared)
    _exact(theirs)
    assert replay([str(bag), "--from-step", str(index_recording(bag).starts()[-1].step)]) == 0
    assert "max deviation 0 m" in capsys.readouterr().out
    assert f"keyframes  {len(index_recording(late['path']).keyframes)}" in info(bag)
    (bag / "metadata.yaml").unlink()  # a bare folder of .mcap files reads too
    assert replay_recording(bag).frames_compared == ours.frames_compared
    stripped = tmp_path / "stripped"
    stripped.mkdir()
    _without_keyframes(bag / "run_0.mcap", stripped / "run_0.mcap")
    with pytest.raises(ValueError, match="no keyframe"):
        replay_recording(stripped)


# --------------------------------------------------------------------------- bad input


def _first_keyframe(edit):
    return lambda n, msg: edit(msg) if n == 0 else None


def _other_particle_count(msg: UInt8MultiArray) -> UInt8MultiArray:
    version, step = codecs.keyframe_label_from_msg(msg)
    sim = Simulation(small_model(2, particles=120), SolverParams())
    sim.step()
    return codecs.keyframe_to_msg(keyframe_to_arrays(Keyframe(sim.snapshot(), SessionState(step, version))),
                                  model_version=version, step=step)


def _other_format(msg: UInt8MultiArray) -> UInt8MultiArray:
    version, step = codecs.keyframe_label_from_msg(msg)
    arrays = codecs.keyframe_from_msg(msg).arrays
    arrays["snapshot_format"] = arrays["snapshot_format"] + 1
    return codecs.keyframe_to_msg(arrays, model_version=version, step=step)


@pytest.mark.parametrize("case, match", [
    ("corrupt", r"keyframe of step \d+ \(.*\) is corrupt: .*CRC"),
    ("other format", r"keyframe of step \d+ .* was written by another palpate: its snapshot_format is \d+"),
    ("truncated payload", r"keyframe of step \d+ .* is corrupt: .*truncated"),
    ("truncated message", r"the keyframe at [\d.]+ s is corrupt: .*does not deserialize"),
    ("other particle count", r"keyframe of step \d+ .* has \d+ particles, model version \d+ 200"),
    ("model not in the file", r"keyframe of step \d+ .*: model version \d+ is not in recording"),
])
def test_a_bad_keyframe_is_refused_in_one_line_with_exit_2_and_nothing_written(late, tmp_path, capsys, case, match):
    bad = tmp_path / "bad.mcap"
    first = late["first"].version
    if case == "model not in the file":
        changed = _copy(late["path"], bad, keyframe=lambda n, msg: None, keep=lambda m: not (
            m.topic == names.DUAL_MODEL
            and codecs.model_version_from_msg(deserialize_message(m.data, UInt8MultiArray)) == first))
        changed = len(index_recording(bad).keyframes)
    elif case == "truncated message":
        changed = _truncate_first_keyframe_cdr(late["path"], bad)
    else:
        edit = {"corrupt": _corrupt, "truncated payload": _truncate, "other particle count": _other_particle_count,
                "other format": _other_format}
        changed = _copy(late["path"], bad, keyframe=_first_keyframe(edit[case]))
    assert changed  # a file without keyframes has nothing to spoil: this case would not be tested
    output = tmp_path / "out.rrd"
    assert replay([str(bad), "--rrd", str(output)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("palpate replay: error: ") and re.search(match, err[0]), err
    assert not output.exists() and not list(tmp_path.glob(".*.tmp"))


def _truncate_first_keyframe_cdr(source: Path, target: Path) -> bool:
    writer = recording.McapWriter(target)
    cut = False
    for message in recording.read_messages(source):
        data = message.data
        if message.topic == KEYFRAME_TOPIC and not cut:
            data, cut = data[: len(data) // 2], True
        writer.add_topic(message.topic, message.type_name)
        writer.write(message.topic, data, log_time=message.log_time, publish_time=message.publish_time)
    writer.close()
    return cut


@pytest.mark.parametrize("args, match", [
    (["--from", "-1"], r"--from -1 s: seconds from the recording's start must be >= 0"),
    (["--from", "1e4"], r"--from 10000 s is beyond the end of .* \([\d.]+ s long\)"),
    (["--from-step", "999999"], r"--from-step 999999 is beyond the end of .* \(its last step is \d+\)"),
    (["--from", "0"], r"--from 0 s: recording .* has no keyframe at or before it; the first start is at [\d.]+ s"),
])
def test_a_seek_outside_the_recording_is_refused_in_one_line(late, tmp_path, capsys, args, match):
    output = tmp_path / "out.rrd"
    assert replay([str(late["path"]), *args, "--rrd", str(output)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err
    assert not output.exists()
