"""The image beside the model: the bridge reads it, checks it against the model, serves the page a copy.

How the bridge gets the image: its own ``image_path`` parameter (``palpate up --image`` sets it
for the builder and the bridge alike).  The builder checks the image against the labels it
builds from; the bridge reads the file itself, once, on a thread of its own, and checks it
against each model it receives (a model carries its label grid: ``shape``, ``spacing``,
``origin``, ``direction``).  No new topic: a 15 MB latched ROS message would cross DDS to every
subscriber for one consumer, and the page fetches the copy over the bridge's page server anyway
(``TouchServer.set_image``, in parts at ``/image/<n>/<k>``).

:class:`ImageFeed` never blocks the bridge: reading and shrinking the image (0.4 s for HVSMR
pat4, ~1.5 s for a 512 x 512 x 239 CT) runs on its thread; the model's arrival only compares
grids.  A refused image is logged once per model version with its reason, shown in the bridge's
diagnostics, and the page simply gets no image.
"""

from __future__ import annotations

import threading
from typing import Callable

__all__ = ["ImageFeed"]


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
        self.state = "loading"
        self._thread = threading.Thread(target=self._load, name="bridge-image", daemon=True)

    def start(self) -> "ImageFeed":
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def _load(self) -> None:
        # The readers (nibabel, SimpleITK, scipy) load only in a bridge that shows an image.
        from dual_model_builder import image

        try:
            volume = image.load_image(self.path)
            copy = image.downsample(volume, max_side=self.max_side)
        except (ValueError, OSError, MemoryError) as error:
            with self._lock:
                self.state = f"refused: {error}"
            self._log_error(f"image_path refused: {error}")
            return
        with self._lock:
            self._grid = image.Grid.of(volume)  # the full data is not kept: only the page's copy
            self._copy = copy
        self._log_info(f"image {self.path}: {'x'.join(map(str, volume.shape))} voxels, page copy "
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
