"""What each touch page shows -- its clip planes and hidden structures -- and what follows from it.

A page tells the bridge with a ``view`` message (``protocol``) whenever its clip planes or its
hidden structures change.  :class:`PageViews` keeps the latest per page and

- makes that page's touches respect it: :meth:`PageViews.pick` casts the finger's ray on the
  deformed surface skipping hidden structures' triangles and hits whose rest position the
  planes clip away (``raycast.HitFilter``), so a touch reaches through the opening to what the
  page shows behind it, never what it hides;
- answers it with the caps of its planes (``caps``, one ``PLPC`` frame to that page only).
  Caps are made on a worker thread, newest request per page only: a dragged plane sends many
  views, each cap of the CT heart takes ~50 ms, and the page server's thread must stay free
  for touches.

Threads: :meth:`set_view`, :meth:`forget` and :meth:`pick` run on the page server's thread,
:meth:`set_model` on the executor's; the worker only reads the model it was handed.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import protocol
from .camera import Camera
from .caps import Sections
from .raycast import HitFilter, MeshRaycaster
from .structures import face_structures, structure_table

__all__ = ["PageView", "PageViews"]


@dataclass(frozen=True)
class PageView:
    """One page's view: rest-frame clip planes (K, 4) and hidden structure labels."""

    planes: np.ndarray
    hidden: frozenset[int]


class PageViews:
    """See the module docstring.

    Parameters
    ----------
    send_to : callable(client_id, frame bytes)
        Delivers a cap frame to one page (``TouchServer.send_to``); None: caps are not made.
    """

    def __init__(self, send_to: Callable[[str, bytes], None] | None = None) -> None:
        self.send_to = send_to
        self._lock = threading.Condition()
        self._views: dict[str, PageView] = {}
        self._model = None
        self._face_labels: np.ndarray | None = None
        self._sections: Sections | None = None
        self._jobs: dict[str, tuple[object, np.ndarray]] = {}
        self._worker: threading.Thread | None = None
        self._closed = False
        self.caps_sent = 0

    def set_model(self, model) -> None:
        """A new model version; the pages' views stay (a cut keeps the rest frame) until they
        send new ones, and each page with planes gets this model's caps unasked (its own
        ``view`` after the new model may have reached the bridge before the model did)."""
        table = np.array([entry["label"] for entry in structure_table(model)], dtype=np.int64)
        with self._lock:
            self._model = model
            self._face_labels = table[face_structures(model)]
            self._sections = None
            self._jobs = {client_id: (model, view.planes) for client_id, view in self._views.items()
                          if len(view.planes) and self.send_to is not None}
            if self._jobs:
                self._start_worker()
                self._lock.notify_all()

    def set_view(self, client_id: str, message: dict) -> PageView:
        """Apply a parsed ``view`` message of page ``client_id``.

        Raises
        ------
        protocol.MessageRefused
            It hides a structure the model does not have (the view is not applied).
        """
        with self._lock:
            model = self._model
            if model is None:
                raise ValueError("no dual model yet")
            known = {entry["label"] for entry in structure_table(model)}
            unknown = sorted(set(message["hidden"]) - known)
            if unknown:
                raise protocol.MessageRefused(
                    f"view: unknown structure {', '.join(map(str, unknown))}; this model has "
                    f"{', '.join(str(label) for label in sorted(known))}")
            view = PageView(np.asarray(message["clip"], dtype=np.float64).reshape(-1, 4),
                            frozenset(message["hidden"]))
            self._views[client_id] = view
            if self.send_to is not None:
                self._jobs[client_id] = (model, view.planes)
                self._start_worker()
                self._lock.notify_all()
            return view

    def forget(self, client_id: str) -> None:
        """The page went away."""
        with self._lock:
            self._views.pop(client_id, None)
            self._jobs.pop(client_id, None)

    def view(self, client_id: str) -> PageView | None:
        with self._lock:
            return self._views.get(client_id)

    def hit_filter(self, client_id: str) -> HitFilter | None:
        """What the page's touches must skip, or None when it shows everything."""
        with self._lock:
            view, model, labels = self._views.get(client_id), self._model, self._face_labels
        if view is None or model is None or (not view.hidden and not len(view.planes)):
            return None
        keep = ~np.isin(labels, list(view.hidden)) if view.hidden else None
        return HitFilter(keep_faces=keep, rest_vertices=model.vertices, planes=view.planes)

    def pick(self, mapper, camera: Camera, pixel, skip: HitFilter) -> np.ndarray | None:
        """(3,) first hit on ``mapper``'s deformed surface that ``skip`` keeps, or None."""
        vertices, _ = mapper.deformed()
        hits = MeshRaycaster(vertices, mapper.model.faces, backend="numba").cast(*camera.rays(pixel), skip=skip)
        return hits.points[0].copy() if hits.hit[0] else None

    # -- caps ---------------------------------------------------------------------------------
    def _start_worker(self) -> None:
        if self._worker is None and not self._closed:
            self._worker = threading.Thread(target=self._work, name="bridge-caps", daemon=True)
            self._worker.start()

    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._jobs and not self._closed:
                    self._lock.wait()
                if self._closed:
                    return
                client_id = next(iter(self._jobs))
                model, planes = self._jobs.pop(client_id)
                sections = self._sections
            if sections is None or sections.model is not model:
                sections = Sections(model)  # its voxel lookup: 0.3 s on the CT heart, once per model
                with self._lock:
                    self._sections = sections
            frame = protocol.encode_cap_frame(model.version, list(enumerate(sections.caps(planes))))
            send = self.send_to
            if send is not None:
                send(client_id, frame)
                self.caps_sent += 1

    def close(self) -> None:
        """Stop the worker (within the cap it is making)."""
        with self._lock:
            self._closed = True
            self._lock.notify_all()
            worker, self._worker = self._worker, None
        if worker is not None:
            worker.join(2.0)
