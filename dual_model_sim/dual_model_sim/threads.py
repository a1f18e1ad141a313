"""How many threads a model's kernels run on: the ``threads`` of the solver and the skinner.

One thread runs the serial kernels; more run their parallel twins (``kernels.parallel``),
whose results are bitwise the same, so the choice changes only the time.  ``threads=0``
(auto) leaves a small model on one thread (a parallel region's wake-up and barrier cost
more than its work saves) and lets :class:`Adaptive` time both on a large one, where it
runs: on an idle two-core machine two threads made the 20 000-particle CT heart's frame
~1.7x faster, but with one core busy elsewhere its barriers waited for a descheduled
thread and the mean frame was 1.7x *slower* than one thread's (``bench/threads.py``).
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType, SimpleNamespace

import numpy as np

from . import kernels

#: ``threads`` value that picks by size and by timing.
AUTO = 0
#: Particles from which auto may run the step on several threads.
AUTO_MIN_PARTICLES = 8_000
#: Mesh vertices from which auto may skin on several threads.
AUTO_MIN_VERTICES = 100_000


def available_cores() -> int:
    """CPUs this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def resolve(threads: int, size: int, auto_min: int) -> int:
    """The most threads ``threads`` may run on: itself (0 = auto: all available cores once
    ``size`` reaches ``auto_min``, else 1), at most numba's pool and the available cores."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ValueError(f"threads must be an integer >= 0 (0 = by the model's size), got {threads!r}")
    import numba

    limit = max(1, min(available_cores(), int(numba.config.NUMBA_NUM_THREADS)))
    if threads == AUTO:
        threads = limit if size >= auto_min else 1
    return max(1, min(int(threads), limit))


def use(threads: int) -> None:
    """Set numba's thread count for the calling thread (numba's setting is per thread)."""
    import numba

    if numba.get_num_threads() != threads:
        numba.set_num_threads(threads)


class Adaptive:
    """Runs calls on one thread or on ``parallel`` threads, whichever it timed faster.

    A round times ``trial`` calls on ``parallel`` threads, then ``trial`` on one (the
    first call on each is left out: it loads the kernels), and keeps the parallel kernels
    for the next ``period`` calls only if their median beat one thread's by ``margin``;
    then the next round.  A machine that becomes busy (or idle) is followed within
    ``period + 2 trial`` calls; about ``trial / period`` of the calls run on the slower
    choice.  The caller runs on :attr:`threads` and reports each call's wall time.
    """

    def __init__(self, parallel: int, *, period: int = 600, trial: int = 8,
                 margin: float = 0.9) -> None:
        if parallel < 2 or trial < 1 or period < 1 or not 0.0 < margin <= 1.0:
            raise ValueError(f"Adaptive needs parallel >= 2, trial >= 1, period >= 1 and 0 < margin <= 1, "
                             f"got {parallel}, {trial}, {period}, {margin}")
        self.parallel, self.period, self.trial, self.margin = int(parallel), int(period), int(trial), margin
        #: Threads of the next call.
        self.threads = self.parallel
        #: The last round's median call time per thread count, seconds.
        self.times: dict[int, float] = {}
        #: The last round's choice (None before the first round ends).
        self.chosen: int | None = None
        #: Rounds whose choice differed from the previous one's.
        self.switches = 0
        self._timing = True  # in a round (else running the choice)
        self._left = trial
        self._samples: list[float] = []
        self._loaded: set[int] = set()

    def record(self, seconds: float) -> None:
        """The wall time of the call just made on :attr:`threads` threads."""
        if not self._timing:
            self._left -= 1
            if self._left <= 0:
                self._timing, self.threads, self._left = True, self.parallel, self.trial
            return
        if self.threads not in self._loaded:
            self._loaded.add(self.threads)
            return
        self._samples.append(float(seconds))
        self._left -= 1
        if self._left > 0:
            return
        self.times[self.threads] = statistics.median(self._samples)
        self._samples = []
        if self.threads == self.parallel:  # now one thread
            self.threads, self._left = 1, self.trial
            return
        chosen = self.parallel if self.times[self.parallel] < self.margin * self.times[1] else 1
        self.switches += int(self.chosen is not None and chosen != self.chosen)
        self.chosen = chosen
        self.threads, self._timing, self._left = chosen, False, self.period


class KernelThreads:
    """The threads of one model's kernels (a :class:`~dual_model_sim.solver.Simulation`'s
    step, a :class:`~dual_model_sim.skinning.Skinner`'s skinning): ``threads`` resolved
    for the model's ``size`` (:func:`resolve`), and on auto the :class:`Adaptive` timing."""

    def __init__(self, threads: int, size: int, auto_min: int) -> None:
        #: Most threads a call may run on.
        self.max_threads = resolve(threads, size, auto_min)
        #: Auto on a large model: times one thread against ``max_threads`` where it runs.
        self.adaptive = Adaptive(self.max_threads) if threads == AUTO and self.max_threads > 1 else None

    @property
    def threads(self) -> int:
        """Threads the next call runs on (bitwise the same result on any)."""
        return self.max_threads if self.adaptive is None else self.adaptive.threads

    @contextmanager
    def call(self) -> Iterator[tuple[int, ModuleType | SimpleNamespace]]:
        """One call: ``(threads, the kernels to call)`` (the serial ones or their twins),
        with numba's count set for this thread; its wall time goes to the timing."""
        threads = self.threads
        if threads > 1:
            use(threads)
        start = time.perf_counter()
        yield threads, (kernels if threads == 1 else kernels.parallel)
        if self.adaptive is not None:
            self.adaptive.record(time.perf_counter() - start)


def partition(row_ptr: np.ndarray, columns: np.ndarray, n_columns: int, blocks: int):
    """A scatter's rows in ``blocks`` contiguous blocks of about equal entries, and the
    columns that rows of two blocks write (a ``kernels.Partition``).

    ``row_ptr`` (R+1,) and ``columns`` (E,) are the scatter's CSR: row r writes the columns
    ``columns[row_ptr[r]:row_ptr[r + 1]]`` (groups → members, faces → corners).  Each
    boundary column's entries are listed in row order, the order a serial scatter adds
    them in; the scatter sends them to a spare column per block (``C + b``) instead.  One
    block gives the serial scatter: no boundary, the targets are ``columns``.
    """
    row_ptr = np.asarray(row_ptr, dtype=np.int64)
    columns = np.asarray(columns, dtype=np.int64)
    n_rows = row_ptr.shape[0] - 1
    blocks = max(1, min(int(blocks), n_rows))
    cuts = np.searchsorted(row_ptr, row_ptr[-1] * np.arange(1, blocks) / blocks)
    block_ptr = np.unique(np.concatenate([[0], cuts, [n_rows]])).astype(np.uint64)
    boundary = np.zeros(n_columns, dtype=np.uint8)
    empty = np.zeros(0, dtype=np.uint32)
    if block_ptr.shape[0] <= 2 or columns.shape[0] == 0:
        return kernels.Partition(block_ptr, boundary, columns.astype(np.uint32), np.zeros(n_rows, dtype=np.uint8),
                         empty, np.zeros(1, dtype=np.uint64), empty, np.zeros(0, dtype=np.uint64))
    row_of = np.repeat(np.arange(n_rows), np.diff(row_ptr))
    block_of = np.searchsorted(block_ptr.astype(np.int64), row_of, side="right") - 1
    low = np.full(n_columns, np.iinfo(np.int64).max)
    high = np.full(n_columns, -1)
    np.minimum.at(low, columns, block_of)
    np.maximum.at(high, columns, block_of)
    crossing = (high >= 0) & (low != high)
    boundary[crossing] = 1
    left = crossing[columns]
    targets = np.where(left, n_columns + block_of, columns).astype(np.uint32)
    left_out = np.zeros(n_rows, dtype=np.uint8)
    left_out[row_of[left]] = 1
    entries = np.flatnonzero(left)
    entries = entries[np.argsort(columns[entries], kind="stable")]  # stable: rows ascending
    listed = np.flatnonzero(crossing)
    ptr = np.zeros(listed.shape[0] + 1, dtype=np.uint64)
    np.cumsum(np.bincount(columns[entries], minlength=n_columns)[listed], out=ptr[1:])
    return kernels.Partition(block_ptr, boundary, targets, left_out, listed.astype(np.uint32), ptr,
                     row_of[entries].astype(np.uint32), entries.astype(np.uint64))
