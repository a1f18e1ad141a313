"""Bridge: the ROS-free core (page messages, disconnects, cuts, frames) and the node over real DDS."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from touch_bridge.bridge_core import BridgeCore, page_prefix
from touch_bridge.camera import Camera
from msgs_py.values import BEGIN, END, MOVE, PIN, UNPIN, Stroke
from touch_bridge.rerun_view import RerunView
from touch_bridge.synthetic import sphere_model

RADIUS = 0.05
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model():
    return sphere_model(radius=RADIUS, n_lat=16, n_lon=24, particles=60, seed=4)


@pytest.fixture(scope="module")
def camera() -> Camera:
    return Camera.look_at([0.0, -0.3, 0.0], [0.0, 0.0, 0.0], width=640, height=480)


def _touch(phase, pointer, camera, x=320.0, y=240.0):
    return {"type": "touch", "phase": phase, "id": str(pointer), "x": x, "y": y, "camera": camera.to_dict()}


class FakePage:
    def __init__(self):
        self.models, self.poses, self.status = [], [], []

    def send_model(self, model):
        self.models.append(model.version)

    def send_poses(self, version, positions, orientations):
        self.poses.append(version)

    def send_status(self, status):
        self.status.append(status)


@pytest.fixture
def core(model):
    touches, cuts = [], []
    bridge = BridgeCore(emit_touch=touches.append, emit_cut=cuts.append, backend="numba", page=FakePage())
    bridge.set_model(model)
    bridge.touches, bridge.cuts = touches, cuts
    return bridge


# -- core --------------------------------------------------------------------------------------------

def test_page_ids_are_per_client():
    assert page_prefix("c3") == "web3/"
    assert page_prefix("odd") == "web-odd/"


def test_page_drag_begins_on_surface_and_keeps_depth(core, camera):
    core.on_page_message("c1", _touch("down", 7, camera))
    core.on_page_message("c1", _touch("move", 7, camera, 360, 200))
    core.on_page_message("c1", _touch("up", 7, camera))
    kinds = [(e.kind, e.touch_id) for e in core.touches]
    assert kinds == [(BEGIN, "web1/7"), (MOVE, "web1/7"), (END, "web1/7")]
    begin, move = core.touches[0].point, core.touches[1].point
    assert abs(np.linalg.norm(begin) - RADIUS) < 2e-3
    assert camera.depth(move)[0] == pytest.approx(camera.depth(begin)[0])
    assert np.allclose(camera.project(move), [[360, 200]])


def test_two_pages_same_pointer_are_independent(core, camera):
    core.on_page_message("c1", _touch("down", 1, camera, 320, 240))
    core.on_page_message("c2", _touch("down", 1, camera, 330, 250))
    core.on_page_message("c2", _touch("move", 1, camera, 400, 250))
    assert set(core.mapper.touches) == {"web1/1", "web2/1"}
    assert np.allclose(core.mapper.touches["web1/1"].target, core.touches[0].point)


def test_disconnect_ends_held_touches_and_keeps_pins(core, camera):
    core.on_page_message("c1", _touch("down", 1, camera, 320, 240))
    core.on_page_message("c1", _touch("down", 2, camera, 330, 240))
    core.on_page_message("c1", {"type": "pin", "id": "2"})
    core.on_page_message("c2", _touch("down", 1, camera, 310, 240))
    ended = core.on_page_disconnect("c1")
    assert sorted(e.touch_id for e in ended) == ["web1/1", "web1/2"]
    assert set(core.mapper.touches) == {"web1/2", "web2/1"} and core.mapper.touches["web1/2"].pinned
    core.on_page_message("c3", {"type": "clear_pins"})
    assert [e.kind for e in core.touches[-1:]] == [UNPIN]
    assert set(core.mapper.touches) == {"web2/1"}


def test_page_cut_yields_a_stroke_on_the_rest_surface(core, camera):
    core.on_page_message("c1", {"type": "cut", "points": [[300, 240], [340, 240]], "camera": camera.to_dict()})
    (stroke,) = core.cuts
    assert isinstance(stroke, Stroke) and stroke.points.shape[0] > 5
    assert np.all(np.abs(np.linalg.norm(stroke.points, axis=1) - RADIUS) < 2e-3)


def test_bad_page_content_is_counted_not_raised(core, camera):
    core.on_page_message("c1", {"type": "hello", "viewport": [640, 480]})
    core.on_page_message("c1", {"type": "touch", "phase": "down", "id": "1", "x": 1, "y": 1,
                                "camera": {"p": [0, 0]}})
    core.on_page_message("c1", {"type": "teleport"})
    core.on_page_message("c1", _touch("down", 9, camera, 2, 2))  # misses the sphere
    core.on_page_message("c1", _touch("move", 9, camera, 3, 3))  # unknown touch: nothing
    assert core.stats.page_errors == 2 and core.stats.page_misses == 1 and core.touches == []


def test_pinned_id_reuse_is_refused(core, camera):
    core.on_page_message("c1", _touch("down", 1, camera))
    core.on_page_message("c1", {"type": "pin", "id": "1"})
    core.on_page_message("c1", _touch("up", 1, camera))
    core.on_page_message("c1", _touch("down", 1, camera))
    assert [e.kind for e in core.touches] == [BEGIN, PIN, END]
    assert core.stats.page_errors == 1


def test_frames_go_to_rerun_and_page(model, tmp_path):
    page = FakePage()
    view = RerunView(None, mode="memory")
    core = BridgeCore(emit_touch=lambda e: None, emit_cut=lambda s: None, view=view, page=page, backend="numba")
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))
    assert core.on_poses(1, model.particles, identity) is None  # no model yet
    core.set_model(model)
    core.on_viewer_click([("begin", "rerun/click", model.vertices[0]), ("move", "rerun/click", [0, -0.08, 0])])
    for _ in range(3):
        cost = core.on_poses(model.version, model.particles, identity, step_ms=1.0)
        assert cost.total >= cost.skin + cost.rerun + cost.page - 1e-9
    assert core.on_poses(model.version + 1, model.particles, identity) is None
    assert core.stats.frames == 3 and core.stats.stale_poses == 2
    assert page.models == [model.version] and page.poses == [model.version] * 3
    assert page.status[-1]["touches"][0]["id"] == "rerun/click"
    from rerun.chunk import RrdReader

    path = tmp_path / "frames.rrd"
    path.write_bytes(view.drain())
    paths = {c.entity_path for c in RrdReader(path).stream().collect().stream()}
    assert {"/heart/surface", "/heart/touches", "/stats/step_ms"} <= paths


def test_script_plays_through_the_core(core):
    from touch_bridge.script import parse_script

    script = parse_script({"steps": [
        {"pull": {"id": "a", "from": [0, -RADIUS, 0], "to": [0, -0.07, 0], "duration": 0.5, "pin": True}},
        {"cut": {"points": [[0, -RADIUS, 0]], "direction": [0, 1, 0]}},
        {"unpin": {"id": "a", "at": 1.0}}]})
    core.play(script, now=100.0)
    assert core.tick(100.0) == 1 and core.playing
    core.tick(100.5)
    core.tick(101.0)
    assert not core.playing
    kinds = [e.kind for e in core.touches]
    assert kinds[0] == BEGIN and kinds[-3:] == [PIN, END, UNPIN]
    assert len(core.cuts) == 1


# -- node over DDS -----------------------------------------------------------------------------------

ros_helpers = pytest.importorskip("ros_helpers")
ros = ros_helpers.ros  # fixture


_publish_model_and_poses = ros_helpers.publish_model_and_poses
_bridge = ros_helpers.start_bridge


def _ws(node, **kwargs):
    from websockets.sync.client import connect

    origin = f"http://127.0.0.1:{node.server.port}"
    return connect(node.server.ws_url, origin=origin, open_timeout=5, **kwargs)


def _wait_for_page_ready(ros, node, model):
    ros.spin_until(lambda: node.core.model is not None and node.core.stats.frames > 0,
                   what="the bridge to get the model and poses")


@pytest.mark.ros
def test_page_touch_to_touch_messages(ros, model, camera):
    from visualization_msgs.msg import InteractiveMarkerFeedback as Feedback

    from msgs_py import codecs, names, qos

    touches = ros_helpers.subscribe(ros, Feedback, names.TOUCH, qos.TOUCH)
    node = _bridge(ros)
    _publish_model_and_poses(ros, model)
    _wait_for_page_ready(ros, node, model)
    with _ws(node) as ws:
        for phase, x in (("down", 320), ("move", 340), ("move", 360), ("up", 360)):
            ws.send(json.dumps(_touch(phase, 5, camera, x, 240)))
        ros.spin_until(lambda: len(touches) >= 4, what="four /touch messages")
    events = [codecs.touch_from_msg(m) for m in touches.messages]
    assert [e.kind for e in events] == ["begin", "move", "move", "end"]
    assert len({e.touch_id for e in events}) == 1 and events[0].touch_id.startswith("web")
    assert events[0].model_version == model.version
    assert abs(np.linalg.norm(events[0].point) - RADIUS) < 2e-3


@pytest.mark.ros
def test_disconnect_ends_touches_and_cut_reaches_cut(ros, model, camera):
    from nav_msgs.msg import Path as PathMsg
    from visualization_msgs.msg import InteractiveMarkerFeedback as Feedback

    from msgs_py import codecs, names, qos

    touches = ros_helpers.subscribe(ros, Feedback, names.TOUCH, qos.TOUCH)
    cuts = ros_helpers.subscribe(ros, PathMsg, names.CUT, qos.CUT)
    node = _bridge(ros)
    _publish_model_and_poses(ros, model)
    _wait_for_page_ready(ros, node, model)
    with _ws(node) as ws:
        ws.send(json.dumps(_touch("down", 1, camera, 320, 240)))
        ws.send(json.dumps(_touch("down", 2, camera, 330, 250)))
        ws.send(json.dumps({"type": "cut", "points": [[300, 240], [340, 240]], "camera": camera.to_dict()}))
        ros.spin_until(lambda: len(touches) >= 2 and len(cuts) >= 1, what="two begins and a cut")
    # the page went away with two fingers down
    ros.spin_until(lambda: len(touches) >= 4, what="the touches to end on disconnect")
    ends = [codecs.touch_from_msg(m) for m in touches.messages[2:]]
    assert sorted(e.kind for e in ends) == ["end", "end"]
    cut = codecs.cut_from_msg(cuts.messages[0])
    assert np.all(np.abs(np.linalg.norm(cut.points, axis=1) - RADIUS) < 2e-3)


@pytest.mark.ros
def test_bad_websocket_input_is_refused_and_node_keeps_running(ros, model, camera):
    from websockets.exceptions import ConnectionClosed, InvalidStatus
    from visualization_msgs.msg import InteractiveMarkerFeedback as Feedback

    from msgs_py import names, qos
    from websockets.sync.client import connect

    touches = ros_helpers.subscribe(ros, Feedback, names.TOUCH, qos.TOUCH)
    node = _bridge(ros, max_frame_bytes=4096)
    _publish_model_and_poses(ros, model)
    _wait_for_page_ready(ros, node, model)
    # a page from another origin cannot open the WebSocket
    with pytest.raises(InvalidStatus):
        connect(node.server.ws_url, origin="http://evil.example", open_timeout=5)
    # malformed messages: refused one by one, the connection stays usable
    with _ws(node) as ws:
        for text in ("not json", "[1, 2]", json.dumps({"type": "touch", "phase": "down"}),
                     json.dumps({"type": "touch", "phase": "down", "id": "1", "x": float("nan"), "y": 0,
                                 "camera": camera.to_dict()}).replace("NaN", "1e999")):
            ws.send(text)
        ws.send(json.dumps(_touch("down", 3, camera)))
        ros.spin_until(lambda: len(touches) >= 1, what="a touch after the bad messages")
    # an oversized frame closes that client only
    with _ws(node) as ws:
        ws.send("x" * 10000)
        with pytest.raises(ConnectionClosed):
            for _ in range(50):
                ws.recv(timeout=1.0)
    with _ws(node) as ws:
        ws.send(json.dumps(_touch("up", 3, camera)))
        ws.send(json.dumps(_touch("down", 4, camera)))
        ros.spin_until(lambda: len(touches) >= 2, what="a touch after the oversized frame")
    assert node.server.stats["messages_refused"] >= 4
    ros.spin_until(lambda: node.core.stats.frames > 5, what="frames still flowing")
    # what the page server refused reaches /diagnostics, not only the bridge's own count
    values = node.stats()
    assert values["server_messages_refused"] >= 4 and values["server_ws_refused"] >= 1


@pytest.mark.ros
def test_rviz_feedback_passes_straight_through(ros, model):
    from visualization_msgs.msg import InteractiveMarkerFeedback as Feedback

    from msgs_py import codecs, names, qos

    touches = ros_helpers.subscribe(ros, Feedback, names.TOUCH, qos.TOUCH)
    node = _bridge(ros, page=False)
    rviz = ros.node.create_publisher(Feedback, "/palpate_test/feedback", qos.TOUCH)
    ros.spin_until(lambda: rviz.get_subscription_count() > 0, what="the bridge to subscribe to RViz feedback")
    rviz.publish(codecs.touch_to_msg("begin", "rviz/marker", [0.0, -RADIUS, 0.0]))
    bad = Feedback(marker_name="", event_type=Feedback.MOUSE_DOWN)
    rviz.publish(bad)
    rviz.publish(Feedback(marker_name="rviz/marker", event_type=Feedback.KEEP_ALIVE))  # RViz, while dragging
    rviz.publish(codecs.touch_to_msg("end", "rviz/marker"))
    ros.spin_until(lambda: len(touches) >= 3, what="the RViz feedback on /touch")
    assert [codecs.touch_from_msg(m).kind for m in touches.messages] == ["begin", "keep_alive", "end"]
    assert touches.messages[0].marker_name == "rviz/marker"
    assert node.stats()["bad_input_total"] == 1


@pytest.mark.ros
def test_script_path_plays_pull_pin_and_cut(ros, model, tmp_path):
    from nav_msgs.msg import Path as PathMsg
    from visualization_msgs.msg import InteractiveMarkerFeedback as Feedback

    from msgs_py import codecs, names, qos

    script = tmp_path / "strokes.yaml"
    script.write_text("camera: {fit: {direction: [0, 1, 0]}, w: 640, h: 480}\nrate_hz: 20\nsteps:\n"
                      "  - pull: {id: a, pixels: [[320, 240], [360, 220]], duration: 0.3, pin: true}\n"
                      "  - cut: {pixels: [[300, 250], [340, 250]]}\n"
                      "  - unpin: {id: a}\n")
    touches = ros_helpers.subscribe(ros, Feedback, names.TOUCH, qos.TOUCH)
    cuts = ros_helpers.subscribe(ros, PathMsg, names.CUT, qos.CUT)
    node = _bridge(ros, page=False, script_path=str(script), script_delay_s=0.0)
    _publish_model_and_poses(ros, model)
    ros.spin_until(lambda: node.script_done, what="the script to finish")
    ros.spin_until(lambda: len(cuts) >= 1 and touches.last is not None
                   and codecs.touch_from_msg(touches.last).kind == "unpin", what="the script's messages")
    kinds = [codecs.touch_from_msg(m).kind for m in touches.messages]
    assert kinds[0] == "begin" and kinds[-3:] == ["pin", "end", "unpin"]
    assert all(m.marker_name == "script/a" for m in touches.messages)


@pytest.mark.ros
def test_params_file_loads(ros):
    from touch_bridge.bridge_node import DEVICE_PARAMETERS, PARAMETERS, BridgeNode

    node = BridgeNode(context=ros.context, cli_args=["--ros-args", "--params-file", str(REPO / "config" /
                                                                                        "bridge.yaml"),
                                                     "-p", "port:=0", "-p", "page:=false"])
    ros.add(node)
    declared = {name for name, _, _ in PARAMETERS} | set(DEVICE_PARAMETERS)
    import yaml

    config = yaml.safe_load((REPO / "config" / "bridge.yaml").read_text(encoding="utf-8"))
    listed = set(config["palpate_bridge"]["ros__parameters"])
    assert listed == declared
    assert node.params["rerun"] == "none" and node.params["allowed_origins"] == []


@pytest.mark.ros
def test_bad_parameters_are_refused(ros):
    from rclpy.parameter import Parameter

    from touch_bridge.bridge_node import BridgeNode

    with pytest.raises(ValueError, match="rerun must be one of"):
        BridgeNode(context=ros.context, parameter_overrides=[Parameter("rerun", value="tv"),
                                                             Parameter("page", value=False)])


@pytest.mark.ros
def test_page_drag_moves_particles_of_the_real_sim(ros, camera):
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import UInt8MultiArray

    from msgs_py import codecs, names, qos

    sim_node = pytest.importorskip("dual_model_sim.sim_node")
    model = sphere_model(radius=RADIUS, n_lat=16, n_lon=24, particles=120, seed=5)
    sim = ros.add(sim_node.SimNode(context=ros.context))
    # keep-alives on, as a page's bridge sends them for a held finger (keep_alive_s' default):
    # without them the sim ends the touch 3 s (touch_timeout_s) after the drag's last move, and
    # the test then held only where the particles got within those 3 s on a loaded machine
    node = _bridge(ros, keep_alive_s=0.5)
    poses = ros_helpers.subscribe(ros, PointCloud2, names.PARTICLE_POSES, qos.POSES_SUBSCRIBER)
    model_pub = ros.node.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
    model_pub.publish(codecs.model_to_msg(model))
    _wait_for_page_ready(ros, node, model)
    with _ws(node) as ws:
        ws.send(json.dumps(_touch("down", 1, camera, 320, 240)))
        for x in range(322, 382, 4):
            ws.send(json.dumps(_touch("move", 1, camera, x, 240)))
        ros.spin_until(lambda: node.touches_sent >= 16, what="the drag on /touch")
        near = np.argsort(np.linalg.norm(model.particles - [0.0, -RADIUS, 0.0], axis=1))[:4]

        def moved():
            if poses.last is None:
                return False
            frame = codecs.poses_from_msg(poses.last)
            return frame.model_version == model.version and \
                float(np.mean(frame.positions[near, 0] - model.particles[near, 0])) > 0.005

        ros.spin_until(moved, timeout_s=15.0, what="the touched particles to follow the finger (+x)")
        assert sim.session.stats()["touches_timed_out"] == 0  # the finger's touch, not a timed-out one
        ws.send(json.dumps(_touch("up", 1, camera, 380, 240)))


# -- end to end: F1's page in Chromium -> bridge -> sim / builder ---------------------------------------

def _browser_reason() -> str | None:
    try:
        from browser_helpers import missing_reason
    except ImportError:
        return "tests/browser_helpers.py missing"
    return missing_reason()


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.ros
@pytest.mark.skipif(_browser_reason() is not None, reason=str(_browser_reason()))
def test_browser_drag_moves_particles_and_cut_rebuilds_the_model(ros):
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2

    from browser_helpers import browser_page, wait_model
    from dual_model_builder.builder_node import BuilderNode
    from dual_model_sim.sim_node import SimNode
    from msgs_py import codecs, names, qos

    poses = ros_helpers.subscribe(ros, PointCloud2, names.PARTICLE_POSES, qos.POSES_SUBSCRIBER)
    ros.add(BuilderNode(context=ros.context, parameter_overrides=[
        Parameter("particles", value=300), Parameter("phantom_scale", value=0.5)]))
    ros.add(SimNode(context=ros.context))
    node = _bridge(ros)
    ros.spin_until(lambda: node.core.model is not None and node.core.stats.frames > 3, timeout_s=180,
                   what="the phantom to be built and simulated")
    model = node.core.model

    def latest():
        return codecs.poses_from_msg(poses.last) if poses.last is not None else None

    with browser_page(node.server.url, width=800, height=600, touch=True) as page:
        ros.spin_until(lambda: _page_ready(page), timeout_s=60, what="the page to build the model")
        wait_model(page)
        pixel = next(p for p in ((400, 300), (380, 320), (420, 280), (400, 340))
                     if page.evaluate(f"() => window.__palpate.pick({p[0]}, {p[1]})") is not None)
        grab = np.asarray(page.evaluate(f"() => window.__palpate.pick({pixel[0]}, {pixel[1]})"))
        near = np.argsort(np.linalg.norm(model.particles - grab, axis=1))[:4]
        before = latest().positions[near].copy()
        page.mouse.move(*pixel)
        page.mouse.down()
        page.mouse.move(pixel[0] + 60, pixel[1] - 30, steps=8)

        def moved():
            frame = latest()
            return frame is not None and float(np.linalg.norm(frame.positions[near] - before, axis=1).max()) > 2e-3

        ros.spin_until(moved, timeout_s=20, what="particles under the mouse to follow the drag")
        page.mouse.up()
        ros.spin_for(0.3)
        # a cut stroke across the heart gives a new model version on /particle_poses
        page.evaluate("() => window.__palpate.setMode('cut')")
        page.mouse.move(pixel[0] - 50, pixel[1])
        page.mouse.down()
        page.mouse.move(pixel[0] + 50, pixel[1], steps=20)
        page.mouse.up()
        ros.spin_until(lambda: node.cuts_sent >= 1, timeout_s=20, what="the cut on /cut")
        ros.spin_until(lambda: latest() is not None and latest().model_version != model.version, timeout_s=180,
                       what="the rebuilt model's poses")
    assert node.core.model.version != model.version


def _page_ready(page) -> bool:
    return bool(page.evaluate("() => !!window.__palpate && window.__palpate.stats().particles > 0"))


@pytest.mark.ros
def test_rerun_serve_with_click_input(ros, model):
    import urllib.request

    node = _bridge(ros, page=False, rerun="serve")
    _publish_model_and_poses(ros, model)
    ros.spin_until(lambda: node.core.stats.frames > 2, what="frames logged to the served viewer")
    stats = node.stats()
    assert stats["rerun_url"].startswith("http://127.0.0.1:")
    assert "on_viewer_event" in urllib.request.urlopen(stats["rerun_input_url"], timeout=5).read().decode()
    # a viewer click, as the page would post it, grabs the heart
    node.viewer_input.on_event({"type": "selection_change", "items": [
        {"type": "entity", "entity_path": "/heart/surface", "position": [0.0, -RADIUS, 0.0]}]})
    assert "rerun/click" in node.core.mapper.touches


def test_auto_backend_picks_brute_force_and_cuts_with_embree(model, camera):
    from touch_bridge import raycast

    bridge = BridgeCore(emit_touch=lambda e: None, emit_cut=lambda s: None, backend="auto")
    bridge.set_model(model)
    bridge.on_page_message("c1", _touch("down", 1, camera))
    bridge.on_page_message("c1", {"type": "cut", "points": [[300, 240], [340, 240]], "camera": camera.to_dict()})
    assert bridge.mapper._deformed_caster[1].backend == "numba"
    assert bridge.mapper._rest_caster.backend == ("embree" if raycast.HAVE_EMBREE else "numba")


@pytest.mark.ros
def test_token_stays_out_of_diagnostics(ros):
    node = _bridge(ros, token="a-long-secret-token")
    assert "token" in node.server.url
    assert "token" not in node.stats()["page_url"]


# -- keep-alive, shutdown, file parameters ------------------------------------------------------------


@pytest.mark.ros
def test_held_touches_get_keep_alives_until_the_finger_lifts(ros, model, camera):
    from visualization_msgs.msg import InteractiveMarkerFeedback as Feedback

    from msgs_py import codecs, names, qos

    touches = ros_helpers.subscribe(ros, Feedback, names.TOUCH, qos.TOUCH)
    node = _bridge(ros, keep_alive_s=0.1)
    _publish_model_and_poses(ros, model)
    _wait_for_page_ready(ros, node, model)

    def kinds():
        return [codecs.touch_from_msg(m).kind for m in touches.messages]
    with _ws(node) as ws:
        ws.send(json.dumps(_touch("down", 1, camera)))
        ros.spin_until(lambda: kinds().count("keep_alive") >= 3, what="keep-alives of the held touch")
        ws.send(json.dumps(_touch("up", 1, camera)))
        ros.spin_until(lambda: "end" in kinds(), what="the end")
    ros.spin_for(0.4)
    events = [codecs.touch_from_msg(m) for m in touches.messages]
    assert events[0].kind == "begin" and len({e.touch_id for e in events}) == 1
    end = [e.kind for e in events].index("end")
    assert all(e.kind == "keep_alive" for e in events[1:end]) and "keep_alive" not in kinds()[end + 1:]
    assert events[1].model_version == model.version
    assert node.keep_alives_sent == kinds().count("keep_alive") and node.touches_sent == 2


@pytest.mark.ros
def test_sigint_ends_the_held_touches_on_touch_and_exits(ros, model, camera):
    import os
    import signal

    from websockets.sync.client import connect
    from visualization_msgs.msg import InteractiveMarkerFeedback as Feedback

    from fault_helpers import NodeProcess, node_env
    from msgs_py import codecs, names, qos

    touches = ros_helpers.subscribe(ros, Feedback, names.TOUCH, qos.TOUCH)
    _publish_model_and_poses(ros, model)
    # keep_alive_s 0: only the shutdown itself can end the touch here
    bridge = NodeProcess("bridge", env=node_env(ros.domain_id), overrides={
        "port": 0, "rerun": "none", "raycast_backend": "numba", "keep_alive_s": 0.0})
    try:
        bridge.start()
        port = int(bridge.wait_log(r"touch page: http://127\.0\.0\.1:(\d+)/").group(1))
        with connect(f"ws://127.0.0.1:{port}/ws", origin=f"http://127.0.0.1:{port}", open_timeout=10,
                     close_timeout=1, proxy=None) as ws:
            def begun():
                ws.send(json.dumps(_touch("down", 1, camera)))
                ros.spin_for(0.3)
                return any(codecs.touch_from_msg(m).kind == "begin" for m in touches.messages)
            ros.spin_until(begun, timeout_s=60.0, what="the page touch on /touch")
            os.kill(bridge.pid, signal.SIGINT)
            ros.spin_until(lambda: any(codecs.touch_from_msg(m).kind == "end" for m in touches.messages),
                           timeout_s=10.0, what="MOUSE_UP of the held touch after SIGINT:\n" + bridge.output())
        process = bridge.nodes.processes["bridge"]
        assert process.wait(timeout=10.0) == 0, bridge.output()
        assert "RCLError" not in bridge.output() and "Traceback" not in bridge.output(), bridge.output()
    finally:
        bridge.stop()


@pytest.mark.ros
def test_file_parameters_are_checked_before_use(tmp_path):
    import os

    from touch_bridge.bridge_node import PARAMETERS, check_input_file, validate

    values = {name: default for name, default, _ in PARAMETERS}
    script = tmp_path / "s.yaml"
    script.write_text("steps: []\n")
    assert validate({**values, "script_path": str(script)}) == []
    problems = validate({**values, "script_path": str(script), "max_script_bytes": 4})
    assert any("script_path" in p and "too large" in p for p in problems), problems
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert "not a regular file" in check_input_file(str(fifo), "x", max_bytes=10)
    assert "cannot be read" in check_input_file(str(tmp_path / "missing"), "x", max_bytes=10)
    if os.geteuid() != 0:  # root reads anything
        locked = tmp_path / "locked.yaml"
        locked.write_text("steps: []\n")
        locked.chmod(0)
        assert "not readable" in check_input_file(str(locked), "x", max_bytes=100)
    assert any("rerun_save_path" in p for p in validate({**values, "rerun": "save",
                                                        "rerun_save_path": str(tmp_path)}))
    assert any("rerun_save_path" in p for p in validate({**values, "rerun": "save",
                                                        "rerun_save_path": str(tmp_path / "no" / "x.rrd")}))
    assert validate({**values, "rerun": "save", "rerun_save_path": str(tmp_path / "x.rrd")}) == []
    assert any("keep_alive_s" in p for p in validate({**values, "keep_alive_s": -1.0}))
