"""The touch page's wire format: JSON text from the page, binary frames to it.

Page -> bridge (text frames, UTF-8 JSON objects, one message per frame)::

    {"type": "hello", "viewport": [w, h], "acks": bool}
    {"type": "ack", "serial": n}
    {"type": "touch", "phase": "down"|"move"|"up"|"cancel", "id": str,
     "x": px, "y": px, "camera": {"p": [3], "q": [4], "fov": deg, "w": px, "h": px}}
    {"type": "pin", "id": str}        {"type": "unpin", "id": str}
    {"type": "clear_pins"}
    {"type": "cut", "points": [[x, y], ...], "camera": {...}}
    {"type": "view", "clip": [[nx, ny, nz, c], ...], "hidden": [label, ...]}

``hello`` with ``acks`` true asks for pose flow control: the page acks each pose frame it
takes in (``ack`` with the frame's serial), and the server keeps at most
``POSES_IN_FLIGHT`` unacked pose frames on the way to it, the newest waiting in its slot.
Without it a page that takes poses in slower than they come (software WebGL on a loaded
machine: 2 a second) has seconds of them queued in the sockets' buffers: it shows old
poses, and the server's keepalive ping waits behind them until the connection is dropped.
The server handles ``ack`` itself; it does not reach the bridge.

``view`` says what the page shows, so that a touch cannot grab what it does not: up to
``MAX_CLIP_PLANES`` clip planes of the model's *rest* frame (kept where ``n . x + c >= 0``;
``n`` is normalised on parsing) and the labels of the hidden structures.  The bridge keeps
the latest per page, uses it for that page's touches and answers with the caps (below).

``x``, ``y`` and ``camera`` are required for ``down`` and ``move`` and optional
for ``up`` and ``cancel``.  :func:`parse_client_message` checks all of it and
returns a normalised copy (floats, known keys only) or raises ``ValueError``
naming the problem.

Bridge -> page: text frames ``{"type": "welcome" | "status" | "error" | "image" | "anchors", ...}``
and binary frames, little-endian, every section 4-byte aligned.

``status`` carries ``text``, ``touches`` (``[{"id", "target": [3], "pinned", "force_mN"?}]``)
and, while the sim reports anchor forces, ``anchors_mN``: the magnitude of the sum of the
shown anchors' reaction forces, in mN; with the readout (touches or ``anchors_mN``) and while
the sim reports one, ``pericardium_mN``: the pericardium's (``anchors.amend_with_pericardium``).

Anchors frame (text, after each change of the anchors the page should show, kept for pages
that join later; :func:`encode_anchors_text`)::

    {"type": "anchors", "version": <model version>, "colour": [r, g, b],
     "anchors": [{"id": "anchor0", "why": "cut end, image border +z",
                  "points": [[x, y, z], ...]}, ...]}

``points`` are the held points (the anchored particles' rest positions, metres, model frame,
rounded to 1 µm; they do not move), ``colour`` 0-255.  An empty ``anchors`` list: none to show.
The page draws them for the model of that version only (the frame may come before its model
frame), and they take no touches.

Model frame (once per model version; the page builds a ``SkinnedMesh`` with one
bone per particle, bones siblings)::

    offset  size      field
    0       4         magic b"PLPM"
    4       u32       frame format (2)
    8       u32       model version
    12      u32       V vertices
    16      u32       F faces
    20      u32       P particles
    24      u32       K skin weights per vertex (4)
    28      u32       E graph edges
    32      f32 V*3   rest vertex positions, metres, model frame
            u32 F*3   faces, outward counter-clockwise
            u16 V*K   skin indices (particle per weight), padded to 4 bytes
            f32 V*K   skin weights, rows sum to 1
            f32 P*3   rest particle positions (the bones' bind positions)
            u32 E*2   graph edges (particle pairs)
            u8  V*4   vertex colours RGBA: the vertex's structure colour (format 2); alpha 0
                      everywhere when the model has no structure labels

Structures frame (after each model frame; the page draws one mesh per structure)::

    0       4         magic b"PLPS"
    4       u32       frame format (1)
    8       u32       model version
    12      u32       F faces
    16      u32       J bytes of the structure table
    20      u8  J     the table, UTF-8 JSON ``[{"label", "name", "color": [r, g, b]}, ...]``,
                      padded with spaces to 4 bytes
            u16 F     each face's row of the table (``structures.face_structures``), padded

Cap frame (to one page, after its ``view``: the cross-section of each clip plane,
``caps.cross_section``)::

    0       4         magic b"PLPC"
    4       u32       frame format (1)
    8       u32       model version
    12      u32       K caps, then per cap:
            u32 x5    plane index, cells along u, cells along v, C corners, N cells
            f32 x9    grid origin, one cell's u edge, one cell's v edge (rest frame, metres)
            u16 C*2   corner (i, j) in cells: at origin + i * u + j * v
            u16 C*4   skin indices (particles)
            u8  C*4   skin weights, /255, rows sum to 255
            u32 N     cells (j * cells_u + i)
            u16 N     each cell's row of the structure table, padded to 4 bytes

Pose frame (every simulation frame; latest only)::

    0       4         magic b"PLPP"
    4       u32       model version the poses belong to
    8       u32       P particles
    12      u32       serial (frame counter, wraps)
    16      f64       stamp, seconds (sender's clock)
    24      f32 P*3   particle positions, metres
            f32 P*4   particle orientations, quaternions (x, y, z, w)
"""

from __future__ import annotations

import json
import math
import re
import struct
import time
from typing import Any

import numpy as np

from msgs_py.anchors import ANCHOR_COLOUR

from .skin import top_k_weights
from .structures import face_structures, structure_colours, structure_table

MODEL_MAGIC = b"PLPM"
POSE_MAGIC = b"PLPP"
STRUCTURES_MAGIC = b"PLPS"
CAP_MAGIC = b"PLPC"
FRAME_FORMAT = 2
SKIN_K = 4
MAX_CLIP_PLANES = 3
MAX_HIDDEN = 1024

MAX_MESSAGE_BYTES = 65536
MAX_CUT_POINTS = 4096
MAX_ID_LENGTH = 64
MAX_VIEWPORT_PX = 16384.0
MAX_PIXEL = 1.0e5

TOUCH_PHASES = ("down", "move", "up", "cancel")
MESSAGE_TYPES = ("hello", "ack", "touch", "pin", "unpin", "clear_pins", "cut", "view")
#: Unacked pose frames a page that asked for acks has on the way at most.
POSES_IN_FLIGHT = 2

_ID_PATTERN = re.compile(r"[A-Za-z0-9_.:\-]+")
_MODEL_HEADER = struct.Struct("<4s7I")
_POSE_HEADER = struct.Struct("<4s3Id")
_STRUCTURES_HEADER = struct.Struct("<4s4I")
_CAP_HEADER = struct.Struct("<4s3I")
_CAP_SECTION = struct.Struct("<5I9f")


class MessageRefused(ValueError):
    """A well-formed message the bridge refuses for what it says (e.g. an unknown structure):
    the server answers it with an ``error`` frame, as it does a malformed one."""


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"message: {name} is not allowed (numbers must be finite)")


def _number(value: Any, what: str) -> float:
    # bool is an int in Python; the page never sends one as a coordinate
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"message: {what} must be a number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"message: {what} must be finite, got {value!r}")
    return number


def _vector(value: Any, length: int, what: str) -> list[float]:
    if not isinstance(value, list) or len(value) != length:
        raise ValueError(f"message: {what} must be a list of {length} numbers")
    return [_number(item, f"{what}[{index}]") for index, item in enumerate(value)]


def _touch_id(message: dict) -> str:
    if "id" not in message:
        raise ValueError("message: missing field 'id'")
    value = message["id"]
    if not isinstance(value, str) or not 0 < len(value) <= MAX_ID_LENGTH:
        raise ValueError(f"message: 'id' must be a string of 1 to {MAX_ID_LENGTH} characters")
    if not _ID_PATTERN.fullmatch(value):
        raise ValueError("message: 'id' may hold only letters, digits and _ . : -")
    return value


def _camera(value: Any) -> dict:
    if not isinstance(value, dict):
        raise ValueError("message: 'camera' must be an object {p, q, fov, w, h}")
    for key in ("p", "q", "fov", "w", "h"):
        if key not in value:
            raise ValueError(f"message: camera is missing '{key}'")
    position = _vector(value["p"], 3, "camera.p")
    orientation = _vector(value["q"], 4, "camera.q")
    if math.sqrt(sum(c * c for c in orientation)) < 1e-6:
        raise ValueError("message: camera.q has zero length")
    fov = _number(value["fov"], "camera.fov")
    if not 0.0 < fov < 180.0:
        raise ValueError(f"message: camera.fov must be in (0, 180) degrees, got {fov}")
    width = _number(value["w"], "camera.w")
    height = _number(value["h"], "camera.h")
    if not (0.0 < width <= MAX_VIEWPORT_PX and 0.0 < height <= MAX_VIEWPORT_PX):
        raise ValueError(f"message: camera viewport must be in (0, {MAX_VIEWPORT_PX:g}] px, got {width} x {height}")
    return {"p": position, "q": orientation, "fov": fov, "w": width, "h": height}


def _pixel(message: dict, key: str) -> float:
    if key not in message:
        raise ValueError(f"message: missing field '{key}'")
    value = _number(message[key], key)
    if abs(value) > MAX_PIXEL:
        raise ValueError(f"message: '{key}' = {value} px is out of range")
    return value


def parse_client_message(text: str | bytes) -> dict:
    """Check and normalise one message from the page.

    Parameters
    ----------
    text : str or bytes
        One WebSocket frame: a UTF-8 JSON object, at most ``MAX_MESSAGE_BYTES``.

    Returns
    -------
    message : dict
        The known fields only, numbers as float, e.g. ``{"type": "touch",
        "phase": "down", "id": "a-1", "x": 10.0, "y": 20.0, "camera": {...}}``.

    Raises
    ------
    ValueError
        Oversized, not UTF-8, not JSON, not an object, unknown type, missing or
        non-finite fields, bad id, too many cut points.
    """
    if isinstance(text, (bytes, bytearray, memoryview)):
        raw = bytes(text)
        if len(raw) > MAX_MESSAGE_BYTES:
            raise ValueError(f"message: oversized ({len(raw)} bytes > {MAX_MESSAGE_BYTES})")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as error:
            raise ValueError(f"message: not UTF-8 ({error.reason})") from error
    elif isinstance(text, str):
        if len(text) > MAX_MESSAGE_BYTES or len(text.encode("utf-8", "surrogatepass")) > MAX_MESSAGE_BYTES:
            raise ValueError(f"message: oversized (> {MAX_MESSAGE_BYTES} bytes)")
    else:
        raise ValueError(f"message: expected str or bytes, got {type(text).__name__}")
    try:
        message = json.loads(text, parse_constant=_refuse_constant)
    except RecursionError as error:
        raise ValueError("message: JSON nested too deeply") from error
    except json.JSONDecodeError as error:
        raise ValueError(f"message: not JSON ({error.msg} at {error.pos})") from error
    if not isinstance(message, dict):
        raise ValueError(f"message: must be a JSON object, got {type(message).__name__}")
    kind = message.get("type")
    if kind not in MESSAGE_TYPES:
        raise ValueError(f"message: unknown type {kind!r} (expected one of {', '.join(MESSAGE_TYPES)})")

    if kind == "touch":
        phase = message.get("phase")
        if phase not in TOUCH_PHASES:
            raise ValueError(f"message: touch phase must be one of {', '.join(TOUCH_PHASES)}, got {phase!r}")
        out: dict = {"type": "touch", "phase": phase, "id": _touch_id(message)}
        if phase in ("down", "move") or any(key in message for key in ("x", "y", "camera")):
            out["x"] = _pixel(message, "x")
            out["y"] = _pixel(message, "y")
            if "camera" not in message:
                raise ValueError("message: missing field 'camera'")
            out["camera"] = _camera(message["camera"])
        return out
    if kind in ("pin", "unpin"):
        return {"type": kind, "id": _touch_id(message)}
    if kind == "view":
        return _view(message)
    if kind == "clear_pins":
        return {"type": "clear_pins"}
    if kind == "hello":
        if "viewport" not in message:
            raise ValueError("message: missing field 'viewport'")
        viewport = _vector(message["viewport"], 2, "viewport")
        if not all(0.0 < side <= MAX_VIEWPORT_PX for side in viewport):
            raise ValueError(f"message: viewport must be in (0, {MAX_VIEWPORT_PX:g}] px")
        acks = message.get("acks", False)
        if not isinstance(acks, bool):
            raise ValueError("message: hello 'acks' must be true or false")
        return {"type": "hello", "viewport": viewport, "acks": acks}
    if kind == "ack":
        serial = message.get("serial")
        if isinstance(serial, bool) or not isinstance(serial, int) or not 0 <= serial < 2**32:
            raise ValueError("message: ack 'serial' must be an integer in [0, 2**32)")
        return {"type": "ack", "serial": serial}
    # cut
    if "points" not in message:
        raise ValueError("message: missing field 'points'")
    points = message["points"]
    if not isinstance(points, list) or len(points) < 2:
        raise ValueError("message: cut 'points' must be a list of at least 2 [x, y] pairs")
    if len(points) > MAX_CUT_POINTS:
        raise ValueError(f"message: too many cut points ({len(points)} > {MAX_CUT_POINTS})")
    pixels = [_vector(point, 2, f"points[{index}]") for index, point in enumerate(points)]
    if any(abs(c) > MAX_PIXEL for point in pixels for c in point):
        raise ValueError("message: cut point out of range")
    if "camera" not in message:
        raise ValueError("message: missing field 'camera'")
    return {"type": "cut", "points": pixels, "camera": _camera(message["camera"])}


def _view(message: dict) -> dict:
    clip = message.get("clip", [])
    if not isinstance(clip, list) or len(clip) > MAX_CLIP_PLANES:
        raise ValueError(f"message: view 'clip' must be a list of at most {MAX_CLIP_PLANES} planes")
    planes = []
    for index, plane in enumerate(clip):
        values = _vector(plane, 4, f"clip[{index}]")
        length = math.sqrt(sum(c * c for c in values[:3]))
        if length < 1e-9:
            raise ValueError(f"message: clip[{index}] has a zero normal")
        if abs(values[3]) / length > 1e3:
            raise ValueError(f"message: clip[{index}] lies {values[3] / length:g} m from the origin")
        planes.append([c / length for c in values])
    hidden = message.get("hidden", [])
    if not isinstance(hidden, list) or len(hidden) > MAX_HIDDEN:
        raise ValueError(f"message: view 'hidden' must be a list of at most {MAX_HIDDEN} labels")
    labels = []
    for index, label in enumerate(hidden):
        if isinstance(label, bool) or not isinstance(label, int) or not -2 ** 31 <= label < 2 ** 31:
            raise ValueError(f"message: hidden[{index}] must be an integer label, got {label!r}")
        labels.append(label)
    return {"type": "view", "clip": planes, "hidden": sorted(set(labels))}


def _pad(data: bytes, fill: bytes = b"\0") -> bytes:
    return data + fill * (-len(data) % 4)


def encode_structures_frame(model) -> bytes:
    """The binary structures frame of ``model`` (layout in the module docstring)."""
    table = _pad(json.dumps(structure_table(model), separators=(",", ":")).encode("utf-8"), b" ")
    faces = face_structures(model).astype("<u2")
    header = _STRUCTURES_HEADER.pack(STRUCTURES_MAGIC, 1, int(model.version), faces.shape[0], len(table))
    return b"".join([header, table, _pad(faces.tobytes())])


def decode_structures_frame(frame: bytes) -> dict:
    """Inverse of :func:`encode_structures_frame`: ``{"version", "structures", "faces" (F,) uint16}``."""
    frame = bytes(frame)
    if len(frame) < _STRUCTURES_HEADER.size:
        raise ValueError("structures frame: shorter than its header")
    magic, fmt, version, n_faces, table_bytes = _STRUCTURES_HEADER.unpack_from(frame)
    if magic != STRUCTURES_MAGIC or fmt != 1:
        raise ValueError(f"structures frame: bad magic/format {magic!r}/{fmt}")
    offset = _STRUCTURES_HEADER.size
    if len(frame) != offset + table_bytes + n_faces * 2 + (-(n_faces * 2) % 4):
        raise ValueError("structures frame: its size does not match its header")
    table = json.loads(frame[offset:offset + table_bytes].decode("utf-8"))
    faces = np.frombuffer(frame, dtype="<u2", count=n_faces, offset=offset + table_bytes)
    return {"version": version, "structures": table, "faces": faces}


def encode_cap_frame(version: int, caps: list[tuple[int, Any]]) -> bytes:
    """The binary cap frame: ``caps`` is ``[(plane index, caps.CapSection), ...]``."""
    parts = [_CAP_HEADER.pack(CAP_MAGIC, 1, int(version), len(caps))]
    for index, cap in caps:
        weights = np.rint(np.asarray(cap.skin_weight, dtype=np.float64) * 255.0)
        if len(weights):  # rounding may leave a row at 254 or 256: the largest weight takes it
            rows = np.arange(len(weights))
            weights[rows, weights.argmax(axis=1)] += 255.0 - weights.sum(axis=1)
        parts += [_CAP_SECTION.pack(int(index), int(cap.cells_u), int(cap.cells_v), len(cap.corners),
                                    len(cap.cells), *map(float, cap.origin), *map(float, cap.axis_u),
                                    *map(float, cap.axis_v)),
                  np.ascontiguousarray(cap.corners, dtype="<u2").tobytes(),
                  np.ascontiguousarray(cap.skin_index, dtype="<u2").tobytes(),
                  weights.astype(np.uint8).tobytes(),
                  np.ascontiguousarray(cap.cells, dtype="<u4").tobytes(),
                  _pad(np.ascontiguousarray(cap.cell_structure, dtype="<u2").tobytes())]
    return b"".join(parts)


def decode_cap_frame(frame: bytes) -> dict:
    """Inverse of :func:`encode_cap_frame`: ``{"version", "caps": [{"plane", "cells_u", "cells_v",
    "origin", "axis_u", "axis_v", "corners", "skin_index", "skin_weight" (uint8), "cells",
    "cell_structure"}, ...]}``."""
    frame = bytes(frame)
    if len(frame) < _CAP_HEADER.size:
        raise ValueError("cap frame: shorter than its header")
    magic, fmt, version, count = _CAP_HEADER.unpack_from(frame)
    if magic != CAP_MAGIC or fmt != 1:
        raise ValueError(f"cap frame: bad magic/format {magic!r}/{fmt}")
    offset, caps = _CAP_HEADER.size, []
    for _ in range(count):
        if offset + _CAP_SECTION.size > len(frame):
            raise ValueError("cap frame: truncated")
        plane, cells_u, cells_v, n_corners, n_cells, *axes = _CAP_SECTION.unpack_from(frame, offset)
        offset += _CAP_SECTION.size
        cap: dict = {"plane": plane, "cells_u": cells_u, "cells_v": cells_v,
                     "origin": np.array(axes[:3]), "axis_u": np.array(axes[3:6]), "axis_v": np.array(axes[6:])}
        for name, dtype, shape in (("corners", "<u2", (n_corners, 2)), ("skin_index", "<u2", (n_corners, 4)),
                                   ("skin_weight", "u1", (n_corners, 4)), ("cells", "<u4", (n_cells,)),
                                   ("cell_structure", "<u2", (n_cells,))):
            size = int(np.prod(shape)) * np.dtype(dtype).itemsize
            if offset + size > len(frame):
                raise ValueError(f"cap frame: truncated in {name}")
            cap[name] = np.frombuffer(frame, dtype=dtype, count=int(np.prod(shape)), offset=offset).reshape(shape)
            offset += size + (-size % 4 if name == "cell_structure" else 0)
        caps.append(cap)
    if offset != len(frame):
        raise ValueError(f"cap frame: {len(frame) - offset} trailing bytes")
    return {"version": version, "caps": caps}


def encode_model_frame(model, *, k: int = SKIN_K) -> bytes:
    """The binary model frame of ``model`` (layout in the module docstring).

    Parameters
    ----------
    model : DualModel
    k : int
        Skin weights per vertex (the page's GPU skinning takes 4).

    Returns
    -------
    frame : bytes
    """
    if model.n_particles > 65535:
        raise ValueError(f"encode_model_frame: {model.n_particles} particles do not fit 16-bit skin indices")
    indices, weights = top_k_weights(model, k)
    vertices = np.ascontiguousarray(model.vertices, dtype="<f4")
    faces = np.ascontiguousarray(model.faces, dtype="<u4")
    particles = np.ascontiguousarray(model.particles, dtype="<f4")
    edges = np.ascontiguousarray(model.edges, dtype="<u4").reshape(-1, 2)
    skin_index = np.ascontiguousarray(indices, dtype="<u2").tobytes()
    skin_index += b"\0" * (-len(skin_index) % 4)
    header = _MODEL_HEADER.pack(MODEL_MAGIC, FRAME_FORMAT, int(model.version), vertices.shape[0],
                                faces.shape[0], particles.shape[0], k, edges.shape[0])
    colours = np.zeros((vertices.shape[0], 4), dtype=np.uint8)
    rgb = structure_colours(model)
    if rgb is not None:
        colours[:, :3], colours[:, 3] = rgb, 255
    return b"".join([header, vertices.tobytes(), faces.tobytes(), skin_index,
                     np.ascontiguousarray(weights, dtype="<f4").tobytes(), particles.tobytes(), edges.tobytes(),
                     colours.tobytes()])


def decode_model_frame(frame: bytes) -> dict:
    """Inverse of :func:`encode_model_frame`: a dict of the header fields and arrays.

    Keys: ``version``, ``vertices`` (V, 3) float32, ``faces`` (F, 3) uint32,
    ``skin_index`` (V, K) uint16, ``skin_weight`` (V, K) float32,
    ``particles`` (P, 3) float32, ``edges`` (E, 2) uint32, ``colours`` (V, 4) uint8.
    """
    frame = bytes(frame)
    if len(frame) < _MODEL_HEADER.size:
        raise ValueError("model frame: shorter than its header")
    magic, fmt, version, n_v, n_f, n_p, k, n_e = _MODEL_HEADER.unpack_from(frame)
    if magic != MODEL_MAGIC or fmt != FRAME_FORMAT:
        raise ValueError(f"model frame: bad magic/format {magic!r}/{fmt}")
    offset = _MODEL_HEADER.size
    out: dict = {"version": version}
    index_bytes = n_v * k * 2 + (-(n_v * k * 2) % 4)
    sections = [("vertices", "<f4", (n_v, 3)), ("faces", "<u4", (n_f, 3)), ("skin_index", "<u2", (n_v, k)),
                ("skin_weight", "<f4", (n_v, k)), ("particles", "<f4", (n_p, 3)), ("edges", "<u4", (n_e, 2)),
                ("colours", "u1", (n_v, 4))]
    for name, dtype, shape in sections:
        count = shape[0] * shape[1]
        size = index_bytes if name == "skin_index" else count * np.dtype(dtype).itemsize
        if offset + size > len(frame):
            raise ValueError(f"model frame: truncated in section {name}")
        out[name] = np.frombuffer(frame, dtype=dtype, count=count, offset=offset).reshape(shape)
        offset += size
    if offset != len(frame):
        raise ValueError(f"model frame: {len(frame) - offset} trailing bytes")
    return out


def encode_pose_frame(version: int, positions: np.ndarray, orientations: np.ndarray, *,
                      serial: int = 0, stamp: float | None = None) -> bytes:
    """The binary pose frame (layout in the module docstring).

    Parameters
    ----------
    version : int
        Model version (uint32) the poses belong to.
    positions : (P, 3) float
        Particle positions, metres.
    orientations : (P, 4) float
        Unit quaternions ``(x, y, z, w)``.
    serial : int
        Frame counter, stored modulo 2**32.
    stamp : float, optional
        Seconds; defaults to ``time.time()``.
    """
    positions = np.asarray(positions)
    orientations = np.asarray(orientations)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"encode_pose_frame: positions must be (P, 3), got {positions.shape}")
    if orientations.shape != (positions.shape[0], 4):
        raise ValueError(f"encode_pose_frame: orientations must be ({positions.shape[0]}, 4), got {orientations.shape}")
    if not 0 <= int(version) < 2 ** 32:
        raise ValueError(f"encode_pose_frame: version must be uint32, got {version}")
    header = _POSE_HEADER.pack(POSE_MAGIC, int(version), positions.shape[0], int(serial) % 2 ** 32,
                               time.time() if stamp is None else float(stamp))
    return b"".join([header, np.ascontiguousarray(positions, dtype="<f4").tobytes(),
                     np.ascontiguousarray(orientations, dtype="<f4").tobytes()])


def pose_frame_serial(frame: bytes) -> int:
    """The serial of a pose frame (:func:`encode_pose_frame`), read from its header."""
    return _POSE_HEADER.unpack_from(frame)[3]


def decode_pose_frame(frame: bytes) -> tuple[int, int, float, np.ndarray, np.ndarray]:
    """Inverse of :func:`encode_pose_frame`: ``(version, serial, stamp, positions (P, 3), orientations (P, 4))``."""
    frame = bytes(frame)
    if len(frame) < _POSE_HEADER.size:
        raise ValueError("pose frame: shorter than its header")
    magic, version, n_p, serial, stamp = _POSE_HEADER.unpack_from(frame)
    if magic != POSE_MAGIC:
        raise ValueError(f"pose frame: bad magic {magic!r}")
    if len(frame) != _POSE_HEADER.size + n_p * 28:
        raise ValueError(f"pose frame: {len(frame)} bytes do not hold {n_p} poses")
    positions = np.frombuffer(frame, dtype="<f4", count=n_p * 3, offset=_POSE_HEADER.size).reshape(n_p, 3)
    orientations = np.frombuffer(frame, dtype="<f4", count=n_p * 4,
                                 offset=_POSE_HEADER.size + n_p * 12).reshape(n_p, 4)
    return version, serial, stamp, positions, orientations


def encode_anchors_text(version: int, anchors) -> str:
    """The ``anchors`` text frame of model ``version``'s anchors (``anchors.Anchor``)."""
    return encode_text("anchors", version=int(version), colour=[round(255 * c) for c in ANCHOR_COLOUR[:3]],
                       anchors=[{"id": anchor.anchor_id, "why": anchor.why, "points": np.round(anchor.points, 6)}
                                for anchor in anchors])


def encode_text(kind: str, **fields: Any) -> str:
    """A text frame for the page: ``{"type": kind, **fields}`` as compact JSON (finite numbers only)."""
    return json.dumps({"type": kind, **fields}, separators=(",", ":"), allow_nan=False, default=_jsonable)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
