"""Shared fixtures. DDS discovery stays on this machine in every test."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# Node state (pins kept through a crash, cut histories) goes to a folder of this test session,
# never into the user's home; child processes of the tests inherit it.
_STATE_HOME = tempfile.mkdtemp(prefix="palpate-test-state-")
os.environ["XDG_STATE_HOME"] = _STATE_HOME
atexit.register(shutil.rmtree, _STATE_HOME, ignore_errors=True)
os.environ.setdefault("NUMBA_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".numba_cache"))

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PALPATE_DATA", REPO.parent / "shared" / "data"))


def data_file(relative: str) -> Path:
    """Path of a real volume in the shared data folder, or skip with the reason."""
    path = DATA / relative
    if not path.is_file():
        pytest.skip(f"real volume {relative} not found under {DATA} (set PALPATE_DATA)")
    return path


def _mask_file(path: Path, mask: np.ndarray) -> Path:
    np.savez(path, mask=mask.astype(np.uint8), spacing=np.array([1.0, 1.0, 1.0]))
    return path


@pytest.fixture
def blob_file(tmp_path: Path) -> Path:
    """``sim_models.blob_mask`` as a 1 mm ``.npz`` volume."""
    from sim_models import blob_mask

    return _mask_file(tmp_path / "blob.npz", blob_mask())


@pytest.fixture
def hollow_file(tmp_path: Path) -> Path:
    """``sim_models.hollow_mask`` as a 1 mm ``.npz`` volume."""
    from sim_models import hollow_mask

    return _mask_file(tmp_path / "hollow.npz", hollow_mask())


@pytest.fixture(autouse=True)
def own_state_home(monkeypatch, tmp_path_factory) -> Path:
    """Each test its own ``XDG_STATE_HOME``: nodes that keep state there by default (the
    sim's pins, the builder's cut history) must not find another test's."""
    home = tmp_path_factory.mktemp("state-home")
    monkeypatch.setenv("XDG_STATE_HOME", str(home))
    return home


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
