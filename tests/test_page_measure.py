"""Measurements in real headless Chromium: two taps, the distance in mm, live as the heart deforms."""

from __future__ import annotations

import json

import numpy as np
import pytest

from browser_helpers import missing_reason, open_page, wait_for
from page_fixtures import ball, bridge, browser  # noqa: F401 - fixtures
from page_models import OUTER_R
from touch_bridge.server import WEB_ROOT
from touch_bridge.skin import top_k_weights

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(missing_reason() is not None, reason=str(missing_reason())),
    pytest.mark.skipif(not (WEB_ROOT / "node_modules/three/build/three.module.js").is_file(),
                       reason="three.js not installed (make setup runs npm ci)"),
]


@pytest.fixture
def page(browser, bridge):
    errors: list[str] = []
    page = open_page(browser, bridge.url, errors=errors)
    yield page
    page.context.close()
    assert errors == []


def skinned(model, anchor: dict, positions: np.ndarray, orientations: np.ndarray) -> np.ndarray:
    """The deformed position of a material point, as the page's GPU draws it (4 weights)."""
    from scipy.spatial.transform import Rotation

    index, weight = top_k_weights(model, 4)
    rotations = Rotation.from_quat(orientations)
    out = np.zeros(3)
    for vertex, share in ((anchor["a"], anchor["u"]), (anchor["b"], anchor["v"]), (anchor["c"], anchor["w"])):
        rest = model.vertices[vertex]
        for j, w in zip(index[vertex], weight[vertex]):
            out += share * w * (rotations[j].apply(rest - model.particles[j]) + positions[j])
    return out


def measure_between(page, first, second) -> tuple[dict, dict]:
    """Tap two pixels in measure mode; the material points the page placed them on."""
    page.evaluate("() => window.__palpate.setMode('measure')")
    anchors = [page.evaluate(f"() => window.__palpate.pickHit({x}, {y}).anchor") for x, y in (first, second)]
    for x, y in (first, second):
        page.mouse.click(x, y)
    page.wait_for_function("() => window.__palpate.measure.count() === 1")
    return anchors[0], anchors[1]


def test_two_taps_measure_the_distance_in_mm(page, ball):
    a, b = measure_between(page, (340, 300), (460, 300))
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (ball.n_particles, 1))
    expected = 1e3 * np.linalg.norm(skinned(ball, a, ball.particles, identity) - skinned(ball, b, ball.particles, identity))
    assert 5.0 < expected < 2e3 * OUTER_R
    assert page.evaluate("() => window.__palpate.measure.lengths()")[0] == pytest.approx(expected, abs=1e-3)
    label = page.locator("#labels .measure-label").first
    assert label.inner_text() == f"{expected:.1f} mm"
    page.click("#panel-toggle")
    assert page.locator("#measure-list .measurement span").first.inner_text() == f"1: {expected:.1f} mm"


def test_the_length_follows_the_deforming_heart_on_its_material_points(page, bridge, ball):
    a, b = measure_between(page, (340, 300), (460, 300))
    rest = page.evaluate("() => window.__palpate.measure.lengths()")[0]
    rng = np.random.default_rng(4)
    positions = ball.particles * [1.3, 1.0, 1.0] + rng.normal(0, 2e-4, ball.particles.shape)  # stretched along x
    angles = rng.normal(0, 0.05, (ball.n_particles, 3))
    from scipy.spatial.transform import Rotation

    orientations = Rotation.from_rotvec(angles).as_quat()
    bridge.core.on_poses(ball.version, positions, orientations)
    expected = 1e3 * np.linalg.norm(skinned(ball, a, positions, orientations) - skinned(ball, b, positions, orientations))
    assert expected > rest * 1.2  # the two taps lie across x: the stretch shows
    wait_for(lambda: abs(page.evaluate("() => window.__palpate.measure.lengths()")[0] - expected) < 1e-3,
             what="the live length")


def test_measurements_are_kept_per_page_and_can_be_cleared(page):
    measure_between(page, (340, 300), (460, 300))
    length = page.evaluate("() => window.__palpate.measure.lengths()")[0]
    page.reload()
    page.wait_for_function("() => window.__palpate.measure.count() === 1")
    page.wait_for_function(f"() => Math.abs(window.__palpate.measure.lengths()[0] - {length}) < 1e-3")
    page.click("#panel-toggle")
    page.click("#clear-measurements")
    assert page.evaluate("() => window.__palpate.measure.count()") == 0
    page.reload()
    page.wait_for_function("() => window.__palpate.stats().particles > 0")
    assert page.evaluate("() => window.__palpate.measure.count()") == 0


def test_bad_stored_or_given_measurements_are_refused_and_the_page_keeps_working(page, ball, bridge):
    good = {"a": 0, "b": 1, "c": 2, "u": 0.2, "v": 0.3, "w": 0.5}
    stored = [{"a": good, "b": {**good, "a": 5}},
              {"a": {**good, "u": None}, "b": good},           # NaN becomes null in JSON
              {"a": {**good, "a": ball.n_vertices + 7}, "b": good},
              {"a": {**good, "u": 0.9}, "b": good},            # weights do not sum to 1
              "garbage"]
    key = f"palpate.measurements.{ball.version}"
    page.evaluate("([key, value]) => localStorage.setItem(key, value)", [key, json.dumps(stored)])
    page.reload()
    page.wait_for_function("() => window.__palpate.measure.count() === 1")
    assert page.evaluate("() => window.__palpate.measure.refused()") == 4
    assert page.evaluate(f"() => window.__palpate.measure.add({json.dumps(good)}, {{...{json.dumps(good)}, v: NaN}})") \
        is False
    page.evaluate("([key]) => localStorage.setItem(key, '{not json')", [key])
    page.reload()
    page.wait_for_function("() => window.__palpate.stats().particles > 0")
    assert page.evaluate("() => window.__palpate.measure.count()") == 0
    # and it still measures
    measure_between(page, (340, 300), (460, 300))
