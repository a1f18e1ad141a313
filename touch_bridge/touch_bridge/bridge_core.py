"""The bridge's logic without ROS: input sources in, contract events out, frames to the viewers.

:class:`BridgeCore` keeps a :class:`~touch_bridge.mapping.TouchMapper` on the
current model and the latest particle poses, and

- turns touch-page messages (already parsed by ``protocol.parse_client_message``)
  into touch events and cut strokes; touch ids are ``web<n>/<pointerId>`` so
  fingers of different pages never collide, and a page that goes away has its
  held touches ended (its pins stay: they are meant to outlive the finger);
- plays scripted strokes (:class:`~touch_bridge.script.ScriptPlayer`) and
  Rerun viewer clicks (:class:`~touch_bridge.viewer_input.ViewerClickInput`)
  through the same mapper;
- on every pose frame skins the surface once (vertices + normals, shared with
  ray casting for the next touch), logs the frame to Rerun and sends the poses
  and the touch markers to the page, timing each part (:class:`FrameCost`);
- keeps the sim's anchors (:class:`~touch_bridge.anchors.AnchorBook`) and shows
  the current model's on the page and in Rerun, their total reaction force
  beside the touches' forces.

The bridge node wires ``emit_touch`` / ``emit_cut`` to the ``/touch`` and
``/cut`` publishers; tests and benchmarks wire them to lists.  Every method is
safe to call from the page server's thread and the ROS executor's thread at once.
"""

from __future__ import annotations

import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from .camera import Camera
from msgs_py.values import BEGIN, END, MOVE, Stroke, TouchEvent

from . import protocol
from .anchors import Anchor, AnchorBook, amend_with_pericardium
from .mapping import TouchMapper
from .page_views import PageViews
from .script import Script, ScriptPlayer
from .skin import make_skinner

PAGE_PREFIX = "web"
_CLIENT_ID = re.compile(r"c(\d+)")


class PageSink(Protocol):
    def send_model(self, model) -> None: ...
    def send_to(self, client_id: str, frame: bytes) -> None: ...
    def send_poses(self, version: int, positions: np.ndarray, orientations: np.ndarray) -> None: ...
    def send_status(self, status: dict) -> None: ...
    def send_anchors(self, version: int, anchors: tuple[Anchor, ...]) -> None: ...


def page_prefix(client_id: str) -> str:
    """Touch-id prefix of a page client: ``"c3"`` -> ``"web3/"``."""
    match = _CLIENT_ID.fullmatch(client_id)
    return f"{PAGE_PREFIX}{match.group(1) if match else '-' + client_id}/"


@dataclass
class FrameCost:
    """Seconds spent on one pose frame, by part."""

    skin: float = 0.0
    rerun: float = 0.0
    page: float = 0.0
    total: float = 0.0


@dataclass
class BridgeStats:
    frames: int = 0
    stale_poses: int = 0
    page_messages: int = 0
    page_misses: int = 0
    page_errors: int = 0
    costs: deque = field(default_factory=lambda: deque(maxlen=600))
    last_error: str = ""


class _CappedSkinner:
    """Runs a (numba-parallel) skinner with at most ``threads`` threads in the calling thread.

    On a loaded machine a parallel region waits for its slowest worker to be
    scheduled: measured here (2 cores, load 8), one 7 k-vertex skin took
    0.3 ms single-threaded and 25-900 ms with two threads.  The bridge has
    little work per frame, so one thread is the robust default.
    """

    def __init__(self, skinner, threads: int) -> None:
        self.skinner = skinner
        self.threads = threads

    def skin(self, positions, orientations):
        _cap_numba_threads(self.threads)
        return self.skinner.skin(positions, orientations)


def _cap_numba_threads(threads: int) -> None:
    if threads:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))


class BridgeCore:
    """See the module docstring.

    Parameters
    ----------
    emit_touch : callable(TouchEvent)
        Receives every touch event (begin / move / end / pin / unpin).
    emit_cut : callable(Stroke)
        Receives every cut stroke.
    view : RerunView, optional
        Gets a frame per pose message (every ``rerun_every``-th).
    page : object with send_model / send_poses / send_status, optional
        The touch page server.
    skinner_factory : callable(model) -> skinner, optional
        Passed to :class:`TouchMapper`.
    backend : {"auto", "embree", "numba"}
        Ray casting.  ``"auto"``: brute-force numba for touch picks on the
        deformed surface (one ray, no per-frame BVH build) and Embree, when
        installed, for cut strokes on the rest surface; otherwise both use the
        given backend.
    rerun_every : int
        Log every n-th pose frame to Rerun (1 = all).
    skin_threads : int
        Threads of the default skinner (1: serial kernels; N: their parallel twins; 0:
        auto, by the mesh's size and timing), and the cap of numba's threads for the
        bridge's other kernels in the calling thread (0 = numba's default).
    """

    def __init__(self, *, emit_touch: Callable[[TouchEvent], None], emit_cut: Callable[[Stroke], None],
                 view=None, page: PageSink | None = None, skinner_factory=None, backend: str = "auto",
                 rerun_every: int = 1, skin_threads: int = 1) -> None:
        if not (isinstance(rerun_every, int) and rerun_every >= 1):
            raise ValueError(f"bridge: rerun_every must be an integer >= 1, got {rerun_every!r}")
        if not (isinstance(skin_threads, int) and skin_threads >= 0):
            raise ValueError(f"bridge: skin_threads must be an integer >= 0, got {skin_threads!r}")
        factory = (skinner_factory if skinner_factory is not None
                   else lambda model: make_skinner(model, threads=skin_threads))
        self.skin_threads = skin_threads
        # The deformed surface changes every frame, so a BVH would be rebuilt for each
        # touch-down: at the paper's size (120 k triangles) Embree's build plus one ray took
        # 82 ms here, the brute-force numba kernel 1.3 ms for the one ray a touch needs.
        # Cuts cast many rays on the *rest* surface, built once, where Embree pays off.
        self.mapper = TouchMapper(skinner_factory=lambda model: _CappedSkinner(factory(model), skin_threads),
                                  backend=backend, pick_backend="numba" if backend == "auto" else backend)
        self.view = view
        self.page = page
        self.views = PageViews(send_to=self._send_to_page)
        self.rerun_every = rerun_every
        self.stats = BridgeStats()
        self._emit_touch = emit_touch
        self._emit_cut = emit_cut
        self._lock = threading.RLock()
        self._players: list[tuple[ScriptPlayer, float]] = []
        self._status_sent = False  # a status with touches or anchor forces went out: the next clears it
        self.anchors = AnchorBook()
        self._anchors_shown: tuple[Anchor, ...] = ()
        self._rate_times: deque[float] = deque(maxlen=120)
        self._forces: dict[str, tuple[np.ndarray, float]] = {}  # id -> (N, arrival time)

    # -- model and poses -----------------------------------------------------------------------
    @property
    def model(self):
        return self.mapper.model

    def set_model(self, model) -> None:
        """A new model version.

        The sim ends held touches itself when it swaps models and re-attaches
        pins, so here held touches are forgotten silently and pins are kept
        (the page can still unpin them).
        """
        with self._lock:
            old = self.mapper.model
            if old is not None and old.version == model.version:
                return
            if self.page is not None:  # first: the page's build overlaps the mapper's (its skinner)
                self.page.send_model(model)
            self.mapper.set_model(model, end_touches=True)
            self.views.set_model(model)
            if self.view is not None:
                self.view.set_model(model)
            self._show_anchors()

    def on_poses(self, version: int, positions: np.ndarray, orientations: np.ndarray, *,
                 step_ms: float | None = None) -> FrameCost | None:
        """One ``/particle_poses`` frame; None (and counted) if it is not for the current model."""
        start = time.perf_counter()
        with self._lock:
            model = self.mapper.model
            if model is None or version != model.version:
                self.stats.stale_poses += 1
                return None
            cost = FrameCost()
            self.mapper.set_poses(positions, orientations)
            vertices, normals = self.mapper.deformed()
            t_skin = time.perf_counter()
            cost.skin = t_skin - start
            self.stats.frames += 1
            now = time.monotonic()
            self._rate_times.append(now)
            held, pinned = self.mapper.targets()
            if self.view is not None and self.stats.frames % self.rerun_every == 0:
                previous = self.stats.costs[-1].total * 1e3 if self.stats.costs else None
                self.view.log_frame(vertices, normals, positions=positions, touches=held, pins=pinned,
                                    step_ms=step_ms, rate_hz=self.pose_rate_hz(), bridge_ms=previous,
                                    forces=self.forces(now))
            t_rerun = time.perf_counter()
            cost.rerun = t_rerun - t_skin
            if self.page is not None:
                self.page.send_poses(version, positions, orientations)
                markers, forces = self.touch_markers(), self.forces()
                anchors_mN = self.anchor_force_mN(forces)
                if markers or anchors_mN is not None or self._status_sent:
                    extra = {} if anchors_mN is None else {"anchors_mN": anchors_mN}
                    self.page.send_status(amend_with_pericardium({"touches": markers, **extra}, forces))
                    self._status_sent = bool(markers) or anchors_mN is not None
            end = time.perf_counter()
            cost.page = end - t_rerun
            cost.total = end - start
            self.stats.costs.append(cost)
            return cost

    def pose_rate_hz(self) -> float | None:
        times = self._rate_times
        if len(times) < 2 or times[-1] == times[0]:
            return None
        return (len(times) - 1) / (times[-1] - times[0])

    def touch_markers(self) -> list[dict[str, Any]]:
        """Touches for the page to draw: ``[{"id", "target": [3], "pinned", "force_mN"}]``
        (``force_mN``: the sim's reaction force, when it has reported one)."""
        forces = self.forces()
        return [{"id": tid, "target": s.target.tolist(), "pinned": s.pinned,
                 **({"force_mN": round(float(np.linalg.norm(forces[tid][1])) * 1e3, 2)} if tid in forces else {})}
                for tid, s in self.mapper.touch_states().items()]

    # -- forces --------------------------------------------------------------------------------
    #: A force not renewed for this long is no longer shown [s].
    FORCE_MAX_AGE_S = 0.5

    def on_force(self, touch_id: str, force: np.ndarray) -> None:
        """The sim's reaction force (N, model frame) of ``touch_id`` (any touch, any source)."""
        force = np.asarray(force, dtype=np.float64)
        with self._lock:
            if float(np.linalg.norm(force)) == 0.0:
                self._forces.pop(touch_id, None)  # the sim's last word on an ended touch
            else:
                self._forces[touch_id] = (force, time.monotonic())

    def forces(self, now: float | None = None) -> dict[str, tuple[np.ndarray | None, np.ndarray]]:
        """``{id: (point or None, force N)}`` of the recent forces; the point is the touch's
        target where this bridge drives the touch, an anchor's centre for a shown anchor."""
        now = time.monotonic() if now is None else now
        with self._lock:
            states = self.mapper.touch_states()
            anchors = {anchor.anchor_id: anchor for anchor in self._anchors_shown}
            recent = {tid: force for tid, (force, at) in self._forces.items() if now - at <= self.FORCE_MAX_AGE_S}
        return {tid: (states[tid].target if tid in states else anchors[tid].centre if tid in anchors else None, force)
                for tid, force in recent.items()}

    # -- anchors -------------------------------------------------------------------------------
    def on_anchors(self, version: int, anchors) -> bool:
        """The sim's anchors (``msgs_py.anchors.anchors_from_msg``: model version, anchors).

        Returns True when they are the current model's (shown now), False when they wait for
        their model (:class:`~touch_bridge.anchors.AnchorBook`).

        Raises
        ------
        ValueError
            Naming what is wrong with them; what is shown stays.
        """
        with self._lock:
            self.anchors.receive(version, anchors)
            self._show_anchors()
            model = self.mapper.model
            return model is not None and model.version == self.anchors.version

    def anchors_shown(self) -> tuple[Anchor, ...]:
        """The anchors shown with the current model."""
        with self._lock:
            return self._anchors_shown

    def anchor_force_mN(self, forces: dict | None = None) -> float | None:
        """The magnitude of the sum of the shown anchors' recent reaction forces [mN], or None
        when the sim reports none (``forces``: :meth:`forces`, taken now when not given)."""
        forces = {tid: force for tid, (_, force) in (self.forces() if forces is None else forces).items()}
        total = AnchorBook.total_force(self.anchors_shown(), forces)
        return None if total is None else round(float(np.linalg.norm(total)) * 1e3, 2)

    def _show_anchors(self) -> None:
        """Send what the book says to show with the current model, where it changed (under the lock)."""
        model = self.mapper.model
        shown = self.anchors.shown(model.version if model is not None else None)
        if shown is self._anchors_shown:  # the book hands out one tuple per message
            return
        self._anchors_shown = shown
        if self.page is not None and model is not None:
            self.page.send_anchors(model.version, shown)
        if self.view is not None:
            self.view.set_anchors(shown)

    # -- touch page ----------------------------------------------------------------------------
    def on_page_message(self, client_id: str, message: dict) -> None:
        """A parsed page message (``protocol.parse_client_message``); bad content is counted, not raised."""
        self.stats.page_messages += 1
        _cap_numba_threads(self.skin_threads)
        try:
            self._page_message(client_id, message)
        except (ValueError, KeyError, TypeError) as error:
            self.stats.page_errors += 1
            self.stats.last_error = f"page {client_id}: {error}"
            if isinstance(error, protocol.MessageRefused):
                raise  # the server answers the page with the reason

    def _page_message(self, client_id: str, message: dict) -> None:
        kind = message.get("type")
        prefix = page_prefix(client_id)
        if kind == "hello":
            return
        if self.mapper.model is None:
            raise ValueError("no dual model yet")
        if kind == "touch":
            touch_id = prefix + str(message["id"])
            phase = message["phase"]
            if phase in ("up", "cancel"):
                self._emit(self.mapper.end(touch_id))
                return
            camera = Camera.from_dict(message["camera"])
            pixel = (message["x"], message["y"])
            if phase == "down":
                if touch_id in self.mapper.touches:
                    # a repeated down (lost up): end the old touch first
                    self._emit(self.mapper.end(touch_id))
                    if touch_id in self.mapper.touches:
                        raise ValueError(f"touch {touch_id!r} is pinned; unpin it before reusing its id")
                skip = self.views.hit_filter(client_id)
                if skip is None:
                    event = self.mapper.begin(touch_id, camera, pixel)
                else:  # what the page clips away or hides cannot be grabbed
                    point = self.views.pick(self.mapper, camera, pixel, skip)
                    event = None if point is None else self.mapper.begin_at(touch_id, point)
                if event is None:
                    self.stats.page_misses += 1
                self._emit(event)
            else:
                self._emit(self.mapper.move(touch_id, camera, pixel))
        elif kind == "pin":
            self._emit(self.mapper.pin(prefix + str(message["id"])))
        elif kind == "unpin":
            self._emit(self.mapper.unpin(prefix + str(message["id"])))
        elif kind == "clear_pins":
            for event in self.mapper.unpin_all():
                self._emit(event)
        elif kind == "view":
            self.views.set_view(client_id, message)
        elif kind == "cut":
            stroke = self.mapper.cut(Camera.from_dict(message["camera"]), np.asarray(message["points"]))
            if stroke is None:
                self.stats.page_misses += 1
            else:
                self._emit_cut(stroke)
        else:
            raise ValueError(f"unknown page message type {kind!r}")

    def on_page_disconnect(self, client_id: str) -> list[TouchEvent]:
        """A page went away: end its held touches (pins stay)."""
        self.views.forget(client_id)
        events = self.mapper.end_all(prefix=page_prefix(client_id))
        for event in events:
            self._emit(event)
        return events

    # -- other sources -------------------------------------------------------------------------
    def play(self, script: Script, *, now: float | None = None, prefix: str = "script/") -> ScriptPlayer:
        """Start playing ``script`` (advanced by :meth:`tick`)."""
        if self.mapper.model is None:
            raise ValueError("bridge: a script needs a dual model first")
        player = ScriptPlayer(script, self.mapper, prefix=prefix)
        with self._lock:
            self._players.append((player, time.monotonic() if now is None else now))
        return player

    @property
    def playing(self) -> bool:
        with self._lock:
            return bool(self._players)

    def tick(self, now: float | None = None) -> int:
        """Run the scripts' due commands; returns how many events went out."""
        now = time.monotonic() if now is None else now
        _cap_numba_threads(self.skin_threads)
        count = 0
        with self._lock:
            players = list(self._players)
        for player, started in players:
            for event in player.due(now - started):
                count += 1
                if isinstance(event, Stroke):
                    self._emit_cut(event)
                    if self.view is not None:
                        self.view.log_cut(event.points)
                else:
                    self._emit(event)
            if player.done:
                with self._lock:
                    self._players = [p for p in self._players if p[0] is not player]
        return count

    def on_viewer_click(self, actions: list[tuple[str, str, np.ndarray | None]]) -> None:
        """Run :class:`~touch_bridge.viewer_input.ViewerClickInput` actions (begin / move / end at 3-D points)."""
        _cap_numba_threads(self.skin_threads)
        for kind, touch_id, point in actions:
            if kind == BEGIN:
                if touch_id in self.mapper.touches:
                    self._emit(self.mapper.end(touch_id))
                self._emit(self.mapper.begin_at(touch_id, point))
            elif kind == MOVE:
                self._emit(self.mapper.move_to(touch_id, point))
            elif kind == END:
                self._emit(self.mapper.end(touch_id))

    def held_touch_ids(self) -> list[str]:
        """Ids of the touches whose finger is down (pinned or not)."""
        return [tid for tid, state in self.mapper.touch_states().items() if state.down]

    def end_held(self) -> list[TouchEvent]:
        """Lift every held touch; pins stay (they are meant to outlive the finger)."""
        events = self.mapper.end_all()
        for event in events:
            self._emit(event)
        return events

    def _send_to_page(self, client_id: str, frame: bytes) -> None:
        if self.page is not None:
            self.page.send_to(client_id, frame)

    def close(self) -> None:
        """Stop the caps' worker thread (the bridge's other parts have no threads of their own)."""
        self.views.close()

    def end_all(self) -> None:
        """Lift every held touch and release every pin (shutdown)."""
        for event in self.mapper.unpin_all() + self.mapper.end_all():
            self._emit(event)

    def _emit(self, event: TouchEvent | None) -> None:
        if event is not None:
            self._emit_touch(event)
