"""A look inside, in real headless Chromium: the structure panel, clip planes and their caps.

The page talks to a real TouchServer and BridgeCore (the bridge node's path without ROS), so the
structures frame, the view message, the caps and the bridge's own picks are the real ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from browser_helpers import missing_reason, open_page, snapshot, wait_for, wait_frames
from page_fixtures import ball, bridge, browser  # noqa: F401 - fixtures
from page_models import OUTER_R, POOL, VESSEL, WALL
from touch_bridge.server import WEB_ROOT

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(missing_reason() is not None, reason=str(missing_reason())),
    pytest.mark.skipif(not (WEB_ROOT / "node_modules/three/build/three.module.js").is_file(),
                       reason="three.js not installed (make setup runs npm ci)"),
]

POOL_RGB = np.array([60, 60, 220]) * 0.82


@pytest.fixture
def page(browser, bridge):
    errors: list[str] = []
    page = open_page(browser, bridge.url, errors=errors)
    yield page
    page.context.close()
    assert errors == []


def pixel_of(page, point) -> tuple[float, float]:
    at = page.evaluate("(p) => window.__palpate.project(p[0], p[1], p[2])", list(map(float, point)))
    return at["x"], at["y"]


def centre_rgb(page) -> np.ndarray:
    """Mean colour a little left of the view's centre (the plane's ring sits in the centre)."""
    rgba = np.asarray(snapshot(page, 64, 48)).reshape(48, 64, 4)
    return rgba[23:25, 27:29, :3].reshape(-1, 3).mean(axis=0)


def grab(page, bridge, x, y) -> np.ndarray:
    """A short pull at (x, y); the point the bridge began the touch at."""
    count = len(bridge.events)
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.up()
    wait_for(lambda: any(e.kind == "end" for e in bridge.events[count:]), what="the touch's end")
    begins = [e for e in bridge.events[count:] if e.kind == "begin"]
    assert begins, "the bridge began no touch"
    return begins[0].point


def test_the_panel_is_built_from_the_structure_table(page):
    table = page.evaluate("() => window.__palpate.structures.table()")
    assert [(s["label"], s["name"]) for s in table] == [(WALL, "wall"), (POOL, "pool"), (VESSEL, "vessel")]
    page.click("#panel-toggle")
    rows = page.locator("#structure-list .structure")
    assert rows.count() == 3
    assert rows.nth(2).locator(".name").inner_text() == "vessel"
    # the pool lies inside: no faces, no mesh; the wall and the vessel stub have one each
    meshes = page.evaluate("() => window.__palpate.structures.meshes()")
    assert sorted(m["row"] for m in meshes) == [0, 2] and all(m["faces"] > 0 for m in meshes)


def test_a_hidden_structure_is_not_drawn_and_cannot_be_touched(page, bridge):
    stub = pixel_of(page, [0.0, 0.0, OUTER_R + 0.003])
    assert grab(page, bridge, *stub)[2] > OUTER_R  # the vessel stub
    before = np.asarray(snapshot(page))
    page.click("#panel-toggle")
    page.locator('#structure-list .structure[data-label="3"] input[type="checkbox"]').uncheck()
    meshes = {m["row"]: m["visible"] for m in page.evaluate("() => window.__palpate.structures.meshes()")}
    assert meshes == {0: True, 2: False}
    wait_frames(page)
    assert not np.array_equal(np.asarray(snapshot(page)), before)
    # under the finger there is nothing now (the ray leaves through the opening the stub leaves)
    assert page.evaluate(f"() => window.__palpate.pick({stub[0]}, {stub[1]})") is None
    # "only this one" on the vessel hides the wall: the stub can be grabbed again, the wall cannot
    page.locator('#structure-list .structure[data-label="3"] button').click()
    assert [s["visible"] for s in page.evaluate("() => window.__palpate.structures.table()")] == [False, False, True]
    assert page.evaluate("() => window.__palpate.pick(400, 300)") is None
    count = len(bridge.events)
    page.mouse.click(400, 300)  # where the wall was: an orbit, no touch
    assert grab(page, bridge, *stub)[2] > OUTER_R
    assert [e.kind for e in bridge.events[count:]] == ["begin", "end"]


def test_opacity_makes_a_structure_see_through(page):
    before = centre_rgb(page)
    page.evaluate(f"() => window.__palpate.structures.set({WALL}, {{opacity: 0.2}})")
    wait_frames(page)
    after = centre_rgb(page)
    assert np.abs(after - before).sum() > 30  # the background shows through the wall
    assert page.evaluate("() => window.__palpate.structures.table()")[0]["opacity"] == pytest.approx(0.2)


def test_a_clip_plane_opens_the_heart_and_the_cap_shows_the_cut(page, bridge):
    wall = centre_rgb(page)
    assert wall[0] > wall[2]  # the red wall faces the camera
    page.evaluate("() => window.__palpate.setMode('clip')")
    page.mouse.click(400, 300)  # a plane through the tapped point, facing the camera
    planes = page.evaluate("() => window.__palpate.clip.planes()")
    assert len(planes) == 1
    page.wait_for_function("() => window.__palpate.clip.caps().length === 1")
    cap = page.evaluate("() => window.__palpate.clip.caps()")[0]
    assert cap["cells"] > 0 and cap["shown"] == cap["cells"]  # at the surface: a small cut
    # dragging the plane's ring moves it along its normal, and new caps come
    normal = np.array(planes[0][:3])
    assert normal[1] > 0.9  # facing the camera, which looks along +y
    handle = (400, 300)  # the plane's ring sits where it was placed
    received = page.evaluate("() => window.__palpate.clip.capsReceived()")
    page.mouse.move(*handle)
    page.mouse.down()
    page.mouse.move(handle[0], handle[1] - 60, steps=6)  # up the screen: deeper along the normal
    page.mouse.up()
    page.wait_for_function(f"() => window.__palpate.clip.capsReceived() > {received}")
    moved = page.evaluate("() => window.__palpate.clip.planes()")[0]
    np.testing.assert_allclose(moved[:3], planes[0][:3])
    assert -moved[3] + planes[0][3] > 0.002  # moved deeper along its normal (n . p grew)
    page.wait_for_function(f"() => window.__palpate.clip.caps()[0].cells > {cap['cells'] * 5}")  # a wider cut


def test_the_cut_shows_the_pool_and_follows_the_deforming_heart(page, bridge):
    page.evaluate("() => window.__palpate.clip.add([0, 0, 0], [0, 1, 0])")  # keeps y >= 0: the front half cut
    page.wait_for_function("() => window.__palpate.clip.caps().length === 1")
    wait_for(lambda: np.linalg.norm(centre_rgb(page) - POOL_RGB) < 40, what="the blue pool in the centre")
    # through the opening, the bridge grabs the far wall's inside, and so does the page
    far = grab(page, bridge, 400, 300)
    assert far[1] == pytest.approx(OUTER_R, abs=1.5e-3)
    np.testing.assert_allclose(page.evaluate("() => window.__palpate.pick(400, 300)"), far, atol=2e-4)
    # the heart moved 6 mm to its right (the screen's right): the opening and its cap go along
    model = bridge.model
    columns = np.arange(64)

    def pool_column() -> float:
        rgba = np.asarray(snapshot(page, 64, 48)).reshape(48, 64, 4)[..., :3]
        pool = np.linalg.norm(rgba - POOL_RGB, axis=2) < 40
        return float((pool.sum(axis=0) @ columns) / max(pool.sum(), 1))

    start = pool_column()
    bridge.core.on_poses(model.version, model.particles + [0.006, 0.0, 0.0],
                         np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))
    wait_for(lambda: pool_column() > start + 2, what="the cap to move with the heart")
    assert far[1] > 0


def test_three_planes_at_most_and_clear(page):
    for normal in ([0, 1, 0], [1, 0, 0], [0, 0, -1], [0, -1, 0]):
        page.evaluate(f"() => window.__palpate.clip.add([0, 0, 0], {normal})")
    assert len(page.evaluate("() => window.__palpate.clip.planes()")) == 3
    page.wait_for_function("() => window.__palpate.clip.caps().length === 3")
    page.click("#panel-toggle")
    page.click("#clear-clips")
    assert page.evaluate("() => window.__palpate.clip.planes()") == []
    assert page.evaluate("() => window.__palpate.clip.caps()") == []


def test_hiding_a_structure_hides_its_cells_in_the_cap(page):
    page.evaluate("() => window.__palpate.clip.add([0, 0, 0], [0, 1, 0])")
    page.wait_for_function("() => window.__palpate.clip.caps().length === 1")
    whole = page.evaluate("() => window.__palpate.clip.caps()")[0]
    page.evaluate(f"() => window.__palpate.structures.set({POOL}, {{visible: false}})")
    part = page.evaluate("() => window.__palpate.clip.caps()")[0]
    assert part["cells"] == whole["cells"] and 0 < part["shown"] < whole["shown"]
    wait_frames(page)
    assert np.linalg.norm(centre_rgb(page) - POOL_RGB) > 60  # the pool's disc is gone from the cut


def test_bad_clip_and_structure_input_gets_a_reason_and_the_page_keeps_working(page, bridge):
    # a view message with a non-finite plane: refused by the server with its reason
    page.evaluate("""() => window.__palpate.sendText('{"type": "view", "clip": [[0, 0, 1, NaN]]}')""")
    page.wait_for_function("() => window.__palpate.lastError().includes('not allowed')")
    # an unknown structure: refused by the bridge with the model's structures named
    page.evaluate("""() => window.__palpate.sendText('{"type": "view", "hidden": [999]}')""")
    page.wait_for_function("() => window.__palpate.lastError().includes('unknown structure 999')")
    assert bridge.server.stats["messages_refused"] == 2
    # the page's own hooks refuse the same without sending anything
    assert page.evaluate("() => window.__palpate.clip.add([0, NaN, 0], [0, 1, 0])") is False
    assert page.evaluate("() => window.__palpate.structures.set(999, {visible: false})") is False
    assert page.evaluate("() => window.__palpate.clip.planes()") == []
    # and the page still pulls
    assert grab(page, bridge, 400, 300)[1] < 0
