"""Rerun live view: logged entities, timelines and components, read back from the recording."""

from __future__ import annotations

import numpy as np
import pytest

from touch_bridge.rerun_view import RerunView
from touch_bridge.viewer_input import ViewerClickInput
from touch_bridge.skin import NumpySkinner
from touch_bridge.synthetic import sphere_model


@pytest.fixture(scope="module")
def model():
    return sphere_model(radius=0.05, n_lat=10, n_lon=12, particles=40, seed=2)


def _read(data: bytes, tmp_path):
    from rerun.chunk import RrdReader

    path = tmp_path / "view.rrd"
    path.write_bytes(data)
    return RrdReader(path).stream().collect()


def _columns(store) -> dict[str, bool]:
    """Column name -> static, from the store's schema text."""
    columns, name = {}, None
    for line in str(store.schema()).splitlines():
        line = line.strip()
        if line.startswith("Column name:"):
            name = line.split(":", 1)[1].strip()
            columns[name] = False
        elif line.startswith("Static:") and name is not None:
            columns[name] = line.endswith("true")
    return columns


def _log_frames(view, model, frames=3):
    skinner = NumpySkinner(model, k=4)
    rng = np.random.default_rng(0)
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))
    for i in range(frames):
        positions = model.particles + rng.normal(0, 1e-3, model.particles.shape)
        vertices, normals = skinner.skin(positions, identity)
        view.log_frame(vertices, normals, positions=positions, touches=positions[:1], pins=positions[1:3],
                       step_ms=1.5, rate_hz=60.0, bridge_ms=0.8, frame=i, time_s=i / 60)


def test_memory_recording_has_entities_and_timeline(model, tmp_path):
    view = RerunView(model, mode="memory")
    _log_frames(view, model)
    view.log_cut(model.vertices[:5])
    store = _read(view.drain(), tmp_path)
    chunks = list(store.stream())
    paths = {c.entity_path for c in chunks}
    assert {"/heart/surface", "/heart/graph", "/heart/particles", "/heart/touches", "/heart/pins",
            "/heart/cuts", "/stats/step_ms", "/stats/rate_hz", "/stats/bridge_ms"} <= paths
    surface = [c for c in chunks if c.entity_path == "/heart/surface"]
    assert all("frame" in c.timeline_names and "time" in c.timeline_names for c in surface)
    assert sum(c.num_rows for c in surface) == 3 + 1  # per-frame positions + one topology row
    columns = _columns(store)
    for component in ("vertex_positions", "vertex_normals", "triangle_indices"):
        name = f"/heart/surface:Mesh3D:{component}"
        assert name in columns and columns[name] is False  # on the timeline, so a cut can be scrubbed
    assert "/heart/graph:LineStrips3D:strips" in columns
    assert "/heart/particles:Points3D:positions" in columns
    view.close()


def test_topology_logged_once_per_model_version(model, tmp_path):
    view = RerunView(model, mode="memory")
    _log_frames(view, model, frames=4)
    other = sphere_model(radius=0.05, n_lat=8, n_lon=10, particles=40, seed=2)
    view.set_model(other)
    _log_frames(view, other, frames=2)
    store = _read(view.drain(), tmp_path)
    rows = 0
    for chunk in store.stream():
        if chunk.entity_path == "/heart/surface":
            batch = chunk.to_record_batch()
            column = [n for n in batch.schema.names if n.endswith("triangle_indices")]
            if column:
                rows += sum(v is not None for v in batch.column(column[0]).to_pylist())
    assert rows == 2


def test_graph_can_be_left_out(model, tmp_path):
    view = RerunView(model, mode="memory", show_graph=False)
    _log_frames(view, model, frames=1)
    paths = {c.entity_path for c in _read(view.drain(), tmp_path).stream()}
    assert "/heart/graph" not in paths and "/heart/particles" in paths


def test_save_mode_writes_a_readable_rrd(model, tmp_path):
    path = tmp_path / "out" / "demo.rrd"
    with RerunView(model, mode="save", save_path=path) as view:
        view.log_rest()
    from rerun.chunk import RrdReader

    paths = {c.entity_path for c in RrdReader(path).stream().collect().stream()}
    assert "/heart/surface" in paths
    assert RrdReader(path).blueprints(), "the blueprint is saved with the recording"


def test_none_mode_logs_nothing_and_checks_input(model):
    view = RerunView(model, mode="none")
    view.log_rest()
    with pytest.raises(ValueError, match="vertices"):
        view.log_frame(np.zeros((3, 3)), np.zeros((3, 3)))
    view.close()


@pytest.mark.parametrize("kwargs, message", [
    ({"mode": "tv"}, "unknown mode"),
    ({"mode": "save"}, "save_path"),
    ({"mode": "serve", "web_port": 70000}, "web_port"),
])
def test_bad_options(model, kwargs, message):
    with pytest.raises(ValueError, match=message):
        RerunView(model, **kwargs)


def test_frame_without_model_is_refused():
    view = RerunView(None, mode="memory")
    with pytest.raises(ValueError, match="no dual model"):
        view.log_frame(np.zeros((3, 3)), np.zeros((3, 3)))


def test_serve_mode_binds_loopback_and_gives_a_url(model):
    import psutil

    view = RerunView(model, mode="serve", start_timeout_s=30.0)
    try:
        assert view.web_url.startswith("http://127.0.0.1:")
        assert "rerun%2Bhttp%3A%2F%2F127.0.0.1" in view.web_url
        view.log_rest()
        process = psutil.Process(view._process.pid)
        listening = [c for c in process.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
        assert listening and all(c.laddr.ip == "127.0.0.1" for c in listening)
    finally:
        view.close()
    assert view._process is None


def test_served_viewer_stays_in_our_process_group_and_stops_on_close(model):
    import os

    import psutil

    view = RerunView(model, mode="serve", start_timeout_s=30.0)
    try:
        pid = view._process.pid
        assert os.getpgid(pid) == os.getpgrp(), "a supervisor's killpg must reach the viewer"
    finally:
        view.close()
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


_PARENT_OF_A_SLEEPER = """
import subprocess, sys, time
from touch_bridge.rerun_view import death_signal_preexec
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], preexec_fn=death_signal_preexec())
print(child.pid, flush=True)
time.sleep(60)
"""


def test_a_child_started_with_the_death_signal_dies_with_its_killed_parent():
    import signal
    import subprocess
    import sys
    import time

    import psutil

    parent = subprocess.Popen([sys.executable, "-c", _PARENT_OF_A_SLEEPER], stdout=subprocess.PIPE, text=True)
    try:
        child = psutil.Process(int(parent.stdout.readline()))
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10.0
        while child.is_running() and child.status() != psutil.STATUS_ZOMBIE and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not child.is_running() or child.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        pass
    finally:
        parent.kill()
        parent.wait(timeout=10)
        parent.stdout.close()


def test_viewer_clicks_grab_then_set_target():
    clicks = ViewerClickInput()
    grab = {"type": "selection_change", "items": [
        {"type": "entity", "entity_path": "heart/surface", "position": [0.0, -0.05, 0.0]}]}
    assert clicks.handle({"type": "time_update", "time": 3}) == []
    (kind, tid, point), = clicks.handle(grab)
    assert kind == "begin" and tid == "rerun/click" and np.allclose(point, [0, -0.05, 0])
    target = {"type": "selection_change", "items": [
        {"type": "entity", "entity_path": "/heart/graph", "position": [0.0, -0.08, 0.01]}]}
    (kind, _, point), = clicks.handle(target)
    assert kind == "move" and np.allclose(point, [0, -0.08, 0.01])
    assert clicks.handle({"type": "selection_change", "items": []}) == [("end", "rerun/click", None)]
    assert clicks.handle({"type": "selection_change", "items": []}) == []
    # a click off the surface does not grab
    assert clicks.handle({"type": "selection_change", "items": [
        {"type": "entity", "entity_path": "/stats/step_ms"}]}) == []
    with pytest.raises(ValueError, match="position"):
        clicks.handle({"type": "selection_change", "items": [
            {"type": "entity", "entity_path": "/heart/surface", "position": [0, float("nan"), 0]}]})


def test_graph_every_nth_frame(model, tmp_path):
    view = RerunView(model, mode="memory", graph_every=2)
    _log_frames(view, model, frames=5)
    rows = {}
    for chunk in _read(view.drain(), tmp_path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/heart/graph"] == 3 and rows["/heart/particles"] == 5
    with pytest.raises(ValueError, match="graph_every"):
        RerunView(model, mode="memory", graph_every=0)


def _post(url, body: bytes, origin=None):
    import urllib.error
    import urllib.request

    request = urllib.request.Request(url, data=body, method="POST", headers={"Content-Type": "application/json"})
    if origin:
        request.add_header("Origin", origin)
    try:
        with urllib.request.urlopen(request, timeout=5) as response:
            return response.status
    except urllib.error.HTTPError as error:
        return error.code


def test_viewer_input_server_checks_and_forwards_events(model):
    import json
    import urllib.request

    from touch_bridge.viewer_input import ViewerInputServer

    events = []
    view = RerunView(model, mode="serve", start_timeout_s=30.0)
    server = ViewerInputServer(view, on_event=events.append).start()
    try:
        page = urllib.request.urlopen(server.url, timeout=5).read().decode()
        assert "on_viewer_event" in page and view.grpc_url in page
        assert urllib.request.urlopen(server.url + "re_viewer_bg.wasm", timeout=10).read()[:4] == b"\0asm"
        event = {"type": "selection_change", "items": [
            {"type": "entity", "entity_path": "/heart/surface", "position": [0, -0.05, 0]}]}
        good = f"{server.origin}/event?token={server.token}"
        assert _post(good, json.dumps(event).encode(), origin=server.origin) == 204
        assert _post(f"{server.origin}/event?token=wrong", b"{}") == 403
        assert _post(good, b"{}", origin="http://evil.example") == 403
        assert _post(good, b"not json") == 400
        assert _post(good, b" " * 70000) == 403
        assert events == [event] and server.refused == 4
    finally:
        server.stop()
        view.close()


@pytest.mark.slow
@pytest.mark.browser
def test_clicks_in_the_real_viewer_grab_and_move(model):
    import time

    from browser_helpers import browser_page, missing_reason
    from touch_bridge.viewer_input import ViewerInputServer

    if missing_reason():
        pytest.skip(missing_reason())
    clicks, actions = ViewerClickInput(), []
    view = RerunView(model, mode="serve", start_timeout_s=30.0)
    view.log_rest()
    view.recording.flush()
    server = ViewerInputServer(view, on_event=lambda e: actions.extend(clicks.handle(e))).start()

    def click(page, x, y, expected):
        # the viewer picks what is under the pointer on a rendered frame: hover first, then a quick
        # click; on a loaded machine a frame can take long, so try a few times
        for _ in range(4):
            for i in range(30):
                page.mouse.move(x + i % 2, y)
                time.sleep(0.1)
            page.mouse.down()
            page.mouse.up()
            for i in range(40):
                page.mouse.move(x + i % 2, y)
                time.sleep(0.1)
                if len(actions) >= expected:
                    return

    try:
        # a small viewport: egui counts a press and release as a click only within 0.8 s of frame
        # time, and a software-rasterised 1200 x 700 frame took 0.8-1.1 s here (640 x 400: 0.2 s)
        with browser_page(server.url, width=640, height=400, touch=False) as page:
            page.wait_for_function("() => window.__palpate_viewer.started || window.__palpate_viewer.error",
                                   timeout=120_000)
            assert page.evaluate("() => window.__palpate_viewer.error") is None
            time.sleep(5.0)  # the data arrives and the 3-D view renders (software WebGL)
            click(page, 230, 210, 1)
            click(page, 270, 190, 2)
    finally:
        server.stop()
        view.close()
    kinds = [kind for kind, _, _ in actions]
    assert kinds[:2] == ["begin", "move"], actions
    for _, _, point in actions[:2]:
        assert abs(np.linalg.norm(point) - 0.05) < 3e-3  # both on the sphere


def _labelled(model):
    """The sphere with its upper half labelled 2 and the rest 1 (names and colours given)."""
    upper = model.vertices[:, 2] > 0
    vertex_label = np.where(upper, 2, 1).astype(np.int32)
    particle_label = np.where(model.particles[:, 2] > 0, 2, 1).astype(np.int32)
    voxel_label = particle_label[model.voxel_particle]
    return model.replace(voxel_label=voxel_label, particle_label=particle_label, vertex_label=vertex_label,
                         structures=[{"label": 1, "name": "wall", "color": [10, 20, 30]},
                                     {"label": 2, "name": "aorta", "color": [200, 100, 0]}])


def test_structures_are_coloured_from_the_label_table(model, tmp_path):
    from touch_bridge.rerun_view import structure_colours

    labelled = _labelled(model)
    colours = structure_colours(labelled)
    upper = labelled.vertices[:, 2] > 0
    assert np.all(colours[upper] == [200, 100, 0]) and np.all(colours[~upper] == [10, 20, 30])
    assert structure_colours(model) is None  # no labels: one surface colour
    view = RerunView(labelled, mode="memory")
    _log_frames(view, labelled, frames=1)
    columns = _columns(_read(view.drain(), tmp_path))
    assert "/heart/surface:Mesh3D:vertex_colors" in columns
    assert "/heart/structures:TextDocument:text" in columns
    view.close()


def test_forces_are_plotted_in_millinewtons_and_drawn_as_arrows(model, tmp_path):
    view = RerunView(model, mode="memory")
    skinner = NumpySkinner(model, k=4)
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))
    vertices, normals = skinner.skin(model.particles, identity)
    view.log_frame(vertices, normals, forces={"page:1": (model.vertices[0], np.array([0.0, 0.0, 0.025])),
                                              "haptic0": (None, np.array([0.003, 0.0, 0.004]))}, frame=0)
    store = _read(view.drain(), tmp_path)
    paths = {c.entity_path for c in store.stream()}
    assert {"/forces/page_1", "/forces/haptic0", "/heart/forces"} <= paths
    values = {}
    for chunk in store.stream():
        if chunk.entity_path.startswith("/forces/"):
            table = chunk.to_record_batch()
            column = [n for n in table.schema.names if n.endswith("scalars")][0]
            values[chunk.entity_path] = float(table.column(column)[0].as_py()[0])
    assert values == pytest.approx({"/forces/page_1": 25.0, "/forces/haptic0": 5.0})
    view.close()
