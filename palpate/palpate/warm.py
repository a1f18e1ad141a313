"""``palpate warm``: compile every numba kernel before a user waits for it.

numba compiles a kernel on its first call with new argument types and, with
``cache=True``, keeps the machine code on disk for the next process: in
``$NUMBA_CACHE_DIR`` where that is set (the tests and benchmarks use ``.numba_cache``),
else in ``__pycache__`` beside the source, which for the editable install of
``make setup`` is the source tree itself.  A kernel whose source file changes
compiles again.  Compiled on first use, the builder's kernels alone kept a new user's
first ``palpate build phantom`` waiting 31 s on a 2-core machine (issue 16), so
``make setup`` ends with ``palpate warm``.

:func:`warm` drives the kernels through the functions the CLI and the nodes call, with
the arrays they pass (the argument types, read-only flags included, pick the compiled
version): the demo's phantom is built with each graph method and mesh reducer, sent
through the wire codecs as the nodes receive it, stepped by the solver while the
bridge's core plays the demo's script (a pull, a pin, a cut) on the poses the sim
publishes (each skinning kernel once more), and cut incrementally and in full; the
library's checks (``mesh_report``, ``weights.top_k``) run once too.  It then lists the kernels it did not
reach, so that a new kernel that ``palpate warm`` misses is seen at set-up, not by a
user.

:func:`compile_notices` prints a line for a kernel that compiles anyway (changed since
set-up, or a fresh cache folder), so that a command is not silent for seconds.
"""

# Each step imports the modules it warms inside its function (the imports below the
# steps' def lines): `palpate warm` then times and reports the compile of each part alone.

from __future__ import annotations

import contextlib
import importlib
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import IO, Any

from numba.core import event
from numba.core.dispatcher import Dispatcher

__all__ = ["CompileLog", "KERNEL_PACKAGES", "WarmReport", "compile_notices", "unreached_kernels", "warm"]

#: Packages whose modules hold numba kernels.
KERNEL_PACKAGES = ("dual_model_builder", "dual_model_sim", "touch_bridge", "msgs_py")
_DEMO_SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "demo_strokes.yaml"
_HINT = "compiled once, then cached; `palpate warm` compiles them all ahead"


def _kernel_name(dispatcher: Any) -> str:
    function = dispatcher.py_func
    return f"{function.__module__}.{function.__qualname__}"


class CompileLog(event.Listener):
    """Counts (and optionally prints) the kernels numba compiles, not those it loads
    from its cache.  A kernel compiled inside another one's compilation counts once,
    under the outer kernel."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        self.stream = stream
        self.compiled: list[str] = []
        self.seconds = 0.0
        self._depth = 0
        self._started = 0.0

    def on_start(self, ev: event.Event) -> None:
        if self._depth == 0:
            name = _kernel_name(ev.data["dispatcher"])
            self.compiled.append(name)
            self._started = time.perf_counter()
            if self.stream is not None:
                hint = f" ({_HINT})" if len(self.compiled) == 1 else ""
                self.stream.write(f"  compiling numba kernel {name}{hint} ...\n")
                self.stream.flush()
        self._depth += 1

    def on_end(self, ev: event.Event) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._started


@contextlib.contextmanager
def compile_notices(stream: IO[str] | None = sys.stderr) -> Iterator[CompileLog]:
    """While active, each kernel numba compiles (not found in its cache) is counted and,
    with a ``stream``, announced with a line before the wait."""
    log = CompileLog(stream)
    event.register("numba:compile", log)
    try:
        yield log
    finally:
        event.unregister("numba:compile", log)


def _kernel_modules() -> list[Any]:
    """The modules of :data:`KERNEL_PACKAGES` whose source holds ``@njit``, imported."""
    modules = []
    for package in KERNEL_PACKAGES:
        root = Path(importlib.import_module(package).__file__).parent
        for path in sorted(root.glob("*.py")):
            if "@njit" in path.read_text(encoding="utf-8"):
                modules.append(importlib.import_module(f"{package}.{path.stem}"))
    return modules


def _twins_run() -> bool:
    """Whether this machine runs the kernels' parallel twins (it has two cores)."""
    from dual_model_sim import threads

    return threads.available_cores() > 1


def unreached_kernels() -> list[str]:
    """Kernels of this process with no compiled or loaded version: not called yet.

    Kernels inlined into others (``inline="always"``) and kernels that other kernels
    call (a caller loaded from the cache carries their code) are not counted."""
    dispatchers = {}
    for module in _kernel_modules():
        for name, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == module.__name__:
                dispatchers[f"{module.__name__}.{name}"] = value
            elif isinstance(value, SimpleNamespace) and _twins_run():  # kernels.parallel
                for twin, kernel in vars(value).items():
                    if isinstance(kernel, Dispatcher):
                        dispatchers[f"{module.__name__}.{name}.{twin}"] = kernel
    called = set()
    for dispatcher in dispatchers.values():
        called.update(dispatcher.py_func.__code__.co_names)
    return sorted(name for name, dispatcher in dispatchers.items()
                  if not dispatcher.signatures and dispatcher.targetoptions.get("inline") != "always"
                  and name.rsplit(".", 1)[1] not in called)


@dataclass
class WarmReport:
    """What :func:`warm` did: seconds per part, kernels compiled, kernels not reached."""

    seconds: dict[str, float] = field(default_factory=dict)
    compiled: list[str] = field(default_factory=list)
    compile_seconds: float = 0.0
    unreached: list[str] = field(default_factory=list)


def _apply(sim: Any, event_: Any) -> None:
    """One touch event on the solver, as the sim's session applies it."""
    from msgs_py.values import BEGIN, END, MOVE, PIN, UNPIN

    if event_.kind == BEGIN:
        sim.touch_begin(event_.touch_id, event_.point)
    elif event_.kind == MOVE and event_.touch_id in sim.touches:
        sim.touch_move(event_.touch_id, event_.point)
    elif event_.kind == END and event_.touch_id in sim.touches:
        sim.touch_end(event_.touch_id)
    elif event_.kind == PIN and event_.touch_id in sim.touches:
        sim.pin(event_.touch_id)
    elif event_.kind == UNPIN and event_.touch_id in sim.pins:
        sim.unpin(event_.touch_id)


def _skin_every_way(model: Any, positions: Any, orientations: Any, *, threads: int = 1) -> None:
    """Each skinning kernel once: both normal modes, with and without rigid fans."""
    from dual_model_sim import skinning

    chosen = skinning.RIGID_FAN_MAX_OPEN
    try:
        for share in (0.0, 1.0):
            # Rigid fans are chosen by the model's weights (neither the demo phantom's model
            # nor MM-WHS 1002's uses them): both choices are forced here.
            skinning.RIGID_FAN_MAX_OPEN = share
            for normals in skinning.NORMALS:
                skinning.Skinner(model, normals=normals, threads=threads).skin(positions, orientations)
    finally:
        skinning.RIGID_FAN_MAX_OPEN = chosen


def _parallel_kernels(model: Any) -> None:
    """The kernels' parallel twins, which ``threads=0`` picks for big models (and an
    explicit ``threads`` above 1): a step with a touch, and each skinning path."""
    from dual_model_sim.solver import Simulation

    sim = Simulation(model, threads=2)
    grab = model.particles[0]
    sim.touch_begin("warm", grab)
    sim.touch_move("warm", grab + 1e-4)
    sim.step()
    _press_probe(sim, model)
    _skin_every_way(model, sim.positions, sim.orientations, threads=2)


def _press_probe(sim: Any, model: Any) -> None:
    """A probe pressing the surface for a few steps (the contact kernels' variant of the step)."""
    import numpy as np

    vertex = np.asarray(model.vertices[0], dtype=np.float64)
    outward = vertex - np.mean(model.particles, axis=0)
    outward /= max(float(np.linalg.norm(outward)), 1e-12)
    start = vertex + 2.5e-3 * outward
    sim.probe_begin("warm", start, 2e-3, friction=0.1)
    for k in range(3):
        sim.probe_move("warm", start - (k + 1) * 0.5e-3 * outward)
        sim.step()
    sim.probe_surface_distance("warm")
    sim.probe_end("warm")


def _play_demo(model: Any, *, frames_hz: float = 30.0) -> list[Any]:
    """The demo's script on ``model`` (as the nodes receive it): the bridge's core maps
    the script to touches on the poses the solver publishes. Returns its cut strokes."""
    from dual_model_sim.solver import Simulation
    from msgs_py import codecs
    from touch_bridge.bridge_core import BridgeCore
    from touch_bridge.script import load_script

    events: list[Any] = []
    strokes: list[Any] = []
    core = BridgeCore(emit_touch=events.append, emit_cut=strokes.append)
    core.set_model(model)
    sim = Simulation(model)
    script = load_script(_DEMO_SCRIPT)
    core.play(script, now=0.0)
    for frame in range(int(script.duration * frames_hz) + 2):
        core.tick(now=frame / frames_hz)
        for touch in events:
            _apply(sim, touch)
        events.clear()
        sim.step()
        poses = codecs.poses_from_msg(codecs.poses_to_msg(sim.positions, sim.orientations,
                                                          model_version=model.version))
        core.on_poses(poses.model_version, poses.positions, poses.orientations)
    _skin_every_way(model, poses.positions, poses.orientations)
    _press_probe(sim, model)
    sim.clear_pins()
    sim.reset()
    return strokes


def _twins_child(model_bytes: bytes) -> tuple[list[str], float]:
    """In the second process: run the parallel twins on the model; what it compiled."""
    from msgs_py import codecs
    from std_msgs.msg import UInt8MultiArray

    with compile_notices(stream=None) as log:
        _parallel_kernels(codecs.model_from_msg(UInt8MultiArray(data=model_bytes)))
    return list(log.compiled), log.seconds


class _TwinsProcess:
    """:func:`_twins_child` in a spawned process (a fresh interpreter, this environment)."""

    def __init__(self, model_bytes: Any) -> None:
        import concurrent.futures
        import multiprocessing

        self._pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        self._future = self._pool.submit(_twins_child, bytes(model_bytes))
        self.compiled: list[str] = []
        self.seconds = 0.0

    def wait(self) -> None:
        try:
            self.compiled, self.seconds = self._future.result()
        finally:
            self.close()

    def close(self) -> None:
        """Stop it (waits for a compile under way: a kernel is not left half-written)."""
        self._pool.shutdown(wait=True, cancel_futures=True)


def warm(*, phantom_scale: float = 1.0, progress: Callable[[str], None] | None = None) -> WarmReport:
    """Compile (or load from the cache) every kernel the CLI and the nodes call.

    Parameters
    ----------
    phantom_scale : float
        Size of the phantom built (1.0: the demo's, ~120 k foreground voxels).
    progress : callable(str), optional
        Told each part's outcome, one line each.

    Returns
    -------
    WarmReport
    """
    from dual_model_builder import phantom, pipeline
    from msgs_py import codecs

    say = progress or (lambda line: None)
    report = WarmReport()
    with compile_notices(stream=None) as log:
        def part(name: str, run: Callable[[], Any]) -> Any:
            start, before = time.perf_counter(), len(log.compiled)
            result = run()
            report.seconds[name] = time.perf_counter() - start
            say(f"{name:<10} {report.seconds[name]:6.1f} s, {len(log.compiled) - before} kernels compiled")
            return result

        volume = phantom.make_phantom(scale=phantom_scale)
        model = part("build", lambda: pipeline.build_dual_model(volume))
        # The parallel twins compile in a second process meanwhile (numba compiles one
        # kernel at a time per process; they took 21 s of a 65 s warm on two cores).
        twins = _TwinsProcess(codecs.model_to_msg(model).data) if _twins_run() else None
        try:
            _warm_the_rest(part, model, phantom_scale, twins, log, say)
        finally:
            if twins is not None:
                twins.close()
    report.compiled = list(log.compiled)
    report.compile_seconds = log.seconds
    report.unreached = unreached_kernels()
    return report


def _warm_the_rest(part: Callable[[str, Callable[[], Any]], Any], model: Any, phantom_scale: float,
                   twins: _TwinsProcess | None, log: CompileLog, say: Callable[[str], None]) -> None:
    """:func:`warm`'s parts after the first build, the twins' process running meanwhile."""
    from dual_model_builder import cut, mesh_reduce, phantom, pipeline, weights
    from msgs_py import codecs

    part("build-2", lambda: pipeline.build_dual_model(
        phantom.make_phantom(scale=min(phantom_scale, 0.5)), particles=300, graph_method="greedy",
        reducer="quadric"))
    received = codecs.model_from_msg(codecs.model_to_msg(model))
    strokes = part("sim+bridge", lambda: _play_demo(received))
    if not strokes:
        raise RuntimeError(f"palpate warm: the demo script {_DEMO_SCRIPT} made no cut stroke")

    def cuts() -> None:
        result = cut.cut_model(model, strokes[0])
        cut.cut_model(model, strokes[0], incremental=False)
        _play_demo(codecs.model_from_msg(codecs.model_to_msg(result.model)), frames_hz=2.0)

    part("cut", cuts)
    if twins is not None:  # one core: the twins are never run
        # loaded here from what the second process compiled (and counted for it)
        part("parallel", lambda: (twins.wait(), _parallel_kernels(received)))
        log.compiled.extend(twins.compiled)
        log.seconds += twins.seconds
        say(f"{'':<10} {len(twins.compiled)} parallel kernels compiled in a second process "
            f"({twins.seconds:.1f} s)")
    part("checks", lambda: (mesh_reduce.mesh_report(model.vertices, model.faces),
                            weights.top_k(model.weights_indptr, model.weights_indices, model.weights_data)))
