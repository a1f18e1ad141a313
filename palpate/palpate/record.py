"""``palpate record OUT.mcap``: record the node set's contract topics as a ROS 2 MCAP file.

The recorder is its own node (``palpate_recorder``) in its own process, so writing never
runs on the sim's executor; it takes every message as the CDR bytes the middleware
delivered (raw subscriptions: no decoding) and appends them with
:class:`palpate.recording.McapWriter`.  It records the fixed contract topics and, as they
appear, the sim's own topics (``/palpate_sim/...``: the applied events and the forces).
Ctrl-C or SIGTERM closes the file (index and summary written); SIGKILL leaves it readable
up to its last complete chunk.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from msgs_py import names, qos

from .recording import McapWriter, qos_metadata

__all__ = ["CONTRACT_TOPICS", "Recorder", "record"]

#: topic -> (type, QoS the recorder subscribes with).  Poses are taken reliably and with
#: room for a burst, so that a busy recorder drops as few frames as the DDS history allows.
CONTRACT_TOPICS: dict[str, tuple[str, QoSProfile]] = {
    names.DUAL_MODEL: ("std_msgs/msg/UInt8MultiArray", qos.MODEL),
    names.PARTICLE_POSES: ("sensor_msgs/msg/PointCloud2",
                           QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=30,
                                      reliability=ReliabilityPolicy.RELIABLE)),
    names.TOUCH: ("visualization_msgs/msg/InteractiveMarkerFeedback", qos.TOUCH),
    names.PROBES: ("visualization_msgs/msg/MarkerArray", qos.PROBES),
    names.CUT: ("nav_msgs/msg/Path", qos.CUT),
    names.DIAGNOSTICS: ("diagnostic_msgs/msg/DiagnosticArray", qos.DIAGNOSTICS),
}
#: Topics under this prefix (the sim node's own) are recorded as they appear.
SIM_PREFIX = f"/{names.SIM_NODE}/"
_DISCOVERY_PERIOD_S = 0.25
_RECORDER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)


def message_type(type_name: str) -> type:
    """The Python class of ``pkg/msg/Name``."""
    package, _, name = type_name.partition("/msg/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError):
        raise ValueError(f"unknown message type {type_name!r}") from None


class Recorder(Node):
    """Subscribes (raw) to the contract topics and writes every message to ``output``."""

    def __init__(self, output: str | Path, **kwargs: Any) -> None:
        super().__init__("palpate_recorder", **kwargs)
        self.writer = McapWriter(output)
        self._recorded: dict[str, Any] = {}
        for topic, (type_name, profile) in CONTRACT_TOPICS.items():
            self._record(topic, type_name, profile)
        self._discover()
        self.create_timer(_DISCOVERY_PERIOD_S, self._discover)
        self.get_logger().info(f"recording to {self.writer.path}")

    def _record(self, topic: str, type_name: str, profile: QoSProfile) -> None:
        transient = profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        self.writer.add_topic(topic, type_name, qos_profiles=qos_metadata(
            reliable=profile.reliability == ReliabilityPolicy.RELIABLE, transient_local=transient,
            depth=profile.depth))

        def on_message(data: bytes, info: dict[str, Any]) -> None:
            received = int(info.get("received_timestamp") or time.time_ns())
            self.writer.write(topic, data, log_time=received,
                              publish_time=int(info.get("source_timestamp") or received))

        self._recorded[topic] = self.create_subscription(message_type(type_name), topic, on_message,
                                                              profile, raw=True)

    def _discover(self) -> None:
        """Subscribe to the sim's own topics (applied events, forces) once they exist."""
        for topic, types in self.get_topic_names_and_types():
            if topic.startswith(SIM_PREFIX) and topic not in self._recorded and len(types) == 1:
                self._record(topic, types[0], _RECORDER_QOS)

    def close(self) -> None:
        self.writer.close()


def record(argv: Sequence[str] | None = None) -> int:
    """``palpate record OUT.mcap [--duration S]``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="palpate record", description=__doc__.split("\n\n")[0])
    parser.add_argument("output", metavar="OUT.mcap", help="the recording to write")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: Ctrl-C or SIGTERM)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.duration is not None and not args.duration > 0:
        parser.error("--duration must be > 0")
    output = Path(args.output)
    if not output.parent.is_dir():
        print(f"palpate record: error: folder {output.parent} of {output} does not exist", file=sys.stderr)
        return 2
    stop: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    recorder = Recorder(output, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not stop and (deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.05)
    finally:
        recorder.close()
        executor.remove_node(recorder)
        recorder.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    counts = ", ".join(f"{topic} {n}" for topic, n in sorted(recorder.writer.counts.items()))
    print(f"recorded {output}: {counts or 'no messages'}")
    return 0


if __name__ == "__main__":
    sys.exit(record())
