"""The image beside the model: the bridge reads it, checks it against the model, serves the page a copy.

How the bridge gets the image: its own ``image_path`` parameter (``palpate up --image`` sets it
for the builder and the bridge alike).  The builder checks the image against the labels it
builds from; the bridge reads the file itself, once, and checks it against each model it
receives (a model carries its label grid: ``shape``, ``spacing``, ``origin``, ``direction``).  No
new topic: a 15 MB latched ROS message would cross DDS to every subscriber for one consumer, and
the page fetches the copy over the bridge's page server anyway (``TouchServer.set_image``, in
parts at ``/image/<n>/<k>``).

:class:`ImageFeed` never blocks the bridge nor its pose stream: reading and shrinking the image
(0.4 s of CPU for HVSMR pat4, ~1.5 s for a 512 x 512 x 239 CT) runs in a child process
(``multiprocessing``'s ``spawn``: a fresh interpreter, never a fork of a process with DDS
threads), niced, in a session -- and so, with Linux's autogroups, a scheduling group -- of its
own (:func:`_step_back`); it hands the page's copy back in a temporary ``.npy`` file, and a thread
of the bridge only waits for it.  On a thread of the bridge (before), or in a child of the
bridge's session, it took CPU time the pose stream wanted on a busy 2-core machine and doubled
the stream's p99 jitter at the page's socket while it ran (docs/touch_page.md, *Measured here*).
The model's arrival only compares grids.  A refused image is logged once per model version with
its reason (the reader's own words, from the child), shown in the bridge's diagnostics, and the
page simply gets no image.  :meth:`ImageFeed.close` (the node's shutdown) ends a child still
reading; one whose bridge died unannounced gets SIGTERM (Linux) when the thread that started it
ends.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path
from typing import Callable

__all__ = ["ImageFeed"]

#: How the reader's child starts: a fresh interpreter (``fork`` would copy the DDS threads' state).
START_METHOD = "spawn"
#: The reader's niceness (its own and its group's, :func:`_step_back`): it yields the CPU to the
#: bridge's pose stream and still gets on (19 starved it: 70-90 s for the CT on this 2-core machine
#: at load 6, against 17-19 s at 10 and 5-7 s at 0; an idle machine's CPU it takes whatever the nice).
READER_NICE = 10
#: Whether the reader's child runs in a session (and so an autogroup) of its own (:func:`_step_back`).
SESSION_OF_ITS_OWN = True
#: The errors of a bad image, reported as ``refused: <reason>``; anything else names its type too.
_REFUSALS = (ValueError, OSError, MemoryError)


def _step_back(nice: int, own_session: bool) -> None:
    """Take the CPU only where the bridge does not want it: a niced task of a group of its own.

    ``os.nice`` alone orders the tasks of one scheduling group; with autogroups (Linux's default
    for a desktop or a shell: one group per session) a niced child in the bridge's session still
    spends the *group's* share of the CPU, and the pose stream then waits behind the other
    sessions' work as if the child were not niced.  So the child starts a session (a group) of
    its own and nices that group too.
    """
    if own_session:
        try:
            os.setsid()
            with open("/proc/self/autogroup", "w") as group:  # absent without autogroups
                group.write(str(nice))
        except OSError:
            pass
    os.nice(nice)


def _read_and_shrink(path: str, max_side: int, out: str, parent: int, priority: tuple[int, bool], reply) -> None:
    """The child's work: read ``path``, shrink it, save the copy's voxels to ``out`` (.npy,
    Fortran order: the page's byte order) and send back ``("ok", grid, copy without its voxels,
    who)`` or ``("refused", reason, who)``; ``who``: this process's pid and niceness."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the bridge went before the line above took effect
        os._exit(1)
    _step_back(*priority)
    who = {"pid": os.getpid(), "nice": os.nice(0)}
    import numpy as np

    from dual_model_builder import image

    try:
        volume = image.load_image(path)
        copy = image.downsample(volume, max_side=max_side)
        np.save(out, np.asfortranarray(copy.voxels))
    except _REFUSALS as error:
        reply.send(("refused", str(error), who))
        return
    except Exception as error:  # noqa: BLE001 - a reader's bug: reported, not a silent "loading"
        reply.send(("refused", f"{type(error).__name__}: {error}", who))
        return
    reply.send(("ok", image.Grid.of(volume), dataclasses.replace(copy, voxels=np.zeros((0, 0, 0), np.uint8)), who))


class ImageFeed:
    """See the module docstring.

    Parameters
    ----------
    path : str
        The intensity image.
    publish : callable(body bytes, meta dict)
        Serves the copy (``TouchServer.set_image``).
    log_error, log_info : callable(str)
    max_side : int
        Largest side of the page's copy, in voxels.
    """

    def __init__(self, path: str, *, publish: Callable[[bytes, dict], object], log_error: Callable[[str], None],
                 log_info: Callable[[str], None], max_side: int = 256) -> None:
        self.path = path
        self.name = path.rstrip("/").rsplit("/", 1)[-1]
        self.max_side = max_side
        self._publish = publish
        self._log_error = log_error
        self._log_info = log_info
        self._lock = threading.Lock()
        self._grid = None         # the image's own grid (an ImageVolume without its data)
        self._copy = None         # the page's copy (image.SliceVolume)
        self._model = None
        self._served_for = None   # the grid of the model the copy was served for
        self._refused_versions: set[int] = set()
        self._closed = False
        #: The reader's child process while it runs (None before and after).
        self.process: multiprocessing.process.BaseProcess | None = None
        #: The child's ``{"pid", "nice"}`` once it answered.
        self.reader: dict | None = None
        self.state = "loading"
        self._thread = threading.Thread(target=self._load, name="bridge-image", daemon=True)

    def start(self) -> "ImageFeed":
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def close(self, timeout: float = 2.0) -> None:
        """Stop: end the reader's child if it still runs (SIGTERM, then SIGKILL) and wait for it."""
        with self._lock:
            self._closed = True
            process = self.process
        if process is not None and process.is_alive():
            process.terminate()
            process.join(timeout)
            if process.is_alive():
                process.kill()
        if self._thread.is_alive():
            self._thread.join(timeout)

    @property
    def copy(self):
        """The page's copy (``image.SliceVolume``) once read, else None."""
        with self._lock:
            return self._copy

    def _read(self) -> tuple:
        """Run the child and take its answer: ``("ok", grid, copy)`` or ``("refused", reason)``."""
        import numpy as np

        context = multiprocessing.get_context(START_METHOD)
        with tempfile.TemporaryDirectory(prefix="palpate-image-") as folder:
            out = str(Path(folder) / "copy.npy")
            receive, send = context.Pipe(duplex=False)
            process = context.Process(target=_read_and_shrink, name="bridge-image-reader", daemon=True,
                                      args=(self.path, self.max_side, out, os.getpid(),
                                            (READER_NICE, SESSION_OF_ITS_OWN), send))
            with self._lock:
                if self._closed:
                    return ("refused", "the bridge stopped before the image was read")
                self.process = process
                process.start()
            send.close()
            try:
                answer = receive.recv()
            except EOFError:  # the child ended without a word: killed, or out of memory
                process.join(5.0)
                answer = ("refused", f"the image reader stopped (exit code {process.exitcode})", None)
            finally:
                receive.close()
            process.join(5.0)
            with self._lock:
                self.process = None
            self.reader = answer[-1]
            if answer[0] == "ok":
                return ("ok", answer[1], dataclasses.replace(answer[2], voxels=np.load(out)))
        return answer[:2]

    def _load(self) -> None:
        answer = self._read()
        if self._closed:  # stopped: nothing to say, nothing to serve
            return
        if answer[0] != "ok":
            with self._lock:
                self.state = f"refused: {answer[1]}"
            self._log_error(f"image_path refused: {answer[1]}")
            return
        _, grid, copy = answer
        with self._lock:
            self._grid = grid  # the full data is not kept: only the page's copy
            self._copy = copy
        self._log_info(f"image {self.path}: {'x'.join(map(str, grid.shape))} voxels, page copy "
                       f"{'x'.join(map(str, copy.voxels.shape))} ({copy.voxels.nbytes / 1e6:.1f} MB)")
        self._offer()

    def set_model(self, model) -> None:
        """A model arrived: serve the image if it lies on the model's grid."""
        with self._lock:
            self._model = model
        self._offer()

    def _offer(self) -> None:
        from dual_model_builder import image

        with self._lock:
            model, grid, copy = self._model, self._grid, self._copy
            if model is None or copy is None:
                return
            labels = image.Grid.of(model)
            key = (labels.shape, *(tuple(a.ravel().tolist()) for a in (labels.spacing, labels.origin,
                                                                       labels.direction)))
            if key == self._served_for or model.version in self._refused_versions:
                return
            try:
                image.check_same_grid(grid, labels, name=self.name, what="the model's labels")
            except ValueError as error:
                self._refused_versions.add(model.version)
                self.state = f"refused: {error}"
                refused = str(error)
            else:
                self._served_for = key
                self.state = "served"
                refused = None
        if refused is not None:
            self._log_error(f"image_path refused for model version {model.version}: {refused}")
            return
        self._publish(copy.to_bytes(), {**copy.meta(), "source": self.name})
