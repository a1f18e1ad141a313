"""The touch page's server: files, WebSocket, and its defences (issue 7)."""

from __future__ import annotations

import http.client
import json
import queue
import socket
import threading

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from browser_helpers import wait_for
from touch_bridge import protocol
from touch_bridge.server import WEB_ROOT, TouchServer
from touch_bridge.synthetic import sphere_model

CAMERA = {"p": [0.0, -0.3, 0.0], "q": [0.7071067811865476, 0.0, 0.0, 0.7071067811865476], "fov": 45.0,
          "w": 800, "h": 600}
THREE_INSTALLED = (WEB_ROOT / "node_modules/three/build/three.module.js").is_file()


class Inbox:
    """Collects on_message / on_disconnect calls from the server thread."""

    def __init__(self) -> None:
        self.messages: queue.Queue = queue.Queue()
        self.gone: queue.Queue = queue.Queue()

    def on_message(self, client: str, message: dict) -> None:
        self.messages.put((client, message))

    def on_disconnect(self, client: str) -> None:
        self.gone.put(client)

    def next(self, timeout: float = 5.0):
        return self.messages.get(timeout=timeout)


@pytest.fixture
def inbox():
    return Inbox()


@pytest.fixture
def server(inbox):
    with TouchServer(on_message=inbox.on_message, on_disconnect=inbox.on_disconnect) as running:
        yield running


def _origin(server: TouchServer) -> str:
    return f"http://127.0.0.1:{server.port}"


def _ws(server: TouchServer, **options):
    options.setdefault("origin", _origin(server))
    return connect(options.pop("url", server.ws_url), proxy=None, open_timeout=5, close_timeout=1, **options)


def _get(server: TouchServer, path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
    """A raw GET (http.client sends the path exactly as given)."""
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
    try:
        connection.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
        connection.putheader("Host", (headers or {}).pop("Host", f"127.0.0.1:{server.port}"))
        for key, value in (headers or {}).items():
            connection.putheader(key, value)
        connection.endheaders()
        response = connection.getresponse()
        return response.status, {k.lower(): v for k, v in response.getheaders()}, response.read()
    finally:
        connection.close()


def _texts(ws, kind: str, timeout: float = 5.0) -> dict:
    """The next text frame of type ``kind`` (binary frames and other types skipped)."""
    while True:
        frame = ws.recv(timeout=timeout)
        if isinstance(frame, str):
            message = json.loads(frame)
            if message["type"] == kind:
                return message


def test_serves_the_page_and_its_scripts(server):
    status, headers, body = _get(server, "/")
    assert status == 200
    assert headers["content-type"].startswith("text/html")
    assert b'<canvas id="view">' in body
    policy = headers["content-security-policy"]
    assert "'sha256-" in policy and "frame-ancestors 'none'" in policy and "default-src 'none'" in policy
    assert headers["x-content-type-options"] == "nosniff"
    for path, kind in (("/app.js", "text/javascript"), ("/style.css", "text/css"), ("/index.html", "text/html")):
        status, headers, body = _get(server, path)
        assert status == 200 and headers["content-type"].startswith(kind) and body


@pytest.mark.skipif(not THREE_INSTALLED, reason="three.js not installed (make setup runs npm ci)")
def test_serves_three_from_node_modules(server):
    status, headers, body = _get(server, "/node_modules/three/build/three.module.js")
    assert status == 200 and headers["content-type"].startswith("text/javascript")
    assert body == (WEB_ROOT / "node_modules/three/build/three.module.js").read_bytes()


@pytest.mark.parametrize("path", [
    "/../server.py", "/%2e%2e/server.py", "/%2E%2E%2Fserver.py", "/node_modules/three/../../server.py",
    "/node_modules/three/build/../../three/package.json", "//etc/passwd", "/..\\server.py",
    "/node_modules/three/package.json", "/package.json", "/node_modules/three/src/Three.js", "/etc/passwd",
    "/app.js%00.html", "/./app.js/..", "/web/index.html",
])
def test_path_traversal_and_unlisted_files_are_refused(server, path):
    status, _, body = _get(server, path)
    assert status in (403, 404)
    assert b"import" not in body and b"root:" not in body


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "OPTIONS"])
def test_only_get_is_served(server, method):
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
    try:
        connection.request(method, "/")
        assert connection.getresponse().status == 405
    finally:
        connection.close()
    connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
    try:  # a request body is not even read: the server hangs up or refuses
        connection.request(method, "/", body=b"x")
        assert connection.getresponse().status in (400, 405)
    except http.client.RemoteDisconnected:
        pass
    finally:
        connection.close()


def test_malformed_http_does_not_stop_the_server(server):
    for junk in (b"garbage\r\n\r\n", b"GET / HTTP/1.1\r\n" + b"X: y\r\n" * 300 + b"\r\n", b"\x00" * 70000):
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as raw:
            try:
                raw.sendall(junk)
                raw.recv(100)
            except OSError:
                pass  # the server may hang up before reading it all
    assert _get(server, "/")[0] == 200


def test_foreign_host_header_is_refused(server):
    # DNS rebinding: a foreign name resolving to 127.0.0.1 must not reach the page or socket
    status, _, _ = _get(server, "/", {"Host": f"evil.example:{server.port}"})
    assert status == 403
    for origin in (f"http://evil.example:{server.port}", None):
        with pytest.raises(InvalidStatus) as refused:
            _ws(server, url=f"ws://evil.example:{server.port}/ws", origin=origin,
                sock=socket.create_connection(("127.0.0.1", server.port)))
        assert refused.value.response.status_code == 403
    assert _get(server, "/", {"Host": "a", "host": "b"})[0] == 400
    assert _get(server, "/", {"Host": f"localhost:{server.port}"})[0] == 200


@pytest.mark.parametrize("origin", ["http://evil.example", "http://127.0.0.1:1", "null",
                                    "http://127.0.0.1.evil.example"])
def test_foreign_origin_is_refused(server, origin):
    with pytest.raises(InvalidStatus) as refused:
        _ws(server, origin=origin)
    assert refused.value.response.status_code == 403
    assert server.stats["ws_refused"] >= 1
    with _ws(server) as ws:  # the page's own origin still gets in
        assert _texts(ws, "welcome")["client"]


def test_allowed_origins_list(inbox):
    allowed = "http://tablet.example:8080"
    with TouchServer(allowed_origins=[allowed]) as server:
        with _ws(server, origin=allowed) as ws:
            assert _texts(ws, "welcome")
        with pytest.raises(InvalidStatus):
            _ws(server)  # not in the list, even the server's own origin


def test_websocket_only_on_its_path(server):
    with pytest.raises(InvalidStatus) as refused:
        _ws(server, url=f"ws://127.0.0.1:{server.port}/other")
    assert refused.value.response.status_code == 404


def test_on_message_gets_parsed_messages(server, inbox):
    with _ws(server) as ws:
        client = _texts(ws, "welcome")["client"]
        ws.send(json.dumps({"type": "touch", "phase": "down", "id": "a-1", "x": 3, "y": 4, "camera": CAMERA}))
        ws.send(json.dumps({"type": "pin", "id": "a-1", "ignored": True}))
        ws.send(json.dumps({"type": "cut", "points": [[1, 2], [3, 4]], "camera": CAMERA}))
        got = [inbox.next() for _ in range(3)]
    assert [c for c, _ in got] == [client] * 3
    assert got[0][1] == {"type": "touch", "phase": "down", "id": "a-1", "x": 3.0, "y": 4.0,
                         "camera": {**CAMERA, "w": 800.0, "h": 600.0}}
    assert got[1][1] == {"type": "pin", "id": "a-1"}
    assert got[2][1]["points"] == [[1.0, 2.0], [3.0, 4.0]]
    assert inbox.gone.get(timeout=5) == client
    assert server.clients == []


def test_bad_input_is_refused_and_the_server_keeps_running(server, inbox):
    bad = ["not json", "[1]", '{"type":"touch","phase":"down","id":"a","x":NaN,"y":0,"camera":{}}',
           json.dumps({"type": "explode"}), b"\xff\xfe\x00binary", json.dumps({"type": "pin"})]
    with _ws(server) as ws:
        _texts(ws, "welcome")
        for frame in bad:
            ws.send(frame)
        reasons = [_texts(ws, "error")["reason"] for _ in range(5)]  # error replies are capped at 5 per burst
        ws.send(json.dumps({"type": "clear_pins"}))
        assert inbox.next()[1] == {"type": "clear_pins"}
    assert any("not JSON" in r for r in reasons) and any("finite" in r for r in reasons)
    assert server.stats["messages_refused"] == len(bad)
    assert inbox.messages.empty()


def test_handler_errors_do_not_stop_the_server():
    calls = []

    def broken(client, message):
        calls.append(message)
        raise RuntimeError("bridge bug")

    with TouchServer(on_message=broken) as server, _ws(server) as ws:
        for _ in range(2):
            ws.send(json.dumps({"type": "clear_pins"}))
        ws.send("junk")
        _texts(ws, "error")  # still answering after the handler raised twice
    assert len(calls) == 2 and server.stats["handler_errors"] == 2


def test_oversized_frames_close_the_connection_only(inbox):
    with TouchServer(max_frame_bytes=1024, on_message=inbox.on_message) as server:
        with _ws(server) as ws:
            _texts(ws, "welcome")
            ws.send(json.dumps({"type": "pin", "id": "a", "pad": "x" * 2000}))
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        with _ws(server) as ws:  # the next client is served as before
            ws.send(json.dumps({"type": "clear_pins"}))
            assert inbox.next()[1] == {"type": "clear_pins"}
    assert inbox.messages.empty()


def test_token_is_required_when_set(inbox):
    token = "s3cret-token-123"
    with TouchServer(token=token, on_message=inbox.on_message) as server:
        assert server.url.endswith(f"?token={token}") and server.ws_url.endswith(f"/ws?token={token}")
        assert _get(server, "/")[0] == 403
        assert _get(server, "/?token=wrong-token-000")[0] == 403
        assert _get(server, "/app.js")[0] == 403
        status, headers, _ = _get(server, f"/?token={token}")
        assert status == 200
        cookie = headers["set-cookie"].split(";")[0]
        assert "HttpOnly" in headers["set-cookie"] and "SameSite=Strict" in headers["set-cookie"]
        # the page's module imports carry no query; the cookie lets them load
        assert _get(server, "/app.js", {"Cookie": cookie})[0] == 200
        with pytest.raises(InvalidStatus) as refused:
            _ws(server, url=f"ws://127.0.0.1:{server.port}/ws")
        assert refused.value.response.status_code == 403
        with pytest.raises(InvalidStatus):
            _ws(server, url=f"ws://127.0.0.1:{server.port}/ws?token=wrong-token-000")
        with _ws(server) as ws:
            ws.send(json.dumps({"type": "clear_pins"}))
            assert inbox.next()[1]["type"] == "clear_pins"


def test_non_loopback_bind_needs_a_token():
    with pytest.raises(ValueError, match="requires a token"):
        TouchServer(host="0.0.0.0")
    with pytest.raises(ValueError, match="at least 8"):
        TouchServer(token="short")
    with pytest.raises(ValueError, match="port"):
        TouchServer(port=70000)
    with pytest.raises(ValueError, match="max_frame_bytes"):
        TouchServer(max_frame_bytes=0)


def test_binds_loopback_by_default(server):
    assert server.host == "127.0.0.1"
    probe = socket.socket()
    try:
        probe.settimeout(2)
        assert probe.connect_ex(("127.0.0.1", server.port)) == 0
    finally:
        probe.close()


def test_late_joiner_gets_model_status_and_latest_poses(server):
    model = sphere_model(n_lat=8, n_lon=12, particles=30)
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))
    server.send_model(model)
    server.send_status({"text": "ok", "touches": []})
    for shift in range(3):
        server.send_poses(model.version, model.particles + shift, identity)
    with _ws(server) as ws:
        frames = [ws.recv(timeout=5) for _ in range(4)]
    assert json.loads(frames[0])["type"] == "welcome"
    assert json.loads(frames[1]) == {"type": "status", "text": "ok", "touches": []}
    assert protocol.decode_model_frame(frames[2])["version"] == model.version
    version, serial, _, positions, _ = protocol.decode_pose_frame(frames[3])
    assert version == model.version and serial == 3
    np.testing.assert_allclose(positions, model.particles + 2, atol=1e-6)


def test_slow_client_does_not_block_send_poses(server):
    """A client that stops reading: send_poses keeps returning, a fast client keeps up."""
    particles = 20000  # 560 kB frames fill the socket buffers quickly
    positions = np.zeros((particles, 3))
    orientations = np.tile([0.0, 0.0, 0.0, 1.0], (particles, 1))
    received: list[int] = []

    with _ws(server, max_queue=1) as slow, _ws(server, max_size=None) as fast:
        _texts(slow, "welcome"), _texts(fast, "welcome")

        def read_fast():
            try:
                while True:
                    frame = fast.recv(timeout=10)
                    if isinstance(frame, bytes):
                        received.append(protocol.decode_pose_frame(frame)[1])
                        if received[-1] == 200:
                            return
            except (TimeoutError, ConnectionClosed):
                return

        reader = threading.Thread(target=read_fast)
        reader.start()
        sender = threading.Thread(target=lambda: [server.send_poses(7, positions, orientations)
                                                  for _ in range(200)])
        sender.start()
        sender.join(60)
        assert not sender.is_alive(), "send_poses blocked behind a slow client"
        reader.join(30)
        assert received and received[-1] == 200  # the fast client got the latest frame
        assert received == sorted(received)
        # the slow client's frames were replaced, not queued
        assert server.stats["poses_superseded"] > 0
        assert slow.protocol is not None


def test_a_page_that_acks_has_at_most_two_pose_frames_on_the_way(server, inbox):
    """A slow page with acks gets only the newest poses, never a backlog in the sockets (behind
    which the keepalive ping timed out and dropped it); its acks do not reach the bridge."""
    positions, orientations = np.zeros((50, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (50, 1))
    with _ws(server) as ws:
        ws.send(json.dumps({"type": "hello", "viewport": [800, 600], "acks": True}))
        _texts(ws, "welcome")
        assert inbox.next()[1]["acks"] is True
        for _ in range(100):  # while the page takes none in
            server.send_poses(3, positions, orientations)
        wait_for(lambda: server.stats["poses_superseded"] >= 97, what="the slot to take the rest")
        got = []  # what arrives before any ack: one or two frames, however the sends and the writer interleave
        while True:
            try:
                got.append(protocol.decode_pose_frame(ws.recv(timeout=1.0))[1])
            except TimeoutError:
                break
        assert 1 <= len(got) <= protocol.POSES_IN_FLIGHT, got
        if got[-1] != 100:  # the newest waits in the slot for an ack
            ws.send(json.dumps({"type": "ack", "serial": got[0]}))
            got.append(protocol.decode_pose_frame(ws.recv(timeout=5))[1])
        assert got[-1] == 100  # the newest, not the next
        assert server.stats["poses_sent"] == len(got)
        assert inbox.messages.empty()


def test_max_clients(inbox):
    with TouchServer(max_clients=2) as server:
        with _ws(server) as a, _ws(server) as b:
            _texts(a, "welcome"), _texts(b, "welcome")
            with pytest.raises(InvalidStatus) as refused:
                _ws(server)
            assert refused.value.response.status_code == 503


def test_message_rate_is_capped(inbox):
    with TouchServer(max_messages_per_s=10, on_message=inbox.on_message) as server, _ws(server) as ws:
        for _ in range(100):
            ws.send(json.dumps({"type": "clear_pins"}))
        counted = lambda: server.stats["messages"] + server.stats["messages_dropped"] >= 100  # noqa: E731
        wait_for(counted, timeout=10, what="the server to read all 100 messages")
    assert server.stats["messages_dropped"] > 0
    assert server.stats["messages"] <= 60


def test_stop_closes_clients_and_the_port(inbox):
    server = TouchServer(on_message=inbox.on_message, on_disconnect=inbox.on_disconnect).start()
    with _ws(server) as ws:
        _texts(ws, "welcome")
        thread = server._thread
        server.stop()
        assert not thread.is_alive()
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=2)
    assert inbox.gone.get(timeout=2)
    probe = socket.socket()
    try:
        assert probe.connect_ex(("127.0.0.1", server.port)) != 0
    finally:
        probe.close()
    server.stop()  # idempotent


def test_a_flooding_client_neither_stops_poses_nor_floods_the_log(server, caplog):
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (10, 1))
    with _ws(server) as flooder, _ws(server) as viewer:
        _texts(flooder, "welcome"), _texts(viewer, "welcome")
        with caplog.at_level("WARNING", logger="touch_bridge.server"):
            for index in range(3000):
                flooder.send("{bad" if index % 2 else b"\x00\x01")
                if index % 100 == 0:
                    server.send_poses(1, np.full((10, 3), index / 100), identity)
            wait_for(lambda: server.stats["messages_refused"] + server.stats["messages_dropped"] >= 3000,
                     timeout=20, what="the flood to be read")
            server.send_poses(1, np.full((10, 3), 99.0), identity)
            while True:
                frame = viewer.recv(timeout=5)
                if isinstance(frame, bytes) and protocol.decode_pose_frame(frame)[3][0, 0] == 99.0:
                    break
        lines = [r for r in caplog.records if r.name == "touch_bridge.server"]
        assert len(lines) <= 30  # rate-limited: one line per second per kind, with a suppressed count
