"""Screenshots of the touch page on the real CT heart (MM-WHS 1002, all seven labels).

Runs the bridge's pieces in one process without ROS (``tests/browser_helpers.PageBridge``): a
TouchServer serving the page, the simulation core, and a BridgeCore between them.  The touches
go in as page messages (``BridgeCore.on_page_message``) and the sim's forces as
``BridgeCore.on_force``, the bridge node's paths, so the page draws what it draws live.

- ``docs/img/touch_page.png``: held where the body holds it (the sim's anchors, ``anchor:
  auto`` as the sim node runs), pulled by one touch and held by a pin, the forces in mN;
- ``docs/img/touch_page_inside.png``: clipped open (the cap in each structure's colour), the
  axial slice of the image with the mesh's outline and the inset, a measurement, the panel;
- ``docs/img/touch_page_vr.png``: the emulated headset's view (IWER) with a controller pulling.

MM-WHS 1002 comes with no image in the shared data, so the slice shows a synthetic CT
(``tests/page_models.synthetic_ct``) made on the labels' own grid (each label's typical HU plus noise); the captions
say so.  Without the CT labels (``$PALPATE_DATA``) the script falls back to the phantom.

    python scripts/screenshots.py [--model ct|phantom|sphere] [--out-dir docs/img]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for folder in ("touch_bridge", "dual_model_builder", "dual_model_sim", "msgs_py", "tests", "."):
    sys.path.insert(0, str(REPO / folder))

from browser_helpers import PageBridge, chromium, missing_reason, open_page, wait_frames  # noqa: E402
from page_models import CT_LABELS, MMWHS_LABELS, synthetic_ct  # noqa: E402
from dual_model_sim.params import SolverParams  # noqa: E402
from msgs_py.anchors import AnchorMarker  # noqa: E402
from touch_bridge.camera import Camera  # noqa: E402
from touch_bridge.mapping import TouchMapper  # noqa: E402
from touch_bridge.server import WEB_ROOT  # noqa: E402

#: The page client the touches are sent as (ids become ``web1/pull``, ``web1/pin``).
CLIENT = "c1"


def build_model(kind: str):
    if kind == "sphere":
        from touch_bridge.synthetic import sphere_model
        return sphere_model()
    from dual_model_builder.pipeline import build_dual_model
    if kind == "ct":
        from dual_model_builder.volume import load_volume
        return build_dual_model(load_volume(CT_LABELS, labels=MMWHS_LABELS))
    from dual_model_builder.phantom import make_phantom
    return build_dual_model(make_phantom())


def surface_pixel(mapper: TouchMapper, camera: Camera, pixel: np.ndarray) -> np.ndarray:
    """``pixel`` or the nearest pixel around it whose ray hits the surface."""
    for radius in range(0, 200, 8):
        for angle in np.linspace(0, 2 * np.pi, max(1, radius // 2), endpoint=False):
            candidate = pixel + radius * np.array([np.cos(angle), np.sin(angle)])
            if mapper.pick(camera, candidate) is not None:
                return candidate
    raise RuntimeError(f"no surface near pixel {pixel}")


def show_anchors(bridge: PageBridge) -> None:
    """The sim's anchors to the bridge as the sim node publishes them (``msgs_py.anchors``)."""
    sim, reasons = bridge.sim, bridge.sim.anchor_reasons()
    bridge.core.on_anchors(bridge.model.version, [
        AnchorMarker(anchor_id, bridge.model.particles[state.particles], reasons.get(anchor_id, "anchored"))
        for anchor_id, state in sorted(sim.anchors.items(), key=lambda item: int(item[0][len("anchor"):]))])


def pull_and_pin(bridge: PageBridge, page, steps: int) -> None:
    """One touch pulls the heart's right side out, one pin holds its left: the page's messages."""
    core, model = bridge.core, bridge.model
    view = page.evaluate("() => window.__palpate.camera()")
    camera = Camera.from_dict(view)
    centre = camera.project(model.particles.mean(axis=0))[0]
    span = np.ptp(camera.project(model.vertices), axis=0)

    def touch(phase: str, touch_id: str, pixel: np.ndarray) -> None:
        core.on_page_message(CLIENT, {"type": "touch", "phase": phase, "id": touch_id,
                                      "x": float(pixel[0]), "y": float(pixel[1]), "camera": view})

    pull_px = surface_pixel(core.mapper, camera, centre + [0.28 * span[0], -0.15 * span[1]])
    touch("down", "pull", pull_px)
    touch("down", "pin", surface_pixel(core.mapper, camera, centre + [-0.25 * span[0], 0.2 * span[1]]))
    core.on_page_message(CLIENT, {"type": "pin", "id": "pin"})
    touch("move", "pull", pull_px + [0.2 * span[0], -0.12 * span[1]])
    if core.stats.page_errors or core.stats.page_misses:
        raise RuntimeError(f"the touches did not land: {core.stats}")
    bridge.step(steps)
    for touch_id, force in bridge.sim.forces().items():
        core.on_force(touch_id, force)
    bridge.step(1)
    page.wait_for_function("() => window.__palpate.stats().markers == 2 && !document.getElementById('forces').hidden")
    if core.anchors_shown():
        page.wait_for_function("() => window.__palpate.anchors.forcesText().includes('anchors')")


def shoot(page, path: Path) -> None:
    wait_frames(page, 6)
    path.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(path))
    print(f"wrote {path}")


def look_inside(page, model) -> None:
    """Clipped open through the middle, the axial slice and its inset, a measurement, the panel."""
    centre = model.vertices.mean(axis=0)
    page.evaluate(f"() => window.__palpate.clip.add({centre.tolist()}, [0, 1, 0])")
    page.wait_for_function("() => window.__palpate.clip.caps().length === 1", timeout=60000)
    state = page.evaluate("() => window.__palpate.slices.state()")
    if state["loaded"]:
        page.evaluate(f"() => {{ window.__palpate.slices.show(2, true); window.__palpate.slices.set(2, {centre[2]});"
                      " window.__palpate.slices.setWindow(150, 700); }")
    anchors = [page.evaluate(f"() => window.__palpate.pickHit({x}, {y})") for x, y in ((520, 330), (640, 330))]
    if all(anchors):
        page.evaluate(f"() => window.__palpate.measure.add({json.dumps(anchors[0]['anchor'])}, "
                      f"{json.dumps(anchors[1]['anchor'])})")
    page.click("#panel-toggle")


def vr_view(page, bridge: PageBridge) -> None:
    """Enter VR in the emulated headset (IWER), a controller pulling the heart toward the user."""
    iwer = (WEB_ROOT / "node_modules/iwer/build/iwer.module.js").read_bytes()
    page.context.route("**/__test__/iwer.module.js",
                       lambda route: route.fulfill(status=200, body=iwer, content_type="text/javascript"))
    page.evaluate("""async () => {
        const iwer = await import('/__test__/iwer.module.js');
        const device = new iwer.XRDevice(iwer.metaQuest3);
        device.installRuntime({ forceInstall: true });
        device.position.set(0, 1.40, 0.05); // eyes a little above the heart (0.55 m ahead, at 1.35 m)
        window.__iwer = device;
        return await window.__palpate.xr.refresh();
    }""")
    page.click("#enter-vr")
    page.wait_for_function("() => window.__palpate.xr.state().presenting", timeout=30000)
    page.evaluate("() => { const c = window.__iwer.controllers.right; c.position.set(0.05, 1.30, -0.25);"
                  " c.quaternion.set(0, 0, 0, 1); }")
    wait_frames(page, 3)
    page.evaluate("() => window.__iwer.controllers.right.updateButtonValue('trigger', 1)")
    page.wait_for_function("() => window.__palpate.xr.state().touches === 1")
    for k in range(1, 6):
        page.evaluate(f"() => window.__iwer.controllers.right.position.set(0.05 + {0.01 * k}, 1.30, -0.25 + {0.012 * k})")
        wait_frames(page, 2)
    bridge.step(90)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("ct", "phantom", "sphere"), default=None,
                        help="default: the CT heart when its labels are in $PALPATE_DATA, else the phantom")
    parser.add_argument("--out-dir", type=Path, default=REPO / "docs" / "img")
    parser.add_argument("--steps", type=int, default=120, help="simulation steps before the first shot")
    parser.add_argument("--width", type=int, default=1200)
    parser.add_argument("--height", type=int, default=760)
    args = parser.parse_args(argv)
    if missing_reason():
        print(f"cannot take screenshots: {missing_reason()}", file=sys.stderr)
        return 1
    kind = args.model or ("ct" if CT_LABELS.is_file() else "phantom")
    started = time.perf_counter()
    model = build_model(kind)
    print(f"model ({kind}): {model.n_particles} particles, {model.n_vertices} vertices "
          f"({time.perf_counter() - started:.1f} s)")
    with tempfile.TemporaryDirectory() as tmp, chromium() as browser:
        image = str(synthetic_ct(CT_LABELS, Path(tmp) / "ct_1002_synthetic.nii")) if kind == "ct" else None
        with PageBridge(model, sim=True, image=image, sim_params=SolverParams(anchor="auto")) as bridge:
            show_anchors(bridge)
            page = open_page(browser, bridge.url, width=args.width, height=args.height)
            pull_and_pin(bridge, page, args.steps)
            shoot(page, args.out_dir / "touch_page.png")
            if image is not None:
                page.wait_for_function("() => window.__palpate.slices.state().loaded", timeout=120000)
            look_inside(page, model)
            shoot(page, args.out_dir / "touch_page_inside.png")
            page.context.close()
        with PageBridge(model, sim=True) as bridge:
            page = open_page(browser, bridge.url, width=args.width, height=args.height)
            vr_view(page, bridge)
            shoot(page, args.out_dir / "touch_page_vr.png")
            page.context.close()
    print(f"done ({time.perf_counter() - started:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
