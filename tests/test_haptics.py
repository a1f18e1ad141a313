"""The haptic device core: touches from the tool, the 1 kHz force and its safety rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from msgs_py.values import BEGIN, END, MOVE, PIN, PROBE_ADD, PROBE_DELETE, UNPIN
from touch_bridge.haptics import (PROBE_LIFETIME_S, DeviceParams, ForceRenderer, SpaceMouse, Surface, ToolTouch,
                                  params_from_mapping)

PERIOD = 1e-3


def plane_surface() -> Surface:
    """The plane z = 0 sampled every mm, normals +z (outside is z > 0)."""
    g = np.arange(-10, 11) * 1e-3
    x, y = np.meshgrid(g, g)
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    return Surface(vertices, np.tile([0.0, 0.0, 1.0], (vertices.shape[0], 1)))


def run(renderer: ForceRenderer, start: float, seconds: float) -> tuple[float, np.ndarray]:
    now = start
    out = renderer.tick(now)
    for _ in range(int(round(seconds / PERIOD))):
        now += PERIOD
        out = renderer.tick(now)
    return now, out


def rendering(params: DeviceParams | None = None, force=(0.0, 0.0, 1.0)) -> tuple[ForceRenderer, float]:
    params = params or DeviceParams(force_on_start=True)
    renderer = ForceRenderer(params, now=0.0)
    renderer.on_model_version(7)
    renderer.touch_changed("haptic0")
    renderer.on_tool(np.zeros(3))
    renderer.on_sim_force(np.array(force), 7, 0.0)
    return renderer, 0.0


def test_the_device_feels_the_opposite_of_the_touch_force_clamped_and_rate_limited():
    renderer, now = rendering(force=(0.0, 0.0, 10.0))
    first = renderer.tick(now + PERIOD)
    assert np.linalg.norm(first) <= 0.1 + 1e-12  # at most 0.1 N per ms
    now, out = run(renderer, now + PERIOD, 0.08)
    renderer.on_sim_force(np.array([0.0, 0.0, 10.0]), 7, now)
    out = renderer.tick(now + PERIOD)
    np.testing.assert_allclose(out, [0.0, 0.0, -3.0], atol=1e-9)  # clamped to max_force, opposite sign


def _time_to_zero(renderer: ForceRenderer, now: float, event) -> float:
    event(now)
    start = now
    while np.linalg.norm(renderer.tick(now)) > 0.0:
        now += PERIOD
        if now - start > 1.0:
            return math.inf
    return now - start


@pytest.mark.parametrize("event", ["release", "disable", "version", "fault"])
def test_force_goes_to_zero_within_50_ms(event):
    renderer, now = rendering(force=(0.0, 0.0, 3.0))
    now, out = run(renderer, now, 0.05)
    renderer.on_sim_force(np.array([0.0, 0.0, 3.0]), 7, now)
    now, out = run(renderer, now, 0.04)
    assert np.linalg.norm(out) > 2.9
    act = {"release": lambda t: renderer.touch_changed(None), "disable": lambda t: renderer.set_enabled(False),
           "version": lambda t: renderer.on_model_version(8), "fault": lambda t: renderer.fault("a NaN pose")}[event]
    assert _time_to_zero(renderer, now, act) <= 0.05


def test_force_goes_to_zero_when_the_sims_forces_stop():
    renderer, now = rendering(force=(0.0, 0.0, 3.0))
    now, out = run(renderer, now, 0.06)
    renderer.on_sim_force(np.array([0.0, 0.0, 3.0]), 7, now)
    last_frame = now
    now, out = run(renderer, now, 0.09)  # still within the 100 ms time-out
    assert np.linalg.norm(out) > 2.9
    while np.linalg.norm(renderer.tick(now)) > 0.0:
        now += PERIOD
    assert now - last_frame <= 0.1 + 0.05 + 1e-9
    assert renderer.reason == "the sim's forces stopped"


def test_between_frames_the_local_model_follows_the_tool():
    renderer, now = rendering(force=(0.0, 0.0, 0.0))
    # Two frames: the touch force grows 0.2 N per mm of tool travel along +z.
    renderer.on_tool(np.array([0.0, 0.0, 1e-3]))
    renderer.on_sim_force(np.array([0.0, 0.0, 0.2]), 7, 0.016)
    renderer.on_tool(np.array([0.0, 0.0, 2e-3]))
    renderer.on_sim_force(np.array([0.0, 0.0, 0.4]), 7, 0.033)
    np.testing.assert_allclose(renderer.target(0.034), [0.0, 0.0, -0.4])  # the tool is where the frame saw it
    renderer.on_tool(np.array([0.0, 0.0, 3e-3]))  # 1 mm further before the next frame
    moved = -renderer.target(0.035)[2]
    assert 0.4 < moved < 0.6  # the stiffness estimate (smoothed toward 200 N/m) adds force


def test_the_local_model_is_removed_when_its_stiffness_is_not_used():
    renderer, _ = rendering(force=(0.0, 0.0, 0.4))
    renderer.on_tool(np.array([0.0, 0.0, 5e-3]))
    np.testing.assert_allclose(renderer.target(0.001), [0.0, 0.0, -0.4])  # no secant yet: the frame's force


def test_a_frame_of_another_model_version_is_ignored():
    renderer, _ = rendering(force=(0.0, 0.0, 1.0))
    renderer.on_sim_force(np.array([0.0, 0.0, 2.0]), 99, 0.01)
    np.testing.assert_allclose(renderer.target(0.011), [0.0, 0.0, -1.0])


def test_grab_begins_at_the_nearest_surface_point_and_follows_the_tool():
    touch = ToolTouch(DeviceParams(contact=False))
    surface = plane_surface()
    tool = np.array([2.2e-3, -1.1e-3, 4e-3])
    assert touch.update(tool, (False, False), surface, 0.0) == []
    events = touch.update(tool, (True, False), surface, 0.01)
    assert [e.kind for e in events] == [BEGIN, MOVE]
    np.testing.assert_allclose(events[0].point, [2e-3, -1e-3, 0.0])
    np.testing.assert_allclose(events[1].point, events[0].point)  # no jump to the tool: it keeps its offset
    moved = touch.update(tool + [0, 0, 1e-3], None, surface, 0.02)
    assert [e.kind for e in moved] == [MOVE] and moved[0].touch_id == "haptic0"
    np.testing.assert_allclose(moved[0].point, [2e-3, -1e-3, 1e-3])  # moves with the tool
    assert touch.update(tool, None, surface, 0.021) == []  # moves are rate-limited (120 Hz)
    assert [e.kind for e in touch.update(tool, (False, False), surface, 0.03)] == [END]


def test_pin_button_pins_the_grabbed_touch_then_unpins_it():
    touch = ToolTouch(DeviceParams(contact=False))
    surface = plane_surface()
    tool = np.array([0.0, 0.0, 1e-3])
    touch.update(tool, (True, False), surface, 0.0)
    events = touch.update(tool, (True, True), surface, 0.1)
    assert [e.kind for e in events if e.kind != MOVE] == [PIN, END]
    # Still holding grab: a new touch with a new id, so the pin stays.
    again = touch.update(tool, (True, False), surface, 0.2)
    assert again[0].kind == BEGIN and again[0].touch_id == "haptic0.2"
    touch.update(tool, (False, False), surface, 0.3)
    assert [e.kind for e in touch.update(tool, (False, True), surface, 0.4)] == [UNPIN]


def test_the_free_tool_is_a_probe_of_its_radius_that_a_grab_replaces():
    touch = ToolTouch(DeviceParams(tool_radius=2.5e-3))
    surface = plane_surface()
    tool = np.array([0.0, 0.0, 4e-3])
    assert touch.update(tool, (False, False), None, 0.0) == []  # no model yet: nothing begins
    begin = touch.update(tool, (False, False), surface, 0.001)
    assert [(c.kind, c.probe_id) for c in begin] == [(PROBE_ADD, "haptic0/0")] and touch.mode == "contact"
    assert begin[0].radius == 2.5e-3 and begin[0].length == 0.0 and begin[0].lifetime_s == PROBE_LIFETIME_S
    np.testing.assert_array_equal(begin[0].centre, tool)
    # The tool presses through the plane: the probe follows it (moves as ADDs, at most 120 Hz),
    # and nothing ends when it is inside, nor when it comes out: a probe is no touch that enters.
    deeper = tool - [0.0, 0.0, 6e-3]
    assert touch.update(deeper, None, surface, 0.002) == []
    moved = touch.update(deeper, None, surface, 0.011)
    assert [c.kind for c in moved] == [PROBE_ADD]
    np.testing.assert_array_equal(moved[0].centre, deeper)
    assert [c.kind for c in touch.update(tool, None, surface, 0.02)] == [PROBE_ADD]
    # A grab ends the probe and begins a touch at the nearest surface point; its release brings the probe back.
    grab = touch.update(tool, (True, False), surface, 0.03)
    assert [e.kind for e in grab] == [PROBE_DELETE, BEGIN, MOVE] and touch.mode == "grab"
    assert grab[0].probe_id == "haptic0/0" and grab[1].touch_id == "haptic0"
    again = touch.update(tool, (False, False), surface, 0.04)
    assert [e.kind for e in again] == [END, PROBE_ADD] and touch.mode == "contact"
    assert [e.kind for e in touch.release()] == [PROBE_DELETE] and touch.mode is None
    # A new model: a grab lets go, a probe stays (the sim begins it again).
    touch.update(tool, None, surface, 0.05)
    assert touch.let_go() == [] and touch.mode == "contact"


def test_the_probe_begins_only_once_the_tools_ball_is_clear_of_the_surface():
    touch = ToolTouch(DeviceParams(tool_radius=2.5e-3))
    surface = plane_surface()
    for z in (-1e-3, 0.0, 1e-3, 2.4e-3):  # inside, on it, and a vertex within the ball
        assert touch.update(np.array([0.3e-3, 0.0, z]), (False, False), surface, z) == [], z
    assert touch.mode is None
    begin = touch.update(np.array([0.3e-3, 0.0, 2.6e-3]), None, surface, 0.01)
    assert [c.kind for c in begin] == [PROBE_ADD] and touch.mode == "contact"


def test_without_contact_the_free_tool_does_nothing():
    touch = ToolTouch(DeviceParams(contact=False))
    assert touch.update(np.array([0.0, 0.0, -1e-3]), (False, False), plane_surface(), 0.0) == []
    assert touch.mode is None


def test_a_pin_press_while_probing_unpins_the_newest_pin():
    touch = ToolTouch(DeviceParams())
    surface = plane_surface()
    tool = np.array([0.0, 0.0, 4e-3])  # the 3 mm ball clear of the plane
    touch.update(tool, (True, False), surface, 0.0)
    assert [e.kind for e in touch.update(tool, (True, True), surface, 0.1) if e.kind != MOVE] == [PIN, END]
    touch.update(tool, (False, False), surface, 0.2)
    assert touch.mode == "contact"
    assert [e.kind for e in touch.update(tool, (False, True), surface, 0.3) if e.kind != PROBE_ADD] == [UNPIN]
    assert touch.mode == "contact"  # the probe goes on


def test_a_probe_force_never_pulls_the_tool_onto_the_surface():
    """Pressing down (the heart is pushed -z): the tool rises between frames beyond where the
    local model's force would cross zero; a probe then feels nothing, a grab would feel a pull."""
    for push_only, expected in ((True, 0.0), (False, -0.08)):
        renderer = ForceRenderer(DeviceParams(force_on_start=True), now=0.0)
        renderer.on_model_version(7)
        renderer.touch_changed("haptic0/0", push_only=push_only)
        renderer.on_tool(np.array([0.0, 0.0, -1e-3]))
        renderer.on_sim_force(np.array([0.0, 0.0, -0.2]), 7, 0.0)
        renderer.on_tool(np.array([0.0, 0.0, -2e-3]))
        renderer.on_sim_force(np.array([0.0, 0.0, -0.4]), 7, 0.016)  # secant: 200 N/m, smoothed to 60
        assert -renderer.target(0.017)[2] == pytest.approx(-0.4)  # the device is pushed up
        renderer.on_tool(np.array([0.0, 0.0, 6e-3]))  # 8 mm up before the next frame: 0.4 N - 60 N/m * 8 mm < 0
        assert renderer.target(0.018)[2] == pytest.approx(expected, abs=1e-9)
        assert (renderer.reason == "the probe touches nothing") is push_only
    renderer.on_sim_force(np.zeros(3), 7, 0.033)  # a frame without contact
    assert renderer.target(0.034).tolist() == [0.0, 0.0, 0.0]


def test_space_mouse_moves_in_the_camera_frame():
    camera = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # x right, up = model -y... columns
    mouse = SpaceMouse(np.zeros(3), camera, speed=0.1)
    mouse.update([0, 0, 0, 0, 0, 0], 0.0)
    tool = mouse.update([1.0, 0.0, 0.0, 0, 0, 0], 0.1)  # right for 0.1 s
    np.testing.assert_allclose(tool, 0.01 * camera[:, 0])
    tool = mouse.update([0.0, 1.0, 0.0, 0, 0, 0], 0.2)  # forward: into the screen (-camera z)
    np.testing.assert_allclose(tool, 0.01 * camera[:, 0] - 0.01 * camera[:, 2])
    with pytest.raises(ValueError, match="finite"):
        mouse.update([np.nan, 0, 0], 0.3)


@pytest.mark.parametrize("values, message", [
    ({"max_force": -1.0}, "device.max_force"),
    ({"rate_hz": 0.0}, "device.rate_hz"),
    ({"scale": float("nan")}, "device.scale"),
    ({"offset": [0.0, 1.0]}, "device.offset"),
    ({"touch_id": ""}, "device.touch_id"),
    ({"tool_radius": 0.0}, "device.tool_radius"),
    ({"tool_radius": float("inf")}, "device.tool_radius"),
    ({"bogus": 1}, "unknown device parameter"),
])
def test_bad_device_parameters_are_refused(values, message):
    with pytest.raises(ValueError, match=message):
        params_from_mapping(values)


def test_a_surface_without_its_tree_builds_it_at_the_first_query():
    rng = np.random.default_rng(3)
    vertices = rng.normal(size=(500, 3))
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    indexed, deferred = Surface(vertices, normals), Surface(vertices, normals, indexed=False)
    assert deferred._tree is None
    for point in rng.normal(size=(20, 3)):
        vertex, normal, distance = deferred.nearest(point)
        nearest = vertices[np.argmin(np.linalg.norm(vertices - point, axis=1))]
        np.testing.assert_array_equal(vertex, nearest)
        np.testing.assert_array_equal(normal, normals[np.argmin(np.linalg.norm(vertices - point, axis=1))])
        assert distance == pytest.approx(float(np.dot(point - nearest, normal)))
        assert indexed.nearest(point)[2] == distance
    assert deferred._tree is not None
