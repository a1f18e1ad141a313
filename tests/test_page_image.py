"""The image beside the model, without a browser: reading, the grid check, the page's copy, the
bridge's feed, the builder's image_path and ``palpate up --image``."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import numpy as np
import pytest

from browser_helpers import wait_for
from conftest import DATA, data_file
from dual_model_builder.image import MAX_SIDE, Grid, check_same_grid, downsample, load_image
from dual_model_builder.volume import load_volume
from palpate import launch
from touch_bridge.image_feed import ImageFeed
from touch_bridge.server import IMAGE_PART_BYTES, TouchServer


def _npy(tmp_path, name: str, array: np.ndarray, spacing=(1.0, 1.0, 1.0)):
    """An .npz image with its spacing (and optionally origin) stored beside it."""
    path = tmp_path / f"{name}.npz"
    np.savez(path, image=array, spacing=np.asarray(spacing, float))
    return path


@pytest.fixture(scope="module")
def pat4():
    image = load_image(data_file("hvsmr2016/pat4-image.nii.gz"))
    labels = load_volume(data_file("hvsmr2016/pat4-label.nii.gz"), labels=[1, 2])
    return image, labels


def test_the_real_image_lies_on_its_labels_grid(pat4):
    image, labels = pat4
    assert image.shape == (83, 95, 119) and image.data.dtype == np.float64
    check_same_grid(Grid.of(image), Grid.of(labels))  # no exception
    assert float(np.abs(image.data).max()) > 100  # intensities, not labels


def test_another_grid_is_refused_with_the_difference_named(pat4):
    image, labels = pat4
    grid = Grid.of(labels)
    cases = {"shape": Grid((83, 95, 118), grid.spacing, grid.origin, grid.direction),
             "spacing": Grid(grid.shape, grid.spacing * [1.0, 1.0, 1.1], grid.origin, grid.direction),
             "origin": Grid(grid.shape, grid.spacing, grid.origin + [0.0, 0.002, 0.0], grid.direction),
             "axes": Grid(grid.shape, grid.spacing, grid.origin, grid.direction @ np.diag([-1.0, 1.0, -1.0]))}
    for what, other in cases.items():
        with pytest.raises(ValueError, match=f"pat4-image.nii.gz: its grid differs from the labels': {what}"):
            check_same_grid(Grid.of(image), other, name="pat4-image.nii.gz")
    # header round-off is not a difference
    check_same_grid(Grid.of(image), Grid(grid.shape, grid.spacing * (1 + 1e-7), grid.origin + 1e-9, grid.direction))


def test_a_4d_or_vector_or_non_numeric_image_is_refused(tmp_path):
    import nibabel as nib
    import SimpleITK as sitk

    series = tmp_path / "series.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((8, 8, 8, 3), np.float32), np.eye(4)), series)
    with pytest.raises(ValueError, match="4-D"):
        load_image(series)
    vector = tmp_path / "vector.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((8, 8, 8, 3), np.float32), isVector=True), str(vector))
    with pytest.raises(ValueError, match="values per voxel"):
        load_image(vector)
    rgb = tmp_path / "rgb.nii"
    colours = np.zeros((8, 8, 8), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    nib.save(nib.Nifti1Image(colours, np.eye(4)), rgb)
    with pytest.raises(ValueError, match="scalar"):
        load_image(rgb)
    with pytest.raises(ValueError, match="no finite value"):
        load_image(_npy(tmp_path, "nan", np.full((4, 4, 4), np.nan)))


def test_downsample_keeps_the_grid_and_the_block_means(tmp_path):
    rng = np.random.default_rng(3)
    data = rng.uniform(0, 1000, (600, 90, 300)).astype(np.float32)
    image = load_image(_npy(tmp_path, "big", data, spacing=(0.5, 1.0, 0.8)))
    copy = downsample(image)
    assert copy.factors == (3, 1, 2) and copy.voxels.shape == (200, 90, 150)
    assert max(copy.voxels.shape) <= MAX_SIDE and copy.voxels.dtype == np.uint8
    np.testing.assert_allclose(copy.spacing, image.spacing * [3, 1, 2])
    # block (0, 0, 0) covers voxels 0..2 x 0 x 0..1: its centre is the copy's origin
    np.testing.assert_allclose(copy.origin, image.origin + image.direction @ (image.spacing * [1.0, 0.0, 0.5]))
    block = data[3:6, 7, 10:12].mean()
    assert copy.offset + copy.scale * copy.voxels[1, 7, 5] == pytest.approx(block, abs=copy.scale)
    # the bytes go out with i fastest, as a WebGL 3-D texture reads them
    flat = np.frombuffer(copy.to_bytes(), np.uint8)
    assert flat[1] == copy.voxels[1, 0, 0] and flat[200] == copy.voxels[0, 1, 0]
    with pytest.raises(ValueError, match="max_side"):
        downsample(image, max_side=0)


def test_the_bridge_feed_serves_a_matching_image_and_refuses_another(pat4, tmp_path):
    image, labels = pat4

    class _Model:  # what ImageFeed reads of a model: its version and its label grid
        def __init__(self, grid: Grid, version: int) -> None:
            self.shape, self.spacing, self.origin, self.direction = (np.array(grid.shape), grid.spacing,
                                                                    grid.origin, grid.direction)
            self.version = version

    served, errors = [], []
    feed = ImageFeed(str(data_file("hvsmr2016/pat4-image.nii.gz")), publish=lambda body, meta: served.append(meta),
                     log_error=errors.append, log_info=lambda line: None).start()
    feed.set_model(_Model(Grid.of(labels), 7))
    wait_for(lambda: served, what="the image served")
    assert served[0]["shape"] == [83, 95, 119] and served[0]["source"] == "pat4-image.nii.gz"
    assert feed.state == "served" and errors == []
    shifted = Grid.of(labels)
    feed.set_model(_Model(Grid(shifted.shape, shifted.spacing, shifted.origin + 0.01, shifted.direction), 8))
    assert feed.state.startswith("refused: pat4-image.nii.gz: its grid differs from the model's labels': origin")
    assert len(errors) == 1 and "model version 8" in errors[0]
    feed.set_model(_Model(Grid(shifted.shape, shifted.spacing, shifted.origin + 0.01, shifted.direction), 8))
    assert len(errors) == 1  # once per model version
    assert len(served) == 1
    broken = ImageFeed(str(tmp_path / "missing.nii.gz"), publish=lambda body, meta: served.append(meta),
                       log_error=errors.append, log_info=lambda line: None).start()
    broken.join(10)
    assert broken.state.startswith("refused:") and "file not found" in errors[-1]


def _slow_get(port: int, path: str, *, seconds: float) -> bytes:
    """GET ``path`` reading 64 KiB every ``seconds`` (a page too busy to read); the raw response."""
    import socket as sockets

    with sockets.create_connection(("127.0.0.1", port), timeout=30) as conn:
        conn.setsockopt(sockets.SOL_SOCKET, sockets.SO_RCVBUF, 1 << 16)
        conn.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        received = b""
        while chunk := conn.recv(1 << 16):
            received += chunk
            __import__("time").sleep(seconds)
    return received


def test_the_server_serves_the_image_in_parts_even_to_a_slow_reader():
    """A CT's copy is 15 MB: websockets answers plain HTTP inside its opening handshake, whose
    5 s open_timeout cut off a body a loaded page read for longer; each 1 MiB part must reach a
    reader that takes 1 s over it (and past the WebSocket close timeout, 0.3 s)."""
    body = np.random.default_rng(2).integers(0, 256, 3 * IMAGE_PART_BYTES + 1000, dtype=np.uint8).tobytes()
    with TouchServer() as server:
        path = server.set_image(body, {"shape": [len(body), 1, 1]})
        got = b""
        for part in range(4):
            head, _, data = _slow_get(server.port, f"{path}/{part}", seconds=0.06).partition(b"\r\n\r\n")
            assert head.startswith(b"HTTP/1.1 200") and b"application/octet-stream" in head
            got += data
        assert got == body
        for missing in (f"{path}/4", f"{path}/-1", f"{path}/x", path, "/image/99/0"):
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(f"http://127.0.0.1:{server.port}{missing}")
            assert refused.value.code == 404, missing


def test_a_slow_client_gets_its_frames_between_its_poses():
    """The pose slot refills while a slow page reads; its own frames (caps) still go, in turns."""
    from websockets.sync.client import connect

    positions, orientations = np.zeros((5000, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (5000, 1))
    with TouchServer() as server:
        with connect(server.ws_url, max_size=None) as socket:
            socket.recv(timeout=10)  # welcome
            client = server.clients[0]
            kinds = []
            for n in range(3):
                server.send_to(client, b"PLPC" + bytes([n]) * 100)
                while kinds.count(b"PLPC") < n + 1:
                    server.send_poses(1, positions, orientations)  # always a new pose waiting
                    server.send_poses(1, positions, orientations)
                    frame = socket.recv(timeout=10)
                    kinds.append(frame[:4])
                    assert len(kinds) < 30, kinds
            assert kinds.count(b"PLPC") == 3 and b"PLPP" in kinds


def test_palpate_up_image_reaches_the_builder_and_the_bridge(tmp_path):
    image = tmp_path / "ct.nii.gz"
    image.write_bytes(b"")
    args = launch._parser().parse_args(["--input", "labels.nii.gz", "--labels", "1,2", "--image", str(image)])
    out = launch._overrides(args, ["builder", "sim", "bridge"])
    assert out["builder"]["image_path"] == out["bridge"]["image_path"] == str(image.resolve())
    assert "image_path" not in launch._overrides(args, ["builder", "sim"]).get("bridge", {})
    with pytest.raises(ValueError, match="--image .*not found"):
        launch._overrides(launch._parser().parse_args(["--image", str(tmp_path / "none.nii")]), ["builder", "sim"])


PAT4_LABELS, PAT4_IMAGE = DATA / "hvsmr2016/pat4-label.nii.gz", DATA / "hvsmr2016/pat4-image.nii.gz"
PAT0_LABELS = DATA / "hvsmr2016/pat0-label.nii.gz"
_NO_PAT = not (PAT4_LABELS.is_file() and PAT4_IMAGE.is_file() and PAT0_LABELS.is_file())


@pytest.mark.ros
@pytest.mark.skipif(_NO_PAT, reason=f"HVSMR pat4/pat0 not in {DATA}")
@pytest.mark.palpate(input=str(PAT4_LABELS), labels=[1, 2], particles=200,
                     builder={"output_path": "", "image_path": str(PAT4_IMAGE)})
def test_the_builder_accepts_the_image_of_its_labels(palpate_node_set):
    builder = palpate_node_set.builder
    palpate_node_set.wait_until(lambda: builder.image_state != "none", what="the image check")
    assert builder.image_state == "ok"


@pytest.mark.ros
@pytest.mark.skipif(_NO_PAT, reason=f"HVSMR pat4/pat0 not in {DATA}")
@pytest.mark.palpate(input=str(PAT4_LABELS), labels=[1, 2], particles=200,
                     builder={"output_path": "", "image_path": str(PAT0_LABELS)})
def test_the_builder_refuses_an_image_on_another_grid(palpate_node_set):
    builder = palpate_node_set.builder
    palpate_node_set.wait_until(lambda: builder.image_state != "none", what="the image check")
    assert builder.image_state.startswith("refused: pat0-label.nii.gz: its grid differs from the labels': "
                                          "shape 127x207x141 against 83x95x119")
    assert palpate_node_set.model.n_particles == 200  # the model is built and published all the same
