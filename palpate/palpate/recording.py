"""ROS 2 MCAP recordings of the node set: writing, reading and a short summary.

The files follow rosbag2's MCAP layout, so ``ros2 bag info`` / ``ros2 bag play`` of a full
ROS 2 install, Foxglove and the ``mcap`` tools open them: profile ``ros2``, one schema per
message type with encoding ``ros2msg`` (the ``.msg`` text followed by the definitions it
uses, each after a line of 80 ``=`` and ``MSG: pkg/Type``), channels with message
encoding ``cdr`` and rosbag2's ``offered_qos_profiles`` metadata, messages as the CDR
bytes the middleware delivered (rclpy's raw subscriptions), log time = receive time,
publish time = the publisher's source time.

Chunks are small (256 KiB, ~4 pose frames of the phantom), so a recorder killed with
SIGKILL loses at most the chunk it was filling: :func:`read_messages` reads a truncated
file up to its last complete chunk.

A recording is one ``.mcap`` file or a rosbag2 bag folder (what ``ros2 bag record -s mcap
-o NAME`` writes: ``NAME/metadata.yaml`` and ``NAME/NAME_0.mcap``, more files when split):
the readers take either, the folder's files in the order its metadata lists them.
Indexed files are read through their summary: a time range or a few topics read only the
chunks that hold them (seeking in a long recording, :mod:`palpate.seek`).
"""

from __future__ import annotations

import os
import re
import struct
import sys
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

__all__ = ["CHUNK_SIZE", "Message", "Recording", "RecordingInfo", "McapWriter", "message_definition", "read_info",
           "read_messages", "recording_files"]

#: Chunk size of the writer: what a SIGKILL can lose at most.
CHUNK_SIZE = 256 * 1024
_SEPARATOR = "=" * 80
_BUILTIN = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
            "uint32", "int64", "uint64", "string", "wstring"}


def _msg_file(package: str, name: str) -> Path:
    """The ``.msg`` file of ``package/name``: the ament index, else this interpreter's prefix."""
    candidates = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory  # optional

        try:
            candidates.append(Path(get_package_share_directory(package)) / "msg" / f"{name}.msg")
        except (PackageNotFoundError, OSError):  # OSError: no AMENT_PREFIX_PATH (a venv)
            pass
    except ImportError:
        pass
    candidates.append(Path(sys.prefix) / "share" / package / "msg" / f"{name}.msg")
    for path in candidates:
        if path.is_file():
            return path
    raise ValueError(f"no message definition for {package}/msg/{name} (looked in {[str(p) for p in candidates]})")


def _field_types(text: str, package: str) -> list[str]:
    """The non-builtin types ``text`` names, as ``pkg/Name``."""
    found = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or "=" in line.split()[1 if len(line.split()) > 1 else 0]:
            continue
        parts = line.split()
        if len(parts) < 2:
            continue
        base = re.sub(r"(<=\d+)?(\[[^\]]*\])?$", "", parts[0])
        if base in _BUILTIN or base.startswith(("string<", "wstring<")):
            continue
        if base == "Header":
            base = "std_msgs/Header"
        found.append(base if "/" in base else f"{package}/{base}")
    return found


def message_definition(type_name: str) -> str:
    """rosbag2's ``ros2msg`` schema text of ``type_name`` (``"sensor_msgs/msg/PointCloud2"``)."""
    package, _, name = type_name.partition("/msg/")
    if not name:
        raise ValueError(f"message type must be 'pkg/msg/Name', got {type_name!r}")
    main = _msg_file(package, name).read_text(encoding="utf-8")
    seen: dict[str, str] = {}
    pending = _field_types(main, package)
    while pending:
        dependency = pending.pop(0).replace("/msg/", "/")
        if dependency in seen:
            continue
        dep_package, dep_name = dependency.split("/")
        text = _msg_file(dep_package, dep_name).read_text(encoding="utf-8")
        seen[dependency] = text
        pending += _field_types(text, dep_package)
    parts = [main.rstrip("\n")]
    parts += [f"{_SEPARATOR}\nMSG: {dependency}\n{text.rstrip(chr(10))}" for dependency, text in seen.items()]
    return "\n".join(parts) + "\n"


def qos_metadata(*, reliable: bool, transient_local: bool, depth: int) -> str:
    """rosbag2's ``offered_qos_profiles`` YAML for one publisher (``ros2 bag play`` reads it)."""
    infinite = "{sec: 2147483647, nsec: 4294967295}"
    return (f"- history: 1\n  depth: {int(depth)}\n  reliability: {1 if reliable else 2}\n"
            f"  durability: {1 if transient_local else 2}\n  deadline: {infinite}\n  lifespan: {infinite}\n"
            f"  liveliness: 1\n  liveliness_lease_duration: {infinite}\n"
            f"  avoid_ros_namespace_conventions: false\n")


class McapWriter:
    """Writes raw CDR messages of several topics into one ROS 2 MCAP file.

    Parameters
    ----------
    path : path
        The file; its folder must exist.  Written in place, so that a killed recorder
        leaves what it wrote up to its last complete chunk.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ValueError(f"cannot record to {self.path}: folder {self.path.parent} does not exist")
        self._stream: IO[bytes] = open(self.path, "wb")
        # LZ4: a fraction of zstd's CPU on a machine the sim shares (the poses barely compress anyway)
        self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.LZ4)
        self._writer.start(profile="ros2", library="palpate")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: Counter[str] = Counter()
        self.closed = False

    def add_topic(self, topic: str, type_name: str, *, qos_profiles: str = "") -> None:
        """Register ``topic`` carrying ``type_name`` (``pkg/msg/Name``) before its first message."""
        if topic in self._channels:
            return
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=message_definition(type_name).encode())
        metadata = {"offered_qos_profiles": qos_profiles} if qos_profiles else {}
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name], metadata=metadata)

    def write(self, topic: str, data: bytes, *, log_time: int, publish_time: int) -> None:
        """Append one message (CDR bytes) of a registered topic; times in ns since the epoch."""
        self._writer.add_message(channel_id=self._channels[topic], log_time=int(log_time), data=bytes(data),
                                 publish_time=int(publish_time), sequence=self.counts[topic])
        self.counts[topic] += 1

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._writer.finish()
            self._stream.close()


@dataclass
class Message:
    """One recorded message: topic, ROS type name, CDR bytes, times in ns."""

    topic: str
    type_name: str
    data: bytes
    log_time: int
    publish_time: int


def recording_files(path: str | os.PathLike) -> list[Path]:
    """The MCAP files of a recording: ``path`` itself, or the files of a rosbag2 bag folder
    (in ``metadata.yaml``'s order, else by name); ``ValueError`` if there are none."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ValueError(f"recording {path} does not exist or is not a regular file")
    files: list[Path] = []
    metadata = path / "metadata.yaml"
    if metadata.is_file():
        try:
            document = yaml.safe_load(metadata.read_text(encoding="utf-8")) or {}
            names = document["rosbag2_bagfile_information"]["relative_file_paths"]
        except (yaml.YAMLError, OSError, KeyError, TypeError) as error:
            raise ValueError(f"recording folder {path}: metadata.yaml is not rosbag2's "
                             f"({type(error).__name__}: {error})") from None
        files = [path / str(name) for name in names or ()]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise ValueError(f"recording folder {path}: metadata.yaml lists missing files {missing}")
    else:
        files = sorted(path.glob("*.mcap"))
    if not files:
        raise ValueError(f"recording folder {path} holds no .mcap file")
    return files


class Recording:
    """An open recording (a file or a bag folder): each file's index read once, for many reads.

    Reading a file's summary (its chunk index) is most of the cost of a small read of a long
    recording (~0.5 s for a 10-minute one), so a seek that reads the keyframes, the models and
    the first and last applied records opens the recording once.  Reads may interleave
    (one iteration inside another): the indexed reader seeks before each chunk it reads.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.files = recording_files(path)
        self._opened: dict[Path, tuple[IO[bytes], Any, Any]] = {}

    def _open(self, file: Path) -> tuple[IO[bytes], Any, Any]:
        """(stream, indexed reader, summary or None) of ``file``."""
        if file not in self._opened:
            if not _starts_like_mcap(file):
                raise ValueError(f"recording {file} is not an MCAP file (no MCAP magic at its start)")
            stream = open(file, "rb")
            reader = make_reader(stream)
            try:
                summary = reader.get_summary()
            except (McapError, EOFError, ValueError, KeyError, OSError, struct.error):
                summary = None  # no footer: the writer was killed, or the file was cut short
            self._opened[file] = (stream, reader, summary)
        return self._opened[file]

    def summaries(self) -> Iterator[tuple[Path, Any]]:
        """Each file with its summary section (None: truncated)."""
        for file in self.files:
            yield file, self._open(file)[2]

    def messages(self, *, topics: set[str] | None = None, report: dict[str, Any] | None = None,
                 starting_at: int | None = None, ending_before: int | None = None) -> Iterator[Message]:
        """See :func:`read_messages`."""
        report = {} if report is None else report
        report["truncated"] = False
        for file in self.files:
            stream, reader, summary = self._open(file)
            if summary is None:
                report["truncated"] = True
                with open(file, "rb") as own:  # a stream of its own: a streamed read cannot interleave
                    for message in _stream_messages(own, topics):
                        if (starting_at is None or message.log_time >= starting_at) and (
                                ending_before is None or message.log_time < ending_before):
                            yield message
                continue
            try:
                for schema, channel, message in reader.iter_messages(
                        topics=sorted(topics) if topics else None, log_time_order=True,
                        starting_at=starting_at, ending_before=ending_before):
                    yield Message(channel.topic, _type_name(schema), message.data, message.log_time,
                                  message.publish_time)
            except (McapError, EOFError, ValueError, KeyError, struct.error) as error:
                raise ValueError(f"recording {file} is corrupt: {type(error).__name__}: {error}") from None

    def close(self) -> None:
        for stream, _, _ in self._opened.values():
            stream.close()
        self._opened.clear()

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_messages(path: str | os.PathLike, *, topics: set[str] | None = None,
                  report: dict[str, Any] | None = None, starting_at: int | None = None,
                  ending_before: int | None = None) -> Iterator[Message]:
    """The messages of a recording (a file or a bag folder) in log-time order, optionally only
    those logged in ``[starting_at, ending_before)`` (ns).

    A complete file is read through its index (only the chunks that can hold the topics and
    times asked for); a truncated one (a killed recorder) is streamed up to its last complete
    chunk and ``report["truncated"]`` is set.  Raises ``ValueError`` for a missing file or one
    that is not MCAP.  Many reads of one recording: :class:`Recording`.
    """
    with Recording(path) as recording:
        yield from recording.messages(topics=topics, report=report, starting_at=starting_at,
                                      ending_before=ending_before)


def _type_name(schema: Any) -> str:
    return schema.name if schema is not None else ""


def _starts_like_mcap(path: Path) -> bool:
    with open(path, "rb") as stream:
        return stream.read(8) == b"\x89MCAP0\r\n"


def _stream_messages(stream: IO[bytes], topics: set[str] | None) -> Iterator[Message]:
    """Stream records until the file ends or breaks off (the last chunk of a killed writer)."""
    reader = NonSeekingReader(stream, validate_crcs=True)
    try:
        # In file order: sorting by log time would read to the end first, and the end is broken.
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if topics is None or channel.topic in topics:
                yield Message(channel.topic, _type_name(schema), message.data, message.log_time,
                              message.publish_time)
    except (McapError, EOFError, ValueError, KeyError, OSError, struct.error):
        return  # the broken-off tail: everything before it has been read


@dataclass
class RecordingInfo:
    """What :func:`read_info` finds in a recording."""

    path: str
    truncated: bool
    topics: dict[str, tuple[str, int]] = field(default_factory=dict)   # topic -> (type, count)
    start_ns: int = 0
    end_ns: int = 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9 if self.end_ns > self.start_ns else 0.0


def read_info(path: "str | os.PathLike | Recording") -> RecordingInfo:
    """Topics with their types and message counts, and the time span, of a recording.

    An indexed file answers from its summary's statistics without reading a message; a
    truncated one (or one without statistics) is read through.
    """
    recording = path if isinstance(path, Recording) else Recording(path)
    truncated = False
    counts: Counter[str] = Counter()
    types: dict[str, str] = {}
    start = end = None
    try:
        for file, summary in recording.summaries():
            statistics = summary.statistics if summary is not None else None
            if statistics is None:
                part: dict[str, Any] = {}
                with Recording(file) as single:
                    for message in single.messages(report=part):
                        counts[message.topic] += 1
                        types[message.topic] = message.type_name
                        start = message.log_time if start is None else min(start, message.log_time)
                        end = message.log_time if end is None else max(end, message.log_time)
                truncated = truncated or part["truncated"]
                continue
            for channel_id, count in statistics.channel_message_counts.items():
                channel = summary.channels[channel_id]
                counts[channel.topic] += count
                types[channel.topic] = _type_name(summary.schemas.get(channel.schema_id))
            if statistics.message_count:
                start = statistics.message_start_time if start is None else min(start, statistics.message_start_time)
                end = statistics.message_end_time if end is None else max(end, statistics.message_end_time)
    finally:
        if recording is not path:
            recording.close()
    return RecordingInfo(str(recording.path), truncated,
                         {topic: (types[topic], counts[topic]) for topic in sorted(counts) if counts[topic]},
                         start or 0, end or 0)
