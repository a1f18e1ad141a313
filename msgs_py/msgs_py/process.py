"""Process-wide settings that every palpate node process applies.

The nodes do their numerical work on few threads: they share a lab PC (or a two-core
CI machine) with each other and with the user's other work, and their arrays are
small (a model version's set-up multiplies (N, 3) arrays by 3 x 3 matrices). BLAS's own
pool (OpenBLAS: one thread per core) buys nothing there and costs memory: its threads'
malloc arenas fragment under products of slightly different sizes, one set per model
version. Measured with ``bench/versions.py`` (120 cut versions, phantom, 2 100
particles): the sim grew 12.7 MiB per 100 versions with OpenBLAS's default pool and
4.1 MiB with one BLAS thread; an in-process loop of 200 such products of varying size
grew 18 MiB with the pool and stayed flat with one thread.

glibc's malloc, left to itself, raises its mmap threshold to the size of the largest
block freed so far (up to 32 MiB), so a model version's arrays (a few MiB each) end up
in the heap, where the next version's arrays of slightly different sizes do not fit the
holes they leave: the sim kept ~7 MiB more after 40-80 versions, a step at a time.
``tune_malloc`` fixes the threshold at 1 MiB (such arrays are mapped on their own and
go back to the system when freed) and the trim threshold at 64 MiB (the heap top that
a frame's arrays below 1 MiB reuse is not given back and faulted in again each frame:
with the trim threshold at glibc's 128 KiB default, a 20 000-particle step became 6 %
slower). With both, the sim stayed within 1.6 MiB from version 10 to 120, and the
20 000-particle step time was unchanged within 1.5 %.

A node that cannot start (a parameter out of its range, of the wrong type, rejected by
the node's own checks; a port that cannot be bound; malformed ``--ros-args``) ends with
one ``[ERROR]`` line that names the parameter, the value and the rule, and exit status
:data:`STARTUP_ERROR_STATUS` (argparse's status for a usage error), not a traceback:
:func:`spin_node` does it for the mains that use it, :func:`exit_on_startup_error` for
a main of its own.  Errors after start-up are bugs or runtime faults and keep their
tracebacks.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

__all__ = ["STARTUP_ERROR_STATUS", "StartupError", "configure_node_process", "exit_now", "exit_on_startup_error",
           "limit_blas_threads", "spin_node", "startup_error_message", "tune_malloc", "user_malloc_settings"]

#: Exit status of a node executable that cannot start.
STARTUP_ERROR_STATUS = 2

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


def limit_blas_threads(threads: int = 1) -> int | None:
    """Limit the BLAS thread pools of this process (threadpoolctl) to ``threads``.

    Returns the count now in effect (the largest over the pools found), or ``None``
    when no BLAS library is loaded or threadpoolctl is unavailable.
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"BLAS threads must be an integer >= 1, got {threads!r}")
    try:
        from threadpoolctl import threadpool_info, threadpool_limits
    except ImportError:
        return None
    import numpy  # noqa: F401 - loads numpy's BLAS, so that there is a pool to limit

    threadpool_limits(limits=threads, user_api="blas")
    counts = [int(pool["num_threads"]) for pool in threadpool_info() if pool.get("user_api") == "blas"]
    return max(counts) if counts else None


def user_malloc_settings() -> list[str]:
    """The malloc settings of the user's own in the environment (``MALLOC_*`` variables,
    ``glibc.malloc`` tunables); where there are any, ``tune_malloc`` leaves malloc alone."""
    found = sorted(name for name in os.environ if name.startswith("MALLOC_"))
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        found.append("GLIBC_TUNABLES")
    return found


def tune_malloc(*, mmap_threshold: int = 1 << 20, trim_threshold: int = 64 << 20) -> bool:
    """Fix glibc's mmap and trim thresholds (bytes); ``False`` where nothing was changed:
    the C library is not glibc, or the user set malloc up through the environment
    (``user_malloc_settings``)."""
    for name, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value < 2**31:
            raise ValueError(f"{name} must be an integer in 1 .. 2^31 - 1 bytes, got {value!r}")
    if user_malloc_settings():
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(mallopt(_M_TRIM_THRESHOLD, trim_threshold))


def configure_node_process(*, blas_threads: int | None = 1) -> dict[str, object]:
    """What a node's ``main`` applies before it creates its node: BLAS threads (``None``:
    left to the node) and the malloc thresholds above. Process-wide, so a library user's
    process is left alone: only the node executables call it. Returns what was applied."""
    threads = None if blas_threads is None else limit_blas_threads(blas_threads)
    return {"blas_threads": threads, "malloc_tuned": tune_malloc()}


class StartupError(ValueError):
    """A node's configuration that it cannot start with: ``parameter`` = ``value`` breaks ``rule``.

    Raised by a node's constructor where its own checks (beyond a parameter's declared
    range and type) refuse a value; :func:`exit_on_startup_error` prints it as one line.
    """

    def __init__(self, parameter: str, value: Any, rule: str) -> None:
        super().__init__(f"parameter {parameter} = {value!r}: {rule}")
        self.parameter, self.value, self.rule = parameter, value, rule


# rclpy's texts for a declared parameter its descriptor or type refuses (rclpy.exceptions,
# Jazzy); the exception types say what happened, these only shorten the line.
_RCLPY_VALUE = re.compile(r"Invalid parameter value \((?P<value>.*)\) for parameter\. "
                          r"Reason: (?P<reason>.*): (?P<name>[^\s:]+)", re.DOTALL)
_RCLPY_RANGE = re.compile(r"out of range\.? Min: (?P<low>\S+), Max: (?P<high>\S+), value: .*", re.DOTALL)
_RCLPY_TYPE = re.compile(r"Trying to set parameter '(?P<name>[^']*)' to '(?P<value>.*)' of type "
                         r"'(?P<given>\w+)', expecting type '(?:Type\.)?(?P<expected>\w+)'", re.DOTALL)


def startup_error_message(error: BaseException) -> str | None:
    """The one line that says why a node cannot start, for the errors that mean it
    cannot (see the module's docstring); ``None`` for any other error."""
    from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                                  ParameterUninitializedException)

    text = " ".join(str(error).split())
    if isinstance(error, InvalidParameterValueException):
        found = _RCLPY_VALUE.fullmatch(text)
        if found is None:
            return f"invalid parameter: {text}"
        reason = found["reason"].removeprefix(f"Parameter {found['name']} ").rstrip(".")
        bounds = _RCLPY_RANGE.fullmatch(reason)
        if bounds is not None:
            reason = f"must be in {bounds['low']} .. {bounds['high']}"
        return f"parameter {found['name']} = {found['value']}: {reason}"
    if isinstance(error, InvalidParameterTypeException):
        found = _RCLPY_TYPE.match(text)
        if found is None:
            return f"invalid parameter type: {text}"
        return (f"parameter {found['name']} = {found['value']!r}: must be of type "
                f"{found['expected'].lower()}, got {found['given'].lower()}")
    if isinstance(error, ParameterUninitializedException):
        return f"parameter not set: {text}"
    if isinstance(error, ValueError):
        return text
    if isinstance(error, OSError):
        where = f": {error.filename}" if error.filename else ""
        return f"{error.strerror or text}{where}"
    return None


def _log_error(name: str, message: str) -> None:
    import rclpy.logging

    try:
        rclpy.logging.get_logger(name).error(message)
    except Exception:  # noqa: BLE001 - logging not initialised (rclpy.init failed): same line on stderr
        print(f"[ERROR] [{time.time():.9f}] [{name}]: {message}", file=sys.stderr, flush=True)


def _executable_name() -> str:
    return Path(sys.argv[0]).stem if sys.argv and sys.argv[0] else "palpate"


@contextlib.contextmanager
def exit_on_startup_error(name: str | None = None) -> Iterator[None]:
    """Around a node's construction: an error that means it cannot start
    (:func:`startup_error_message`) is logged as one ``[ERROR]`` line from logger
    ``name`` (default: the executable's name) and ends the process with
    :data:`STARTUP_ERROR_STATUS` (``SystemExit``, so ``finally`` blocks still run)."""
    try:
        yield
    except Exception as error:
        message = startup_error_message(error)
        if message is None:
            raise
        _log_error(name or _executable_name(), f"cannot start: {message}")
        raise SystemExit(STARTUP_ERROR_STATUS) from None


def exit_now(code: int = 0) -> None:
    """End a node's process now that it has shut down: what the interpreter's exit does that
    matters (non-daemon threads joined, the ``atexit`` handlers: logging, recordings, a
    coverage run's data, multiprocessing's children), then ``os._exit(code)``.

    It skips the interpreter's teardown of its modules, which for a process that has loaded
    numba's compiled kernels took 0.3–0.5 s here (the bridge: 0.53 s after ``main`` returned,
    a bare rclpy node 0.19 s): half of the bridge's exit after SIGTERM, which is to be under 2 s
    on a busy machine.  Only for a node executable's ``main``, never in a process that goes on.
    """
    import atexit

    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is not None:
        shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def spin_node(make_node: Callable[[], Any], args: Sequence[str] | None = None, *,
              blas_threads: int | None = 1, name: str | None = None, own_signals: bool = False) -> Any:
    """The ``main`` of a node executable: ``rclpy.init(args)``, ``configure_node_process``,
    ``make_node()``, spin until Ctrl-C / SIGTERM or an external shutdown, destroy the node,
    shut down. Returns the (destroyed) node, or ``None`` if there was none.

    A node that cannot start (:func:`exit_on_startup_error`; ``rclpy.init`` refusing the
    arguments too) logs one ``[ERROR]`` line from logger ``name`` (default: the
    executable's name) and exits with :data:`STARTUP_ERROR_STATUS`.

    ``own_signals``: for a node that publishes on its way out (the bridge's MOUSE_UP of
    the held touches, a haptic device's zero wrench).  rclpy's own SIGINT handler shuts
    the context down before ``destroy_node`` runs, and such messages could no longer be
    sent; with ``own_signals`` SIGINT / SIGTERM only stop the spin loop, the node is
    destroyed while the context is valid, and a second signal raises ``KeyboardInterrupt``.
    """
    import signal

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.signals import SignalHandlerOptions

    options = {"signal_handler_options": SignalHandlerOptions.NO} if own_signals else {}
    try:
        rclpy.init(args=args, **options)
    except rclpy_implementation.RCLError as error:  # e.g. --ros-args that do not parse
        _log_error(name or _executable_name(), f"cannot start: rclpy.init: {' '.join(str(error).split())}")
        raise SystemExit(STARTUP_ERROR_STATUS) from None
    configure_node_process(blas_threads=blas_threads)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)} if own_signals else {}
    executor = SingleThreadedExecutor() if own_signals else None
    node = None
    try:
        with exit_on_startup_error(name):
            node = make_node()
        if executor is None:
            rclpy.spin(node)
        else:
            executor.add_node(node)
            while not stop.is_set() and rclpy.ok():
                executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except rclpy_implementation.RCLError:
        # A callback that was publishing when SIGINT / SIGTERM shut the context down: that
        # is the shutdown itself, not a fault (while the context is valid it is raised).
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            if executor is not None:
                executor.remove_node(node)
            node.destroy_node()
        if executor is not None:
            executor.shutdown(timeout_sec=0.5)
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return node
