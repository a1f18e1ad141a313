"""The intensity image beside the labels: read it, check it lies on the labels' grid, shrink it.

A clinician checks a segmentation-derived model against the CT or MR it came from, so the
touch page shows slices of that image in the model frame.  The image must be the volume the
labels were drawn on: the same voxel grid (shape, spacing, origin, direction), else the model
would sit beside the anatomy, not in it -- :func:`check_same_grid` refuses anything else with
the difference named.  It must be one scalar per voxel in three dimensions (a 4-D series or an
RGB/vector image is refused by the readers, ``volume.read_raw``, or here).

The page holds the image as a 3-D texture, so :func:`downsample` shrinks it to at most
:data:`MAX_SIDE` voxels a side (block means over whole blocks of voxels) and to one byte a voxel
after a window from its 0.5th to its 99.5th percentile: 256 x 256 x 239 bytes (15 MB) for an
MM-WHS CT, which a tablet's GPU takes.  ``value = offset + scale * byte`` gives the intensity back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .volume import DEFAULT_MAX_VOXELS, read_raw

__all__ = ["GRID_TOLERANCE", "MAX_SIDE", "Grid", "ImageVolume", "SliceVolume", "check_same_grid", "downsample",
           "load_image"]

#: Largest side of the copy the page gets, in voxels.
MAX_SIDE = 256
#: Two grids agree when their spacing and origin differ by less than this fraction of a voxel
#: and their axes by less than 1e-4 (header round-off, float32 affines).
GRID_TOLERANCE = 1e-3


@dataclass(frozen=True)
class Grid:
    """A voxel grid in the model frame: shape, spacing and origin (metres), direction (columns: i, j, k)."""

    shape: tuple[int, int, int]
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray

    @classmethod
    def of(cls, placed) -> "Grid":
        """The grid of anything placed like a volume: a ``Volume``, a ``DualModel``, an ``ImageVolume``."""
        return cls(tuple(int(n) for n in np.asarray(placed.shape).reshape(-1)),
                   np.asarray(placed.spacing, dtype=np.float64).reshape(3),
                   np.asarray(placed.origin, dtype=np.float64).reshape(3),
                   np.asarray(placed.direction, dtype=np.float64).reshape(3, 3))


@dataclass(frozen=True)
class ImageVolume:
    """One scalar per voxel on a grid placed like :class:`volume.Volume`'s mask.

    Attributes
    ----------
    data : (X, Y, Z) array, numeric
        Intensities, ``data[i, j, k]`` (a view of the file's data where possible).
    spacing, origin : (3,) float64
        Metres (origin: the model-frame position of voxel (0, 0, 0), LPS).
    direction : (3, 3) float64
        Columns are the i, j, k axes in the model frame.
    source : str
    """

    data: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    source: str = ""

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.data.shape)  # type: ignore[return-value]


@dataclass(frozen=True)
class SliceVolume:
    """The page's copy (:func:`downsample`): ``voxels`` (X, Y, Z) uint8, its grid, and
    ``value = offset + scale * byte``."""

    voxels: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    scale: float
    offset: float
    factors: tuple[int, int, int]

    def meta(self) -> dict[str, Any]:
        """JSON-ready grid and scaling (what the page's ``image`` message carries)."""
        return {"shape": list(self.voxels.shape), "spacing": self.spacing.tolist(), "origin": self.origin.tolist(),
                "direction": self.direction.tolist(), "scale": self.scale, "offset": self.offset,
                "factors": list(self.factors)}

    def to_bytes(self) -> bytes:
        """The voxels with i fastest (a WebGL 3-D texture's order: width, height, depth)."""
        return np.asfortranarray(self.voxels).tobytes(order="F")


def load_image(path: str | Path, *, max_voxels: int = DEFAULT_MAX_VOXELS) -> ImageVolume:
    """Read an intensity image (the formats :func:`volume.load_volume` reads).

    Raises
    ------
    ValueError
        Naming the file and the problem: unreadable, not 3-D (a 4-D series), more than one
        value per voxel (RGB, vector), not numbers, or no finite value at all.
    """
    raw = read_raw(path, max_voxels=max_voxels)
    zyx = raw.zyx
    if zyx.ndim != 3:
        raise ValueError(f"{path}: image has {zyx.shape[3] if zyx.ndim == 4 else '?'} values per voxel "
                         f"(a 4-D or vector image); a 3-D scalar image is needed")
    if zyx.dtype.kind not in "biuf":
        raise ValueError(f"{path}: image voxels are {zyx.dtype} (not one number each: RGB or vector?); "
                         f"a 3-D scalar image is needed")
    data = zyx.T
    if data.dtype.kind == "f" and not np.isfinite(data).any():
        raise ValueError(f"{path}: image has no finite value")
    return ImageVolume(data=data, spacing=raw.spacing_mm / 1000.0, origin=raw.origin_mm / 1000.0,
                       direction=np.asarray(raw.direction, dtype=np.float64), source=str(path))


def check_same_grid(image: Grid, other: Grid, *, name: str = "the image", what: str = "the labels") -> None:
    """Raise ValueError naming the first difference between grid ``image`` and grid ``other``.

    ``name`` and ``what`` name the two in the message (``"CT.nii.gz: its grid differs from the
    labels': shape 84x95x119 against 83x95x119"``).
    """
    voxel = float(np.min(other.spacing))
    differs = f"{name}: its grid differs from {what}'"
    if image.shape != other.shape:
        raise ValueError(f"{differs}: shape {_x(image.shape)} against {_x(other.shape)}")
    if not np.allclose(image.spacing, other.spacing, rtol=0, atol=GRID_TOLERANCE * voxel):
        raise ValueError(f"{differs}: spacing {_mm(image.spacing)} mm against {_mm(other.spacing)} mm")
    if not np.allclose(image.direction, other.direction, rtol=0, atol=1e-4):
        raise ValueError(f"{differs}: axes {np.round(image.direction, 4).tolist()} against "
                         f"{np.round(other.direction, 4).tolist()}")
    if not np.allclose(image.origin, other.origin, rtol=0, atol=GRID_TOLERANCE * voxel):
        raise ValueError(f"{differs}: origin {_mm(image.origin)} mm against {_mm(other.origin)} mm")


def _x(shape) -> str:
    return "x".join(str(int(n)) for n in shape)


def _mm(values: np.ndarray) -> str:
    return "(" + ", ".join(f"{1e3 * v:.4g}" for v in values) + ")"


def downsample(image: ImageVolume, *, max_side: int = MAX_SIDE, window: tuple[float, float] = (0.5, 99.5),
               sample: int = 1 << 20) -> SliceVolume:
    """The page's copy of ``image``: at most ``max_side`` voxels a side, one byte a voxel.

    Each axis shrinks by the smallest integer factor that fits (block means; a last partial block
    is dropped), the grid moving to the blocks' centres.  Bytes span the ``window`` percentiles
    (estimated on ``sample`` voxels at most); values beyond it clip.

    Returns
    -------
    SliceVolume
    """
    if not (isinstance(max_side, int) and max_side >= 1):
        raise ValueError(f"downsample: max_side must be an integer >= 1, got {max_side!r}")
    low_pct, high_pct = window
    if not 0.0 <= low_pct < high_pct <= 100.0:
        raise ValueError(f"downsample: window must be percentiles 0 <= low < high <= 100, got {window!r}")
    factors = tuple(max(1, math.ceil(n / max_side)) for n in image.shape)
    kept = tuple(max(1, n // f) for n, f in zip(image.shape, factors))
    blocks = np.empty(kept, dtype=np.float32)
    fi, fj, fk = factors
    chunk = max(1, (1 << 24) // max(1, kept[0] * fi * kept[1] * fj * fk))  # k-blocks per slab: <= 64 MB of float32
    for start in range(0, kept[2], chunk):
        stop = min(kept[2], start + chunk)
        slab = np.asarray(image.data[: kept[0] * fi, : kept[1] * fj, start * fk: stop * fk], dtype=np.float32)
        blocks[:, :, start:stop] = slab.reshape(kept[0], fi, kept[1], fj, stop - start, fk).mean(axis=(1, 3, 5))
    finite = np.isfinite(blocks)
    values = blocks[finite]
    step = max(1, values.size // sample)
    low, high = (np.percentile(values[::step], [low_pct, high_pct]) if values.size else (0.0, 1.0))
    scale = float(high - low) / 255.0 if high > low else 1.0
    scaled = np.where(finite, (blocks - low) / scale, 0.0)
    voxels = np.clip(np.rint(scaled), 0, 255).astype(np.uint8)
    spacing = image.spacing * np.asarray(factors)
    origin = image.origin + image.direction @ (image.spacing * (np.asarray(factors) - 1) / 2.0)
    return SliceVolume(voxels=voxels, spacing=spacing, origin=origin, direction=image.direction.copy(),
                       scale=scale, offset=float(low), factors=factors)
