"""The sim's anchors on the bridge: kept per model version, sent to the page, logged to Rerun,
their reaction force in the readout; bad anchors messages refused and the node keeps running."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from msgs_py.anchors import AnchorMarker, anchors_from_msg, anchors_to_msg
from touch_bridge import protocol
from touch_bridge.anchors import MAX_ANCHORS, AnchorBook, amend_with_pericardium
from touch_bridge.bridge_core import BridgeCore
from touch_bridge.rerun_view import RerunView
from touch_bridge.synthetic import sphere_model

RADIUS = 0.05
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def model():
    return sphere_model(radius=RADIUS, n_lat=16, n_lon=24, particles=60, seed=4)


def _markers(model, version=None):
    """Two anchors of ``model`` through the wire codec: the lowest and the highest particles."""
    order = np.argsort(model.particles[:, 2])
    msg = anchors_to_msg(model.version if version is None else version,
                         [AnchorMarker("anchor0", model.particles[order[:3]], "cut end, image border -z"),
                          AnchorMarker("anchor1", model.particles[order[-2:]], "open base")])
    return anchors_from_msg(msg)


class _Page:
    def __init__(self) -> None:
        self.anchors, self.status = [], []

    def send_model(self, model) -> None:
        pass

    def send_poses(self, version, positions, orientations) -> None:
        pass

    def send_status(self, status) -> None:
        self.status.append(status)

    def send_to(self, client_id, frame) -> None:
        pass

    def send_anchors(self, version, anchors) -> None:
        self.anchors.append((version, [anchor.anchor_id for anchor in anchors]))


def _core(model, view=None):
    core = BridgeCore(emit_touch=lambda event: None, emit_cut=lambda stroke: None, page=_Page(), view=view,
                      backend="numba")
    core.set_model(model)
    return core


def _poses(core, model) -> None:
    core.on_poses(model.version, model.particles, np.tile(IDENTITY, (model.n_particles, 1)))


# -- the core --------------------------------------------------------------------------------------

def test_the_current_models_anchors_reach_the_page_with_their_total_force(model):
    core = _core(model)
    assert core.on_anchors(*_markers(model)) is True
    assert core.page.anchors == [(model.version, ["anchor0", "anchor1"])]
    shown = core.anchors_shown()
    np.testing.assert_allclose(shown[0].points, model.particles[np.argsort(model.particles[:, 2])[:3]])
    _poses(core, model)
    assert all("anchors_mN" not in status for status in core.page.status)  # no force yet
    pull, hold = np.array([0.0, 0.0, 0.012]), np.array([0.003, 0.0, -0.008])
    core.on_force("anchor0", pull)
    core.on_force("anchor1", hold)
    core.on_force("web1/7", np.array([1.0, 0.0, 0.0]))  # a touch's force is not the anchors'
    _poses(core, model)
    assert core.page.status[-1]["anchors_mN"] == pytest.approx(np.linalg.norm(pull + hold) * 1e3, abs=0.01)
    # Rerun's arrow of each anchor starts at its centre
    forces = core.forces()
    np.testing.assert_allclose(forces["anchor0"][0], shown[0].centre)
    assert forces["web1/7"][0] is None
    # the sim's last zero of each: the readout goes, and the status says so once
    core.on_force("anchor0", np.zeros(3))
    core.on_force("anchor1", np.zeros(3))
    _poses(core, model)
    assert core.page.status[-1] == {"touches": []}
    core.close()


def test_the_pericardiums_force_goes_with_the_readout_apart_from_the_anchors(model):
    core = _core(model)
    core.on_anchors(*_markers(model))
    pull, springs = np.array([0.0, 0.0, 0.012]), np.array([0.0, 0.009, 0.0])
    core.on_force("anchor0", pull)
    core.on_force("pericardium", springs)
    _poses(core, model)
    status = amend_with_pericardium(core.page.status[-1], core.forces())
    assert status["pericardium_mN"] == pytest.approx(9.0, abs=0.01)
    assert status["anchors_mN"] == pytest.approx(12.0, abs=0.01)  # not in the anchors' sum
    # the status after the anchors' last force clears the readout: no pericardium line stays
    core.on_force("anchor0", np.zeros(3))
    _poses(core, model)
    assert core.page.status[-1] == {"touches": []}
    assert amend_with_pericardium(core.page.status[-1], core.forces()) == {"touches": []}
    # with a touch's force the readout is on, and the pericardium's line with it
    assert amend_with_pericardium({"touches": [{"id": "web1/0"}]}, core.forces())["pericardium_mN"] == 9.0
    core.on_force("pericardium", np.zeros(3))
    assert "pericardium_mN" not in amend_with_pericardium({"touches": [{"id": "web1/0"}]}, core.forces())
    core.close()


def test_anchors_of_another_version_wait_for_their_model_and_a_new_model_clears_them(model):
    core = _core(model)
    other = dataclasses.replace(model, cut_history=[{"note": "cut"}])
    assert core.on_anchors(*_markers(other)) is False  # the sim took the cut model first
    assert core.anchors_shown() == () and core.page.anchors == []
    core.set_model(other)
    assert core.page.anchors == [(other.version, ["anchor0", "anchor1"])]
    core.set_model(model)  # anchors of another version never show
    assert core.page.anchors[-1] == (model.version, []) and core.anchors_shown() == ()
    core.close()


@pytest.mark.parametrize("change, reason", [
    (lambda anchors: anchors + [anchors[0]], "anchor0 appears twice"),
    (lambda anchors: [dataclasses.replace(anchors[0], points=anchors[0].points + 2e3)], "m off"),
    (lambda anchors: [dataclasses.replace(anchors[0], points=np.zeros((0, 3)))], "not \\(n > 0, 3\\)"),
    (lambda anchors: [dataclasses.replace(anchors[0], anchor_id="web1/3")], "is not 'anchor' \\+ digits"),
    (lambda anchors: [dataclasses.replace(anchors[0], anchor_id=f"anchor{i}") for i in range(MAX_ANCHORS + 1)],
     "at most"),
])
def test_bad_anchors_are_refused_and_the_shown_ones_stay(model, change, reason):
    core = _core(model)
    version, anchors = _markers(model)
    core.on_anchors(version, anchors)
    with pytest.raises(ValueError, match=reason):
        core.on_anchors(version, change(list(anchors)))
    assert [anchor.anchor_id for anchor in core.anchors_shown()] == ["anchor0", "anchor1"]
    assert len(core.page.anchors) == 1
    with pytest.raises(ValueError, match="uint32"):
        AnchorBook().receive(0, anchors)
    core.close()


def test_the_anchors_frame_carries_the_points_and_the_colour(model):
    version, anchors = _markers(model)
    book = AnchorBook()
    book.receive(version, anchors)
    frame = json.loads(protocol.encode_anchors_text(version, book.shown(version)))
    assert frame["type"] == "anchors" and frame["version"] == version
    assert frame["colour"] == [140, 153, 173]
    assert [a["id"] for a in frame["anchors"]] == ["anchor0", "anchor1"]
    np.testing.assert_allclose(frame["anchors"][0]["points"], anchors[0].points, atol=1e-6)
    assert frame["anchors"][1]["why"] == "open base"


# -- Rerun -----------------------------------------------------------------------------------------

def test_rerun_gets_the_anchor_points_and_their_force_arrows(model, tmp_path):
    from rerun.chunk import RrdReader

    view = RerunView(model, mode="memory")
    core = _core(model, view=view)
    _poses(core, model)
    core.on_anchors(*_markers(model))
    core.on_force("anchor1", np.array([0.0, 0.0, -0.02]))
    core.on_force("pericardium", np.array([0.0, 0.007, 0.0]))
    _poses(core, model)
    _poses(core, model)  # the points go once, with the first frame after the change
    path = tmp_path / "anchors.rrd"
    path.write_bytes(view.drain())
    chunks = list(RrdReader(path).stream().collect().stream())
    anchor_chunks = [c for c in chunks if c.entity_path == "/heart/anchors"]
    rows = []
    for chunk in anchor_chunks:
        table = chunk.to_record_batch()
        column = [name for name in table.schema.names if name.endswith("Points3D:positions")][0]
        rows += [row for row in table.column(column).to_pylist() if row is not None]
    assert len(rows) == 1
    expected = np.concatenate([anchor.points for anchor in core.anchors_shown()])
    np.testing.assert_allclose(np.asarray(rows[0]), expected, atol=1e-7)
    arrows = [c for c in chunks if c.entity_path == "/heart/forces"]
    origins = []
    for chunk in arrows:
        table = chunk.to_record_batch()
        column = [name for name in table.schema.names if name.endswith("Arrows3D:origins")]
        origins += [row for row in table.column(column[0]).to_pylist() if row] if column else []
    np.testing.assert_allclose(origins[-1][0], core.anchors_shown()[1].centre, atol=1e-7)
    forces = [c for c in chunks if c.entity_path == "/forces/anchor1"]
    assert forces, "the anchor's force is plotted as a pin's"
    plotted = []  # the pericardium's beside it, in mN (no arrow: it has no one point)
    for chunk in (c for c in chunks if c.entity_path == "/forces/pericardium"):
        table = chunk.to_record_batch()
        column = [name for name in table.schema.names if name.endswith("Scalars:scalars")][0]
        plotted += [row for row in table.column(column).to_pylist() if row is not None]
    assert plotted and np.ravel(plotted)[-1] == pytest.approx(7.0)
    assert len(origins[-1]) == 1
    core.close()
    view.close()


# -- the node over DDS -----------------------------------------------------------------------------

ros_helpers = pytest.importorskip("ros_helpers")
ros = ros_helpers.ros  # fixture


def _publishers(ros):
    from geometry_msgs.msg import WrenchStamped
    from visualization_msgs.msg import MarkerArray

    from msgs_py import names, qos

    anchors = ros.node.create_publisher(MarkerArray, names.anchors_topic(), qos.ANCHORS)
    force = ros.node.create_publisher(WrenchStamped, names.touch_force_topic("anchor0"), qos.FORCE)
    return anchors, force


def _pericardium_publisher(ros):
    from geometry_msgs.msg import WrenchStamped

    from msgs_py import names, qos
    from msgs_py.values import PERICARDIUM_ID

    return ros.node.create_publisher(WrenchStamped, names.touch_force_topic(PERICARDIUM_ID), qos.FORCE)


@pytest.mark.ros
def test_the_node_shows_the_sims_anchors_and_their_force_on_the_page(ros, model):
    from websockets.sync.client import connect

    from msgs_py import codecs

    anchors_pub, force_pub = _publishers(ros)
    node = ros_helpers.start_bridge(ros)
    ros_helpers.publish_model_and_poses(ros, model)
    version, anchors = _markers(model)
    anchors_pub.publish(anchors_to_msg(version, anchors))
    ros.spin_until(lambda: len(node.core.anchors_shown()) == 2, what="the anchors on the bridge")
    force = np.array([0.0, 0.004, 0.003])

    def force_shown():
        force_pub.publish(codecs.wrench_to_msg(force))
        return node.core.anchor_force_mN() is not None

    ros.spin_until(force_shown, what="the anchor's force on the bridge")
    assert node.core.anchor_force_mN() == pytest.approx(5.0, abs=0.01)
    with connect(node.server.ws_url, origin=f"http://127.0.0.1:{node.server.port}", open_timeout=5) as ws:
        texts = []  # a late joiner's: welcome, status, anchors, then the model and poses
        while not any(text["type"] == "anchors" for text in texts) and len(texts) < 10:
            frame = ws.recv(timeout=5)
            if isinstance(frame, str):
                texts.append(json.loads(frame))
    sent = [text for text in texts if text["type"] == "anchors"]
    assert sent and [a["id"] for a in sent[0]["anchors"]] == ["anchor0", "anchor1"]
    assert node.stats()["anchors"] == 2
    # the pericardium's force: its own field of the page's status, beside the anchors'
    pericardium_pub = _pericardium_publisher(ros)

    statuses = []
    with connect(node.server.ws_url, origin=f"http://127.0.0.1:{node.server.port}", open_timeout=5) as ws:

        def pericardium_sent():
            force_pub.publish(codecs.wrench_to_msg(force))
            pericardium_pub.publish(codecs.wrench_to_msg(np.array([0.0, 0.0, 0.002])))
            try:
                while True:  # what has come so far
                    frame = ws.recv(timeout=0)
                    if isinstance(frame, str) and json.loads(frame)["type"] == "status":
                        statuses.append(json.loads(frame))
            except TimeoutError:
                pass
            return any("pericardium_mN" in text for text in statuses)

        ros.spin_until(pericardium_sent, what="the pericardium's force in the page's status")
    status = [text for text in statuses if "pericardium_mN" in text][0]
    assert status["pericardium_mN"] == pytest.approx(2.0, abs=0.01)
    assert status["anchors_mN"] == pytest.approx(5.0, abs=0.01)


@pytest.mark.ros
def test_bad_anchors_messages_are_logged_with_the_reason_and_the_node_keeps_running(ros, model):
    anchors_pub, _ = _publishers(ros)
    node = ros_helpers.start_bridge(ros)
    lines = ros_helpers.logged(node)
    ros_helpers.publish_model_and_poses(ros, model)
    ros.spin_until(lambda: node.core.model is not None, what="the model on the bridge")
    version, anchors = _markers(model)
    headless = anchors_to_msg(version, anchors)
    headless.markers.pop(0)  # no DELETEALL: anchors_from_msg refuses it
    anchors_pub.publish(headless)
    ros.spin_until(lambda: node.stats()["bad_input_total"] >= 1, what="the first bad anchors message")
    twice = anchors_to_msg(version, [anchors[0], anchors[0]])  # the codec passes it, the bridge does not
    anchors_pub.publish(twice)
    ros.spin_until(lambda: node.stats()["bad_input_total"] >= 2, what="the second bad anchors message")
    assert any("[anchors]" in line and "DELETEALL" in line for line in lines)
    assert node.core.anchors_shown() == ()
    anchors_pub.publish(anchors_to_msg(version, anchors))
    ros.spin_until(lambda: len(node.core.anchors_shown()) == 2, what="good anchors after the bad ones")
    frames = node.core.stats.frames
    ros.spin_until(lambda: node.core.stats.frames > frames + 2, what="frames still flowing")
