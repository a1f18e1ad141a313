"""The image beside the model in real headless Chromium: slices of HVSMR pat4's MR on its labels' model.

The bridge's own ImageFeed reads the image, checks it against the model and serves the copy;
the page fetches it, draws the slices with window/level and the mesh's outline on them.
"""

from __future__ import annotations

import numpy as np
import pytest

from browser_helpers import PageBridge, missing_reason, open_page, snapshot, wait_for, wait_frames
from page_fixtures import browser  # noqa: F401 - fixture
from conftest import DATA
from touch_bridge.server import WEB_ROOT

LABELS, IMAGE = DATA / "hvsmr2016/pat4-label.nii.gz", DATA / "hvsmr2016/pat4-image.nii.gz"
OTHER = DATA / "hvsmr2016/pat0-label.nii.gz"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(missing_reason() is not None, reason=str(missing_reason())),
    pytest.mark.skipif(not (WEB_ROOT / "node_modules/three/build/three.module.js").is_file(),
                       reason="three.js not installed (make setup runs npm ci)"),
    pytest.mark.skipif(not (LABELS.is_file() and IMAGE.is_file()), reason=f"HVSMR pat4 label + image not in {DATA}"),
]
AXIAL = 2


@pytest.fixture(scope="module")
def model():
    from dual_model_builder.pipeline import build_dual_model
    from dual_model_builder.volume import load_volume

    return build_dual_model(load_volume(LABELS, labels=[1, 2]), particles=600)


@pytest.fixture(scope="module")
def copy():
    from dual_model_builder.image import downsample, load_image

    return downsample(load_image(IMAGE))


@pytest.fixture
def bridge(model):
    with PageBridge(model, image=str(IMAGE)) as running:
        yield running


@pytest.fixture
def page(browser, bridge):
    errors: list[str] = []
    page = open_page(browser, bridge.url, errors=errors)
    page.wait_for_function("() => window.__palpate.slices.state().loaded", timeout=30000)
    yield page
    page.context.close()
    assert errors == []


def state(page) -> dict:
    return page.evaluate("() => window.__palpate.slices.state()")


def inset_pixels(page) -> np.ndarray:
    """(h, w, 3) of the inset, from a quarter-size snapshot."""
    rect = {key: value / 4 for key, value in page.evaluate("() => window.__palpate.slices.insetRect()").items()}
    rgba = np.asarray(snapshot(page, 200, 150)).reshape(150, 200, 4)
    return rgba[int(rect["y"]) + 1:int(rect["y"] + rect["h"]) - 1, int(rect["x"]) + 1:int(rect["x"] + rect["w"]) - 1, :3]


def crossing_faces(model, axis: int, position: float, shift: float = 0.0) -> int:
    side = model.vertices[:, axis].astype(np.float32) + np.float32(shift) - np.float32(position) < 0
    corners = side[model.faces]
    return int(np.count_nonzero(corners.any(axis=1) & ~corners.all(axis=1)))


def test_the_page_gets_the_image_on_the_models_grid(page, copy):
    meta = state(page)["meta"]
    assert meta["shape"] == list(copy.voxels.shape) and meta["source"] == "pat4-image.nii.gz"
    np.testing.assert_allclose(meta["direction"], copy.direction)
    # the page samples the voxel the bridge's copy has at each model-frame point
    rng = np.random.default_rng(0)
    ijk = rng.integers(0, copy.voxels.shape, size=(40, 3))
    points = copy.origin + (ijk * copy.spacing) @ copy.direction.T
    for (i, j, k), point in zip(ijk, points):
        assert page.evaluate("(p) => window.__palpate.slices.valueAt(p[0], p[1], p[2])", point.tolist()) \
            == copy.voxels[i, j, k]
    assert page.evaluate("() => window.__palpate.slices.valueAt(9, 9, 9)") is None


def test_window_level_and_the_slider_change_the_slice(page, copy):
    wait_frames(page, 3)
    before = inset_pixels(page)
    assert before.std() > 20  # an image, not a flat colour
    level = copy.offset + copy.scale * 60
    assert page.evaluate(f"() => window.__palpate.slices.setWindow({level}, {copy.scale * 20})")
    wait_frames(page, 3)
    narrow = inset_pixels(page)
    assert np.abs(narrow.astype(int) - before).mean() > 10
    assert page.evaluate("() => window.__palpate.slices.setWindow(NaN, 5)") is False
    # the axial slider moves the axial slice, and what it shows
    page.click("#panel-toggle")
    slider = page.locator('#image-controls [data-axis="axial"] input[type="range"]')
    low, step = float(slider.get_attribute("min")), float(slider.get_attribute("step"))
    position = state(page)["slices"][AXIAL]["position"]
    slider.fill(str(low + 0.3 * (position - low)))  # the slider snaps to its step
    assert state(page)["slices"][AXIAL]["position"] == pytest.approx(low + 0.3 * (position - low), abs=step)
    wait_frames(page, 3)
    assert np.abs(inset_pixels(page).astype(int) - narrow).mean() > 5


def test_a_drag_in_the_inset_moves_the_slice(page, model):
    rect = page.evaluate("() => window.__palpate.slices.insetRect()")
    start = state(page)["slices"][AXIAL]["position"]
    x, y = rect["x"] + rect["w"] / 2, rect["y"] + rect["h"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x, y - 40, steps=4)  # up: towards +z (superior)
    page.mouse.up()
    extent = state(page)["insetExtent"]  # the heart's box and a margin, within the scan's
    meta = state(page)["meta"]
    scan = np.abs(np.asarray(meta["direction"]) @ (np.asarray(meta["shape"]) * meta["spacing"]))
    heart = np.ptp(model.vertices, axis=0)
    assert max(heart[:2]) <= extent <= max(scan[:2]) + 1e-6
    assert state(page)["slices"][AXIAL]["position"] - start == pytest.approx(40 * extent / rect["h"], rel=0.05)


def test_the_outline_is_where_the_deforming_surface_crosses_the_slice(page, bridge, model):
    position = state(page)["slices"][AXIAL]["position"]
    expected = crossing_faces(model, AXIAL, position)
    assert expected > 50
    wait_for(lambda: abs(state(page)["slices"][AXIAL]["segments"] - expected) <= 2, what="the outline at rest")
    bridge.core.on_poses(model.version, model.particles + [0.0, 0.0, 0.004],
                         np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))
    moved = crossing_faces(model, AXIAL, position, shift=0.004)
    assert moved != expected
    wait_for(lambda: abs(state(page)["slices"][AXIAL]["segments"] - moved) <= 2, what="the outline after the move")
    page.evaluate("() => window.__palpate.slices.show(1, true)")
    coronal = state(page)["slices"][1]["position"]
    wait_for(lambda: abs(state(page)["slices"][1]["segments"] - crossing_faces(model, 1, coronal)) <= 2,
             what="the coronal outline")


def test_a_bad_image_message_is_refused_and_the_page_keeps_working(page, bridge):
    loads = state(page)["loads"]
    meta = dict(state(page)["meta"])
    for key in ("type", "url", "bytes"):
        meta.pop(key)
    bridge.server.set_image(b"\0" * 10, {**meta, "shape": [2, 2, 2]})  # 10 bytes for 8 voxels
    page.wait_for_function("() => window.__palpate.slices.state().problem === 'size does not match the shape'")
    bridge.server.set_image(b"\0" * 8, {**meta, "shape": [2, 2, 2], "spacing": [0.001, -1.0, 0.001]})
    page.wait_for_function("() => window.__palpate.slices.state().problem === 'bad spacing'")
    assert state(page)["loaded"] and state(page)["loads"] == loads  # the good image stays
    page.mouse.click(400, 300)
    wait_frames(page, 2)


@pytest.mark.skipif(not OTHER.is_file(), reason=f"HVSMR pat0 not in {DATA}")
def test_an_image_on_another_grid_is_refused_with_the_reason(browser, model):
    with PageBridge(model, image=str(OTHER)) as bridge:
        wait_for(lambda: bridge.image.state.startswith("refused"), timeout=30, what="the refusal")
        assert "pat0-label.nii.gz: its grid differs from the model's labels': shape 127x207x141" in bridge.logged[0]
        page = open_page(browser, bridge.url)
        try:
            wait_frames(page, 3)
            assert state(page)["loaded"] is False
            assert page.evaluate("() => document.getElementById('image-section').hidden")
        finally:
            page.context.close()
