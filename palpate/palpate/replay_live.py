"""``palpate replay IN.mcap --publish``: play a recording's inputs live onto a running node set.

The model (``/dual_model``, latched), the touches (``/touch``), the probes (``/probes``) and
the cuts (``/cut``) go out as the CDR bytes recorded, at their recorded times relative to the first of them, for
other consumers (a node set started fresh, a viewer, a lab's own node).  The poses are not
republished: the running sim computes its own.

From a start point (``--from`` / ``--from-step``, :mod:`palpate.seek`) the model in force
there goes out first, then — from a keyframe — its touches and pins (each begun at its rest
point, moved to its target, pinned, released as the keyframe has it: what the sim does to
carry pins over to a new model version) and its probes (an ADD at each one's commanded pose),
then the recorded inputs after that point, timed from it.  The live sim starts from rest, so
it follows the recorded run, not bit for bit.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from msgs_py import codecs, names, probes, qos
from msgs_py.values import PROBE_ADD, ProbeCommand, is_reserved_id

from .record import CONTRACT_TOPICS, message_type
from .recording import read_messages
from .seek import ReplayPlan

__all__ = ["INPUT_TOPICS", "publish_recording"]

INPUT_TOPICS = (names.DUAL_MODEL, names.TOUCH, names.PROBES, names.CUT)
#: Longest wait for the sim to match the keyframe's touches [s] (discovery on one machine: < 3.3 s).
_MATCH_TIMEOUT_S = 5.0
#: Pause between the model and the keyframe's touches [s]: the touches name its version, and a
#: sim refuses a version it has not begun to decode (tens of ms for the phantom, more for a CT heart).
_MODEL_LEAD_S = 1.0


def publish_recording(path: Path, *, plan: ReplayPlan | None = None, speed: float = 1.0,
                      context: Context | None = None) -> int:
    """Publish the recorded inputs of ``path`` at their times (from ``plan``'s start); the exit status."""
    if plan is None:
        messages = list(read_messages(path, topics=set(INPUT_TOPICS)))
        lead: list[tuple[str, object]] = []
    else:
        messages = list(plan.index.recording.messages(topics=set(INPUT_TOPICS), starting_at=plan.start.log_time + 1))
        lead = [(names.DUAL_MODEL, plan.index.model_message(plan.start.model_version).data), *_keyframe_inputs(plan)]
    if not messages and not lead:
        raise ValueError(f"recording {path} has no messages on {list(INPUT_TOPICS)} to publish")
    own = context is None
    if own:
        context = Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("palpate_replay", context=context)
    profiles = {names.DUAL_MODEL: qos.MODEL, names.TOUCH: qos.TOUCH, names.PROBES: qos.PROBES, names.CUT: qos.CUT}
    publishers = {topic: node.create_publisher(message_type(CONTRACT_TOPICS[topic][0]), topic, profiles[topic])
                  for topic in INPUT_TOPICS}
    first = plan.start.log_time if plan is not None else messages[0].log_time
    sent = 0
    try:
        for topic in (names.TOUCH, names.PROBES):  # volatile: wait for the sim to match them
            if any(t == topic for t, _ in lead) or any(message.topic == topic for message in messages):
                _wait_for_readers(publishers[topic])
        start = time.monotonic()
        for topic, data in lead:
            publishers[topic].publish(data)
            sent += 1
            if topic == names.DUAL_MODEL and len(lead) > 1:
                time.sleep(_MODEL_LEAD_S)
        start = time.monotonic()
        for message in messages:
            delay = start + (message.log_time - first) * 1e-9 / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publishers[message.topic].publish(message.data)
            sent += 1
        time.sleep(0.5)  # let the last messages leave before the publishers go
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        if own:
            rclpy.try_shutdown(context=context)
    print(f"published {sent} of {len(lead) + len(messages)} recorded inputs from {path}")
    return 0


def _wait_for_readers(publisher: object, timeout_s: float = _MATCH_TIMEOUT_S) -> None:
    """Wait (bounded) until ``publisher`` has a reader: ``/touch`` and ``/probes`` are volatile,
    so what is sent before discovery matched the sim would be lost (the keyframe's go out at once)."""
    deadline = time.monotonic() + timeout_s
    while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)


def _keyframe_inputs(plan: ReplayPlan) -> list[tuple[str, object]]:
    """``/touch`` messages re-creating the keyframe's touches and pins on its model version, and
    a ``/probes`` ADD of each of its probes at its commanded pose."""
    if plan.keyframe is None:
        return []
    version = plan.keyframe.model_version
    out: list[tuple[str, object]] = []
    for touch in plan.keyframe.snapshot.touches:
        if is_reserved_id(touch.touch_id):  # the anchors and the pericardium: the sim's own, from its model
            continue
        kinds = [("begin", touch.anchor_rest), ("move", touch.target)]
        kinds += [("pin", None)] * touch.pinned + [("end", None)] * (not touch.active)
        out += [(names.TOUCH, codecs.touch_to_msg(kind, touch.touch_id, point, model_version=version))
                for kind, point in kinds]
    commands = []
    for probe in plan.keyframe.snapshot.probes:
        ns, _, marker_id = probe.probe_id.rpartition("/")
        commands.append(ProbeCommand(PROBE_ADD, ns, int(marker_id), centre=probe.centre, axis=probe.axis,
                                     radius=probe.radius, length=probe.length, friction=probe.friction))
    return out + ([(names.PROBES, probes.probes_to_msg(commands))] if commands else [])


if __name__ == "__main__":
    sys.exit(publish_recording(Path(sys.argv[1])))
