"""Codecs between palpate data and standard ROS 2 messages.

Every pair is ``*_to_msg`` / ``*_from_msg``; decoders raise ``ValueError`` naming the
problem on a malformed message.  Bulk data never goes through Python lists: the
``uint8[]`` fields of ``UInt8MultiArray`` and ``PointCloud2`` are filled from and read
into numpy buffers directly (``array.array.frombytes`` / ``numpy.frombuffer``).

All positions are metres in the frame of the dual model's rest particles
(``names.DEFAULT_FRAME_ID`` unless told otherwise); quaternions are ``(x, y, z, w)``.
"""

from __future__ import annotations

import array
import io
import struct
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseArray, PoseStamped, WrenchStamped
from nav_msgs.msg import Path
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header, MultiArrayDimension, UInt8MultiArray
from visualization_msgs.msg import InteractiveMarkerFeedback

from . import model_file
from .model_file import DualModel, NewerFormatError
from .names import DEFAULT_FRAME_ID
from .values import BEGIN, CLICK, END, KEEP_ALIVE, MOVE, PIN, TOUCH_KINDS, UNPIN, Stroke, TouchEvent

__all__ = [
    "KEYFRAME_LABEL", "KeyframePayload", "MODEL_LABEL", "NewerFormatError", "NonFiniteError", "POSE_FIELDS",
    "POINT_STEP", "TOUCH_KINDS", "PoseFrame", "Stroke", "TouchEvent",
    "cut_from_msg", "cut_to_msg", "keyframe_from_msg", "keyframe_label_from_msg", "keyframe_to_msg",
    "model_from_msg", "model_to_msg", "model_version_from_msg",
    "pose_array_to_poses", "poses_from_msg", "poses_to_msg", "poses_to_pose_array",
    "tool_pose_from_msg", "touch_from_msg", "touch_to_msg", "wrench_from_msg", "wrench_to_msg",
]

_UINT32_MAX = 2**32 - 1


class NonFiniteError(ValueError):
    """A coordinate is NaN or infinite."""


def _header(stamp: Time | None, frame_id: str) -> Header:
    if not isinstance(frame_id, str):
        raise ValueError(f"frame_id must be a string, got {type(frame_id).__name__}")
    return Header(stamp=stamp if stamp is not None else Time(), frame_id=frame_id)


def _byte_array(buffer: Any) -> array.array:
    # One memcpy from any C-contiguous buffer; the message setter accepts array('B') as is.
    out = array.array("B")
    flat = np.ascontiguousarray(buffer).reshape(-1).view(np.uint8)
    out.frombytes(memoryview(flat))
    return out


def _bytes_view(data: Any) -> np.ndarray:
    """The bytes of a ``uint8[]`` field as a numpy view (no copy for array/bytes)."""
    if isinstance(data, (array.array, bytes, bytearray, memoryview, np.ndarray)):
        return np.frombuffer(data, dtype=np.uint8)
    # A message built by hand from a list: slow, but correct.
    return np.asarray(data, dtype=np.uint8)


def _check_version(value: Any, what: str = "model_version") -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{what} must be an integer, got {type(value).__name__}")
    value = int(value)
    if not 0 <= value <= _UINT32_MAX:
        raise ValueError(f"{what} must fit in uint32, got {value}")
    return value


# --------------------------------------------------------------------------- dual model

#: Label of the single layout dimension of a ``/dual_model`` message: ``"<label>:<version>"``.
MODEL_LABEL = "palpate-dual-model"


def model_to_msg(model: "DualModel | bytes", *, compress: bool = False) -> UInt8MultiArray:
    """Encode a dual model (or its file bytes) as a ``UInt8MultiArray``.

    The payload is exactly the ``.npz`` file (``model_file.to_bytes``); the single
    layout dimension is labelled ``"palpate-dual-model:<version>"`` with the payload
    size, so a receiver can skip a version it already has without parsing 12 MB and
    can detect a truncated payload.
    """
    if isinstance(model, DualModel):
        payload = model_file.to_bytes(model, compress=compress)
        version = model.version
    elif isinstance(model, (bytes, bytearray, memoryview)):
        payload = bytes(model)
        version = model_file.from_bytes(payload).version
    else:
        raise ValueError(f"model must be a DualModel or its file bytes, got {type(model).__name__}")
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=f"{MODEL_LABEL}:{version}", size=len(payload),
                                          stride=len(payload))]
    msg.layout.data_offset = 0
    msg.data = _byte_array(np.frombuffer(payload, dtype=np.uint8))
    return msg


def model_version_from_msg(msg: UInt8MultiArray) -> int | None:
    """The model version announced in the layout label, or ``None`` if there is none.

    Raises ``ValueError`` if the label is ours but its version is not a uint32.
    """
    if len(msg.layout.dim) != 1:
        return None
    label = msg.layout.dim[0].label
    prefix = MODEL_LABEL + ":"
    if not label.startswith(prefix):
        return None
    text = label[len(prefix):]
    if not text.isdigit():
        raise ValueError(f"dual model message: layout label {label!r} has no numeric version")
    return _check_version(int(text))


def model_from_msg(msg: UInt8MultiArray) -> "DualModel":
    """Decode a ``/dual_model`` message into a validated ``DualModel``.

    Raises ``ValueError`` on a truncated payload (shorter than the layout says), a
    payload that is not a dual-model file, a file from a newer format version, or a
    version label that does not match the content.
    """
    if not isinstance(msg, UInt8MultiArray):
        raise ValueError(f"dual model message must be std_msgs/UInt8MultiArray, got {type(msg).__name__}")
    data = _bytes_view(msg.data)
    announced = model_version_from_msg(msg)
    if announced is not None:
        size = int(msg.layout.dim[0].size)
        if data.size != size:
            raise ValueError(f"dual model message: payload has {data.size} bytes, layout says {size} "
                             f"(truncated or padded)")
    if data.size == 0:
        raise ValueError("dual model message: empty payload")
    model = model_file.from_bytes(memoryview(data))
    if announced is not None and model.version != announced:
        raise ValueError(f"dual model message: layout announces version {announced}, "
                         f"content has version {model.version}")
    return model


# --------------------------------------------------------------------------- keyframes

#: Label of the single layout dimension of a keyframe: ``"<label>:<model version>:<step>"``.
KEYFRAME_LABEL = "palpate-keyframe"


@dataclass(frozen=True, eq=False)
class KeyframePayload:
    """One ``/palpate_sim/keyframe`` message, decoded: the arrays of the sim's state at ``step``
    of model ``model_version`` (``dual_model_sim.keyframes`` reads them)."""

    model_version: int
    step: int
    arrays: dict[str, np.ndarray]


def keyframe_to_msg(arrays: Mapping[str, np.ndarray], *, model_version: int, step: int) -> UInt8MultiArray:
    """Encode named arrays (numbers only) as a keyframe ``UInt8MultiArray``.

    The payload is an uncompressed ``.npz`` of ``arrays`` (``numpy.load`` reads it, no
    pickles; zip's CRC-32 guards every array); the single layout dimension is labelled
    ``"palpate-keyframe:<model_version>:<step>"`` with the payload size, so a reader lists
    keyframes without parsing them and detects a truncated payload.
    """
    model_version = _check_version(model_version)
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"keyframe: step must be an integer >= 0, got {step!r}")
    payload = _npz_bytes(arrays)
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=f"{KEYFRAME_LABEL}:{model_version}:{int(step)}",
                                          size=len(payload), stride=len(payload))]
    msg.layout.data_offset = 0
    msg.data = _byte_array(np.frombuffer(payload, dtype=np.uint8))
    return msg


def _npy_header(array: np.ndarray) -> bytes:
    """The ``.npy`` format 1.0 header of a C-contiguous ``array`` (padded to 64 bytes, as numpy's)."""
    text = repr(np.lib.format.header_data_from_array_1_0(array))
    text += " " * (-(10 + len(text) + 1) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode("latin1")


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> memoryview:
    """An uncompressed ``.npz`` (a zip of stored ``<name>.npy`` members) of plain arrays.

    What ``numpy.savez`` writes, ~5x faster: its ``zipfile`` costs ~0.1 ms per member, and a
    keyframe has ~30 arrays and leaves the sim's step every second (date 1980-01-01, no extras).
    """
    out, central = io.BytesIO(), []
    for name, value in arrays.items():
        array = np.asarray(value)
        if array.dtype.hasobject:
            raise ValueError(f"keyframe: array {name!r} holds Python objects")
        if not array.flags.c_contiguous:
            array = array.copy(order="C")
        header, member = _npy_header(array), f"{name}.npy".encode()
        data = array.reshape(-1).view(np.uint8)  # the bytes, no copy
        size, crc = len(header) + data.size, zlib.crc32(data, zlib.crc32(header))
        offset = out.tell()
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 0, 0, 0x21, crc, size, size, len(member), 0))
        out.write(member + header)
        out.write(data)
        central.append(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 0, 0, 0x21, crc, size, size,
                                   len(member), 0, 0, 0, 0, 0, offset) + member)
    start = out.tell()
    out.write(b"".join(central))
    out.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), out.tell() - start, start, 0))
    return out.getbuffer()


def keyframe_label_from_msg(msg: UInt8MultiArray) -> tuple[int, int]:
    """``(model_version, step)`` from a keyframe's layout label; ``ValueError`` if it has none."""
    dims = msg.layout.dim
    label = dims[0].label if len(dims) == 1 else ""
    parts = label.split(":")
    if len(parts) != 3 or parts[0] != KEYFRAME_LABEL or not (parts[1].isdigit() and parts[2].isdigit()):
        raise ValueError(f"keyframe message: layout label {label!r} is not "
                         f"'{KEYFRAME_LABEL}:<model version>:<step>'")
    return _check_version(int(parts[1])), int(parts[2])


def keyframe_from_msg(msg: UInt8MultiArray) -> KeyframePayload:
    """Decode a keyframe message; ``ValueError`` naming the problem for a truncated or padded
    payload, one that is not an ``.npz`` of plain arrays, or one failing its CRC."""
    if not isinstance(msg, UInt8MultiArray):
        raise ValueError(f"keyframe message must be std_msgs/UInt8MultiArray, got {type(msg).__name__}")
    version, step = keyframe_label_from_msg(msg)
    data = _bytes_view(msg.data)
    size = int(msg.layout.dim[0].size)
    if data.size != size:
        raise ValueError(f"keyframe message: payload has {data.size} bytes, layout says {size} "
                         f"(truncated or padded)")
    try:
        with np.load(io.BytesIO(data.tobytes()), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError) as error:
        raise ValueError(f"keyframe message: payload is not a readable .npz "
                         f"({type(error).__name__}: {error})") from None
    return KeyframePayload(version, step, arrays)


# --------------------------------------------------------------------------- particle poses

#: PointCloud2 fields of ``/particle_poses``: name -> (offset, datatype).
POSE_FIELDS: dict[str, tuple[int, int]] = {
    "x": (0, PointField.FLOAT32), "y": (4, PointField.FLOAT32), "z": (8, PointField.FLOAT32),
    "qx": (12, PointField.FLOAT32), "qy": (16, PointField.FLOAT32), "qz": (20, PointField.FLOAT32),
    "qw": (24, PointField.FLOAT32), "model_version": (28, PointField.UINT32),
}
POINT_STEP = 32
_POINT_FIELDS = [PointField(name=name, offset=offset, datatype=datatype, count=1)
                 for name, (offset, datatype) in POSE_FIELDS.items()]
_FIELD_DTYPES = {PointField.FLOAT32: "f4", PointField.UINT32: "u4"}


@dataclass(frozen=True, eq=False)
class PoseFrame:
    """One ``/particle_poses`` message, decoded.

    Attributes
    ----------
    positions : (P, 3) float64
        Particle positions, metres.
    orientations : (P, 4) float64
        Particle orientations, quaternions ``(x, y, z, w)``.
    model_version : int
        Version of the dual model these poses belong to.
    stamp : builtin_interfaces/Time
    frame_id : str
    """

    positions: np.ndarray
    orientations: np.ndarray
    model_version: int
    stamp: Time
    frame_id: str


def poses_to_msg(positions: np.ndarray, orientations: np.ndarray, *, model_version: int,
                 stamp: Time | None = None, frame_id: str = DEFAULT_FRAME_ID) -> PointCloud2:
    """Encode particle poses as a ``PointCloud2`` (one 32-byte point per particle).

    Parameters
    ----------
    positions : (P, 3) float
        Metres; written as float32.
    orientations : (P, 4) float
        Quaternions ``(x, y, z, w)``; written as float32.
    model_version : int
        uint32 version of the model, written into every point's ``model_version`` field.
    """
    positions = np.asarray(positions)
    orientations = np.asarray(orientations)
    if positions.ndim != 2 or positions.shape[1] != 3 or positions.shape[0] == 0:
        raise ValueError(f"positions must be (P, 3) with P >= 1, got shape {positions.shape}")
    if orientations.shape != (positions.shape[0], 4):
        raise ValueError(f"orientations must be ({positions.shape[0]}, 4), got shape {orientations.shape}")
    version = _check_version(model_version)
    count = positions.shape[0]
    points = np.empty((count, POINT_STEP // 4), dtype="<f4")
    points[:, 0:3] = positions
    points[:, 3:7] = orientations
    points.view("<u4")[:, 7] = version
    msg = PointCloud2()
    msg.header = _header(stamp, frame_id)
    msg.height = 1
    msg.width = count
    msg.fields = list(_POINT_FIELDS)
    msg.is_bigendian = False
    msg.point_step = POINT_STEP
    msg.row_step = POINT_STEP * count
    msg.is_dense = True
    msg.data = _byte_array(points)
    return msg


def _structured_points(msg: PointCloud2) -> np.ndarray:
    """The points of ``msg`` as a structured array (a view where the layout allows)."""
    height, width, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if height * width == 0:
        raise ValueError("poses message: the cloud has no points")
    by_name = {}
    for field in msg.fields:
        by_name[field.name] = field
    formats, offsets, names = [], [], []
    order = ">" if msg.is_bigendian else "<"
    for name, (_, datatype) in POSE_FIELDS.items():
        field = by_name.get(name)
        if field is None:
            raise ValueError(f"poses message: missing field {name!r}")
        if field.datatype != datatype or field.count != 1:
            raise ValueError(f"poses message: field {name!r} must be one {_FIELD_DTYPES[datatype]}, "
                             f"has datatype {field.datatype} count {field.count}")
        if field.offset + 4 > step:
            raise ValueError(f"poses message: field {name!r} at offset {field.offset} "
                             f"lies outside point_step {step}")
        names.append(name)
        formats.append(order + _FIELD_DTYPES[datatype])
        offsets.append(int(field.offset))
    if row < width * step:
        raise ValueError(f"poses message: row_step {row} < width {width} x point_step {step}")
    data = _bytes_view(msg.data)
    if data.size != row * height:
        raise ValueError(f"poses message: data has {data.size} bytes, expected "
                         f"row_step {row} x height {height} = {row * height}")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    rows = data.reshape(height, row)[:, : width * step]
    if row != width * step:
        rows = np.ascontiguousarray(rows)
    return rows.reshape(-1).view(dtype)


def poses_from_msg(msg: PointCloud2) -> PoseFrame:
    """Decode a ``/particle_poses`` ``PointCloud2``.

    Raises ``ValueError`` if a field is missing or mistyped, the data length does not
    match the declared layout, a value is NaN/inf, or the points disagree on the model
    version.
    """
    if not isinstance(msg, PointCloud2):
        raise ValueError(f"poses message must be sensor_msgs/PointCloud2, got {type(msg).__name__}")
    ours = (not msg.is_bigendian and int(msg.point_step) == POINT_STEP and int(msg.height) == 1
            and len(msg.fields) == len(_POINT_FIELDS)
            and all(a.name == b.name and a.offset == b.offset and a.datatype == b.datatype
                    and a.count == b.count for a, b in zip(msg.fields, _POINT_FIELDS)))
    if ours:
        # Fast path for our own layout: plain strided views.
        count = int(msg.width)
        data = _bytes_view(msg.data)
        if count == 0:
            raise ValueError("poses message: the cloud has no points")
        if data.size != count * POINT_STEP or int(msg.row_step) != count * POINT_STEP:
            raise ValueError(f"poses message: data has {data.size} bytes, expected "
                             f"{count} points x {POINT_STEP} = {count * POINT_STEP}")
        raw = data.view("<f4").reshape(count, POINT_STEP // 4)
        positions = raw[:, 0:3].astype(np.float64)
        orientations = raw[:, 3:7].astype(np.float64)
        versions = raw.view("<u4")[:, 7]
    else:
        points = _structured_points(msg)
        positions = np.stack([points[n] for n in ("x", "y", "z")], axis=1).astype(np.float64)
        orientations = np.stack([points[n] for n in ("qx", "qy", "qz", "qw")], axis=1).astype(np.float64)
        versions = points["model_version"]
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(orientations))):
        raise ValueError("poses message: positions or orientations contain NaN or inf")
    first = int(versions[0])
    if not np.all(versions == versions[0]):
        others = sorted(set(np.unique(versions).tolist()) - {first})[:3]
        raise ValueError(f"poses message: points disagree on model_version ({first} vs {others})")
    return PoseFrame(positions=positions, orientations=orientations, model_version=first,
                     stamp=msg.header.stamp, frame_id=msg.header.frame_id)


def poses_to_pose_array(positions: np.ndarray, orientations: np.ndarray, *,
                        stamp: Time | None = None, frame_id: str = DEFAULT_FRAME_ID) -> PoseArray:
    """Encode poses as ``geometry_msgs/PoseArray`` — slow (one Python object per pose).

    For tools that want a ``PoseArray``; the stream itself uses ``poses_to_msg``.
    It carries no model version.
    """
    positions = np.asarray(positions, dtype=np.float64)
    orientations = np.asarray(orientations, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or orientations.shape != (positions.shape[0], 4):
        raise ValueError(f"positions must be (P, 3) and orientations (P, 4), got "
                         f"{positions.shape} and {orientations.shape}")
    msg = PoseArray(header=_header(stamp, frame_id))
    poses = []
    for (x, y, z), (qx, qy, qz, qw) in zip(positions.tolist(), orientations.tolist()):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = x, y, z
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = qx, qy, qz, qw
        poses.append(pose)
    msg.poses = poses
    return msg


def pose_array_to_poses(msg: PoseArray) -> tuple[np.ndarray, np.ndarray]:
    """Decode a ``PoseArray`` into ``(positions (P, 3), orientations (P, 4))`` float64."""
    if not isinstance(msg, PoseArray):
        raise ValueError(f"expected geometry_msgs/PoseArray, got {type(msg).__name__}")
    values = np.array([(p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
                        p.orientation.z, p.orientation.w) for p in msg.poses], dtype=np.float64)
    values = values.reshape(-1, 7)
    if not np.all(np.isfinite(values)):
        raise ValueError("pose array: positions or orientations contain NaN or inf")
    return values[:, :3].copy(), values[:, 3:].copy()


# --------------------------------------------------------------------------- touches

MENU_PIN, MENU_UNPIN = 1, 2
_VERSION_KEY = "model_version="
_MAX_TOUCH_ID = 256


def _finite_point(point: Any, what: str) -> np.ndarray:
    value = np.asarray(point, dtype=np.float64)
    if value.shape != (3,):
        raise ValueError(f"touch {what} must be a 3-vector, got shape {value.shape}")
    if not np.all(np.isfinite(value)):
        raise NonFiniteError(f"touch {what} contains NaN or inf: {value.tolist()}")
    return value


def _check_touch_id(touch_id: Any) -> str:
    if not isinstance(touch_id, str) or not touch_id:
        raise ValueError("touch id (marker_name) must be a non-empty string")
    if len(touch_id) > _MAX_TOUCH_ID:
        raise ValueError(f"touch id is longer than {_MAX_TOUCH_ID} characters")
    return touch_id


def touch_to_msg(event: TouchEvent | str, touch_id: str | None = None, point: Any = None, *,
                 model_version: int | None = None, stamp: Time | None = None,
                 frame_id: str = DEFAULT_FRAME_ID, client_id: str = "") -> InteractiveMarkerFeedback:
    """Encode a touch as ``InteractiveMarkerFeedback`` (what RViz interactive markers send).

    Call with a ``TouchEvent``, or with ``kind, touch_id, point`` and keywords.
    ``begin`` → MOUSE_DOWN with ``mouse_point`` = point; ``move`` → POSE_UPDATE with
    ``pose.position`` = point; ``end`` → MOUSE_UP; ``pin``/``unpin`` → MENU_SELECT with
    ``menu_entry_id`` 1/2.  A model version goes into ``control_name`` as
    ``"model_version=<n>"``.
    """
    if isinstance(event, TouchEvent):
        if touch_id is not None or point is not None:
            raise ValueError("pass either a TouchEvent or kind/touch_id/point, not both")
        kind, touch_id, point = event.kind, event.touch_id, event.point
        model_version, stamp, frame_id, client_id = (event.model_version, event.stamp, event.frame_id,
                                                     event.client_id)
    else:
        kind = event
    if kind not in TOUCH_KINDS:
        raise ValueError(f"touch kind must be one of {TOUCH_KINDS}, got {kind!r}")
    msg = InteractiveMarkerFeedback()
    msg.header = _header(stamp, frame_id)
    msg.client_id = client_id
    msg.marker_name = _check_touch_id(touch_id)
    if model_version is not None:
        msg.control_name = f"{_VERSION_KEY}{_check_version(model_version)}"
    msg.pose.orientation.w = 1.0
    if kind == BEGIN:
        x, y, z = _finite_point(point, "point").tolist()
        msg.event_type = InteractiveMarkerFeedback.MOUSE_DOWN
        msg.mouse_point.x, msg.mouse_point.y, msg.mouse_point.z = x, y, z
        msg.mouse_point_valid = True
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    elif kind == MOVE:
        x, y, z = _finite_point(point, "target").tolist()
        msg.event_type = InteractiveMarkerFeedback.POSE_UPDATE
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    elif kind == END:
        msg.event_type = InteractiveMarkerFeedback.MOUSE_UP
    elif kind in (PIN, UNPIN):
        msg.event_type = InteractiveMarkerFeedback.MENU_SELECT
        msg.menu_entry_id = MENU_PIN if kind == PIN else MENU_UNPIN
    elif kind == KEEP_ALIVE:
        msg.event_type = InteractiveMarkerFeedback.KEEP_ALIVE
    else:
        msg.event_type = InteractiveMarkerFeedback.BUTTON_CLICK
    return msg


def touch_from_msg(msg: InteractiveMarkerFeedback) -> TouchEvent:
    """Decode ``InteractiveMarkerFeedback`` into a ``TouchEvent``.

    Raises ``ValueError`` on an empty marker name, an unknown event type or menu
    entry, a MOUSE_DOWN without a valid mouse point, NaN/inf coordinates, or a
    malformed ``model_version=`` control name.
    """
    if not isinstance(msg, InteractiveMarkerFeedback):
        raise ValueError(f"touch message must be visualization_msgs/InteractiveMarkerFeedback, "
                         f"got {type(msg).__name__}")
    touch_id = _check_touch_id(msg.marker_name)
    version = None
    if msg.control_name.startswith(_VERSION_KEY):
        text = msg.control_name[len(_VERSION_KEY):]
        if not text.isdigit():
            raise ValueError(f"touch: control_name {msg.control_name!r} has no numeric model version")
        version = _check_version(int(text))
    point = None
    event_type = msg.event_type
    if event_type == InteractiveMarkerFeedback.MOUSE_DOWN:
        if not msg.mouse_point_valid:
            raise ValueError("touch: MOUSE_DOWN without a valid mouse_point (no surface point)")
        kind = BEGIN
        point = _finite_point((msg.mouse_point.x, msg.mouse_point.y, msg.mouse_point.z), "point")
    elif event_type == InteractiveMarkerFeedback.POSE_UPDATE:
        kind = MOVE
        p = msg.pose.position
        point = _finite_point((p.x, p.y, p.z), "target")
    elif event_type == InteractiveMarkerFeedback.MOUSE_UP:
        kind = END
    elif event_type == InteractiveMarkerFeedback.MENU_SELECT:
        if msg.menu_entry_id == MENU_PIN:
            kind = PIN
        elif msg.menu_entry_id == MENU_UNPIN:
            kind = UNPIN
        else:
            raise ValueError(f"touch: unknown menu_entry_id {msg.menu_entry_id} "
                             f"({MENU_PIN} pins, {MENU_UNPIN} unpins)")
    elif event_type == InteractiveMarkerFeedback.KEEP_ALIVE:
        kind = KEEP_ALIVE
    elif event_type == InteractiveMarkerFeedback.BUTTON_CLICK:
        kind = CLICK
    else:
        raise ValueError(f"touch: unknown event_type {event_type}")
    return TouchEvent(kind=kind, touch_id=touch_id, point=point, model_version=version,
                      stamp=msg.header.stamp, frame_id=msg.header.frame_id, client_id=msg.client_id)


# --------------------------------------------------------------------------- cuts


def _z_to_direction(directions: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) of the shortest rotation turning +Z onto each unit direction."""
    dx, dy, dz = directions[:, 0], directions[:, 1], directions[:, 2]
    q = np.stack([-dy, dx, np.zeros_like(dx), 1.0 + dz], axis=1)
    # Opposite to +Z the shortest rotation is not unique: use a half turn about X.
    opposite = q[:, 3] < 1e-9
    q[opposite] = (1.0, 0.0, 0.0, 0.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _normalised(quaternions: np.ndarray, what: str = "cut: a pose") -> np.ndarray:
    """Unit quaternions; ``ValueError`` for one of length below 1e-9.

    Each row is divided by its largest component before the norm is taken, so a
    finite quaternion of any length (up to 1.8e308) normalises without overflow or
    underflow in the squares.
    """
    scale = np.max(np.abs(quaternions), axis=1, keepdims=True)
    if np.any(scale == 0.0):
        raise ValueError(f"{what} has a zero quaternion (no direction)")
    scaled = quaternions / scale  # largest component +-1: the norm lies in [1, 2]
    norms = np.linalg.norm(scaled, axis=1, keepdims=True)
    if np.any(scale < 1e-9 / norms):
        raise ValueError(f"{what} has a zero quaternion (no direction)")
    return scaled / norms


def _rotate_z(quaternions: np.ndarray) -> np.ndarray:
    x, y, z, w = quaternions.T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def cut_to_msg(points: np.ndarray, directions: np.ndarray, *, stamp: Time | None = None,
               frame_id: str = DEFAULT_FRAME_ID) -> Path:
    """Encode a cut stroke as ``nav_msgs/Path``.

    Parameters
    ----------
    points : (S, 3) float
        Stroke points on the non-deformed surface, metres, S >= 1.
    directions : (S, 3) float
        Ray direction at each point (any non-zero length); each pose's orientation turns
        +Z onto it.
    """
    points = np.asarray(points, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f"cut points must be (S, 3) with S >= 1, got shape {points.shape}")
    if directions.shape != points.shape:
        raise ValueError(f"cut directions must have the shape of points {points.shape}, got {directions.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(directions))):
        raise ValueError("cut points or directions contain NaN or inf")
    scale = np.max(np.abs(directions), axis=1, keepdims=True)
    if np.any(scale == 0.0):
        raise ValueError("cut directions must be non-zero")
    scaled = directions / scale  # no overflow in the norm of a huge finite direction
    norms = np.linalg.norm(scaled, axis=1, keepdims=True)
    if np.any(scale < 1e-12 / norms):
        raise ValueError("cut directions must be non-zero")
    quats = _z_to_direction(scaled / norms)
    header = _header(stamp, frame_id)
    msg = Path(header=header)
    poses = []
    for (x, y, z), (qx, qy, qz, qw) in zip(points.tolist(), quats.tolist()):
        pose = PoseStamped(header=header)
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        o = pose.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        poses.append(pose)
    msg.poses = poses
    return msg


def cut_from_msg(msg: Path) -> Stroke:
    """Decode a ``nav_msgs/Path`` cut stroke; ``ValueError`` on an empty path, NaN/inf
    or a zero quaternion."""
    if not isinstance(msg, Path):
        raise ValueError(f"cut message must be nav_msgs/Path, got {type(msg).__name__}")
    if len(msg.poses) == 0:
        raise ValueError("cut: the path has no poses")
    values = np.array([(s.pose.position.x, s.pose.position.y, s.pose.position.z, s.pose.orientation.x,
                        s.pose.orientation.y, s.pose.orientation.z, s.pose.orientation.w)
                       for s in msg.poses], dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError("cut: positions or orientations contain NaN or inf")
    directions = _rotate_z(_normalised(values[:, 3:]))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return Stroke(points=values[:, :3].copy(), directions=directions, stamp=msg.header.stamp,
               frame_id=msg.header.frame_id)



# --------------------------------------------------------------------------- forces and devices


def wrench_to_msg(force: Any, *, torque: Any = None, stamp: Time | None = None,
                  frame_id: str = DEFAULT_FRAME_ID) -> WrenchStamped:
    """Encode a force (N, (3,)) and optional torque (N·m) as ``geometry_msgs/WrenchStamped``."""
    force = np.asarray(force, dtype=np.float64).reshape(-1)
    torque = np.zeros(3) if torque is None else np.asarray(torque, dtype=np.float64).reshape(-1)
    if force.shape != (3,) or torque.shape != (3,):
        raise ValueError(f"wrench: force and torque must be 3-vectors, got {force.shape} and {torque.shape}")
    if not (np.all(np.isfinite(force)) and np.all(np.isfinite(torque))):
        raise NonFiniteError(f"wrench: force or torque contains NaN or inf: {force.tolist()} {torque.tolist()}")
    msg = WrenchStamped(header=_header(stamp, frame_id))
    f, t = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z = force.tolist()
    t.x, t.y, t.z = torque.tolist()
    return msg


def wrench_from_msg(msg: WrenchStamped) -> tuple[np.ndarray, np.ndarray]:
    """Decode ``WrenchStamped`` into ``(force (3,), torque (3,))`` float64; ``ValueError`` on NaN/inf."""
    if not isinstance(msg, WrenchStamped):
        raise ValueError(f"expected geometry_msgs/WrenchStamped, got {type(msg).__name__}")
    f, t = msg.wrench.force, msg.wrench.torque
    force, torque = np.array([f.x, f.y, f.z]), np.array([t.x, t.y, t.z])
    if not (np.all(np.isfinite(force)) and np.all(np.isfinite(torque))):
        raise NonFiniteError("wrench: force or torque contains NaN or inf")
    return force, torque


def tool_pose_from_msg(msg: PoseStamped) -> tuple[np.ndarray, np.ndarray]:
    """A device's tool pose: ``(position (3,), unit quaternion xyzw (4,))``.

    Raises ``NonFiniteError`` on NaN/inf and ``ValueError`` on a quaternion of zero length
    (what a haptic driver's ``pose`` topic must never send).
    """
    if not isinstance(msg, PoseStamped):
        raise ValueError(f"expected geometry_msgs/PoseStamped, got {type(msg).__name__}")
    p, o = msg.pose.position, msg.pose.orientation
    position, quaternion = np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w])
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion))):
        raise NonFiniteError(f"tool pose: position or orientation contains NaN or inf: "
                             f"{position.tolist()} {quaternion.tolist()}")
    return position, _normalised(quaternion[None, :], "tool pose")[0]
