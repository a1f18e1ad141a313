"""VR in headless Chromium with an emulated headset and controllers (IWER 2.5.0, npm ``iwer``).

IWER replaces ``navigator.xr`` (``forceInstall``: else it steps aside for Chromium's own, which
finds no hardware); the session starts from a click on "Enter VR" (a user gesture), with
``local-floor``.  The page's controller touches go through a real TouchServer and BridgeCore
to the simulation core, as a page's touches do.
"""

from __future__ import annotations

import numpy as np
import pytest

from browser_helpers import missing_reason, snapshot, wait_for, wait_frames, wait_model
from page_fixtures import ball, bridge, browser  # noqa: F401 - fixtures
from page_models import OUTER_R
from touch_bridge.server import WEB_ROOT

IWER = WEB_ROOT / "node_modules/iwer/build/iwer.module.js"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(missing_reason() is not None, reason=str(missing_reason())),
    pytest.mark.skipif(not (WEB_ROOT / "node_modules/three/build/three.module.js").is_file(),
                       reason="three.js not installed (make setup runs npm ci)"),
    pytest.mark.skipif(not IWER.is_file(), reason="iwer not installed (make setup runs npm ci)"),
]

INSTALL = """async () => {
    const iwer = await import('/__test__/iwer.module.js');
    const device = new iwer.XRDevice(iwer.metaQuest3);
    device.installRuntime({ forceInstall: true });
    window.__iwer = device;
    return await window.__palpate.xr.refresh();
}"""
#: In front of the heart (which sits at (0, 1.35, -0.55) in local-floor space), pointing at it (-Z).
ON_THE_HEART = (0.0, 1.35, -0.30)


@pytest.fixture
def page(browser, bridge):
    errors: list[str] = []
    context = browser.new_context(viewport={"width": 800, "height": 600})
    body = IWER.read_bytes()
    context.route("**/__test__/iwer.module.js",
                  lambda route: route.fulfill(status=200, body=body, content_type="text/javascript"))
    page = context.new_page()
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.on("console", lambda message: errors.append(message.text) if message.type == "error" else None)
    page.goto(bridge.url)
    wait_model(page)
    yield page
    context.close()
    assert errors == []


def enter_vr(page) -> None:
    assert page.evaluate(INSTALL) is True
    assert page.is_visible("#enter-vr")
    page.click("#enter-vr")  # a user gesture starts the session
    page.wait_for_function("() => window.__palpate.xr.state().presenting", timeout=20000)
    wait_frames(page, 3)
    # the headset sees the heart at arm's length (the wall's red, a good part of the view)
    rgba = np.asarray(snapshot(page, 64, 48)).reshape(48, 64, 4)[..., :3].astype(int)
    red = (rgba[..., 0] > 120) & (rgba[..., 0] > rgba[..., 2] + 40)
    assert red.mean() > 0.01


def controller(page, position, hand: str = "right") -> None:
    page.evaluate("([hand, p]) => { const c = window.__iwer.controllers[hand]; c.position.set(p[0], p[1], p[2]);"
                  " c.quaternion.set(0, 0, 0, 1); }", [hand, list(position)])
    wait_frames(page, 2)


def button(page, name: str, value: float, hand: str = "right") -> None:
    page.evaluate("([hand, name, value]) => window.__iwer.controllers[hand].updateButtonValue(name, value)",
                  [hand, name, value])


def kinds(events) -> list[str]:
    return [event.kind for event in events]


def start_pull(page, bridge) -> int:
    """In VR, the right controller on the heart, its trigger pulled: the index of the touch's first event."""
    enter_vr(page)
    controller(page, ON_THE_HEART)
    start = len(bridge.events)
    button(page, "trigger", 1)
    wait_for(lambda: "begin" in kinds(bridge.events[start:]), what="the controller's touch")
    return start


def test_without_webxr_there_is_no_vr_button(page):
    assert page.evaluate("() => window.__palpate.xr.state().supported") is False
    assert not page.is_visible("#enter-vr")


def test_a_controller_pulls_the_heart_and_the_sim_deforms_it(page, bridge, ball):
    # hold the back of the heart, so that a pull deforms it rather than carries it
    back = ball.vertices[ball.vertices[:, 1] > 0.8 * OUTER_R]
    for n, point in enumerate(back[:: max(1, len(back) // 6)]):
        bridge.sim.touch_begin(f"hold{n}", point)
        bridge.sim.pin(f"hold{n}")
    start = start_pull(page, bridge)
    grabbed = bridge.events[start].point
    assert grabbed[1] == pytest.approx(-OUTER_R, abs=1.5e-3)  # the front of the wall, on the controller's ray
    scale = page.evaluate("() => window.__palpate.xr.state().scale")  # model metres per headset metre
    diagonal = float(np.linalg.norm(np.ptp(ball.vertices, axis=0)))
    assert scale == pytest.approx(diagonal / 0.3, rel=0.01)  # the heart's box held 0.3 m across
    for k in range(1, 9):  # 12 cm towards the user: the heart's -y
        controller(page, (ON_THE_HEART[0], ON_THE_HEART[1], ON_THE_HEART[2] + 0.015 * k))
    wait_for(lambda: kinds(bridge.events[start:]).count("move") >= 4, what="moves")
    wait_for(lambda: np.linalg.norm([e for e in bridge.events[start:] if e.kind == "move"][-1].point - grabbed)
             > 0.1 * scale, what="the last move")
    last = [e for e in bridge.events[start:] if e.kind == "move"][-1].point
    np.testing.assert_allclose(last - grabbed, [0.0, -0.12 * scale, 0.0], atol=0.1 * OUTER_R)
    bridge.step(60)
    moved = np.linalg.norm(bridge.sim.positions - ball.particles, axis=1)
    near = np.linalg.norm(ball.particles - grabbed, axis=1) < 0.004
    far = ball.particles[:, 1] > 0.6 * OUTER_R
    assert moved[near].mean() > 0.3 * 0.12 * scale and moved[far].mean() < 0.5 * moved[near].mean()
    button(page, "trigger", 0)
    wait_for(lambda: kinds(bridge.events[start:])[-1] == "end", what="the touch's end")
    assert page.evaluate("() => window.__palpate.xr.exit()") is None
    page.wait_for_function("() => !window.__palpate.xr.state().presenting")
    # back on the screen, the mouse pulls as before
    count = len(bridge.events)
    page.mouse.click(400, 300)
    wait_for(lambda: kinds(bridge.events[count:]) == ["begin", "end"], what="a mouse touch after VR")


def test_the_grip_pins_and_the_thumbstick_turns_and_scales(page, bridge):
    start = start_pull(page, bridge)
    button(page, "squeeze", 1)
    wait_frames(page, 2)
    button(page, "trigger", 0)
    wait_for(lambda: kinds(bridge.events[start:])[-2:] == ["pin", "end"], what="pin, then the finger up")
    assert [m["pinned"] for m in bridge.core.touch_markers()] == [True]
    button(page, "squeeze", 0)
    page.evaluate("() => window.__iwer.controllers.right.updateAxes('thumbstick', 1, 0)")
    page.wait_for_function("() => window.__palpate.xr.state().yaw < -0.1")
    page.evaluate("() => window.__iwer.controllers.right.updateAxes('thumbstick', 0, 1)")
    page.wait_for_function("() => window.__palpate.xr.state().scale > 1.1")
    page.evaluate("() => window.__iwer.controllers.right.updateAxes('thumbstick', 0, 0)")


def test_the_headset_taken_off_mid_pull_cancels_the_touch_and_the_page_goes_on(page, bridge):
    start = start_pull(page, bridge)
    # the session ends from the runtime's side, the trigger still held
    page.evaluate("() => window.__iwer.activeSession ? window.__iwer.activeSession.end() : "
                  "window.__palpate.xr.exit()")
    page.wait_for_function("() => !window.__palpate.xr.state().presenting")
    wait_for(lambda: kinds(bridge.events[start:])[-1] == "end", what="the held touch ended")
    assert page.evaluate("() => window.__palpate.xr.state().cancelled") == 1
    assert bridge.core.touch_markers() == []
    count = len(bridge.events)
    page.mouse.click(400, 300)
    wait_for(lambda: kinds(bridge.events[count:]) == ["begin", "end"], what="a mouse touch afterwards")
    # and VR can be entered again
    page.click("#enter-vr")
    page.wait_for_function("() => window.__palpate.xr.state().presenting", timeout=20000)
