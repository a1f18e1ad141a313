"""Benchmark the touch page's look inside, its first model, and the pose stream beside an image.

    .venv/bin/python bench/page.py [--model FILE.npz] [--seconds 6] [--rounds 2] [--out bench/results/page.json]

The real CT heart: MM-WHS 1002, all seven labels (2 100 particles, ~28 k vertices), built from
``$PALPATE_DATA/mmwhs/ct_train_1002_label.nii.gz`` (or ``--model``).  MM-WHS ships no image
with that label map here, so the image is made from it: a CT-like volume on the labels' own
grid (each label's typical HU, Gaussian noise; ``tests/page_models.synthetic_ct``) -- the page's cost of a slice
does not depend on what the voxels hold.  The bridge's path runs in this process as the bridge
node runs it (TouchServer, BridgeCore, ImageFeed), the page in headless Chromium with software
WebGL (SwiftShader), 800 x 600.

1. Page frame time (the period between drawn frames) with poses at 60 Hz: the plain page
   against the page with one clip plane (and its cap), the axial slice (and its inset and
   outline) and two measurements shown, rounds alternating (A B A B) in one browser.
   Target (issue 21): at most 1.3x.
   Beside it, the page's own main-thread work per frame (``frameParts``: the modules'
   updates, the render call, the inset), to tell the page's JavaScript from the rasteriser.
2. First model to the page: from the bridge having the model (``BridgeCore.set_model``) to the
   page's first frame drawn with it; the page connected before, with no model yet.  Target: at
   most 1 s.
3. The pose stream beside the image: 60 Hz poses through the core to a WebSocket client (the
   page's transport, no drawing) and to the page, in three kinds of run: without an image; with
   the image loaded on the page (its slices hidden: the page draws the same); and while the
   bridge reads, shrinks and serves it and the page fetches it (the one-off cost at a bridge's
   start).  Rate and p99 jitter (|period - 1/60 s|) at the client and at the page.  Target:
   within 10 % of the run without.

Prints markdown tables; writes the JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for package in ("dual_model_builder", "dual_model_sim", "touch_bridge", "msgs_py", "tests"):
    sys.path.insert(0, str(REPO / package))
os.environ.setdefault("NUMBA_CACHE_DIR", str(REPO / ".numba_cache"))

from browser_helpers import PageBridge, chromium, missing_reason, open_page, wait_for  # noqa: E402
from page_models import CT_LABELS, MMWHS_LABELS, synthetic_ct  # noqa: E402

RESULTS = REPO / "bench" / "results" / "page.json"
RATE_HZ = 60.0


def ct_model(path: str | None):
    from msgs_py import model_file

    if path:
        return model_file.load(path)
    from dual_model_builder.pipeline import build_dual_model
    from dual_model_builder.volume import load_volume

    return build_dual_model(load_volume(CT_LABELS, labels=MMWHS_LABELS), particles=2100)


class PoseStream:
    """Poses through the core at 60 Hz on a thread (the sim's stream as the bridge gets it)."""

    def __init__(self, bridge: PageBridge) -> None:
        self.bridge = bridge
        self.stop = threading.Event()
        self.sent: list[float] = []
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        model = self.bridge.model
        rng = np.random.default_rng(1)
        identity = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))
        period, next_at = 1.0 / RATE_HZ, time.perf_counter()
        while not self.stop.is_set():
            positions = model.particles + rng.normal(0.0, 2e-4, model.particles.shape)
            self.bridge.core.on_poses(model.version, positions, identity)
            self.sent.append(time.perf_counter())
            next_at += period
            time.sleep(max(0.0, next_at - time.perf_counter()))

    def __enter__(self) -> "PoseStream":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(2.0)


#: The socket client's own process: it records when pose frames arrive and prints the times
#: (``time.perf_counter``: CLOCK_MONOTONIC, one clock for every process here) once its stdin closes.
_CLIENT_SCRIPT = """
import asyncio, json, sys, threading, time
from websockets.asyncio.client import connect
arrivals, stop = [], threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
async def run():
    async with connect(sys.argv[1], max_size=None) as socket:
        while not stop.is_set():
            try:
                frame = await asyncio.wait_for(socket.recv(), 0.2)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, bytes) and frame[:4] == b"PLPP":
                arrivals.append(time.perf_counter())
asyncio.run(run())
print(json.dumps(arrivals))
"""


class SocketClient:
    """A WebSocket client on the page's socket that only records when pose frames arrive -- in a
    process of its own, as a browser is: in the bridge's process it would share the interpreter
    lock with whatever the bridge does, and its own delays would count as the stream's."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.arrivals: list[float] = []
        self.process = None

    def __enter__(self) -> "SocketClient":
        import subprocess

        self.process = subprocess.Popen([sys.executable, "-c", _CLIENT_SCRIPT, self.url], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True)
        return self

    def __exit__(self, *exc) -> None:
        out, _ = self.process.communicate("", timeout=10)
        self.arrivals = json.loads(out or "[]")


def stream_stats(times: list[float]) -> dict:
    times = np.asarray(times, dtype=np.float64)
    if times.size < 3:
        return {"n": int(times.size)}
    periods = np.diff(times)
    return {"n": int(times.size), "rate_hz": float((times.size - 1) / (times[-1] - times[0])),
            "period_p50_ms": float(1e3 * np.median(periods)),
            "jitter_p99_ms": float(1e3 * np.percentile(np.abs(periods - 1.0 / RATE_HZ), 99))}


def frame_stats(intervals_ms: list[float]) -> dict:
    values = np.asarray(intervals_ms[2:], dtype=np.float64)  # the first frames may be a warm-up
    return {"frames": int(values.size), "p50_ms": float(np.median(values)), "mean_ms": float(values.mean()),
            "p90_ms": float(np.percentile(values, 90))}


def page_window(page, seconds: float) -> tuple[list[float], list[list[float]]]:
    """The frame periods [ms] and each frame's parts ([updates, render, inset] ms) over ``seconds``."""
    start = page.evaluate("() => window.__palpate.stats().frames")
    time.sleep(seconds)
    done = page.evaluate("() => window.__palpate.stats().frames")
    count = max(done - start, 1)
    return page.evaluate(f"() => [window.__palpate.frameIntervals().slice(-{count}),"
                         f" window.__palpate.frameParts().slice(-{count})]")


def look_inside(page, model, on: bool) -> None:
    """One clip plane, the axial slice, two measurements (on), or none of them (off)."""
    if not on:
        page.evaluate("() => { window.__palpate.clip.clear(); window.__palpate.measure.clear();"
                      " window.__palpate.slices.show(2, false); }")
        return
    centre = model.vertices.mean(axis=0).tolist()
    page.evaluate(f"() => window.__palpate.clip.add({centre}, [0, 1, 0])")
    page.wait_for_function("() => window.__palpate.clip.caps().length === 1", timeout=60000)
    page.evaluate("() => window.__palpate.slices.show(2, true)")
    hits = [page.evaluate(f"() => window.__palpate.pickHit({x}, {y})") for x, y in
            ((360, 300), (440, 300), (400, 250), (400, 350))]
    anchors = [hit["anchor"] for hit in hits if hit]
    assert len(anchors) == 4, "the measurement taps missed the heart"
    for a, b in (anchors[:2], anchors[2:]):
        assert page.evaluate(f"() => window.__palpate.measure.add({json.dumps(a)}, {json.dumps(b)})")


def bench_frames(browser, model, image: Path, seconds: float, rounds: int) -> dict:
    with PageBridge(model, image=str(image)) as bridge:
        page = open_page(browser, bridge.url)
        try:
            wait_for(lambda: page.evaluate("() => window.__palpate.slices.state().loaded"), timeout=600)
        except TimeoutError:
            raise TimeoutError(f"the image did not reach the page: feed {bridge.image.state} {bridge.logged}, page "
                               f"{page.evaluate('() => window.__palpate.slices.state()')}") from None
        page.evaluate("() => window.__palpate.slices.show(2, false)")
        runs: dict[str, list] = {"plain": [], "clip + slice + 2 measurements": []}
        parts: dict[str, list] = {label: [] for label in runs}
        with PoseStream(bridge):
            for _ in range(rounds):
                for label, on in (("plain", False), ("clip + slice + 2 measurements", True)):
                    look_inside(page, model, on)
                    time.sleep(1.0)  # let the caps and outlines settle
                    intervals, frame_parts = page_window(page, seconds)
                    runs[label] += intervals
                    parts[label] += frame_parts
        page.context.close()
    out = {label: {**frame_stats(values), "parts_p50_ms": np.median(np.asarray(parts[label]), axis=0).tolist()}
           for label, values in runs.items()}
    out["ratio_p50"] = out["clip + slice + 2 measurements"]["p50_ms"] / out["plain"]["p50_ms"]
    out["ratio_mean"] = out["clip + slice + 2 measurements"]["mean_ms"] / out["plain"]["mean_ms"]
    return out


def bench_first_model(browser, model, trials: int) -> dict:
    """From ``BridgeCore.set_model`` (the bridge has the model, as the node has it after decoding
    ``/dual_model``) to the page's first frame drawn with it, the page connected and waiting, with
    no model yet (as a page opened before the build ends)."""
    from touch_bridge.bridge_core import BridgeCore
    from touch_bridge.server import TouchServer

    delays, arrivals, builds, draws = [], [], [], []
    for _ in range(trials):
        core = BridgeCore(emit_touch=lambda event: None, emit_cut=lambda stroke: None, backend="numba")
        with TouchServer(on_message=core.on_page_message, on_disconnect=core.on_page_disconnect) as server:
            core.page = server
            context = browser.new_context(viewport={"width": 800, "height": 600})
            page = context.new_page()
            page.goto(server.url)
            page.wait_for_function("() => window.__palpate && window.__palpate.stats().connected"
                                   " && window.__palpate.stats().frames > 10")
            handed = time.time()
            core.set_model(model)
            core.on_poses(model.version, model.particles, np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1)))
            page.wait_for_function(f"() => window.__palpate.stats().modelVersion === {model.version}"
                                   " && window.__palpate.modelTimes().rendered > 0", timeout=60000)
            times = page.evaluate("() => window.__palpate.modelTimes()")
            delays.append(times["rendered"] / 1e3 - handed)
            arrivals.append(times["received"] / 1e3 - handed)
            builds.append((times["built"] - times["received"]) / 1e3)
            draws.append((times["rendered"] - times["built"]) / 1e3)
            context.close()
        core.close()
    return {"trials": trials, "to_first_frame_s": delays, "median_s": float(np.median(delays)),
            "to_page_median_s": float(np.median(arrivals)), "build_on_page_median_s": float(np.median(builds)),
            "first_draw_median_s": float(np.median(draws))}


#: The pose stream's kinds of run: no image; the image served and loaded on the page before the
#: window (its slices hidden, so that the page draws the same); the bridge reading, shrinking and
#: serving it and the page fetching it inside the window (the one-off cost at a bridge's start);
#: and that cost's two halves apart: the read and shrink with nothing served, and the parts of a
#: copy shrunk before the window, fetched by the page inside it; and the read and shrink as the
#: bridge did them before (issue 21): on a thread of its own process, nothing served.
STREAM_RUNS = ("without image", "with the image loaded", "while the image loads",
               "read and shrink only (nothing served)", "parts only (shrunk before, fetched in the window)",
               "read and shrink on a thread of the bridge's process (before; nothing served)",
               "read and shrink only, in a child of the bridge's session at nice 0 (nothing served)")


def bench_stream(browser, model, image: Path, seconds: float, rounds: int, kinds=STREAM_RUNS[:3]) -> dict:
    """Poses at 60 Hz to a WebSocket client and to the page in each of ``kinds`` (:data:`STREAM_RUNS`),
    rounds alternating."""
    from dual_model_builder import image as images
    from touch_bridge import image_feed
    from touch_bridge.image_feed import ImageFeed

    nice, own = image_feed.READER_NICE, image_feed.SESSION_OF_ITS_OWN
    copy = None
    if STREAM_RUNS[4] in kinds:
        shrunk = images.downsample(images.load_image(str(image)))
        copy = (shrunk.to_bytes(), {**shrunk.meta(), "source": image.name})
    runs: dict[str, dict[str, list]] = {label: {"client": [], "page": []} for label in kinds}
    for _ in range(rounds):
        for label in kinds:
            with PageBridge(model, image=str(image) if label == STREAM_RUNS[1] else None) as bridge:
                page = open_page(browser, bridge.url)
                if label == STREAM_RUNS[1]:
                    wait_for(lambda: page.evaluate("() => window.__palpate.slices.state().loaded"), timeout=600,
                             what="the image on the page")
                    page.evaluate("() => window.__palpate.slices.show(2, false)")
                page.evaluate("() => { window.__arrivals = []; window.__palpate.onPose(() =>"
                              " window.__arrivals.push(performance.now())); }")
                feed = thread = None
                served = bridge.server.stats["http_served"]
                with SocketClient(bridge.server.ws_url) as client, PoseStream(bridge):
                    time.sleep(1.0)
                    started = time.perf_counter()
                    if label in (*STREAM_RUNS[2:4], STREAM_RUNS[6]):
                        publish = bridge.server.set_image if label == STREAM_RUNS[2] else lambda body, meta: None
                        image_feed.READER_NICE, image_feed.SESSION_OF_ITS_OWN = \
                            (0, False) if label == STREAM_RUNS[6] else (nice, own)
                        feed = ImageFeed(str(image), publish=publish, log_error=print,
                                         log_info=lambda line: None).start()
                        feed.set_model(model)
                    elif label == STREAM_RUNS[4]:
                        bridge.server.set_image(*copy)
                    elif label == STREAM_RUNS[5]:
                        thread = threading.Thread(target=lambda: images.downsample(images.load_image(str(image))))
                        thread.start()
                    worker, done = feed or thread, []  # when the read and shrink end
                    watcher = threading.Thread(target=lambda: (worker.join(600), done.append(time.perf_counter())))
                    if worker is not None:
                        watcher.start()
                    time.sleep(seconds - 1.0)
                    on_page = page.evaluate("() => window.__palpate.slices.state().loaded")
                    parts = bridge.server.stats["http_served"] - served  # the page's files came before
                if worker is not None:
                    watcher.join(600)
                image_feed.READER_NICE, image_feed.SESSION_OF_ITS_OWN = nice, own
                arrivals = page.evaluate("() => window.__arrivals")
                seen = {"image_on_page": on_page, "parts_served": parts,
                        "load_s": done[0] - started if done else None}
                runs[label]["client"].append({**stream_stats(client.arrivals), **seen})
                runs[label]["page"].append({**stream_stats([t / 1e3 for t in arrivals]), **seen})
                page.context.close()
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a dual model .npz of the CT heart (default: built from MM-WHS 1002)")
    parser.add_argument("--seconds", type=float, default=6.0, help="measuring window per run")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds of each comparison")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--only", choices=("stream", "load-causes"),
                        help="only the pose stream's three runs (stream), or the stream without an image beside "
                             "the load and its two halves apart (load-causes: the read and shrink with nothing "
                             "served, in the bridge's child and on a thread as before; the parts of a copy "
                             "shrunk before)")
    args = parser.parse_args(argv)
    if missing_reason():
        print(f"bench/page.py: {missing_reason()}", file=sys.stderr)
        return 1
    if not CT_LABELS.is_file():
        print(f"bench/page.py: {CT_LABELS} not found (PALPATE_DATA)", file=sys.stderr)
        return 1
    started = time.perf_counter()
    model = ct_model(args.model)
    print(f"model: {model.n_particles} particles, {model.n_vertices} vertices, {model.faces.shape[0]} triangles "
          f"({time.perf_counter() - started:.1f} s)")
    results: dict = {"machine": {"cpus": os.cpu_count(), "load_before": os.getloadavg(), "python": platform.python_version()},
                     "model": {"particles": model.n_particles, "vertices": model.n_vertices,
                               "triangles": int(model.faces.shape[0])}}
    with tempfile.TemporaryDirectory() as tmp, chromium() as browser:
        image = synthetic_ct(CT_LABELS, Path(tmp) / "ct_1002_synthetic.nii")
        if not args.only:
            results["frames"] = bench_frames(browser, model, image, args.seconds, args.rounds)
            results["first_model"] = bench_first_model(browser, model, trials=3)
        kinds = (STREAM_RUNS[0], STREAM_RUNS[2], STREAM_RUNS[3], STREAM_RUNS[6], STREAM_RUNS[5], STREAM_RUNS[4]) \
            if args.only == "load-causes" else STREAM_RUNS[:3]
        results["stream"] = bench_stream(browser, model, image, args.seconds, args.rounds, kinds)
    results["machine"]["load_after"] = os.getloadavg()
    if "frames" in results:
        frames = results["frames"]
        print("\n| page frame time, MM-WHS 1002 all labels, poses at 60 Hz | frames | p50 ms | mean ms | p90 ms "
              "| main thread p50 ms: updates / render call / inset |")
        print("|---|---|---|---|---|---|")
        for label in ("plain", "clip + slice + 2 measurements"):
            f = frames[label]
            print(f"| {label} | {f['frames']} | {f['p50_ms']:.1f} | {f['mean_ms']:.1f} | {f['p90_ms']:.1f} | "
                  f"{' / '.join(f'{part:.1f}' for part in f['parts_p50_ms'])} |")
        print(f"| ratio (target <= 1.3) | | {frames['ratio_p50']:.2f} | {frames['ratio_mean']:.2f} | | |")
        first = results["first_model"]
        print(f"\nfirst model to the page's first frame: median {first['median_s']:.2f} s "
              f"({', '.join(f'{d:.2f}' for d in first['to_first_frame_s'])}): to the page "
              f"{first['to_page_median_s']:.2f} s (encode + send), its build {first['build_on_page_median_s']:.2f} s, "
              f"its first draw {first['first_draw_median_s']:.2f} s; target <= 1 s")
    print("\n| pose stream at 60 Hz | at | rate Hz | period p50 ms | jitter p99 ms | image parts served "
          "| image on the page in the window | read and shrink s |")
    print("|---|---|---|---|---|---|---|---|")
    for label, where in results["stream"].items():
        for at, runs in where.items():
            for run in runs:
                print(f"| {label} | {at} | {run.get('rate_hz', 0):.1f} | {run.get('period_p50_ms', 0):.1f} | "
                      f"{run.get('jitter_p99_ms', 0):.1f} | {run['parts_served']} | {'yes' if run['image_on_page'] else 'no'} | "
                      f"{'' if run['load_s'] is None else format(run['load_s'], '.1f')} |")
    print(f"\nload average before / after: {results['machine']['load_before']} / {results['machine']['load_after']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out} ({time.perf_counter() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
