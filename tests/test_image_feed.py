"""The bridge's image feed reads and shrinks the image in a child process of its own, started
fresh (``spawn``: no fork of a process with DDS threads) and niced, so the pose stream shares
neither the interpreter lock nor the CPU with it (docs/touch_page.md, *Measured here*); a bad
image is refused with the reader's own words; :meth:`ImageFeed.close` ends a child still at work."""

from __future__ import annotations

import os
import time

import pytest

from browser_helpers import wait_for
from conftest import data_file
from dual_model_builder.image import load_image
from touch_bridge import image_feed
from touch_bridge.image_feed import ImageFeed


def _feed(path, errors: list, served: list | None = None) -> ImageFeed:
    return ImageFeed(str(path), publish=lambda body, meta: (served if served is not None else []).append(meta),
                     log_error=errors.append, log_info=lambda line: None)


def test_the_read_and_shrink_run_in_a_fresh_niced_child_process():
    errors: list[str] = []
    feed = _feed(data_file("hvsmr2016/pat4-image.nii.gz"), errors).start()
    feed.join(120)
    assert errors == [] and feed.copy.voxels.shape == (83, 95, 119)
    assert image_feed.START_METHOD in ("spawn", "forkserver")  # never a fork of the bridge
    reader = feed.reader
    assert reader["pid"] != os.getpid()
    assert reader["nice"] == min(19, os.nice(0) + image_feed.READER_NICE) and image_feed.READER_NICE > 0
    assert feed.process is None  # the child is gone once it answered


def test_a_bad_image_is_refused_with_the_readers_own_words(tmp_path):
    bad = tmp_path / "scan.nii.gz"
    bad.write_bytes(b"not a NIfTI file at all" * 10)
    with pytest.raises(ValueError) as raised:  # what the reader says in this process
        load_image(bad)
    errors: list[str] = []
    feed = _feed(bad, errors).start()
    feed.join(120)
    assert feed.state == f"refused: {raised.value}"
    assert errors == [f"image_path refused: {raised.value}"]


def _stuck(*args) -> None:
    """A reader that never answers (the child's target while close() is tested)."""
    time.sleep(120)


def test_close_ends_a_child_still_reading(monkeypatch):
    monkeypatch.setattr(image_feed, "_read_and_shrink", _stuck)
    errors: list[str] = []
    feed = _feed(data_file("hvsmr2016/pat4-image.nii.gz"), errors).start()
    process = wait_for(lambda: feed.process, timeout=60, what="the reader's child")
    wait_for(process.is_alive, timeout=60, what="the child running")
    started = time.monotonic()
    feed.close()
    assert not process.is_alive() and time.monotonic() - started < 5
    feed.join(5)
    assert errors == [] and feed.state == "loading"  # stopped, not refused: nothing to report
