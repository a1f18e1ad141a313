"""Rerun live view of the deforming heart (no ROS).

What is logged (entity paths under ``/heart`` and ``/stats``):

========================  ==================  =============================================
entity                    archetype           when
========================  ==================  =============================================
``heart/surface``         ``Mesh3D``          topology (triangle indices, colour) once per
                                              model version; positions + normals per frame
``heart/graph``           ``LineStrips3D``    per frame: one strip per graph edge
``heart/particles``       ``Points3D``        per frame: particle positions
``heart/touches``         ``Points3D``        per frame: virtual particles (held touches)
``heart/pins``            ``Points3D``        per frame: pinned virtual particles
``heart/anchors``         ``Points3D``        with the first frame after the sim's anchors
                                              change: their held points (they stay put)
``heart/forces``          ``Arrows3D``        per frame: each touch's, pin's and anchor's
                                              reaction force at its point (an anchor's
                                              centre); ``forces/<id>`` plots it in mN
``heart/cuts``            ``LineStrips3D``    each cut stroke, when it is sent
``stats/step_ms`` …       ``Scalars``         per frame: sim step time, pose rate, bridge
                                              frame cost
========================  ==================  =============================================

Everything goes on the ``frame`` (sequence) and ``time`` (duration since the
view started) timelines.  The topology is logged *on the timeline*, at the
first frame of each model version, rather than as static data: a cut changes
the triangle count, and static data would shadow every earlier frame, so a
saved recording could no longer be scrubbed back past a cut.  It is still sent
once per version; per frame only ``Mesh3D.from_fields(vertex_positions,
vertex_normals)`` travels (the viewer does not compute normals).

Sinks (``mode``): ``"memory"`` (tests; :meth:`RerunView.drain`), ``"save"``
(an ``.rrd`` file), ``"spawn"`` (the native viewer, from this environment's
``rerun`` executable), ``"serve"`` (the web viewer: a ``rerun --serve-web
--bind 127.0.0.1`` child process, so nothing listens beyond loopback —
``rr.serve_grpc`` would bind all interfaces) and ``"none"``.

The served web viewer doubles as an input device: see
:mod:`touch_bridge.viewer_input` (its own page with the viewer's events wired
back, and clicks to touches).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path
from urllib.parse import quote

import numpy as np

from msgs_py.anchors import ANCHOR_COLOUR

from .skin import vertex_normals
from .structures import structure_colours, structure_legend

MODES = ("none", "memory", "save", "spawn", "serve")
TIMELINE = "frame"
CLOCK = "time"
_SURFACE_RGBA = (214, 96, 90, 255)
_GRAPH_RGBA = (90, 160, 220, 160)
_PARTICLE_RGBA = (60, 120, 200, 255)
_TOUCH_RGBA = (250, 210, 40, 255)
_FORCE_RGBA = (255, 255, 255, 255)
#: Length of a force arrow per newton [m/N]: 10 mN draws 1 mm.
FORCE_ARROW_M_PER_N = 0.1
_PIN_RGBA = (40, 220, 120, 255)
_ANCHOR_RGBA = tuple(round(255 * c) for c in ANCHOR_COLOUR)
_CUT_RGBA = (255, 255, 255, 255)


_PR_SET_PDEATHSIG = 1


def death_signal_preexec(sig: int = 15):
    """A ``preexec_fn`` that makes the child get ``sig`` when this process dies (Linux).

    Uses ``prctl(PR_SET_PDEATHSIG)`` through ctypes, looked up here in the parent so
    that the child, between fork and exec, only calls it.  The kernel sends the signal
    when the *thread* that forked the child exits, so start children from a thread that
    lives as long as the process (the node's main thread).  Returns None where there is
    no ``prctl`` (not Linux): then only :meth:`RerunView.close` and the process group
    stop the child.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


def rerun_executable() -> str:
    """The ``rerun`` viewer binary of this environment (the wheel's own, not whatever is on PATH)."""
    try:
        import rerun_cli
    except ImportError:  # pragma: no cover - the wheel always ships it
        rerun_cli = None
    if rerun_cli is not None:
        binary = Path(rerun_cli.__file__).resolve().parent / "rerun"
        if binary.is_file():
            return str(binary)
    beside = Path(sys.executable).parent / "rerun"
    if beside.is_file():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise ValueError("rerun view: no rerun executable found (pip install rerun-sdk)")
    return found


def _free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def _wait_listening(host: str, port: int, deadline: float, process: subprocess.Popen | None = None) -> None:
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise ValueError(f"rerun view: the viewer process exited early (code {process.returncode})")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise ValueError(f"rerun view: nothing listens on {host}:{port} after the start-up timeout")


class RerunView:
    """Logs a dual model and its deformation to Rerun.

    Parameters
    ----------
    model : DualModel or None
        The model to show; may be set later with :meth:`set_model`.
    mode : {"none", "memory", "save", "spawn", "serve"}
        Where the data goes (see the module docstring).
    save_path : str or Path
        The ``.rrd`` file for ``mode="save"``.
    application_id : str
        Rerun application id (the blueprint is stored per application).
    host : str
        Bind address of the served web viewer; loopback by default.
    grpc_port, web_port : int
        Ports of the served web viewer (0 picks free ones), or of the spawned
        viewer (``grpc_port``; 0 means Rerun's default 9876).
    show_graph : bool
        Log the graph as line strips.
    graph_every : int
        Log the graph every n-th frame only: 7 600 edges as line strips cost
        ~4 ms per frame here, the surface ~0.6 ms (see docs/bridge.md).
    start_timeout_s : float
        How long to wait for a spawned or served viewer to listen.
    """

    def __init__(self, model=None, *, mode: str = "memory", save_path: str | os.PathLike | None = None,
                 application_id: str = "palpate", host: str = "127.0.0.1", grpc_port: int = 0,
                 web_port: int = 0, show_graph: bool = True, graph_every: int = 4,
                 start_timeout_s: float = 20.0) -> None:
        import rerun as rr

        if mode not in MODES:
            raise ValueError(f"rerun view: unknown mode {mode!r} (one of {MODES})")
        if mode == "save" and not save_path:
            raise ValueError("rerun view: mode 'save' needs a save_path")
        for name, port in (("grpc_port", grpc_port), ("web_port", web_port)):
            if not (isinstance(port, int) and 0 <= port <= 65535):
                raise ValueError(f"rerun view: {name} must be in [0, 65535], got {port!r}")
        if not (isinstance(graph_every, int) and graph_every >= 1):
            raise ValueError(f"rerun view: graph_every must be an integer >= 1, got {graph_every!r}")
        self._rr = rr
        self.mode = mode
        self.graph_every = graph_every
        self._graph_frames = 0
        self.show_graph = bool(show_graph)
        self.save_path = Path(save_path) if save_path else None
        self.web_url: str | None = None
        self.grpc_url: str | None = None
        self._process: subprocess.Popen | None = None
        self._memory = None
        self._frame = 0
        self._start = time.monotonic()
        self._version: int | None = None
        self.model = None
        self._anchors: tuple | None = None  # anchors to log with the next frame (None: no change)
        batcher = rr.ChunkBatcherConfig.LOW_LATENCY() if mode in ("spawn", "serve") else None
        self.recording = rr.RecordingStream(application_id, recording_id=uuid.uuid4(),
                                            default_enabled=mode != "none", batcher_config=batcher)
        if mode == "memory":
            self._memory = self.recording.memory_recording()
        elif mode == "save":
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            self.recording.save(str(self.save_path))
        elif mode == "spawn":
            port = grpc_port or 9876
            rr.spawn(port=port, connect=True, executable_path=rerun_executable(), hide_welcome_screen=True,
                     recording=self.recording)
            self.grpc_url = f"rerun+http://127.0.0.1:{port}/proxy"
        elif mode == "serve":
            self._serve(host, grpc_port or _free_port(host), web_port or _free_port(host), start_timeout_s)
        if mode != "none":
            self.recording.send_blueprint(self.blueprint())
        if model is not None:
            self.set_model(model)

    # -- sinks ------------------------------------------------------------------------------
    def _serve(self, host: str, grpc_port: int, web_port: int, timeout_s: float) -> None:
        command = [rerun_executable(), "--serve-web", "--bind", host, "--port", str(grpc_port),
                   "--web-viewer-port", str(web_port), "--hide-welcome-screen"]
        # The viewer stays in our process group (a supervisor's killpg reaches it) and gets
        # SIGTERM from the kernel when this process dies, however it dies (SIGKILL included).
        self._process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL, preexec_fn=death_signal_preexec())
        deadline = time.monotonic() + timeout_s
        try:
            _wait_listening(host, grpc_port, deadline, self._process)
            _wait_listening(host, web_port, deadline, self._process)
        except ValueError:
            self._stop_process()
            raise
        self.grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
        self.recording.connect_grpc(self.grpc_url)
        self.web_url = f"http://{host}:{web_port}/?url={quote(self.grpc_url, safe='')}"

    def blueprint(self):
        """A 3-D view of ``/heart`` beside time series of the frame statistics."""
        import rerun.blueprint as rrb

        eye = {}
        if self.model is not None:
            centre = 0.5 * (self.model.vertices.min(axis=0) + self.model.vertices.max(axis=0))
            extent = float(np.linalg.norm(self.model.vertices.max(axis=0) - self.model.vertices.min(axis=0)))
            eye = {"eye_controls": rrb.EyeControls3D(position=centre + np.array([0.0, -1.1 * extent, 0.3 * extent]),
                                                     look_target=centre, eye_up=(0.0, 0.0, 1.0))}
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(name="heart", origin="/heart", **eye),
                rrb.Vertical(
                    rrb.TimeSeriesView(name="touch force [mN]", origin="/forces"),
                    rrb.TimeSeriesView(name="step time [ms]", origin="/stats",
                                       contents=["/stats/step_ms", "/stats/bridge_ms"]),
                    rrb.TimeSeriesView(name="pose rate [Hz]", origin="/stats", contents=["/stats/rate_hz"]),
                ),
                column_shares=[3, 1],
            ),
            collapse_panels=True,
        )

    # -- logging ----------------------------------------------------------------------------
    def set_model(self, model) -> None:
        """Show ``model``: its topology is logged with the next frame (or now, at the rest pose)."""
        self.model = model
        self._version = None
        if self.mode != "none":
            self.recording.send_blueprint(self.blueprint())

    def _set_time(self, frame: int | None, time_s: float | None) -> None:
        self._frame = self._frame + 1 if frame is None else int(frame)
        seconds = time.monotonic() - self._start if time_s is None else float(time_s)
        self.recording.set_time(TIMELINE, sequence=self._frame)
        self.recording.set_time(CLOCK, duration=seconds)

    def log_frame(self, vertices: np.ndarray, normals: np.ndarray, *, positions: np.ndarray | None = None,
                  touches: np.ndarray | None = None, pins: np.ndarray | None = None,
                  step_ms: float | None = None, rate_hz: float | None = None, bridge_ms: float | None = None,
                  forces: dict[str, tuple[np.ndarray | None, np.ndarray]] | None = None,
                  frame: int | None = None, time_s: float | None = None) -> None:
        """Log one frame.

        Parameters
        ----------
        vertices, normals : (V, 3) float32
            The skinned surface of the current model.
        positions : (P, 3) float, optional
            Particle positions (drawn as points and, with ``show_graph``, the graph).
        touches, pins : (T, 3) float, optional
            Virtual particles of held touches and of pins.
        step_ms, rate_hz, bridge_ms : float, optional
            Scalars for the time series.
        forces : dict, optional
            ``{touch id: (point (3,) or None, force (3,) N)}``: each touch's reaction force,
            plotted in mN under ``/forces/<id>`` and drawn as an arrow at its point.
        frame, time_s : optional
            Timeline values; by default the next frame number and seconds since start.
        """
        rr = self._rr
        model = self._require_model()
        vertices = np.asarray(vertices, dtype=np.float32)
        normals = np.asarray(normals, dtype=np.float32)
        if vertices.shape != (model.n_vertices, 3) or normals.shape != vertices.shape:
            raise ValueError(f"rerun view: vertices {vertices.shape} / normals {normals.shape} do not fit a "
                             f"model with {model.n_vertices} vertices")
        if self.mode == "none":
            return
        rec = self.recording
        self._set_time(frame, time_s)
        if self._version != model.version:
            self._version = model.version
            colours = structure_colours(model)
            if colours is None:
                rec.log("heart/surface", rr.Mesh3D.from_fields(
                    triangle_indices=np.ascontiguousarray(model.faces, dtype=np.uint32),
                    albedo_factor=_SURFACE_RGBA))
            else:  # one colour per structure, from the model's label table
                rec.log("heart/surface", rr.Mesh3D.from_fields(
                    triangle_indices=np.ascontiguousarray(model.faces, dtype=np.uint32), vertex_colors=colours))
                rec.log("heart/structures", rr.TextDocument(structure_legend(model), media_type="text/markdown"),
                        static=True)
            rec.log("stats/model_version", rr.TextLog(f"model version {model.version}: "
                                                      f"{model.n_particles} particles, {model.n_vertices} vertices, "
                                                      f"{model.faces.shape[0]} triangles"))
        rec.log("heart/surface", rr.Mesh3D.from_fields(vertex_positions=vertices, vertex_normals=normals))
        if positions is not None:
            positions = np.asarray(positions, dtype=np.float32)
            if positions.shape != (model.n_particles, 3):
                raise ValueError(f"rerun view: positions {positions.shape} do not fit "
                                 f"{model.n_particles} particles")
            rec.log("heart/particles", rr.Points3D(positions, radii=rr.Radius.ui_points(2.0),
                                                   colors=_PARTICLE_RGBA))
            self._graph_frames += 1
            if self.show_graph and model.edges.shape[0] and (self._graph_frames - 1) % self.graph_every == 0:
                rec.log("heart/graph", rr.LineStrips3D(positions[model.edges], colors=_GRAPH_RGBA,
                                                       radii=rr.Radius.ui_points(0.5)))
        for path, points, colour in (("heart/touches", touches, _TOUCH_RGBA), ("heart/pins", pins, _PIN_RGBA)):
            if points is not None:
                points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
                rec.log(path, rr.Points3D(points, radii=rr.Radius.ui_points(8.0), colors=colour))
        if self._anchors is not None:
            self._log_anchors(self._anchors)
            self._anchors = None
        if forces:
            self._log_forces(forces)
        for path, value in (("stats/step_ms", step_ms), ("stats/rate_hz", rate_hz), ("stats/bridge_ms", bridge_ms)):
            if value is not None and np.isfinite(value):
                rec.log(path, rr.Scalars(float(value)))

    def set_anchors(self, anchors) -> None:
        """The sim's anchors to show (``anchors.Anchor``s; empty: none), logged with the next frame."""
        self._anchors = tuple(anchors)

    def _log_anchors(self, anchors) -> None:
        rr, rec = self._rr, self.recording
        if not anchors:
            rec.log("heart/anchors", rr.Clear(recursive=False))
            return
        points = np.concatenate([anchor.points for anchor in anchors]).astype(np.float32)
        # each point named by its anchor on hover, not written beside every dot
        labels = [f"{anchor.anchor_id}: {anchor.why}" for anchor in anchors for _ in range(len(anchor.points))]
        rec.log("heart/anchors", rr.Points3D(points, radii=rr.Radius.ui_points(4.0), colors=_ANCHOR_RGBA,
                                             labels=labels, show_labels=False))

    def _log_forces(self, forces: dict[str, tuple[np.ndarray | None, np.ndarray]]) -> None:
        rr, rec = self._rr, self.recording
        origins, vectors, labels = [], [], []
        for touch_id, (point, force) in sorted(forces.items()):
            force = np.asarray(force, dtype=np.float64)
            rec.log(f"forces/{_entity_token(touch_id)}", rr.Scalars(float(np.linalg.norm(force)) * 1e3))
            if point is not None:
                origins.append(np.asarray(point, dtype=np.float32))
                vectors.append((force * FORCE_ARROW_M_PER_N).astype(np.float32))
                labels.append(f"{touch_id}: {np.linalg.norm(force) * 1e3:.1f} mN")
        if origins:
            rec.log("heart/forces", rr.Arrows3D(origins=origins, vectors=vectors, labels=labels,
                                                colors=_FORCE_RGBA, radii=rr.Radius.ui_points(2.0)))
        else:
            rec.log("heart/forces", rr.Clear(recursive=False))

    def log_rest(self) -> None:
        """Log the model in its rest pose (a frame with the rest surface and particles)."""
        model = self._require_model()
        self.log_frame(model.vertices, vertex_normals(model.vertices, model.faces), positions=model.particles,
                       touches=np.zeros((0, 3)), pins=np.zeros((0, 3)))

    def log_cut(self, points: np.ndarray) -> None:
        """Draw a cut stroke (S, 3) on the current frame."""
        if self.mode == "none":
            return
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        self.recording.log("heart/cuts", self._rr.LineStrips3D([points], colors=_CUT_RGBA,
                                                                radii=self._rr.Radius.ui_points(3.0)))

    def drain(self) -> bytes:
        """The bytes of an ``.rrd`` holding everything logged so far (``mode="memory"`` only)."""
        if self._memory is None:
            raise ValueError("rerun view: drain() needs mode 'memory'")
        self.recording.flush()
        return self._memory.drain_as_bytes()

    def close(self) -> None:
        """Flush, disconnect and stop a served viewer (idempotent)."""
        try:
            if self.mode != "none":
                self.recording.flush(timeout_sec=5.0)
                if self.mode in ("save", "spawn", "serve"):
                    self.recording.disconnect()
        finally:
            self._stop_process()

    def _stop_process(self) -> None:
        process, self._process = self._process, None
        if process is None or process.poll() is not None:
            return
        process.terminate()
        try:
            process.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=3.0)

    def _require_model(self):
        if self.model is None:
            raise ValueError("rerun view: no dual model yet")
        return self.model

    def __enter__(self) -> "RerunView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _entity_token(touch_id: str) -> str:
    """An entity-path part for a touch id (Rerun paths split at '/')."""
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in touch_id) or "_"

