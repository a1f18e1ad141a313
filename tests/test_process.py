"""Process-wide settings of the node processes (msgs_py.process)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from msgs_py.process import limit_blas_threads

ROOT = Path(__file__).resolve().parents[1]


def _in_a_fresh_process(body: str, **env: str) -> list[str]:
    """Run ``body`` in a new interpreter with msgs_py importable; its printed words.
    The settings under test are process-wide and must not leak into other tests."""
    code = f"import sys; sys.path.insert(0, {str(ROOT / 'msgs_py')!r})\n" + body
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PATH": "/usr/bin:/bin", **env})
    return out.stdout.split()


def test_bad_thread_counts_are_refused():
    for bad in (0, -1, 1.5, True, "1"):
        with pytest.raises(ValueError, match="BLAS threads"):
            limit_blas_threads(bad)


def test_the_blas_pool_of_a_fresh_process_is_limited():
    words = _in_a_fresh_process(
        "from threadpoolctl import threadpool_info\n"
        "import numpy\n"
        "from msgs_py.process import limit_blas_threads\n"
        "before = max(p['num_threads'] for p in threadpool_info() if p['user_api'] == 'blas')\n"
        "print(before, limit_blas_threads(1), limit_blas_threads(2))\n", OPENBLAS_NUM_THREADS="2")
    before, one, two = map(int, words)
    assert (before, one, two) == (2, 1, 2)


def test_malloc_thresholds_are_validated_and_applied_in_a_fresh_process():
    from msgs_py.process import tune_malloc

    for bad in (0, -5, 2**31, 1.5, True):
        with pytest.raises(ValueError, match="threshold"):
            tune_malloc(mmap_threshold=bad)
    # A 2 MiB block freed and allocated again is a mapping of its own (RSS falls back after
    # the free) only with the fixed threshold; glibc's dynamic threshold would have moved
    # above 2 MiB after the first free, and the block would come from heap already touched.
    words = _in_a_fresh_process(
        "import ctypes\n"
        "from msgs_py.process import configure_node_process\n"
        "applied = configure_node_process()\n"
        "libc = ctypes.CDLL('libc.so.6'); libc.malloc.restype = ctypes.c_void_p\n"
        "libc.free.argtypes = [ctypes.c_void_p]\n"
        "def anon(): return int([l.split()[1] for l in open('/proc/self/status') if l.startswith('RssAnon')][0])\n"
        "for _ in range(3):\n"
        "    p = libc.malloc(8 << 20); ctypes.memset(p, 1, 8 << 20); libc.free(p)\n"
        "base = anon(); p = libc.malloc(2 << 20); ctypes.memset(p, 1, 2 << 20); held = anon(); libc.free(p)\n"
        "print(applied['malloc_tuned'], applied['blas_threads'], held - base, anon() - base)\n")
    tuned, blas, held_kib, after_kib = words
    assert tuned == "True" and blas == "1"
    assert int(held_kib) >= 2000 and int(after_kib) < 500, words


def test_a_users_own_malloc_settings_are_left_alone(monkeypatch):
    from msgs_py import process

    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    for name in [n for n in __import__("os").environ if n.startswith("MALLOC_")]:
        monkeypatch.delenv(name)
    assert process.user_malloc_settings() == []
    monkeypatch.setenv("MALLOC_ARENA_MAX", "2")
    assert process.user_malloc_settings() == ["MALLOC_ARENA_MAX"]
    assert process.tune_malloc() is False
    monkeypatch.delenv("MALLOC_ARENA_MAX")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.mmap_threshold=65536")
    assert process.user_malloc_settings() == ["GLIBC_TUNABLES"] and process.tune_malloc() is False


def test_exit_now_joins_threads_runs_the_atexit_handlers_and_exits_with_the_code(tmp_path):
    # a node's main ends with exit_now: what must happen at exit still happens, only the
    # interpreter's teardown of its modules is skipped
    script = f"""
import atexit, pathlib, threading, time
from msgs_py.process import exit_now
out = pathlib.Path({str(tmp_path)!r})
atexit.register(lambda: (out / "atexit").write_text("ran"))
def late():
    time.sleep(0.3)
    (out / "thread").write_text("joined")
threading.Thread(target=late).start()
print("before", flush=False)
exit_now(3)
print("never")
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 3, done.stderr
    assert done.stdout == "before\n"  # flushed, and nothing after it ran
    assert (tmp_path / "atexit").read_text() == "ran"
    assert (tmp_path / "thread").read_text() == "joined"
