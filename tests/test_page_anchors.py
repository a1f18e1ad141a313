"""The sim's anchors in real headless Chromium: slate dots at the held points, the anchors' force and
the pericardium's in the readout, and a finger on a dot grabs the surface under it."""

from __future__ import annotations

import numpy as np
import pytest

from browser_helpers import PageBridge, missing_reason, open_page, wait_for
from msgs_py.anchors import AnchorMarker, anchors_from_msg, anchors_to_msg
from page_fixtures import ball, browser  # noqa: F401 - fixtures
from page_models import OUTER_R
from touch_bridge.server import WEB_ROOT

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(missing_reason() is not None, reason=str(missing_reason())),
    pytest.mark.skipif(not (WEB_ROOT / "node_modules/three/build/three.module.js").is_file(),
                       reason="three.js not installed (make setup runs npm ci)"),
]

DOT_RGB = np.array([140, 153, 173])  # msgs_py.anchors.ANCHOR_COLOUR
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def _anchors(ball):
    """anchor0: the four particles nearest the page's first view (it looks along +y); anchor1:
    the three nearest the centre, deep inside."""
    front = np.argsort(ball.particles[:, 1])[:4]
    deep = np.argsort(np.linalg.norm(ball.particles, axis=1))[:3]
    return anchors_from_msg(anchors_to_msg(ball.version, [
        AnchorMarker("anchor0", ball.particles[front], "cut end, image border -y"),
        AnchorMarker("anchor1", ball.particles[deep], "open base")]))


@pytest.fixture
def shown(browser, ball):
    """A page on the ball with its two anchors shown (and no other errors on the page)."""
    errors: list[str] = []
    with PageBridge(ball) as bridge:
        assert bridge.core.on_anchors(*_anchors(ball))
        page = open_page(browser, bridge.url, errors=errors)
        page.wait_for_function("() => window.__palpate.anchors.state().drawn")
        yield bridge, page
        page.context.close()
    assert errors == []


def _region(page, x: float, y: float, half: int = 3) -> np.ndarray:
    """(2 half + 1, 2 half + 1, 3) RGB of the canvas around CSS pixel (x, y) (device pixel ratio 1)."""
    side = 2 * half + 1
    data = page.evaluate("""([x, y, half, side]) => {
        const small = document.createElement('canvas');
        small.width = small.height = side;
        const context = small.getContext('2d', { willReadFrequently: true });
        context.drawImage(document.getElementById('view'), x - half, y - half, side, side, 0, 0, side, side);
        return Array.from(context.getImageData(0, 0, side, side).data);
    }""", [round(x), round(y), half, side])
    return np.asarray(data).reshape(side, side, 4)[..., :3]


def _has_dot(region: np.ndarray) -> bool:
    return bool((np.abs(region - DOT_RGB).max(axis=-1) <= 12).any())


def test_the_dots_are_drawn_at_the_anchor_points(shown, ball):
    _, page = shown
    state = page.evaluate("() => window.__palpate.anchors.state()")
    assert state["version"] == ball.version and [a["id"] for a in state["anchors"]] == ["anchor0", "anchor1"]
    points = np.concatenate([np.asarray(a["points"]) for a in state["anchors"]])
    pixels = [page.evaluate("(p) => window.__palpate.project(p[0], p[1], p[2])", p.tolist()) for p in points]
    size = page.evaluate("() => [window.innerWidth, window.innerHeight]")
    inside = [p for p in pixels if 20 < p["x"] < size[0] - 20 and 20 < p["y"] < size[1] - 20]
    assert len(inside) == len(points)
    for pixel in inside:
        assert _has_dot(_region(page, pixel["x"], pixel["y"], half=1)), f"no dot at {pixel}"
    # and nowhere else: a step of 12 px off every dot finds none (unless it lands on another)
    far = [(p["x"] + 12, p["y"] + 12) for p in inside
           if min(np.hypot(q["x"] - p["x"] - 12, q["y"] - p["y"] - 12) for q in inside) > 8]
    assert far and not any(_has_dot(_region(page, x, y, half=2)) for x, y in far)


def _forces_then_frame(bridge, ball, **forces) -> None:
    """The sim's forces (``id=(3,) N``), then a pose frame: the status that carries them."""
    for touch_id, force in forces.items():
        bridge.core.on_force(touch_id, np.asarray(force, dtype=float))
    bridge.core.on_poses(ball.version, ball.particles, np.tile(IDENTITY, (ball.n_particles, 1)))


def test_the_readout_shows_the_anchors_total_force(shown, ball):
    bridge, page = shown
    _forces_then_frame(bridge, ball, anchor0=[0.0, 0.003, 0.0], anchor1=[0.0, 0.0, 0.004])
    page.wait_for_function("() => window.__palpate.anchors.forcesText().includes('anchors: 5.0 mN')")
    assert page.is_visible("#forces")


def test_the_readout_shows_the_pericardiums_force_on_its_own_line(shown, ball):
    bridge, page = shown
    _forces_then_frame(bridge, ball, anchor0=[0.0, 0.003, 0.0], pericardium=[0.006, 0.0, 0.008])
    page.wait_for_function("() => window.__palpate.anchors.forcesText().includes('pericardium')")
    lines = page.evaluate("() => window.__palpate.anchors.forcesText()").split("\n")
    assert lines == ["anchors: 3.0 mN", "held by the pericardium: 10.0 mN"]
    assert page.is_visible("#forces")
    # the anchors' last force clears the readout, the pericardium's line with it
    _forces_then_frame(bridge, ball, anchor0=[0.0, 0.0, 0.0])
    page.wait_for_function("() => window.__palpate.anchors.forcesText() === ''")
    assert not page.is_visible("#forces")


def test_a_touch_on_a_dot_grabs_the_surface(shown, ball):
    bridge, page = shown
    state = page.evaluate("() => window.__palpate.anchors.state()")
    held = np.asarray(state["anchors"][1]["points"][0])
    assert np.linalg.norm(held) < OUTER_R / 2  # deep inside the tissue
    pixel = page.evaluate("(p) => window.__palpate.project(p[0], p[1], p[2])", held.tolist())
    page.mouse.move(pixel["x"], pixel["y"])
    page.mouse.down()
    begun = wait_for(lambda: [e for e in bridge.events if e.kind == "begin"], what="the touch on /touch")
    page.mouse.up()
    # the touch began where the finger's ray meets the surface, as without the dot
    assert np.linalg.norm(begun[0].point) == pytest.approx(OUTER_R, abs=1.5e-3)
    assert np.linalg.norm(begun[0].point - held) > OUTER_R / 3
    expected = page.evaluate(f"() => window.__palpate.pick({pixel['x']}, {pixel['y']})")
    np.testing.assert_allclose(begun[0].point, expected, atol=2e-4)
