"""Builder node: builds the dual model at start, publishes it latched, and applies cuts.

- publishes ``/dual_model`` (``UInt8MultiArray``, reliable + transient-local, depth 1)
  once per model version, and ``/diagnostics`` (progress, stage times, errors);
- the build runs in a worker thread so the node keeps serving parameters and
  diagnostics meanwhile; a failed build is logged and reported as ERROR, and the
  node stays up;
- with ``output_path`` set, the model is also saved there, and a file saved earlier
  with the same parameters and input is republished instead of rebuilt;
- ``/cut`` (``nav_msgs/Path``) strokes are validated and queued; the same worker applies
  them one after the other through ``dual_model_builder.cut_session.CutSession`` and
  publishes each new version; ``~/undo_cut`` (``std_srvs/Trigger``) queues an undo.  A cut
  that arrives during a build or another cut waits in the queue; none is dropped
  silently (a full queue refuses it with a log line and a diagnostics count).  With
  ``state_dir`` (default ``$XDG_STATE_HOME/palpate``; or beside ``output_path``) the cut
  history and the undo stack are saved there and a restarted node comes back with the
  same cut model.
"""

from __future__ import annotations

import functools
import os
import queue
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from nav_msgs.msg import Path as PathMsg
from std_msgs.msg import UInt8MultiArray
from std_srvs.srv import Trigger

from msgs_py import model_file
from msgs_py.model_file import DualModel
from msgs_py.values import Stroke
from msgs_py import codecs, diagnostics, names, qos
from msgs_py.diagnostics import Level
from msgs_py.node_params import parameter_descriptor
from msgs_py.process import spin_node
from msgs_py.state import default_state_dir, file_stem

REDUCERS = ("shortest", "quadric")
GRAPH_METHODS = ("matching", "greedy")
#: Key in ``build_params`` under which the node records what a saved file was built from.
CACHE_KEY = "builder_node"


@dataclass(frozen=True)
class BuildParams:
    """What the node builds, read once from its ROS parameters."""

    input_path: str
    labels: tuple[int, ...]
    particles: int
    edge_factor: float
    reducer: str
    graph_method: str
    seed: int
    phantom_scale: float
    output_path: str
    state_dir: str = ""
    cut_radius_mm: float = 2.0

    def cache_key(self) -> dict[str, Any]:
        """Everything that determines the model: compared with a saved file's record."""
        key = asdict(self)
        for name in ("output_path", "state_dir", "cut_radius_mm"):
            key.pop(name)
        key["labels"] = sorted(key["labels"])
        if self.input_path:
            path = Path(self.input_path).expanduser().resolve()
            key["input_path"] = str(path)
            try:
                stat = path.stat()
                key["input_stat"] = [stat.st_size, stat.st_mtime_ns]
            except OSError:
                key["input_stat"] = None
        else:
            key.pop("input_path")
        return key


# Read once at start: a change needs a restart, so every parameter is read-only.
_descriptor = functools.partial(parameter_descriptor, read_only=True)


class BuilderNode(Node):
    """ROS 2 adapter around ``dual_model_builder.pipeline.build_dual_model``."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(kwargs.pop("node_name", names.BUILDER_NODE), **kwargs)
        string, integer, double = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_INTEGER,
                                   ParameterType.PARAMETER_DOUBLE)
        self.declare_parameter("input_path", "", _descriptor(
            "Segmented volume (NIfTI, NRRD, MHA/MHD, DICOM folder, .npy/.npz); empty builds the embedded phantom",
            string))
        # An empty list cannot carry its type in YAML or rclpy, so `labels` is declared by
        # type only; unset means "binary mask: every non-zero voxel".
        self.declare_parameter("labels", Parameter.Type.INTEGER_ARRAY, _descriptor(
            "Label values of a label map that form the foreground; unset = binary mask (non-zero voxels)",
            ParameterType.PARAMETER_INTEGER_ARRAY))
        self.declare_parameter("particles", 2100, _descriptor(
            "Target number of graph particles", integer, low=1, high=1_000_000))
        self.declare_parameter("edge_factor", 1.9, _descriptor(
            "Mesh reduction stops when every edge exceeds edge_factor x the initial mean edge length",
            double, low=1.0, high=20.0))
        self.declare_parameter("reducer", "shortest", _descriptor(
            "Mesh reducer", string, constraints=f"one of {', '.join(REDUCERS)}"))
        self.declare_parameter("graph_method", "matching", _descriptor(
            "Graph reduction method", string, constraints=f"one of {', '.join(GRAPH_METHODS)}"))
        self.declare_parameter("seed", 0, _descriptor(
            "Seed of the random tie-breaking (and of the phantom)", integer, low=0, high=2**31 - 1))
        self.declare_parameter("phantom_scale", 1.0, _descriptor(
            "Phantom grid relative to 256 x 256 x 70 (used when input_path is empty; 2.0 = paper scale)",
            double, low=0.2, high=4.0))
        self.declare_parameter("output_path", "", _descriptor(
            "Also save the model here (.npz); a file saved with the same parameters is republished, not rebuilt",
            string))
        self.declare_parameter("state_dir", default_state_dir(), _descriptor(
            "Folder for the cut history and undo stack (restored at start), one history per node and "
            "base model; default $XDG_STATE_HOME/palpate; empty = beside output_path, or not saved",
            string))
        self.declare_parameter("cut_radius_mm", 2.0, _descriptor(
            "Brush radius of a cut [mm]", double, low=0.0, high=50.0))
        self.declare_parameter("cut_queue_size", 16, _descriptor(
            "Most cuts/undos waiting for the worker; further ones are refused and reported", integer,
            low=1, high=1000))
        self.declare_parameter("diagnostics_period_s", 0.5, _descriptor(
            "Period of /diagnostics [s]", double, low=0.05, high=60.0))
        self.declare_parameter("image_path", "", _descriptor(
            "Intensity image (CT/MR) the labels were drawn on, checked against their grid after each build "
            "(the bridge shows it; empty: none); a different grid, a 4-D or non-scalar image is refused with "
            "the reason", string))
        self._image_path: str = self.get_parameter("image_path").value
        self.image_state = "none"
        self.params = self._read_params()
        self._cut_queue_size: int = self.get_parameter("cut_queue_size").value

        self._lock = threading.Lock()
        self._state: dict[str, Any] = {"level": Level.OK, "message": "starting", "stage": "", "fraction": 0.0}
        self._stage_seconds: dict[str, float] = {}
        self._started = time.monotonic()
        self._finished_model: DualModel | None = None
        self.model: DualModel | None = None
        self.published_versions: list[int] = []
        self._jobs: queue.Queue = queue.Queue()
        self._pending_jobs = 0
        self._session: Any = None
        self._cut_counts = {"applied": 0, "no_op": 0, "failed": 0, "refused": 0, "undone": 0}
        self._last_cut = ""
        self._bad = diagnostics.BadInputLog(self.get_logger().warning)

        self._model_pub = self.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, names.DIAGNOSTICS, qos.DIAGNOSTICS)
        # The worker triggers this guard condition; publishing happens on the executor thread.
        self._done = self.create_guard_condition(self._on_build_done)
        self.create_subscription(PathMsg, names.CUT, self._on_cut, qos.CUT)
        self.create_service(Trigger, names.UNDO_CUT, self._handle_undo_cut)
        self.create_timer(self.get_parameter("diagnostics_period_s").value, self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name="dual-model-build", daemon=True)
        self._jobs.put(("build", None))
        self._pending_jobs = 1
        self._worker.start()
        source = self.params.input_path or f"the phantom (scale {self.params.phantom_scale:g})"
        self.get_logger().info(f"building a dual model of {source} with {self.params.particles} particles")

    def _read_params(self) -> BuildParams:
        get = lambda name: self.get_parameter(name).value  # noqa: E731
        try:
            labels = tuple(int(v) for v in get("labels"))
        except ParameterUninitializedException:
            labels = ()
        params = BuildParams(input_path=get("input_path"), labels=labels, particles=get("particles"),
                             edge_factor=get("edge_factor"), reducer=get("reducer"),
                             graph_method=get("graph_method"), seed=get("seed"),
                             phantom_scale=get("phantom_scale"), output_path=get("output_path"),
                             state_dir=get("state_dir"), cut_radius_mm=get("cut_radius_mm"))
        if params.reducer not in REDUCERS:
            raise ValueError(f"reducer must be one of {REDUCERS}, got {params.reducer!r}")
        if params.graph_method not in GRAPH_METHODS:
            raise ValueError(f"graph_method must be one of {GRAPH_METHODS}, got {params.graph_method!r}")
        return params

    # ------------------------------------------------------------------ worker thread

    def _set_state(self, **changes: Any) -> None:
        with self._lock:
            self._state.update(changes)

    def _progress(self, stage: str, fraction: float, message: str) -> None:
        with self._lock:
            self._state.update(stage=stage, fraction=float(fraction), message=f"{stage}: {message}")

    def _work(self) -> None:
        """The worker: the build first, then cuts and undos in arrival order."""
        while True:
            kind, payload = self._jobs.get()
            if kind == "stop":
                return
            try:
                if kind == "build":
                    self._build()
                elif kind == "cut":
                    self._cut(payload)
                elif kind == "undo":
                    self._undo()
            finally:
                with self._lock:
                    self._pending_jobs -= 1
                self._done.trigger()

    def _build(self) -> None:
        params = self.params
        try:
            model = self._load_saved(params)
            if model is not None and not self._has_history(model.version):
                # Nothing to restore: publish the saved model now; the cut session (numba and
                # the cut kernels, ~1 s) loads while the sim already runs on it.
                self._hand_over(model)
                self._done.trigger()
            if model is None:
                model = self._build_new(params)
            self._hand_over(self._open_session(model))
            self._check_image(model)
        except Exception as error:  # noqa: BLE001 - any failure is reported, the node stays up
            detail = f"{type(error).__name__}: {error}"
            self.get_logger().error(f"dual model build failed: {detail}")
            self.get_logger().debug(traceback.format_exc())
            self._set_state(level=Level.ERROR, message=f"build failed: {detail}")

    def _check_image(self, model: DualModel) -> None:
        """Whether ``image_path`` lies on the grid of the labels ``model`` was built from (after the
        model is handed over: the check reads the whole image and must not delay it)."""
        if not self._image_path:
            return
        from dual_model_builder.image import Grid, check_same_grid, load_image  # readers: as in _build_new

        name = Path(self._image_path).name
        try:
            check_same_grid(Grid.of(load_image(self._image_path)), Grid.of(model), name=name)
        except ValueError as error:
            self.image_state = f"refused: {error}"
            self.get_logger().error(f"image_path refused: {error}")
            return
        self.image_state = "ok"
        self.get_logger().info(f"image {name} lies on the labels' grid")

    def _hand_over(self, model: DualModel) -> None:
        """Give ``model`` to the executor to publish (``_on_build_done``)."""
        with self._lock:
            self._finished_model = model
            self._stage_seconds = dict(model.build_report.get("stages", {}))
            self._state.update(level=Level.OK, stage="done", fraction=1.0,
                               message=f"model version {model.version} ready")

    def _has_history(self, base_version: int) -> bool:
        history = self.history_path(base_version)
        return history is not None and history.is_file()

    # ------------------------------------------------------------------ cuts (worker thread)

    def history_path(self, base_version: int) -> Path | None:
        """Where the cut history of the base model ``base_version`` is saved:
        ``<state_dir>/<node>-cuts-<version>.json``, else beside ``output_path``, else nowhere."""
        if self.params.state_dir:
            name = f"{file_stem(self.get_fully_qualified_name())}-cuts-{base_version:08x}.json"
            return Path(self.params.state_dir).expanduser() / name
        if self.params.output_path:
            out = Path(self.params.output_path).expanduser()
            return out.with_name(out.stem + ".cuts.json")
        return None

    def _open_session(self, model: DualModel) -> DualModel:
        """Wrap the built model in a cut session (restoring a saved history); the current model.

        With a history on disk the undo stack is spilled beside it (``<history>.undo/``), so
        only the base and the current model stay in memory however many cuts are made."""
        try:  # numba and the cut kernels load here (after a saved model without cuts is published)
            from dual_model_builder.cut_session import CutSession
        except ImportError as error:
            self.get_logger().warning(f"cuts are unavailable: {error}")
            return model
        history = self.history_path(model.version)
        disk = {}
        if history is not None:
            disk = {"history_path": history, "keep_models": 1,
                    "spill_dir": history.with_name(history.name + ".undo")}
        try:
            if history is not None:
                history.parent.mkdir(parents=True, exist_ok=True)
            self._session = CutSession(model, **disk)
        except (OSError, ValueError) as error:
            # An unreadable history must not cost the model: start uncut, keep the file.
            self.get_logger().error(f"cut history {history} not restored: {error}; starting uncut, "
                                    "cuts are not saved")
            self._session = CutSession(model)
        current = self._session.model
        restored = getattr(self._session, "restored", "")
        if restored:
            self.get_logger().info(f"cut history {history}: {restored} (model version {current.version})")
        return current

    def _cut(self, stroke: Stroke) -> None:
        session = self._session
        if session is None:
            self._cut_counts["failed"] += 1
            self._last_cut = "refused: no model to cut (the build failed or cuts are unavailable)"
            self.get_logger().error(f"cut {self._last_cut}")
            self._set_state(level=Level.ERROR, message=f"cut {self._last_cut}")
            return
        self._set_state(stage="cut", fraction=0.0, message=f"cutting along {stroke.points.shape[0]} points")
        start = time.perf_counter()
        try:
            result = session.apply(stroke,
                                   radius=self.params.cut_radius_mm * 1e-3)
        except Exception as error:  # noqa: BLE001 - reported; the node and the model stay
            self._cut_counts["failed"] += 1
            self._last_cut = f"failed: {type(error).__name__}: {error}"
            self.get_logger().error(f"cut {self._last_cut}")
            self._set_state(level=Level.WARN if isinstance(error, ValueError) else Level.ERROR,
                            stage="cut", fraction=1.0, message=f"cut {self._last_cut}")
            return
        seconds = time.perf_counter() - start
        model = getattr(result, "model", None) or session.model
        summary = result.summary() if hasattr(result, "summary") else str(result)
        changed = self.model is None or model.version != self.model.version
        self._cut_counts["applied" if changed else "no_op"] += 1
        self._last_cut = f"{summary} ({seconds:.2f} s)"
        self.get_logger().info(f"cut: {self._last_cut}")
        with self._lock:
            self._stage_seconds = {**self._stage_seconds, "cut": seconds}
            self._state.update(level=Level.OK, stage="cut", fraction=1.0,
                               message=f"cut: {self._last_cut}" if changed else f"cut changed nothing: {summary}")
            if changed:
                self._finished_model = model

    def _undo(self) -> None:
        session = self._session
        try:
            model = session.undo()
        except Exception as error:  # noqa: BLE001 - reported
            self._last_cut = f"undo failed: {type(error).__name__}: {error}"
            self.get_logger().warning(self._last_cut)
            self._set_state(level=Level.WARN, message=self._last_cut)
            return
        self._cut_counts["undone"] += 1
        self._last_cut = f"undone: back to model version {model.version}"
        self.get_logger().info(self._last_cut)
        with self._lock:
            self._finished_model = model
            self._state.update(level=Level.OK, stage="undo", fraction=1.0, message=self._last_cut)

    def _load_saved(self, params: BuildParams) -> DualModel | None:
        if not params.output_path or not Path(params.output_path).is_file():
            return None
        try:
            saved = model_file.load(params.output_path)
        except ValueError as error:
            self.get_logger().warning(f"{params.output_path}: unreadable saved model, rebuilding ({error})")
            return None
        if saved.build_params.get(CACHE_KEY) != params.cache_key():
            self.get_logger().info(f"{params.output_path} was built with other parameters or input; rebuilding")
            return None
        self.get_logger().info(f"republishing {params.output_path} (model version {saved.version})")
        self._set_state(stage="load", fraction=1.0, message=f"loaded {params.output_path}")
        return saved

    def _build_new(self, params: BuildParams) -> DualModel:
        from dual_model_builder.pipeline import build_dual_model  # numba import: off the node's start path

        self._set_state(stage="load_volume", fraction=0.0, message="loading the volume")
        start = time.perf_counter()
        if params.input_path:  # the readers load only when a build needs them (as the pipeline above)
            from dual_model_builder.volume import load_volume

            volume = load_volume(params.input_path, labels=list(params.labels) or None)
        else:  # scipy.ndimage: only when a build needs it
            from dual_model_builder.phantom import make_phantom

            volume = make_phantom(scale=params.phantom_scale, seed=params.seed)
        load_seconds = time.perf_counter() - start
        model = build_dual_model(volume, particles=params.particles, edge_factor=params.edge_factor,
                                 reducer=params.reducer, graph_method=params.graph_method, seed=params.seed,
                                 progress=self._progress)
        report = dict(model.build_report)
        report["stages"] = {"load_volume": load_seconds, **report.get("stages", {})}
        # build_params is not part of the version hash: recording the inputs keeps the version.
        model = model.replace(build_params={**model.build_params, CACHE_KEY: params.cache_key()},
                              build_report=report)
        if params.output_path:
            model_file.save(model, params.output_path)
            self.get_logger().info(f"saved model version {model.version} to {params.output_path}")
        return model

    # ------------------------------------------------------------------ executor thread

    def _on_cut(self, msg: PathMsg) -> None:
        try:
            stroke = codecs.cut_from_msg(msg)
        except ValueError as error:
            self._bad.report("malformed_cut", str(error))
            self._cut_counts["refused"] += 1
            return
        if stroke.frame_id and stroke.frame_id != names.DEFAULT_FRAME_ID:
            self._bad.report("wrong_frame", f"cut in frame {stroke.frame_id!r}, expected {names.DEFAULT_FRAME_ID!r}")
            self._cut_counts["refused"] += 1
            return
        if not self._queue_job("cut", stroke):
            self._bad.report("cut_queue_full", f"{self._cut_queue_size} cuts already wait; this one is refused")
            self._cut_counts["refused"] += 1

    def _queue_job(self, kind: str, payload: Any) -> bool:
        with self._lock:
            if self._pending_jobs >= self._cut_queue_size + 1:  # + the job running now
                return False
            self._pending_jobs += 1
        self._jobs.put((kind, payload))
        return True

    def _handle_undo_cut(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self._lock:
            busy = self._pending_jobs
        if self._session is None and not busy:
            response.success, response.message = False, "no cut model (the build failed or cuts are unavailable)"
            return response
        if not self._queue_job("undo", None):
            response.success, response.message = False, "the cut queue is full; undo refused"
            return response
        response.success = True
        response.message = "undo queued" + (f" behind {busy} job(s)" if busy else "")
        return response

    def _on_build_done(self) -> None:
        with self._lock:
            model, self._finished_model = self._finished_model, None
        if model is None:
            self._publish_diagnostics()
            return
        self.publish_model(model)

    def publish_model(self, model: DualModel) -> None:
        """Publish ``model`` on ``/dual_model`` unless it is the version latched there now.

        An undo publishes an earlier version again: it becomes the latched one.
        """
        previous, self.model = self.model, model
        if previous is not None and previous.version == model.version and self.published_versions:
            return
        self._model_pub.publish(codecs.model_to_msg(model))
        self.published_versions.append(model.version)
        self.get_logger().info(f"published model version {model.version}: {model.n_particles} particles, "
                               f"{model.n_vertices} vertices, {model.faces.shape[0]} triangles")
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        with self._lock:
            state = dict(self._state)
            stages = dict(self._stage_seconds)
        values: dict[str, Any] = {"stage": state["stage"], "fraction": state["fraction"],
                                  "elapsed_s": time.monotonic() - self._started,
                                  "input": self.params.input_path or "phantom",
                                  "particles_target": self.params.particles}
        values.update({f"stage_s.{name}": seconds for name, seconds in stages.items()})
        values.update({f"cuts.{name}": count for name, count in self._cut_counts.items()})
        values.update(jobs_pending=self._pending_jobs, last_cut=self._last_cut or "none",
                      bad_input_total=self._bad.total, image=self.image_state)
        if self.model is not None:
            values.update(model_version=self.model.version, particles=self.model.n_particles,
                          vertices=self.model.n_vertices, faces=int(self.model.faces.shape[0]))
        status = diagnostics.status(f"{self.get_name()}: build", state["level"], state["message"], values)
        self._diagnostics_pub.publish(diagnostics.diagnostic_array([status], self.get_clock().now().to_msg()))

    @property
    def building(self) -> bool:
        """True while the worker has a build, cut or undo to finish."""
        with self._lock:
            return self._pending_jobs > 0

    def destroy_node(self) -> None:
        self._jobs.put(("stop", None))
        super().destroy_node()


def main(args: Sequence[str] | None = None) -> int:
    node = spin_node(BuilderNode, args, name=names.BUILDER_NODE)  # with BLAS threads and malloc thresholds: see msgs_py.process
    if node is not None and node.building:
        # A kernel mid-build cannot be interrupted; the result is not wanted any more.
        os._exit(0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
