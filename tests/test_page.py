"""The touch page in real headless Chromium, against a real TouchServer."""

from __future__ import annotations

import queue

import numpy as np
import pytest

from browser_helpers import chromium, missing_reason, snapshot, touch_drag, wait_for, wait_model
from touch_bridge.camera import Camera
from touch_bridge.raycast import MeshRaycaster
from touch_bridge.server import WEB_ROOT, TouchServer
from touch_bridge.synthetic import sphere_model

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(missing_reason() is not None, reason=str(missing_reason())),
    pytest.mark.skipif(not (WEB_ROOT / "node_modules/three/build/three.module.js").is_file(),
                       reason="three.js not installed (make setup runs npm ci)"),
]

WIDTH, HEIGHT = 800, 600


class Inbox:
    def __init__(self) -> None:
        self.messages: queue.Queue = queue.Queue()

    def on_message(self, client: str, message: dict) -> None:
        self.messages.put((client, message))

    def drain(self) -> list[dict]:
        out = []
        while True:
            try:
                out.append(self.messages.get_nowait()[1])
            except queue.Empty:
                return out

    def wait(self, predicate, *, timeout: float = 15.0, what: str = "messages") -> list[dict]:
        seen: list[dict] = []

        def check():
            seen.extend(self.drain())
            return predicate(seen)

        wait_for(check, timeout=timeout, what=what)
        return seen


@pytest.fixture(scope="module")
def model():
    return sphere_model(radius=0.05, n_lat=24, n_lon=32, particles=200)


@pytest.fixture(scope="module")
def inbox():
    return Inbox()


@pytest.fixture(scope="module")
def server(model, inbox):
    with TouchServer(on_message=inbox.on_message) as running:
        running.send_model(model)
        yield running


def rest(server, model):
    server.send_poses(model.version, model.particles, np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))


@pytest.fixture(scope="module")
def browser():
    with chromium() as launched:
        yield launched


@pytest.fixture
def page(browser, server, model, inbox):
    rest(server, model)
    context = browser.new_context(viewport={"width": WIDTH, "height": HEIGHT}, has_touch=True,
                                  device_scale_factor=1)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.on("console", lambda message: errors.append(message.text) if message.type == "error" else None)
    page.goto(server.url)
    wait_model(page)
    inbox.drain()
    yield page
    context.close()
    assert errors == []


def touches(messages: list[dict]) -> list[dict]:
    return [m for m in messages if m["type"] == "touch"]


def ends(messages: list[dict], count: int) -> bool:
    return sum(1 for m in touches(messages) if m["phase"] == "up") >= count


def foreground(pixels: list[int], width: int = 64, height: int = 48) -> np.ndarray:
    """(h, w) bool: pixels that differ from the page background (#101418)."""
    rgba = np.asarray(pixels, dtype=np.int32).reshape(height, width, 4)
    return np.abs(rgba[..., :3] - np.array([0x10, 0x14, 0x18])).sum(axis=2) > 30


def test_page_loads_and_renders_the_model(page, model):
    stats = page.evaluate("() => window.__palpate.stats()")
    assert stats["connected"] and stats["modelVersion"] == model.version and stats["particles"] == model.n_particles
    mask = foreground(snapshot(page))
    assert 0.05 < mask.mean() < 0.8          # the sphere covers part of the view, not all of it
    assert mask[24, 32] and not mask[2, 2]   # centre drawn, corner is background
    assert page.evaluate("() => window.__palpate.fps()") > 0


def test_page_camera_matches_the_bridge_camera(page, model):
    """A point the page picks projects back to the same pixel with the bridge's Camera."""
    camera = Camera.from_dict(page.evaluate("() => window.__palpate.camera()"))
    assert (camera.width, camera.height) == (WIDTH, HEIGHT)
    raycaster = MeshRaycaster(model.vertices, model.faces)
    for pixel in ((400, 300), (430, 270), (370, 320)):
        hit = page.evaluate(f"() => window.__palpate.pick({pixel[0]}, {pixel[1]})")
        assert hit is not None
        np.testing.assert_allclose(camera.project(np.array(hit))[0], pixel, atol=0.5)
        origins, directions = camera.rays(np.array([pixel], dtype=float))
        ours = raycaster.cast(origins, directions).points[0]
        np.testing.assert_allclose(ours, hit, atol=2e-4)  # same surface point (mesh is the same)


def test_camera_agreement_on_a_high_dpi_screen(browser, server, model, inbox):
    """Pixels are CSS pixels whatever the device pixel ratio."""
    context = browser.new_context(viewport={"width": 640, "height": 480}, device_scale_factor=2)
    try:
        page = context.new_page()
        page.goto(server.url)
        wait_model(page)
        camera = Camera.from_dict(page.evaluate("() => window.__palpate.camera()"))
        assert (camera.width, camera.height) == (640, 480)
        inbox.drain()
        hit = page.evaluate("() => window.__palpate.pick(300, 250)")
        np.testing.assert_allclose(camera.project(np.array(hit))[0], (300, 250), atol=0.5)
        page.mouse.click(300, 250)
        down = [m for m in touches(inbox.wait(lambda seen: ends(seen, 1), what="tap")) if m["phase"] == "down"]
        assert (down[0]["x"], down[0]["y"]) == (300.0, 250.0)
    finally:
        context.close()


def test_mouse_drag_sends_down_move_up(page, inbox):
    page.mouse.move(400, 300)
    page.mouse.down()
    page.mouse.move(460, 280, steps=6)
    page.mouse.up()
    messages = touches(inbox.wait(lambda seen: ends(seen, 1), what="touch up"))
    assert [m["phase"] for m in messages] == ["down"] + ["move"] * 6 + ["up"]
    assert len({m["id"] for m in messages}) == 1
    assert (messages[0]["x"], messages[0]["y"]) == (400.0, 300.0)
    assert (messages[-2]["x"], messages[-2]["y"]) == (460.0, 280.0)
    Camera.from_dict(messages[0]["camera"])


def test_two_finger_touch_drag_gives_two_independent_touches(page, inbox):
    cdp = page.context.new_cdp_session(page)
    touch_drag(cdp, [(385, 300), (415, 300)], [(345, 260), (455, 340)], steps=8)
    messages = touches(inbox.wait(lambda seen: ends(seen, 2), what="two touch ups"))
    ids = sorted({m["id"] for m in messages})
    assert len(ids) == 2
    for touch_id in ids:
        phases = [m["phase"] for m in messages if m["id"] == touch_id]
        assert phases[0] == "down" and phases[-1] == "up" and phases.count("move") >= 4
    downs = {m["id"]: (m["x"], m["y"]) for m in messages if m["phase"] == "down"}
    lasts = {m["id"]: (m["x"], m["y"]) for m in messages if m["phase"] == "move"}
    # each id follows its own finger: left finger went up-left, right finger down-right
    paired = {downs[i]: lasts[i] for i in ids}
    assert paired[(385.0, 300.0)] == pytest.approx((345.0, 260.0), abs=1.0)
    assert paired[(415.0, 300.0)] == pytest.approx((455.0, 340.0), abs=1.0)


def test_two_fingers_on_empty_space_orbit_without_touches(page, inbox):
    before = page.evaluate("() => window.__palpate.camera()")
    cdp = page.context.new_cdp_session(page)
    touch_drag(cdp, [(60, 500), (120, 500)], [(200, 450), (260, 450)], steps=8)
    wait_for(lambda: page.evaluate("() => window.__palpate.stats().pointers") == 0, what="pointers released")
    after = page.evaluate("() => window.__palpate.camera()")
    assert not np.allclose(before["p"], after["p"])
    assert touches(inbox.drain()) == []


def test_cut_stroke_sends_a_cut(page, inbox):
    page.evaluate("() => window.__palpate.setMode('cut')")
    page.mouse.move(330, 300)
    page.mouse.down()
    page.mouse.move(470, 300, steps=20)
    page.mouse.up()
    cuts = [m for m in inbox.wait(lambda seen: any(m["type"] == "cut" for m in seen), what="cut")
            if m["type"] == "cut"]
    assert len(cuts) == 1
    points = np.array(cuts[0]["points"])
    assert points[0].tolist() == [330.0, 300.0] and points[-1, 0] == pytest.approx(470.0, abs=3.1)
    assert np.all(np.diff(points[:, 0]) > 0) and np.all(points[:, 1] == 300.0)
    Camera.from_dict(cuts[0]["camera"])
    assert touches(inbox.drain()) == []


def test_pin_mode_pins_on_release_and_a_tap_unpins(page, inbox):
    page.evaluate("() => window.__palpate.setMode('pin')")
    page.mouse.move(400, 300)
    page.mouse.down()
    page.mouse.move(420, 300, steps=3)
    page.mouse.up()
    messages = inbox.wait(lambda seen: ends(seen, 1), what="pinned touch")
    kinds = [(m["type"], m.get("phase")) for m in messages]
    assert kinds[-2:] == [("pin", None), ("touch", "up")]
    pinned = messages[-2]["id"]
    assert page.evaluate("() => window.__palpate.stats().markers") == 1
    page.mouse.click(420, 300)  # tap the pin
    unpins = inbox.wait(lambda seen: any(m["type"] == "unpin" for m in seen), what="unpin")
    assert [m for m in unpins if m["type"] == "unpin"] == [{"type": "unpin", "id": pinned}]
    page.click("#clear-pins")
    assert inbox.wait(lambda seen: any(m["type"] == "clear_pins" for m in seen), what="clear_pins")


def test_pose_frames_move_the_rendered_mesh(page, server, model):
    before = foreground(snapshot(page))
    shifted = model.particles + np.array([0.03, 0.0, 0.0])  # 3 cm to the model's +x: screen right
    server.send_poses(model.version, shifted, np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))
    wait_for(lambda: page.evaluate("() => window.__palpate.stats().poses") >= 2, what="pose frame")
    page.wait_for_function("() => window.__palpate.stats().frames > 0")

    def changed():
        mask = foreground(snapshot(page))
        return (mask,) if (mask != before).any() else None

    (after,) = wait_for(changed, what="pixels to change")
    columns = np.arange(before.shape[1])
    assert (after.sum(axis=0) @ columns) / after.sum() > (before.sum(axis=0) @ columns) / before.sum() + 2
    assert after.sum() == pytest.approx(before.sum(), rel=0.25)  # moved, not squashed
    # the page's own picking sees the moved surface: a hit lies on the shifted sphere
    pixel = page.evaluate("() => window.__palpate.project(0.03, 0, 0)")
    hit = np.array(page.evaluate(f"() => window.__palpate.pick({pixel['x']}, {pixel['y']})"))
    assert np.linalg.norm(hit - [0.03, 0.0, 0.0]) == pytest.approx(0.05, abs=1e-3)


def test_shaders_and_see_through_view_render(page):
    looks = {}
    for look in ({"shader": "standard"}, {"shader": "normals"}, {"shader": "flat"}, {"shader": "wire"},
                 {"shader": "standard", "transparent": True}):
        page.evaluate(f"() => window.__palpate.setLook({__import__('json').dumps(look)})")
        frames = page.evaluate("() => window.__palpate.stats().frames")
        page.wait_for_function(f"() => window.__palpate.stats().frames > {frames + 1}")
        looks[str(look)] = np.asarray(snapshot(page))
    images = list(looks.values())
    assert all(foreground(image.tolist()).mean() > 0.03 for image in images)
    assert all(not np.array_equal(images[0], other) for other in images[1:])


def test_page_reconnects_after_the_server_restarts(browser, model):
    inbox = Inbox()
    first = TouchServer(on_message=inbox.on_message).start()
    first.send_model(model)
    port = first.port
    context = browser.new_context(viewport={"width": WIDTH, "height": HEIGHT})
    try:
        page = context.new_page()
        page.goto(first.url)
        wait_model(page)
        first.stop()
        page.wait_for_function("() => !window.__palpate.stats().connected", timeout=10000)
        second = TouchServer(port=port, on_message=inbox.on_message).start()
        try:
            second.send_model(model)
            page.wait_for_function("() => window.__palpate.stats().connected", timeout=15000)
            assert inbox.wait(lambda seen: sum(m["type"] == "hello" for m in seen) >= 2, what="second hello")
            page.mouse.move(400, 300)
            page.mouse.down()
            page.mouse.up()
            assert inbox.wait(lambda seen: ends(seen, 1), what="touch after reconnect")
        finally:
            second.stop()
    finally:
        context.close()


def test_touches_reported_by_the_bridge_are_drawn_and_own_pins_unpin(browser, model):
    inbox = Inbox()
    with TouchServer(on_message=inbox.on_message) as server:
        server.send_model(model)
        context = browser.new_context(viewport={"width": WIDTH, "height": HEIGHT})
        try:
            page = context.new_page()
            page.goto(server.url)
            wait_model(page)
            page.evaluate("() => window.__palpate.setMode('pin')")
            page.mouse.move(400, 300)
            page.mouse.down()
            page.mouse.up()
            own = [m for m in inbox.wait(lambda seen: ends(seen, 1), what="pin") if m["type"] == "pin"][0]["id"]
            mine, theirs = [0.0, -0.05, 0.02], [0.03, -0.05, -0.02]
            # the bridge names touches with a client prefix; the page must recognise its own
            server.send_status({"touches": [{"id": f"web1/{own}", "target": mine, "pinned": True},
                                            {"id": "web2/foreign", "target": theirs, "pinned": True}]})
            page.wait_for_function("() => window.__palpate.stats().markers == 2")
            for target in (theirs, mine):
                pixel = page.evaluate("(p) => window.__palpate.project(p[0], p[1], p[2])", target)
                page.mouse.click(pixel["x"], pixel["y"])
            unpins = inbox.wait(lambda seen: any(m["type"] == "unpin" for m in seen), what="unpin")
            assert [m for m in unpins if m["type"] == "unpin"] == [{"type": "unpin", "id": own}]
            server.send_status({"touches": []})
            page.wait_for_function("() => window.__palpate.stats().markers == 0")
        finally:
            context.close()


def test_page_works_with_a_token(browser, model):
    """The token in the URL opens the page; its scripts load by cookie; the socket needs it too."""
    inbox = Inbox()
    with TouchServer(token="tablet-secret-42", on_message=inbox.on_message) as server:
        server.send_model(model)
        context = browser.new_context(viewport={"width": WIDTH, "height": HEIGHT})
        errors: list[str] = []
        try:
            page = context.new_page()
            page.on("pageerror", lambda error: errors.append(str(error)))
            page.goto(server.url)
            wait_model(page)
            assert inbox.wait(lambda seen: any(m["type"] == "hello" for m in seen), what="hello")
            assert errors == []
            # the browser that opened the tokened URL holds the cookie (HttpOnly, SameSite=Strict)
            other = context.new_page()
            assert other.goto(f"http://127.0.0.1:{server.port}/").status == 200
            wait_model(other)
        finally:
            context.close()
        fresh = browser.new_context()
        try:
            assert fresh.new_page().goto(f"http://127.0.0.1:{server.port}/").status == 403
        finally:
            fresh.close()


def _distance(camera: dict) -> float:
    return float(np.linalg.norm(camera["p"]))  # the sphere sits at the origin


def test_wheel_zooms_pinch_zooms_and_right_button_orbits(page, inbox):
    start = page.evaluate("() => window.__palpate.camera()")
    page.mouse.move(400, 300)
    page.mouse.wheel(0, 400)
    page.wait_for_function(f"() => Math.hypot(...window.__palpate.camera().p) > {_distance(start) * 1.05}")
    zoomed = page.evaluate("() => window.__palpate.camera()")
    page.mouse.down(button="right")
    page.mouse.move(500, 250, steps=5)
    page.mouse.up(button="right")
    orbited = page.evaluate("() => window.__palpate.camera()")
    assert not np.allclose(orbited["q"], zoomed["q"])
    assert _distance(orbited) == pytest.approx(_distance(zoomed), rel=1e-6)  # orbit keeps the distance
    cdp = page.context.new_cdp_session(page)
    touch_drag(cdp, [(100, 500), (200, 500)], [(40, 500), (260, 500)], steps=6)  # fingers spread: zoom in
    wait_for(lambda: page.evaluate("() => window.__palpate.stats().pointers") == 0, what="pointers released")
    assert _distance(page.evaluate("() => window.__palpate.camera()")) < _distance(orbited)
    assert touches(inbox.drain()) == []
