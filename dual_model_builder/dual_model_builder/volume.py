"""Read a segmented volume from disk into a binary foreground mask.

Every format ends up in one physical frame, ITK's LPS frame (what SimpleITK's
``GetOrigin`` / ``GetDirection`` / ``GetSpacing`` report), converted from millimetres
to metres: voxel ``ijk`` (array index order ``mask[i, j, k]``) sits at
``origin + direction @ (spacing * ijk)``.  Voxel sizes come from the header's voxel
sizes (NIfTI ``pixdim``), never from an affine's column lengths; orientation and
origin from the header's direction/affine.  Connected components smaller than
max(64, 0.1 % of the largest) voxels are dropped and reported.  Each kept voxel keeps
its label (``Volume.label_map``): the label value of a plain label map, 1 for a
boolean mask, the segment number (and the segment's name and colour in
``Volume.structures``) for a 3D Slicer segmentation.

Formats: NIfTI (``.nii``, ``.nii.gz``), NRRD (``.nrrd``, ``.nhdr``, 3D Slicer
``.seg.nrrd`` with segments and layers), MetaImage (``.mha``, ``.mhd``), a DICOM series
folder, and ``.npy`` / ``.npz`` arrays with an explicit spacing in millimetres.
See ``docs/volumes.md``.
"""

from __future__ import annotations

import contextlib
import gzip
import math
import re
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy import ndimage

from .labels import default_structures

try:  # ISA-L inflates gzip ~2.3x faster than zlib (MM-WHS 1002: 0.23 s against 0.52 s)
    from isal import igzip as _igzip
    from isal.isal_zlib import error as _isal_error
except ImportError:  # optional: the standard library reads the same streams
    _igzip, _isal_error = gzip, zlib.error

__all__ = [
    "DEFAULT_MAX_VOXELS",
    "DEFAULT_MIN_COMPONENT_FRACTION",
    "DEFAULT_MIN_COMPONENT_VOXELS",
    "Volume",
    "default_min_component_voxels",
    "keep_components",
    "load_volume",
    "read_raw",
]

DEFAULT_MAX_VOXELS = 512 * 512 * 1024
#: Components smaller than max(DEFAULT_MIN_COMPONENT_VOXELS,
#: DEFAULT_MIN_COMPONENT_FRACTION * largest component) are dropped by default.
DEFAULT_MIN_COMPONENT_VOXELS = 64
DEFAULT_MIN_COMPONENT_FRACTION = 0.001

_SLAB_VOXELS = 1 << 22  # voxels per chunk when scanning big arrays (bounds temporaries)
_SIX_CONNECTED = ndimage.generate_binary_structure(3, 1)


@dataclass(frozen=True)
class Volume:
    """A binary foreground mask on a voxel grid placed in physical space.

    Attributes
    ----------
    mask : (X, Y, Z) bool
        Foreground voxels, indexed ``mask[i, j, k]``.
    spacing : (3,) float64
        Voxel size along i, j, k in metres, all > 0.
    origin : (3,) float64
        Physical position (metres, LPS) of voxel (0, 0, 0).
    direction : (3, 3) float64
        Columns are the physical (LPS) unit directions of the i, j, k axes.
    source : str
        Where the volume came from (a path, or ``"phantom(...)"``).
    labels : tuple of int
        The label values (or segment numbers) that make up the foreground.
    report : dict
        What was read: format, original dtype, labels present with voxel counts,
        dropped components, notes. JSON-serialisable.
    label_map : (X, Y, Z) int32 or None
        The label value of every voxel (0 outside the foreground), when the input is a
        label map (a boolean mask read from a file: 1); ``None`` when it has none.  The
        builder carries it to the particles and vertices (format 2 labels).
    structures : list of dict
        ``{"label", "name", "color": [r, g, b]}`` for each foreground label: the segment's
        own name and colour where the file has them (3D Slicer), else a default palette.

    Treat the arrays as immutable; derive a new ``Volume`` with
    ``dataclasses.replace`` to change the mask.
    """

    mask: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    source: str = ""
    labels: tuple[int, ...] = ()
    report: dict[str, Any] = field(default_factory=dict)
    label_map: np.ndarray | None = None
    structures: list = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.label_map is not None:
            label_map = np.asarray(self.label_map)
            if label_map.shape != np.shape(self.mask) or label_map.dtype.kind not in "iu":
                raise ValueError(f"Volume label_map must be an integer array of the mask's shape "
                                 f"{np.shape(self.mask)}, got {label_map.dtype} {label_map.shape}")
            object.__setattr__(self, "label_map", label_map.astype(np.int32, copy=False))
        mask = np.asarray(self.mask)
        if mask.ndim != 3:
            raise ValueError(f"Volume mask must be 3-D (X, Y, Z), got shape {mask.shape}")
        if mask.dtype != np.bool_:
            raise ValueError(f"Volume mask must be bool, got {mask.dtype}")
        spacing = np.array(self.spacing, dtype=np.float64).reshape(-1)
        origin = np.array(self.origin, dtype=np.float64).reshape(-1)
        direction = np.array(self.direction, dtype=np.float64)
        if spacing.shape != (3,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
            raise ValueError(f"Volume spacing must be 3 finite values > 0, got {self.spacing!r}")
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"Volume origin must be 3 finite values, got {self.origin!r}")
        if direction.shape != (3, 3) or not np.all(np.isfinite(direction)) \
                or abs(np.linalg.det(direction)) < 1e-6:
            raise ValueError(f"Volume direction must be a finite, non-singular (3, 3) matrix, "
                             f"got {self.direction!r}")
        object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "direction", direction)
        object.__setattr__(self, "labels", tuple(int(v) for v in self.labels))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.mask.shape)  # type: ignore[return-value]

    def index_to_physical(self, ijk: np.ndarray) -> np.ndarray:
        """Physical positions (N, 3) float64 metres of voxel indices ``ijk`` (N, 3)."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return self.origin + (ijk * self.spacing) @ self.direction.T


# ----------------------------------------------------------------------------- components

def default_min_component_voxels(largest: int) -> int:
    """The default size threshold: max(64, ceil(0.1 % of the largest component))."""
    return max(DEFAULT_MIN_COMPONENT_VOXELS, math.ceil(DEFAULT_MIN_COMPONENT_FRACTION * largest))


def _bounding_box(mask: np.ndarray) -> tuple[slice, ...] | None:
    box = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(mask.any(axis=other))
        if hit.size == 0:
            return None
        box.append(slice(int(hit[0]), int(hit[-1]) + 1))
    return tuple(box)


def _components(mask: np.ndarray, min_voxels: int | None,
                box: tuple[slice, ...] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """``box``: the foreground's bounding box where the caller knows it already."""
    if box is None:
        box = _bounding_box(mask)
    info: dict[str, Any] = {"kept": 0, "kept_sizes": [], "dropped_sizes": [], "min_voxels": min_voxels}
    if box is None:
        return mask, info
    crop = mask[box]
    labelled, count = ndimage.label(crop, structure=_SIX_CONNECTED)
    sizes = np.bincount(labelled.ravel(), minlength=count + 1)[1:]
    largest = int(sizes.max())
    threshold = default_min_component_voxels(largest) if min_voxels is None else int(min_voxels)
    keep = sizes >= threshold
    keep[int(np.argmax(sizes))] = True  # never drop the largest piece
    info["min_voxels"] = threshold
    info["kept"] = int(keep.sum())
    info["kept_sizes"] = sorted((int(s) for s in sizes[keep]), reverse=True)
    info["dropped_sizes"] = sorted((int(s) for s in sizes[~keep]), reverse=True)
    if keep.all():
        return mask, info
    lookup = np.concatenate(([False], keep))
    out = np.zeros_like(mask)
    out[box] = lookup[labelled]
    return out, info


def keep_components(mask: np.ndarray, *, min_voxels: int | None) -> tuple[np.ndarray, list[int]]:
    """Drop 6-connected foreground components smaller than ``min_voxels``.

    Parameters
    ----------
    mask : (X, Y, Z) bool
        Foreground mask.
    min_voxels : int or None
        Components with fewer voxels are removed; the largest component is always
        kept. ``None`` uses :func:`default_min_component_voxels` of the largest
        component (max(64, 0.1 %)). ``0`` or ``1`` keeps everything.

    Returns
    -------
    mask : (X, Y, Z) bool
        The filtered mask (the input object itself when nothing was dropped).
    dropped : list of int
        Sizes in voxels of the removed components, largest first.
    """
    mask = np.asarray(mask)
    if mask.ndim != 3:
        raise ValueError(f"mask must be 3-D, got shape {mask.shape}")
    if mask.dtype != np.bool_:
        raise ValueError(f"mask must be bool, got {mask.dtype}")
    if min_voxels is not None:
        if isinstance(min_voxels, bool) or not isinstance(min_voxels, (int, np.integer)) or min_voxels < 0:
            raise ValueError(f"min_voxels must be an integer >= 0 or None, got {min_voxels!r}")
    out, info = _components(mask, min_voxels)
    return out, info["dropped_sizes"]


# ----------------------------------------------------------------------------- reading

@dataclass
class _Raw:
    """What a reader found: data in (Z, Y, X[, layer]) order plus geometry in mm."""

    zyx: np.ndarray
    spacing_mm: np.ndarray
    origin_mm: np.ndarray
    direction: np.ndarray
    report: dict[str, Any]
    segments: list[dict[str, Any]] | None = None
    keep_alive: Any = None  # the SimpleITK image a zero-copy view points into


_FORMATS = {
    ".nii.gz": "nifti", ".nii": "nifti",
    ".seg.nrrd": "nrrd", ".nrrd": "nrrd", ".nhdr": "nrrd",
    ".mha": "metaimage", ".mhd": "metaimage",
    ".npy": "npy", ".npz": "npz",
}


def _format_of(path: Path) -> str:
    if path.is_dir():
        return "dicom"
    name = path.name.lower()
    for suffix, fmt in _FORMATS.items():
        if name.endswith(suffix):
            return fmt
    raise ValueError(f"{path}: unsupported file type; expected a DICOM series folder or one of "
                     f"{', '.join(_FORMATS)}")


def _itk_message(error: Exception) -> str:
    lines = [ln.strip() for ln in str(error).splitlines() if ln.strip()]
    for ln in lines:
        if ln.startswith("Description:"):
            return ln[len("Description:"):].strip()
    return lines[-1] if lines else type(error).__name__


def _check_size(path: Path, size: Sequence[int], components: int, max_voxels: int) -> None:
    count = math.prod(int(n) for n in size) * max(int(components), 1)
    if count > max_voxels:
        dims = "x".join(str(int(n)) for n in size)
        extra = f" x {components} layers" if components > 1 else ""
        raise ValueError(f"{path}: volume of {dims}{extra} = {count:,} voxels exceeds "
                         f"max_voxels={max_voxels:,}")


def _check_dimension(path: Path, shape: Sequence[int], what: str = "image") -> None:
    if len(shape) == 2:
        raise ValueError(f"{path}: {what} is 2-D (shape {tuple(shape)}); a 3-D volume is needed")
    if len(shape) != 3:
        raise ValueError(f"{path}: {what} is {len(shape)}-D (shape {tuple(shape)}); a 3-D volume is needed")


def _check_spacing(path: Path, spacing: Any, where: str) -> np.ndarray:
    try:
        values = np.array(spacing, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {where} spacing {spacing!r} is not three numbers") from None
    if values.shape != (3,):
        raise ValueError(f"{path}: {where} spacing must have 3 values, got {values.size}")
    if not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ValueError(f"{path}: {where} spacing {values.tolist()} mm must be finite and > 0")
    return values


@contextlib.contextmanager
def _quiet_itk():
    """ITK prints warnings straight to stderr; our checks report what matters."""
    import SimpleITK as sitk

    shown = sitk.ProcessObject.GetGlobalWarningDisplay()
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    try:
        yield
    finally:
        sitk.ProcessObject.SetGlobalWarningDisplay(shown)


def _itk_reader(path: Path, io_name: str):
    import SimpleITK as sitk

    reader = sitk.ImageFileReader()
    reader.SetImageIO(io_name)
    reader.SetFileName(str(path))
    try:
        with _quiet_itk():
            reader.ReadImageInformation()
    except RuntimeError as error:
        raise ValueError(f"{path}: cannot read as {io_name[:-7]}: {_itk_message(error)}") from None
    return reader


def _itk_geometry(reader_or_image) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    spacing = np.array(reader_or_image.GetSpacing(), dtype=np.float64)
    origin = np.array(reader_or_image.GetOrigin(), dtype=np.float64)
    direction = np.array(reader_or_image.GetDirection(), dtype=np.float64).reshape(3, 3)
    return spacing, origin, direction


_HEADER_BYTES = 1 << 20  # an NRRD / MetaImage text header longer than this is refused
_SIZE_FIELDS = {"nrrd": re.compile(r"sizes:(.*)"), "metaimage": re.compile(r"DimSize\s*=(.*)")}


def _header_sizes(path: Path, fmt: str) -> list[int] | None:
    """The axis sizes a NRRD (``sizes:``) or MetaImage (``DimSize =``) header states.

    Read from the text header itself, as Python integers: ITK parses them into 32-bit
    values, so ``sizes: 4294967297 1 1`` reads as (1, 1, 1) there and would pass the
    ``max_voxels`` check before ITK allocates the real size.  ``None`` when the
    header states none (ITK then reports the problem).
    """
    with open(path, "rb") as stream:
        text = stream.read(_HEADER_BYTES).decode("latin-1")
    pattern = _SIZE_FIELDS[fmt]
    for line in text.splitlines():
        line = line.strip()
        if not line and fmt == "nrrd":
            break  # end of an attached NRRD header: the data follows
        if fmt == "metaimage" and line.startswith("ElementDataFile"):
            break
        found = pattern.fullmatch(line)
        if found is None:
            continue
        words = found.group(1).split()
        if not words or not all(re.fullmatch(r"[+-]?\d+", w) for w in words):
            raise ValueError(f"{path}: header sizes {found.group(1).strip()!r} are not integers")
        sizes = [int(w) for w in words]
        if any(n <= 0 for n in sizes):
            raise ValueError(f"{path}: header sizes {sizes} must all be > 0")
        return sizes
    return None


def _read_itk_file(path: Path, fmt: str, max_voxels: int) -> _Raw:
    import SimpleITK as sitk

    stated = _header_sizes(path, fmt)
    if stated is not None:
        _check_size(path, stated, 1, max_voxels)  # before ITK parses (and wraps) them
    io_name = {"nrrd": "NrrdImageIO", "metaimage": "MetaImageIO"}[fmt]
    reader = _itk_reader(path, io_name)
    size = reader.GetSize()
    components = reader.GetNumberOfComponents()
    # NRRD sizes include the component (layer) axis; MetaImage's DimSize does not.
    seen = math.prod(size) * (max(int(components), 1) if fmt == "nrrd" else 1)
    if stated is not None and math.prod(stated) != seen:
        raise ValueError(f"{path}: the header states sizes {stated}, the image reader sees "
                         f"{list(size)} x {components} component(s); refused")
    _check_dimension(path, size)
    keys = set(reader.GetMetaDataKeys())
    is_seg = fmt == "nrrd" and "Segment0_LabelValue" in keys
    if components > 1 and not is_seg:
        raise ValueError(f"{path}: image has {components} values per voxel (a 4-D or vector image); "
                         f"a 3-D scalar volume is needed")
    _check_size(path, size, components, max_voxels)
    spacing, origin, direction = _itk_geometry(reader)
    segments = _slicer_segments(reader, keys) if is_seg else None
    try:
        with _quiet_itk():
            image = reader.Execute()
    except RuntimeError as error:
        raise ValueError(f"{path}: cannot read {fmt} data (corrupt or truncated?): "
                         f"{_itk_message(error)}") from None
    zyx = sitk.GetArrayViewFromImage(image)
    report = {"format": "seg.nrrd" if is_seg else fmt,
              "original_dtype": str(zyx.dtype),
              "pixel_type": image.GetPixelIDTypeAsString()}
    if is_seg:
        report["layers"] = int(components)
    return _Raw(zyx, spacing, origin, direction, report, segments, keep_alive=image)


def _slicer_segments(reader, keys: set[str]) -> list[dict[str, Any]]:
    segments = []
    n = 0
    while f"Segment{n}_LabelValue" in keys:
        def get(name: str, default: str = "") -> str:
            key = f"Segment{n}_{name}"
            return reader.GetMetaData(key) if key in keys else default
        segments.append({"label": n + 1, "name": get("Name"), "id": get("ID"),
                         "layer": int(get("Layer", "0") or 0), "value": int(get("LabelValue")),
                         "color": _slicer_color(get("Color"))})
        n += 1
    return segments


def _slicer_color(text: str) -> list[int] | None:
    """Slicer's ``"r g b"`` (floats in 0..1) as 0..255 ints; ``None`` if missing or garbled."""
    try:
        rgb = [float(word) for word in text.split()]
    except ValueError:
        return None
    if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):  # NaN fails the range test too
        return None
    return [int(round(c * 255)) for c in rgb]


def _nifti_raw_pixdim(head: bytes) -> np.ndarray:
    """pixdim[1:4] exactly as stored (nibabel silently replaces negative values by their abs)."""
    for order in "<>":
        size = int(np.frombuffer(head[:4], dtype=f"{order}i4")[0])
        if size == 348:
            return np.frombuffer(head[80:92], dtype=f"{order}f4").astype(np.float64)
        if size == 540:
            return np.frombuffer(head[112:136], dtype=f"{order}f8").astype(np.float64)
    raise ValueError("not a NIfTI header (sizeof_hdr is neither 348 nor 540)")


#: Largest accepted NIfTI data offset (header + extensions), bytes: extensions are
#: metadata (XML, JSON, DICOM tags), far smaller than this.
MAX_NIFTI_DATA_OFFSET = 64 * 2**20
#: Bytes a gzip stream may hold beyond what the header announces (some writers pad).
NIFTI_TRAILING_BYTES = 64 * 2**10


def _open_maybe_gzip(path: Path):
    with open(path, "rb") as probe:
        gz = probe.read(2) == b"\x1f\x8b"
    return gzip.open(path, "rb") if gz else open(path, "rb")


def _check_nifti_extensions(path: Path) -> None:
    """Walk the header extensions' sizes before nibabel reads them.

    nibabel reads each extension whole (``esize`` is an int32, up to 2 GiB), so a
    small gzip file announcing a huge extension would inflate it in memory.  The data
    offset must be at most :data:`MAX_NIFTI_DATA_OFFSET` and every extension must fit
    below it; the extension contents are skipped, never held.
    """
    try:
        with _open_maybe_gzip(path) as stream:
            head = stream.read(544)
            for order in "<>":
                size = int(np.frombuffer(head[:4], dtype=f"{order}i4")[0]) if len(head) >= 4 else 0
                if size in (348, 540):
                    break
            else:
                return  # not a NIfTI header: nibabel names the problem
            if len(head) < size + 4 or head[size:size + 1] == b"\x00":
                return  # no extensions
            if size == 348:
                offset = float(np.frombuffer(head[108:112], dtype=f"{order}f4")[0])
            else:
                offset = float(np.frombuffer(head[168:176], dtype=f"{order}i8")[0])
            if not math.isfinite(offset) or offset > MAX_NIFTI_DATA_OFFSET:
                raise ValueError(f"{path}: NIfTI vox_offset {offset:g} is beyond the "
                                 f"{MAX_NIFTI_DATA_OFFSET:,} bytes allowed for header and extensions")
            stream.seek(size + 4)
            # A vox_offset inside the header makes nibabel read extensions to the end of
            # the file: bound that walk by the largest accepted offset instead.
            to_end = offset < size + 4
            left = (MAX_NIFTI_DATA_OFFSET if to_end else int(offset)) - (size + 4)
            while left >= 16 or to_end:
                entry = stream.read(8)
                if len(entry) < 8:
                    return  # the end, or truncated: nibabel reports it
                esize = int(np.frombuffer(entry[:4], dtype=f"{order}i4")[0])
                if esize < 8 or esize > left:
                    raise ValueError(f"{path}: NIfTI header extension of {esize:,} bytes does not fit "
                                     f"the {left:,} bytes before the data (vox_offset {offset:g})")
                stream.seek(esize - 8, 1)  # skipped in bounded chunks, not held
                left -= esize
    except (OSError, EOFError, zlib.error) as error:
        raise ValueError(f"{path}: corrupt or truncated gzip stream: {error}") from None


def _read_nifti_bytes(path: Path, limit: int) -> bytes:
    """The file's first ``limit`` bytes (header, extensions and voxels), uncompressed.

    A gzip stream is inflated only up to ``limit`` plus :data:`NIFTI_TRAILING_BYTES`:
    more is refused, so trailing data cannot inflate without bound.  A stream that
    ends within that is read to its end, so its CRC and length are verified (nibabel
    and ITK stop after the voxels they need, and ITK accepts a truncated stream).
    """
    with open(path, "rb") as raw:
        if raw.read(2) != b"\x1f\x8b":
            raw.seek(0)
            return raw.read(limit)
        raw.seek(0)
        try:
            with _igzip.GzipFile(fileobj=raw, mode="rb") as stream:
                data = stream.read(limit)
                if len(data) == limit and len(stream.read(NIFTI_TRAILING_BYTES + 1)) > NIFTI_TRAILING_BYTES:
                    raise ValueError(f"{path}: gzip stream inflates to more than the {limit:,} bytes the "
                                     f"header announces (header, extensions and voxels) plus "
                                     f"{NIFTI_TRAILING_BYTES:,}; refused without inflating the rest")
        except (OSError, EOFError, zlib.error, _isal_error) as error:
            raise ValueError(f"{path}: corrupt or truncated gzip stream: {error}") from None
    return data


def _read_nifti(path: Path, max_voxels: int) -> _Raw:
    import nibabel as nib

    notes: list[str] = []
    _check_nifti_extensions(path)
    try:  # the header first: dimensions and size are checked before the data is read
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            image = nib.load(str(path))
            header = image.header
            shape = tuple(int(n) for n in image.shape)
            data_offset = int(image.dataobj.offset)
            data_bytes = math.prod(shape) * header.get_data_dtype().itemsize
            with (gzip.open(path, "rb") if path.name.lower().endswith(".gz") else open(path, "rb")) as handle:
                pixdim = _nifti_raw_pixdim(handle.read(540))
        notes += [str(w.message) for w in caught]
    except Exception as error:  # nibabel raises many types for a bad file
        raise ValueError(f"{path}: cannot read as NIfTI: {error}") from None
    # Trailing singleton axes (e.g. a time axis of length 1) are not a fourth dimension.
    while len(shape) > 3 and shape[-1] == 1:
        shape = shape[:-1]
    _check_dimension(path, shape)
    _check_size(path, shape, 1, max_voxels)
    if not np.all(np.isfinite(pixdim)) or np.any(pixdim <= 0):
        raise ValueError(f"{path}: NIfTI pixdim voxel sizes {pixdim.tolist()} must be finite and > 0")
    # Voxel sizes from pixdim (the header zooms); orientation and origin from the affine
    # nibabel trusts (sform if set, else qform), with its column lengths divided out.
    # A unit-scaled sform over real zooms (ACDC) thus keeps both its orientation and
    # the true voxel size; ITK instead drops such an sform with a warning.
    affine = np.asarray(header.get_best_affine(), dtype=np.float64)
    columns = affine[:3, :3]
    scale = np.linalg.norm(columns, axis=0)
    if not np.all(np.isfinite(affine)) or np.any(scale <= 0):
        raise ValueError(f"{path}: NIfTI affine {affine[:3].tolist()} is not finite or is singular")
    if not np.allclose(scale, pixdim, rtol=1e-4):
        notes.append(f"affine voxel sizes {np.round(scale, 6).tolist()} mm disagree with pixdim "
                     f"{np.round(pixdim, 6).tolist()} mm; pixdim used")
    ras_direction = columns / scale
    u, _, vt = np.linalg.svd(ras_direction)
    if not np.allclose(u @ vt, ras_direction, atol=1e-4):
        notes.append("affine axes are not orthogonal (shear); the nearest rotation is used")
    ras_to_lps = np.diag([-1.0, -1.0, 1.0])
    direction = ras_to_lps @ (u @ vt)
    origin = ras_to_lps @ affine[:3, 3]
    if any(n < 0 for n in shape):
        raise ValueError(f"{path}: NIfTI dims {shape} are negative")
    if not 0 <= data_offset <= MAX_NIFTI_DATA_OFFSET:
        raise ValueError(f"{path}: NIfTI data offset {data_offset:,} is outside 0..{MAX_NIFTI_DATA_OFFSET:,} bytes")
    whole = _read_nifti_bytes(path, data_offset + data_bytes)
    dtype = header.get_data_dtype()
    slope, inter = header.get_slope_inter()
    if 0 < data_bytes <= len(whole) - data_offset and dtype.kind in "biuf" \
            and slope in (None, 1.0) and inter in (None, 0.0):
        # Unscaled numbers: a view of the inflated bytes, as nibabel would return them
        # (same dtype and byte order) without its copy of 125 MB (MM-WHS: 0.2 s).
        data = np.frombuffer(whole, dtype=dtype, count=math.prod(shape), offset=data_offset)
        data = data.reshape(shape, order="F")
    else:
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                klass = nib.Nifti2Image if isinstance(header, nib.Nifti2Header) else nib.Nifti1Image
                data = np.asanyarray(klass.from_bytes(whole).dataobj)
            notes += [str(w.message) for w in caught]
        except Exception as error:
            raise ValueError(f"{path}: cannot read NIfTI data (corrupt or truncated file?): {error}") from None
        del whole
        data = data.reshape(shape)
    report = {"format": "nifti", "original_dtype": str(header.get_data_dtype()),
              "qform_code": int(header["qform_code"]), "sform_code": int(header["sform_code"])}
    if notes:
        report["notes"] = notes
    # NIfTI data is (i, j, k) in Fortran order; its transpose is C-ordered (k, j, i).
    return _Raw(data.T, pixdim, origin, direction, report)


def _read_dicom(path: Path, max_voxels: int) -> _Raw:
    import SimpleITK as sitk

    series = sitk.ImageSeriesReader()
    try:
        with _quiet_itk():
            ids = series.GetGDCMSeriesIDs(str(path))
    except RuntimeError as error:
        raise ValueError(f"{path}: cannot scan folder for DICOM: {_itk_message(error)}") from None
    if not ids:
        raise ValueError(f"{path}: folder holds no DICOM series")
    if len(ids) > 1:
        counts = {uid: len(series.GetGDCMSeriesFileNames(str(path), uid)) for uid in ids}
        raise ValueError(f"{path}: folder holds {len(ids)} DICOM series {counts}; "
                         f"put one series per folder")
    files = series.GetGDCMSeriesFileNames(str(path), ids[0])
    first = _itk_reader(Path(files[0]), "GDCMImageIO")
    cols, rows = first.GetSize()[:2]
    size = (cols, rows, len(files))
    if first.GetNumberOfComponents() > 1:
        raise ValueError(f"{path}: DICOM series has {first.GetNumberOfComponents()} values per voxel; "
                         f"a scalar label image is needed")
    _check_size(path, size, 1, max_voxels)
    if len(files) < 2:
        raise ValueError(f"{path}: DICOM series has one slice, i.e. a 2-D image; a 3-D volume is needed")
    series.SetFileNames(files)
    try:
        with _quiet_itk():
            image = series.Execute()
    except RuntimeError as error:
        raise ValueError(f"{path}: cannot read DICOM series: {_itk_message(error)}") from None
    _check_dimension(path, image.GetSize())
    spacing, origin, direction = _itk_geometry(image)
    zyx = sitk.GetArrayViewFromImage(image)
    report = {"format": "dicom", "original_dtype": str(zyx.dtype), "series_uid": ids[0],
              "slices": len(files)}
    return _Raw(zyx, spacing, origin, direction, report, keep_alive=image)


def _npy_header_shape(handle, path: Path) -> tuple[tuple[int, ...], np.dtype]:
    try:
        version = np.lib.format.read_magic(handle)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(handle)
    except ValueError as error:
        raise ValueError(f"{path}: cannot read the .npy header: {error}") from None
    return tuple(shape), dtype


def _read_numpy(path: Path, fmt: str, spacing: Any, max_voxels: int) -> _Raw:
    extras: dict[str, np.ndarray] = {}
    try:
        if fmt == "npy":
            with open(path, "rb") as handle:
                shape, dtype = _npy_header_shape(handle, path)
            _check_dimension(path, shape, "array")
            _check_size(path, shape, 1, max_voxels)
            data = np.load(path, allow_pickle=False)
            key = None
        else:
            with zipfile.ZipFile(path) as archive:
                names = [n[:-4] for n in archive.namelist() if n.endswith(".npy")]
                arrays = [n for n in names if n not in ("spacing", "origin", "direction")]
                if "mask" in names:
                    key = "mask"
                elif len(arrays) == 1:
                    key = arrays[0]
                else:
                    raise ValueError(f"{path}: npz needs an array named 'mask' or exactly one array, "
                                     f"found {names}")
                with archive.open(key + ".npy") as handle:
                    shape, dtype = _npy_header_shape(handle, path)
                _check_dimension(path, shape, f"array '{key}'")
                _check_size(path, shape, 1, max_voxels)
            with np.load(path, allow_pickle=False) as archive_arrays:
                data = archive_arrays[key]
                extras = {n: archive_arrays[n] for n in ("spacing", "origin", "direction") if n in names}
    except ValueError:
        raise
    except Exception as error:  # zip, pickle and header errors
        raise ValueError(f"{path}: cannot read as {fmt}: {error}") from None
    if data.dtype.kind not in "biuf":
        raise ValueError(f"{path}: array dtype {data.dtype} is not boolean, integer or float")
    report: dict[str, Any] = {"format": fmt, "original_dtype": str(data.dtype)}
    if key is not None:
        report["array"] = key
    if spacing is None:
        if "spacing" not in extras:
            raise ValueError(f"{path}: {fmt} carries no voxel size; pass spacing=(sx, sy, sz) in mm"
                             + (" or store a 'spacing' array" if fmt == "npz" else ""))
        spacing_mm = _check_spacing(path, extras["spacing"], "stored")
    else:
        spacing_mm = _check_spacing(path, spacing, "given")
    origin = np.zeros(3)
    direction = np.eye(3)
    if "origin" in extras:
        origin = np.array(extras["origin"], dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"{path}: stored origin must be 3 finite values (mm)")
    if "direction" in extras:
        direction = np.array(extras["direction"], dtype=np.float64)
        if direction.shape != (3, 3) or not np.all(np.isfinite(direction)) \
                or abs(np.linalg.det(direction)) < 1e-6:
            raise ValueError(f"{path}: stored direction must be a finite non-singular 3x3 matrix")
    return _Raw(data.T, spacing_mm, origin, direction, report)


# ----------------------------------------------------------------------------- labels

def _slabs(zyx: np.ndarray):
    """Yield (first index, slab) along axis 0, each slab about _SLAB_VOXELS voxels."""
    per = max(1, _SLAB_VOXELS // max(1, math.prod(zyx.shape[1:])))
    for start in range(0, zyx.shape[0], per):
        yield start, zyx[start:start + per]


def _label_counts(path: Path, zyx: np.ndarray) -> dict[int, int]:
    """Voxel count of every value, scanning slab by slab (no full-size temporaries)."""
    dtype = zyx.dtype
    if dtype == np.bool_:
        n = int(sum(np.count_nonzero(s) for _, s in _slabs(zyx)))
        return {0: zyx.size - n, 1: n}
    if dtype.kind in "iu" and dtype.itemsize <= 2:
        low = int(np.iinfo(dtype).min)
        total = np.zeros(1 << (8 * dtype.itemsize), dtype=np.int64)
        zeros = 0
        for _, s in _slabs(zyx):
            # A label map is mostly background: counting only the nonzero voxels is
            # ~5x faster than a bincount of them all (MM-WHS 1002: 40 ms against 216 ms).
            flat = s.reshape(-1)
            hit = flat[flat != 0]
            zeros += flat.size - hit.size
            total += np.bincount(np.subtract(hit, low, dtype=np.intp), minlength=total.size)
        total[-low] += zeros
        values = np.flatnonzero(total)
        return {int(v) + low: int(total[v]) for v in values}
    counts: dict[int, int] = {}
    for _, s in _slabs(zyx):
        if dtype.kind == "f":
            if not np.all(np.isfinite(s)):
                raise ValueError(f"{path}: data contains NaN or infinite values; a label map is needed")
            if not np.array_equal(s, np.round(s)):
                raise ValueError(f"{path}: data has non-integer values (an intensity image?); "
                                 f"a label map or binary mask is needed")
        values, n = np.unique(s, return_counts=True)
        for v, c in zip(values.tolist(), n.tolist()):
            counts[int(v)] = counts.get(int(v), 0) + int(c)
    return counts


def _describe(present: dict[int, int], segments: list[dict[str, Any]] | None = None) -> str:
    if segments:
        return ", ".join(f"{s['label']} '{s['name']}' ({s['voxels']:,} voxels)" for s in segments
                         if s["voxels"] > 0) or "none"
    return ", ".join(f"{v} ({n:,} voxels)" for v, n in sorted(present.items())) or "none"


def _choose(path: Path, present: dict[int, int], labels: Sequence[int] | None,
            segments: list[dict[str, Any]] | None = None) -> tuple[int, ...]:
    what = "segments" if segments else "labels"
    if not present:
        raise ValueError(f"{path}: mask is empty (no foreground voxels)")
    if labels is None:
        if len(present) > 1:
            raise ValueError(f"{path}: label map with {len(present)} {what} present: "
                             f"{_describe(present, segments)}; choose them with labels=[...]")
        return tuple(present)
    if isinstance(labels, (int, np.integer)):
        labels = [int(labels)]
    chosen: list[int] = []
    for value in labels:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{path}: labels must be integers, got {value!r}")
        if int(value) not in chosen:
            chosen.append(int(value))
    if not chosen:
        raise ValueError(f"{path}: labels is empty; {what} present: {_describe(present, segments)}")
    if 0 in chosen and not segments:
        raise ValueError(f"{path}: label 0 is background; {what} present: {_describe(present, segments)}")
    missing = [v for v in chosen if v not in present]
    if missing:
        raise ValueError(f"{path}: {what} {missing} not present; {what} present: "
                         f"{_describe(present, segments)}")
    return tuple(chosen)


def _select(zyx: np.ndarray, values: Sequence[int]) -> np.ndarray:
    out = np.empty(zyx.shape, dtype=np.bool_)
    for start, s in _slabs(zyx):
        hit = s == values[0]
        for v in values[1:]:
            hit |= s == v
        out[start:start + s.shape[0]] = hit
    return out


def _transpose_zyx(zyx: np.ndarray) -> np.ndarray:
    """C-ordered (Z, Y, X) -> C-ordered (X, Y, Z), i.e. (i, j, k).

    One 2-D transpose per Y row is ~10x faster than a strided 3-D copy.
    """
    out = np.empty(zyx.shape[::-1], dtype=zyx.dtype)
    for y in range(zyx.shape[1]):
        out[:, y, :] = zyx[:, y, :].T
    return out


def _segment_mask(zyx: np.ndarray, segment: dict[str, Any]) -> np.ndarray:
    layer = zyx if zyx.ndim == 3 else zyx[..., segment["layer"]]
    return layer == segment["value"]


def _box_labels(raw: _Raw, mask_zyx: np.ndarray, box_zyx: tuple[slice, ...],
                chosen: tuple[int, ...]) -> np.ndarray | None:
    """The label of each voxel in the foreground's box, transposed to (i, j, k).

    Nonzero exactly where ``mask_zyx`` is set.  ``None`` where one constant does: a
    single label chosen from a plain label map (or a boolean mask).  Segments give
    their number, a later segment overwriting an earlier one where layered segments
    overlap.  Read before the raw data is released.
    """
    if raw.segments is not None:
        numbers = np.zeros(tuple(s.stop - s.start for s in box_zyx), dtype=np.int32)
        crop = raw.zyx[box_zyx]
        for seg in raw.segments:
            if seg["label"] in chosen:
                numbers[_segment_mask(crop, seg)] = seg["label"]
        return _transpose_zyx(numbers)
    if len(chosen) == 1:
        return None
    return _transpose_zyx(np.where(mask_zyx[box_zyx], raw.zyx[box_zyx], 0))


def _fill_label_map(mask: np.ndarray, box: tuple[slice, ...], box_labels: np.ndarray | None,
                    constant: int) -> np.ndarray:
    """``(X, Y, Z) int32``: ``box_labels`` (or ``constant``) where ``mask`` is set, else 0.

    Only the box is written: the zeros outside it stay untouched pages of ``np.zeros``.
    """
    label_map = np.zeros(mask.shape, dtype=np.int32)
    source = np.int32(constant) if box_labels is None else box_labels
    np.copyto(label_map[box], source, where=mask[box], casting="unsafe")
    return label_map


def _segment_structures(segments: list[dict[str, Any]], chosen: tuple[int, ...]) -> list[dict[str, Any]]:
    """Name and colour of each chosen segment; the default palette where a colour is missing."""
    palette = {entry["label"]: entry["color"] for entry in default_structures(chosen)}
    return [{"label": seg["label"], "name": seg["name"] or f"segment {seg['label']}",
             "color": list(seg["color"] or palette[seg["label"]])}
            for seg in segments if seg["label"] in chosen]


def _foreground(path: Path, raw: _Raw, labels: Sequence[int] | None) -> tuple[np.ndarray, tuple[int, ...]]:
    zyx = raw.zyx
    if raw.segments is not None:
        for seg in raw.segments:
            if zyx.ndim == 4 and not 0 <= seg["layer"] < zyx.shape[3]:
                raise ValueError(f"{path}: segment {seg['name']!r} names layer {seg['layer']}, "
                                 f"file has {zyx.shape[3]}")
            seg["voxels"] = int(np.count_nonzero(_segment_mask(zyx, seg)))
        present = {s["label"]: s["voxels"] for s in raw.segments if s["voxels"] > 0}
        raw.report["segments"] = raw.segments
        raw.report["labels_present"] = present
        chosen = _choose(path, present, labels, raw.segments)
        mask = np.zeros(zyx.shape[:3], dtype=np.bool_)
        for seg in raw.segments:
            if seg["label"] in chosen:
                mask |= _segment_mask(zyx, seg)
        return mask, chosen
    counts = _label_counts(path, zyx)
    present = {v: n for v, n in counts.items() if v != 0 and n > 0}
    raw.report["labels_present"] = present
    chosen = _choose(path, present, labels)
    return _select(zyx, chosen), chosen


# ----------------------------------------------------------------------------- public

def read_raw(path: str | Path, *, spacing: Sequence[float] | None = None,
             max_voxels: int = DEFAULT_MAX_VOXELS) -> _Raw:
    """A file as stored (``.zyx`` (Z, Y, X[, layer]), ``.spacing_mm``, ``.origin_mm``, ``.direction`` LPS,
    ``.report``), checked as :func:`load_volume` checks it before its labels (``image`` reads through it)."""
    path = Path(path)
    if isinstance(max_voxels, bool) or not isinstance(max_voxels, (int, np.integer)) or max_voxels < 1:
        raise ValueError(f"max_voxels must be a positive integer, got {max_voxels!r}")
    if not path.exists():
        raise ValueError(f"{path}: file not found")
    if not (path.is_file() or path.is_dir()):
        # A FIFO or device would block (or never end) the header reads below.
        raise ValueError(f"{path}: not a regular file or a folder")
    fmt = _format_of(path)
    if fmt == "nifti":
        raw = _read_nifti(path, max_voxels)
    elif fmt in ("nrrd", "metaimage"):
        raw = _read_itk_file(path, fmt, max_voxels)
    elif fmt == "dicom":
        raw = _read_dicom(path, max_voxels)
    else:
        raw = _read_numpy(path, fmt, spacing, max_voxels)
    if spacing is not None and fmt not in ("npy", "npz"):
        raw.report.setdefault("notes", []).append(
            f"header spacing {raw.spacing_mm.tolist()} mm overridden by the spacing argument")
        raw.spacing_mm = _check_spacing(path, spacing, "given")
    raw.spacing_mm = _check_spacing(path, raw.spacing_mm, "header")
    if not np.all(np.isfinite(raw.origin_mm)) or not np.all(np.isfinite(raw.direction)) \
            or abs(np.linalg.det(raw.direction)) < 1e-6:
        raise ValueError(f"{path}: header origin/direction is not finite or the direction is singular")
    return raw


def load_volume(path: str | Path, *, labels: Sequence[int] | int | None = None,
                spacing: Sequence[float] | None = None, max_voxels: int = DEFAULT_MAX_VOXELS,
                min_component_voxels: int | None = None) -> Volume:
    """Read a segmented volume and return its binary foreground.

    Parameters
    ----------
    path : str or Path
        A NIfTI (``.nii``, ``.nii.gz``), NRRD (``.nrrd``, ``.nhdr``, ``.seg.nrrd``),
        MetaImage (``.mha``, ``.mhd``), NumPy (``.npy``, ``.npz``) file, or a folder
        holding one DICOM series.
    labels : sequence of int, optional
        Label values that form the foreground (for a 3D Slicer ``.seg.nrrd``: segment
        numbers, 1 = the first segment in the header). Needed only when more than one
        nonzero label is present; a binary mask needs none.
    spacing : (3,) float, optional
        Voxel size in millimetres (like medical headers). Required for ``.npy`` (and
        ``.npz`` without a ``spacing`` array); for other formats it overrides the header.
    max_voxels : int
        Refuse volumes with more voxels (times layers) than this, checked from the
        header before any voxel data is read.
    min_component_voxels : int, optional
        Drop 6-connected foreground pieces smaller than this (see
        :func:`keep_components`); default max(64, 0.1 % of the largest piece).

    Returns
    -------
    Volume
        ``mask`` (X, Y, Z) bool, spacing/origin in metres, LPS direction, a report, and
        ``label_map`` (X, Y, Z) int32: each kept voxel's label value (1 for a boolean
        mask; the segment number for a ``.seg.nrrd``, a later segment winning where
        layered segments overlap), 0 wherever ``mask`` is False.  ``structures`` holds a
        ``.seg.nrrd``'s segment names and colours (the default palette for a segment
        without a readable colour); it is empty for a plain label map.

    Raises
    ------
    ValueError
        Naming the file and the problem: missing/unreadable/corrupt file, not 3-D, too
        big, bad voxel sizes, NaN/inf or non-integer data, empty mask, labels absent or
        not chosen.
    """
    path = Path(path)
    if min_component_voxels is not None and (isinstance(min_component_voxels, bool) or not isinstance(
            min_component_voxels, (int, np.integer)) or min_component_voxels < 0):
        raise ValueError(f"min_component_voxels must be an integer >= 0 or None, got {min_component_voxels!r}")
    raw = read_raw(path, spacing=spacing, max_voxels=max_voxels)
    mask_zyx, chosen = _foreground(path, raw, labels)
    box_zyx = _bounding_box(mask_zyx)
    if box_zyx is None:
        raise ValueError(f"{path}: mask is empty (no foreground voxels)")
    int32 = np.iinfo(np.int32)
    keep_labels = all(int32.min <= v <= int32.max for v in chosen)
    box_labels = _box_labels(raw, mask_zyx, box_zyx, chosen) if keep_labels else None
    raw.keep_alive = None  # the raw data is not read after this
    # Only the foreground's bounding box is transposed (MM-WHS 1002, label 205: 4 % of
    # the grid); the rest of the (i, j, k) mask is zeros the system hands out lazily.
    # Where the labels are transposed anyway, the mask is where they are nonzero
    # (all seven MM-WHS labels: 50 ms less than a second transpose).
    box = box_zyx[::-1]
    mask = np.zeros(mask_zyx.shape[::-1], dtype=np.bool_)
    mask[box] = _transpose_zyx(mask_zyx[box_zyx]) if box_labels is None else box_labels != 0
    del mask_zyx
    foreground = int(np.count_nonzero(mask[box]))
    mask, components = _components(mask, min_component_voxels, box)
    label_map = _fill_label_map(mask, box, box_labels, chosen[0]) if keep_labels else None
    del box_labels
    structures = _segment_structures(raw.segments, chosen) if raw.segments is not None else []

    report = raw.report
    report.update({
        "frame": "LPS",
        "shape": [int(n) for n in mask.shape],
        "spacing_mm": [float(v) for v in raw.spacing_mm],
        "labels_chosen": [int(v) for v in chosen],
        "foreground_voxels_read": foreground,
        "foreground_voxels": foreground - sum(components["dropped_sizes"]),
        "components": components,
    })
    if not keep_labels:
        report.setdefault("notes", []).append(
            f"labels {list(chosen)} do not fit 32-bit integers: the label map is not kept")
    report["labels_present"] = {int(k): int(v) for k, v in sorted(report["labels_present"].items())}
    return Volume(mask=mask, spacing=raw.spacing_mm / 1000.0, origin=raw.origin_mm / 1000.0,
                  direction=raw.direction, source=str(path), labels=chosen, report=report,
                  label_map=label_map, structures=structures)
