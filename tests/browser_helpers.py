"""Headless Chromium for the touch page tests, the screenshot script and the bridge benchmark.

Debian's ``chromium`` driven by the Python ``playwright`` package through its
executable path (no ``playwright install``).  WebGL2 renders in software.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from typing import Callable, Iterator

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-renderer-backgrounding", "--disable-background-timer-throttling"]


def chromium_path() -> str | None:
    """Path of the chromium executable, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def missing_reason() -> str | None:
    """Why the browser tests cannot run here, or None when they can."""
    if chromium_path() is None:
        return "chromium not installed (apt-get install chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "python playwright not installed"
    return None


@contextlib.contextmanager
def browser_page(url: str, *, width: int = 800, height: int = 600, touch: bool = True,
                 console: list | None = None) -> Iterator[object]:
    """A loaded page in a fresh headless Chromium; ``console`` collects (type, text) of messages."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(viewport={"width": width, "height": height}, has_touch=touch,
                                          device_scale_factor=1)
            page = context.new_page()
            if console is not None:
                page.on("console", lambda message: console.append((message.type, message.text)))
                page.on("pageerror", lambda error: console.append(("pageerror", str(error))))
            page.goto(url)
            yield page
        finally:
            browser.close()


@contextlib.contextmanager
def chromium() -> Iterator[object]:
    """A headless Chromium (Playwright's Browser) for a test module's pages."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        try:
            yield launched
        finally:
            launched.close()


def wait_for(predicate: Callable[[], object], *, timeout: float = 20.0, interval: float = 0.05,
             what: str = "condition") -> object:
    """Poll ``predicate`` until truthy (returns its value) or raise TimeoutError naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(interval)


def wait_model(page, *, timeout: float = 30.0) -> dict:
    """Wait until the page has built the model and rendered a few frames; returns its stats."""
    page.wait_for_function("() => window.__palpate && window.__palpate.stats().particles > 0"
                           " && window.__palpate.stats().frames > 3", timeout=timeout * 1000)
    return page.evaluate("() => window.__palpate.stats()")


def snapshot(page, width: int = 64, height: int = 48) -> list[int]:
    """RGBA bytes of the rendered canvas scaled to ``width`` x ``height``."""
    return page.evaluate(f"() => window.__palpate.snapshot({width}, {height})")


def touch_drag(cdp, starts: list[tuple[float, float]], ends: list[tuple[float, float]], *, steps: int = 10) -> None:
    """A multi-finger drag with CDP ``Input.dispatchTouchEvent`` (one touch point per finger)."""
    def points(fraction: float) -> list[dict]:
        return [{"x": sx + (ex - sx) * fraction, "y": sy + (ey - sy) * fraction, "id": i}
                for i, ((sx, sy), (ex, ey)) in enumerate(zip(starts, ends))]

    cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": points(0.0)})
    for step in range(1, steps + 1):
        cdp.send("Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": points(step / steps)})
    cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})


class PageBridge:
    """The bridge node's path for page messages without ROS: a TouchServer, a BridgeCore between
    it and a list of the touch events it emits (what the node publishes on /touch) and, with
    ``sim=True``, the simulation core those events drive (what the sim node does with /touch).

    ``step(n)`` applies the events received since the last step to the simulation, steps it ``n``
    times and sends each pose frame through the core to the page, as the node set does at 60 Hz.
    """

    def __init__(self, model, *, sim: bool = False, image: str | None = None, sim_params=None,
                 **server_options) -> None:
        import numpy as np

        from touch_bridge.bridge_core import BridgeCore
        from touch_bridge.server import TouchServer

        self.model = model
        self.events: list = []
        self.cuts: list = []
        self._applied = 0
        self.core = BridgeCore(emit_touch=self.events.append, emit_cut=self.cuts.append, backend="numba")
        self.server = TouchServer(on_message=self.core.on_page_message, on_disconnect=self.core.on_page_disconnect,
                                  **server_options)
        self.core.page = self.server
        self.sim = None
        if sim:
            from dual_model_sim.solver import Simulation

            self.sim = Simulation(model, sim_params)
        self._identity = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))
        self.image = None
        self.logged: list[str] = []
        if image is not None:
            from touch_bridge.image_feed import ImageFeed

            self.image = ImageFeed(image, publish=self.server.set_image, log_error=self.logged.append,
                                   log_info=lambda line: None)

    def __enter__(self) -> "PageBridge":
        self.server.start()
        self.core.set_model(self.model)
        self.core.on_poses(self.model.version, self.model.particles, self._identity)
        if self.image is not None:
            self.image.start()
            self.image.set_model(self.model)
        return self

    def __exit__(self, *exc) -> None:
        self.server.stop()
        self.core.close()

    @property
    def url(self) -> str:
        return self.server.url

    def step(self, count: int = 1) -> None:
        """Apply the new touch events to the simulation, then ``count`` steps, each sent to the page."""
        events, self._applied = self.events[self._applied:], len(self.events)
        for event in events:
            self.apply(event)
        for _ in range(count):
            self.sim.step()
            self.core.on_poses(self.model.version, self.sim.positions, self.sim.orientations)

    def apply(self, event) -> None:
        """One touch event on the simulation (the sim node's part)."""
        sim = self.sim
        if event.kind == "begin":
            sim.touch_begin(event.touch_id, event.point)
        elif event.kind == "move":
            sim.touch_move(event.touch_id, event.point)
        elif event.kind == "end":
            sim.touch_end(event.touch_id)
        elif event.kind == "pin":
            sim.pin(event.touch_id)
        elif event.kind == "unpin":
            sim.unpin(event.touch_id)


def open_page(browser, url: str, *, width: int = 800, height: int = 600, errors: list | None = None,
              structures: bool = True):
    """A new context and page on ``url``, its model built (and its structures frame in); returns the page.
    ``errors`` collects page errors and console errors."""
    context = browser.new_context(viewport={"width": width, "height": height}, has_touch=True, device_scale_factor=1)
    page = context.new_page()
    if errors is not None:
        page.on("pageerror", lambda error: errors.append(str(error)))
        page.on("console", lambda message: errors.append(message.text) if message.type == "error" else None)
    page.goto(url)
    wait_model(page)
    if structures:
        page.wait_for_function("() => window.__palpate.stats().structureFrames > 0")
    return page


def wait_frames(page, count: int = 2) -> None:
    """Wait until the page has rendered ``count`` more frames."""
    frames = page.evaluate("() => window.__palpate.stats().frames")
    page.wait_for_function(f"() => window.__palpate.stats().frames >= {frames + count}")
