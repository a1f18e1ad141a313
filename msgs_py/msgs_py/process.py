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
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["configure_node_process", "limit_blas_threads", "spin_node", "tune_malloc", "user_malloc_settings"]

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


def spin_node(make_node: Callable[[], Any], args: Sequence[str] | None = None, *,
              blas_threads: int | None = 1) -> Any:
    """The ``main`` of a node executable: ``rclpy.init(args)``, ``configure_node_process``,
    ``make_node()``, spin until Ctrl-C / SIGTERM or an external shutdown, destroy the node,
    shut down. Returns the (destroyed) node, or ``None`` if there was none."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    rclpy.init(args=args)
    configure_node_process(blas_threads=blas_threads)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return node
