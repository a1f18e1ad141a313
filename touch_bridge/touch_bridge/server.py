"""The touch page's server: static files and one WebSocket on one port.

:class:`TouchServer` runs its own asyncio loop on its own thread, so the
bridge node (or a test) calls it from any thread.  It serves only the page's
own files (a fixed table built at start, nothing else on disk is reachable),
accepts WebSocket connections on ``/ws``, parses every text frame with
:func:`protocol.parse_client_message` and hands good messages to
``on_message(client_id, message)``; bad ones are counted, answered with an
``error`` frame (rate-limited) and dropped.  The connection stays open.

Defences (issue 7): binds 127.0.0.1 by default; a non-loopback bind needs a
``token``; the ``Host`` header must name a loopback address unless a token is
set (this stops DNS rebinding); a WebSocket with a foreign ``Origin`` is
refused; frames over ``max_frame_bytes`` close the connection (1009); at most
``max_clients`` connections; per-client message rate cap.  Pose frames are
latest-only per client, so a slow client never blocks the caller or queues
without bound.
"""

from __future__ import annotations

import asyncio
import base64
import email.utils
import hashlib
import hmac
import http
import http.cookies
import ipaddress
import itertools
import logging
import re
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable, Sequence
from urllib.parse import parse_qs, unquote, urlsplit

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from . import protocol

LOG = logging.getLogger("touch_bridge.server")
WEB_ROOT = Path(__file__).resolve().parent / "web"

_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png"}
_PAGE_FILES = ("index.html", "app.js", "style.css", "surface.js", "structures.js", "clip.js", "measure.js",
               "slices.js", "xr.js", "anchors.js")
_THREE_DIR = "node_modules/three/build"
_THREE_FILES = ("three.module.js", "three.core.js")
_IMPORTMAP = re.compile(r"<script type=\"importmap\">(.*?)</script>", re.S)
_LOOPBACK_NAMES = ("localhost",)
#: How long the image copy's HTTP response may take to reach the page (a tablet on Wi-Fi) [s].
IMAGE_SEND_TIMEOUT_S = 120.0
#: The image copy is served in parts of this size, ``/image/<n>/<part>``: websockets answers a
#: plain-HTTP request inside its opening handshake, which ``open_timeout`` (5 s) bounds, so a
#: body the reader takes longer over is cut off -- a loaded machine's page took a 15.7 MB CT in
#: over 5 s and never got it.  1 MiB in 5 s asks for 0.2 MB/s.
IMAGE_PART_BYTES = 1 << 20


def _image_part(body: bytes, token: str) -> bytes | None:
    """Part ``token`` (decimal digits) of the image copy, or None when there is no such part."""
    if not (token.isascii() and token.isdigit() and len(token) <= 6):
        return None
    start = int(token) * IMAGE_PART_BYTES
    return body[start:start + IMAGE_PART_BYTES] if start < len(body) else None


def _is_loopback(host: str) -> bool:
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def token_matches(offered: str | None, token: str) -> bool:
    """Whether ``offered`` is the shared secret ``token``, compared in constant time (how
    much of a guess matched does not show in the reply time); ``None`` never matches."""
    return offered is not None and hmac.compare_digest(offered.encode(), token.encode())


def _split_host(value: str) -> str:
    """Host name of a ``Host`` header value (port and IPv6 brackets removed)."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1:value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class _RateLog:
    """At most one log line per ``period`` seconds per key; the rest are counted."""

    def __init__(self, period: float = 1.0) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, text: str, *args) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= self.period:
            skipped = self._suppressed.pop(key, 0)
            suffix = f" ({skipped} similar suppressed)" if skipped else ""
            LOG.warning(text + suffix, *args)
            self._last[key] = now
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1


class _Client:
    def __init__(self, client_id: str, connection: ServerConnection, rate: float) -> None:
        self.id = client_id
        self.connection = connection
        self.wake = asyncio.Event()
        self.model: bytes | None = None
        self.pose: bytes | None = None
        self.frames: dict[bytes, bytes] = {}  # this client's own binary frames, latest per magic
        self.texts: deque[str] = deque(maxlen=64)
        self.acks = False  # the page acks pose frames (protocol: hello "acks")
        self.in_flight: set[int] = set()  # serials of the pose frames sent and not yet acked
        self.rate = rate
        self.tokens = 2.0 * rate
        self.stamp = time.monotonic()
        self.error_tokens = 5.0

    def may_send_pose(self) -> bool:
        return self.pose is not None and (not self.acks or len(self.in_flight) < protocol.POSES_IN_FLIGHT)

    def allow(self) -> bool:
        now = time.monotonic()
        self.tokens = min(2.0 * self.rate, self.tokens + (now - self.stamp) * self.rate)
        self.error_tokens = min(5.0, self.error_tokens + (now - self.stamp) * 5.0)
        self.stamp = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class TouchServer:
    """HTTP + WebSocket server of the touch page.

    Parameters
    ----------
    host : str
        Address to bind; loopback by default.  Any other address needs ``token``.
    port : int
        TCP port; 0 picks a free one (see :attr:`url`).
    allowed_origins : sequence of str, optional
        ``Origin`` values accepted on the WebSocket (e.g. ``"http://tablet.lan:8080"``).
        None: only the origin the page is served from.
    max_frame_bytes : int
        Largest frame accepted from a client; a bigger one closes it (1009).
    max_clients : int
        Simultaneous WebSocket clients; more are refused (503).
    token : str, optional
        Shared secret, required as ``?token=`` on the page and the WebSocket
        (the page also gets it as a same-site cookie so its scripts load).
    on_message : callable(client_id: str, message: dict), optional
        Called on the server thread with every parsed message.
    on_disconnect : callable(client_id: str), optional
        Called on the server thread when a client goes (end its touches there).
    max_messages_per_s : float
        Per-client sustained message rate (burst twice that); excess is dropped.
    web_root : path, optional
        Folder of the page (default: the package's ``web/``).
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0, allowed_origins: Sequence[str] | None = None,
                 max_frame_bytes: int = 65536, max_clients: int = 8, token: str | None = None,
                 on_message: Callable[[str, dict], None] | None = None,
                 on_disconnect: Callable[[str], None] | None = None,
                 max_messages_per_s: float = 2000.0, web_root: str | Path | None = None) -> None:
        if not isinstance(host, str) or not host:
            raise ValueError("TouchServer: host must be a non-empty string")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"TouchServer: port must be in [0, 65535], got {port!r}")
        if token is not None and (not isinstance(token, str) or len(token) < 8):
            raise ValueError("TouchServer: token must be a string of at least 8 characters")
        if not _is_loopback(host) and token is None:
            raise ValueError(f"TouchServer: binding {host!r} (not loopback) requires a token")
        if not (isinstance(max_frame_bytes, int) and 64 <= max_frame_bytes <= 2 ** 24):
            raise ValueError(f"TouchServer: max_frame_bytes must be in [64, 2**24], got {max_frame_bytes!r}")
        if not (isinstance(max_clients, int) and max_clients >= 1):
            raise ValueError(f"TouchServer: max_clients must be >= 1, got {max_clients!r}")
        if not max_messages_per_s > 0:
            raise ValueError(f"TouchServer: max_messages_per_s must be > 0, got {max_messages_per_s!r}")
        self.host = host
        self._port = port
        self.allowed_origins = None if allowed_origins is None else tuple(allowed_origins)
        self.max_frame_bytes = max_frame_bytes
        self.max_clients = max_clients
        self.token = token
        self.on_message = on_message
        self.on_disconnect = on_disconnect
        self.max_messages_per_s = float(max_messages_per_s)
        self.web_root = Path(web_root).resolve() if web_root is not None else WEB_ROOT
        self.stats = {"http_served": 0, "http_refused": 0, "ws_accepted": 0, "ws_refused": 0,
                      "messages": 0, "messages_refused": 0, "messages_dropped": 0, "handler_errors": 0,
                      "poses_sent": 0, "poses_superseded": 0}
        self._files: dict[str, tuple[bytes, str]] = {}
        self._script_hashes: list[str] = []
        self._clients: dict[str, _Client] = {}
        self._ids = itertools.count(1)
        self._serial = 0
        self._model_frames: tuple[bytes, bytes] | None = None  # model frame, structures frame
        self._pose_frame: bytes | None = None
        self._status_text: str | None = None
        self._image_text: str | None = None
        self._anchors_text: str | None = None
        self._image: tuple[str, bytes] | None = None  # (path, body) of the served image copy
        self._image_serial = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop_event: asyncio.Event | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._lock = threading.Lock()
        self._log = _RateLog()

    # -- lifecycle -------------------------------------------------------------------------------

    def start(self) -> "TouchServer":
        """Start serving on a background thread; returns once listening."""
        if self._thread is not None:
            raise RuntimeError("TouchServer: already started")
        self._load_files()
        self._thread = threading.Thread(target=self._run, name="touch-server", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._start_error is not None:
            self._thread.join(1.0)
            raise self._start_error
        if not self._ready.is_set():
            raise RuntimeError("TouchServer: did not start listening within 10 s")
        LOG.info("touch page at %s", self.url)
        return self

    def stop(self) -> None:
        """Close every connection and the listening socket (within about 1 s)."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        if loop.is_running() and self._stop_event is not None:
            loop.call_soon_threadsafe(self._stop_event.set)
        thread.join(2.0)
        self._thread = None
        self._loop = None

    def __enter__(self) -> "TouchServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> int:
        return self._port

    def _url_host(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else "::1" if self.host == "::" else self.host
        return f"[{host}]" if ":" in host else host

    @property
    def url(self) -> str:
        """The page's URL, including the token when one is set."""
        query = f"?token={self.token}" if self.token else ""
        return f"http://{self._url_host()}:{self._port}/{query}"

    @property
    def ws_url(self) -> str:
        query = f"?token={self.token}" if self.token else ""
        return f"ws://{self._url_host()}:{self._port}/ws{query}"

    @property
    def clients(self) -> list[str]:
        """Ids of the connected WebSocket clients."""
        with self._lock:
            return list(self._clients)

    # -- sending (any thread) --------------------------------------------------------------------

    def send_model(self, model) -> None:
        """Send the model (its model frame, then its structures frame) to every client now and
        to every client that connects later."""
        frames = (protocol.encode_model_frame(model), protocol.encode_structures_frame(model))
        self._model_frames = frames
        self._pose_frame = None  # poses of the old model are meaningless now
        self._call(self._fan_model, frames)

    def send_to(self, client_id: str, frame: bytes) -> None:
        """Send a binary frame to one client; a frame with the same magic not yet sent is
        replaced (latest only, like poses)."""
        self._call(self._queue_frame, client_id, bytes(frame))

    def set_image(self, body: bytes, meta: dict) -> str:
        """Serve an image volume over HTTP and tell every client (now and later) with an ``image``
        text frame (``meta``, its ``url``, ``bytes`` and ``part_bytes``); returns the path it is
        served under: part ``k`` (bytes ``k * part_bytes`` on, :data:`IMAGE_PART_BYTES`) at
        ``<path>/<k>``.

        Over HTTP, not the page's socket: the browser's network process takes the body in while
        the page draws, and the poses keep their own connection (sent on the socket, 15 MB of a
        CT would sit between pose frames)."""
        self._image_serial += 1
        path = f"/image/{self._image_serial}"
        self._image = (path, bytes(body))
        text = protocol.encode_text("image", **{**meta, "url": path, "bytes": len(body), "part_bytes": IMAGE_PART_BYTES})
        self._image_text = text
        self._call(self._fan_text, text)
        return path

    def send_anchors(self, version: int, anchors) -> None:
        """Send the anchors to show (an ``anchors`` text frame, ``protocol.encode_anchors_text``) to
        every client now and later; an empty ``anchors``: none."""
        text = protocol.encode_anchors_text(version, anchors)
        self._anchors_text = text
        self._call(self._fan_text, text)

    def send_poses(self, version: int, positions: np.ndarray, orientations: np.ndarray) -> None:
        """Send particle poses; each client gets only the latest (never blocks, never queues)."""
        self._serial += 1
        frame = protocol.encode_pose_frame(version, positions, orientations, serial=self._serial)
        self._pose_frame = frame
        self._call(self._fan_pose, frame)

    def send_status(self, status: dict) -> None:
        """Send a status object (``{"type": "status", **status}``) to every client; kept for late joiners.

        The page shows ``text`` and draws ``touches``: ``[{"id", "target": [3], "pinned": bool}]``.
        """
        if not isinstance(status, dict):
            raise ValueError("send_status: status must be a dict")
        text = protocol.encode_text("status", **status)
        self._status_text = text
        self._call(self._fan_text, text)

    def _call(self, function, *args) -> None:
        loop = self._loop
        if loop is not None and loop.is_running():
            try:
                loop.call_soon_threadsafe(function, *args)
            except RuntimeError:  # loop closed between the check and the call
                pass

    def _fan_model(self, frames: tuple[bytes, bytes]) -> None:
        for client in list(self._clients.values()):
            self._give_model(client, frames)
            client.wake.set()

    @staticmethod
    def _give_model(client: _Client, frames: tuple[bytes, bytes] | None) -> None:
        client.frames.clear()  # caps of the old model
        client.pose = None
        if frames is None:
            client.model = None
            return
        client.model = frames[0]
        client.frames[frames[1][:4]] = frames[1]

    def _queue_frame(self, client_id: str, frame: bytes) -> None:
        client = self._clients.get(client_id)
        if client is not None:
            client.frames[frame[:4]] = frame
            client.wake.set()

    def _fan_pose(self, frame: bytes) -> None:
        for client in list(self._clients.values()):
            if client.pose is not None:
                self.stats["poses_superseded"] += 1
            client.pose = frame
            client.wake.set()

    def _fan_text(self, text: str) -> None:
        for client in list(self._clients.values()):
            client.texts.append(text)
            client.wake.set()

    # -- the loop --------------------------------------------------------------------------------

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        except BaseException as error:  # reported to start() if it happens before listening
            if not self._ready.is_set():
                self._start_error = error
                self._ready.set()
            else:
                LOG.exception("touch server loop failed")
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()

    async def _main(self) -> None:
        self._stop_event = asyncio.Event()
        async with serve(self._handler, self.host, self._port, process_request=self._process_request,
                         max_size=self.max_frame_bytes, max_queue=64, compression=None,
                         close_timeout=0.3, open_timeout=5, ping_interval=10, ping_timeout=10,
                         logger=logging.getLogger("touch_bridge.server.ws")) as server:
            self._port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop_event.wait()
            server.close(close_connections=True)
            try:
                await asyncio.wait_for(server.wait_closed(), 0.8)
            except asyncio.TimeoutError:
                pass

    # -- HTTP and handshake ----------------------------------------------------------------------

    def _load_files(self) -> None:
        root = self.web_root
        names = list(_PAGE_FILES) + [f"{_THREE_DIR}/{name}" for name in _THREE_FILES]
        for name in names:
            path = (root / name).resolve()
            if not path.is_relative_to(root) or not path.is_file():
                if name.startswith("node_modules"):
                    LOG.warning("touch page: %s missing (run `make setup`)", name)
                continue
            body = path.read_bytes()
            self._files["/" + name] = (body, _CONTENT_TYPES.get(path.suffix, "application/octet-stream"))
        if "/index.html" in self._files:
            self._files["/"] = self._files["/index.html"]
            page = self._files["/index.html"][0].decode("utf-8")
            self._script_hashes = [
                "'sha256-" + base64.b64encode(hashlib.sha256(block.encode()).digest()).decode() + "'"
                for block in _IMPORTMAP.findall(page)]

    def _response(self, status: int, body: bytes, content_type: str = "text/plain; charset=utf-8",
                  extra: Sequence[tuple[str, str]] = ()) -> Response:
        status = http.HTTPStatus(status)
        headers = Headers([("Date", email.utils.formatdate(usegmt=True)), ("Connection", "close"),
                           ("Content-Length", str(len(body))), ("Content-Type", content_type),
                           ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                           ("Referrer-Policy", "no-referrer"), ("Cross-Origin-Resource-Policy", "same-origin")])
        for key, value in extra:
            headers[key] = value
        return Response(status.value, status.phrase, headers, body)

    def _refuse(self, status: int, reason: str, *, websocket: bool) -> Response:
        self.stats["ws_refused" if websocket else "http_refused"] += 1
        self._log.warning(f"refuse-{status}", "touch server refused a %s request: %s",
                          "WebSocket" if websocket else "HTTP", reason)
        return self._response(status, (reason + "\n").encode())

    def _cookie_name(self) -> str:
        return f"palpate_token_{self._port}"

    def _token_ok(self, query: dict, headers: Headers) -> bool:
        if self.token is None:
            return True
        offered = query.get("token", [None])[0]
        if offered is None:
            cookie = http.cookies.SimpleCookie()
            try:
                cookie.load(headers.get("Cookie", ""))
            except http.cookies.CookieError:
                return False
            morsel = cookie.get(self._cookie_name())
            offered = morsel.value if morsel is not None else None
        return token_matches(offered, self.token)

    def _host_ok(self, host_header: str | None) -> bool:
        if host_header is None:
            return False
        if self.token is not None:
            return True  # the token guards non-loopback use; any name may reach us
        return _is_loopback(_split_host(host_header))

    def _origin_ok(self, origin: str | None, host_header: str) -> bool:
        if origin is None:
            return True  # not a browser (browsers always send Origin on WebSockets)
        if self.allowed_origins is not None:
            return origin in self.allowed_origins
        return origin.lower() in (f"http://{host_header.lower()}", f"https://{host_header.lower()}")

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        websocket = "websocket" in request.headers.get("Upgrade", "").lower()
        if getattr(request, "method", "GET") != "GET":
            return self._refuse(405, "only GET is served", websocket=websocket)
        parts = urlsplit(request.path)
        path = parts.path
        hosts = request.headers.get_all("Host")
        origins = request.headers.get_all("Origin")
        if len(hosts) != 1 or len(origins) > 1:
            return self._refuse(400, "exactly one Host and at most one Origin header", websocket=websocket)
        host_header = hosts[0]
        if not self._host_ok(host_header):
            return self._refuse(403, "Host must be a loopback address", websocket=websocket)
        if not self._token_ok(parse_qs(parts.query), request.headers):
            return self._refuse(403, "a valid token is required", websocket=websocket)
        if websocket:
            if path != "/ws":
                return self._refuse(404, "WebSocket only on /ws", websocket=True)
            origin = origins[0] if origins else None
            if not self._origin_ok(origin, host_header):
                return self._refuse(403, f"Origin {origin!r} is not allowed", websocket=True)
            with self._lock:
                full = len(self._clients) >= self.max_clients
            if full:
                return self._refuse(503, "too many clients", websocket=True)
            return None
        decoded = unquote(path)
        if ".." in decoded.split("/") or "\\" in decoded or "\0" in decoded or "//" in path:
            return self._refuse(403, "path traversal refused", websocket=False)
        entry = self._files.get(path)
        image = self._image
        if entry is None and image is not None and path.startswith(image[0] + "/"):
            part = _image_part(image[1], path[len(image[0]) + 1:])
            entry = None if part is None else (part, "application/octet-stream")
            # websockets aborts a plain-HTTP connection close_timeout after handing the response
            # over: a 15 MB body needs longer than the 0.3 s a WebSocket's close gets
            connection.close_timeout = IMAGE_SEND_TIMEOUT_S
        if entry is None:
            return self._refuse(404, "not found", websocket=False)
        body, content_type = entry
        extra: list[tuple[str, str]] = [("X-Frame-Options", "DENY")]
        if content_type.startswith("text/html"):
            extra.append(("Content-Security-Policy",
                          "default-src 'none'; script-src 'self' " + " ".join(self._script_hashes)
                          + f"; style-src 'self'; img-src 'self' data:; connect-src 'self' ws://{host_header}"
                          + " wss://" + host_header + "; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"))
            if self.token is not None:
                extra.append(("Set-Cookie", f"{self._cookie_name()}={self.token}; Path=/; HttpOnly; SameSite=Strict"))
        self.stats["http_served"] += 1
        return self._response(200, body, content_type, extra)

    # -- WebSocket clients -----------------------------------------------------------------------

    async def _handler(self, connection: ServerConnection) -> None:
        with self._lock:
            if len(self._clients) >= self.max_clients:
                full = True
            else:
                full = False
                client = _Client(f"c{next(self._ids)}", connection, self.max_messages_per_s)
                self._clients[client.id] = client
        if full:
            self.stats["ws_refused"] += 1
            await connection.close(1013, "too many clients")
            return
        self.stats["ws_accepted"] += 1
        client.texts.append(protocol.encode_text(
            "welcome", client=client.id,
            limits={"max_frame_bytes": self.max_frame_bytes, "max_cut_points": protocol.MAX_CUT_POINTS,
                    "max_messages_per_s": self.max_messages_per_s}))
        if self._status_text is not None:
            client.texts.append(self._status_text)
        for text in (self._image_text, self._anchors_text):
            if text is not None:
                client.texts.append(text)
        self._give_model(client, self._model_frames)
        client.pose = self._pose_frame
        client.wake.set()
        sender = asyncio.create_task(self._send_loop(client))
        try:
            async for raw in connection:
                self._receive(client, raw)
        except ConnectionClosed:
            pass
        finally:
            sender.cancel()
            with self._lock:
                self._clients.pop(client.id, None)
            if self.on_disconnect is not None:
                try:
                    self.on_disconnect(client.id)
                except Exception:
                    self.stats["handler_errors"] += 1
                    LOG.exception("touch server: on_disconnect failed")

    def _receive(self, client: _Client, raw: str | bytes) -> None:
        if not client.allow():
            self.stats["messages_dropped"] += 1
            self._log.warning("rate", "touch server: client %s over %g messages/s, dropping",
                              client.id, self.max_messages_per_s)
            return
        try:
            message = protocol.parse_client_message(raw)
        except ValueError as error:
            self._refuse_message(client, error)
            return
        self.stats["messages"] += 1
        if message["type"] == "ack":  # flow control, the server's own business
            client.in_flight.discard(message["serial"])
            client.wake.set()
            return
        if message["type"] == "hello":
            client.acks = message["acks"]
            client.in_flight.clear()
        if self.on_message is not None:
            try:
                self.on_message(client.id, message)
            except protocol.MessageRefused as error:
                self._refuse_message(client, error)
            except Exception as error:  # the bridge's bug must not take the server down
                self.stats["handler_errors"] += 1
                self._log.warning("handler", "touch server: on_message failed: %r", error)

    def _refuse_message(self, client: _Client, error: ValueError) -> None:
        """Count, log (rate-limited) and answer (rate-limited) a refused message."""
        self.stats["messages_refused"] += 1
        self._log.warning("bad", "touch server: bad message from %s: %s", client.id, error)
        if client.error_tokens >= 1.0:
            client.error_tokens -= 1.0
            client.texts.append(protocol.encode_text("error", reason=str(error)))
            client.wake.set()

    async def _send_loop(self, client: _Client) -> None:
        connection = client.connection
        try:
            while True:
                await client.wake.wait()
                client.wake.clear()
                # texts, the model, then the latest pose and this client's own frames (structures,
                # caps: the page draws the model without them) in turns -- a slow page, whose pose
                # slot is full again by the time a frame is out, still gets them
                pose_last = False
                while client.model is not None or client.texts or client.may_send_pose() or client.frames:
                    others = bool(client.frames)
                    if client.texts:
                        await connection.send(client.texts.popleft())
                    elif client.model is not None:
                        frame, client.model = client.model, None
                        await connection.send(frame)
                    elif client.may_send_pose() and not (others and pose_last):
                        frame, client.pose = client.pose, None
                        if client.acks:
                            client.in_flight.add(protocol.pose_frame_serial(frame))
                        await connection.send(frame)
                        self.stats["poses_sent"] += 1
                        pose_last = True
                    else:
                        await connection.send(client.frames.pop(next(iter(client.frames))))
                        pose_last = False
        except ConnectionClosed:
            pass
        except asyncio.CancelledError:
            raise

