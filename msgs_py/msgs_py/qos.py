"""Named QoS profiles of the palpate wire contract."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: ``/dual_model``: latched, so a late joiner receives the current model.
MODEL = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                   reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: ``/particle_poses`` publisher: reliable so both reliable and best-effort readers
#: (RViz, recorders, our own) match; depth 1 because only the newest frame matters.
POSES = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                   reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.VOLATILE)

#: ``/particle_poses`` subscriber: best effort never waits on a lost fragment.
POSES_SUBSCRIBER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                              reliability=ReliabilityPolicy.BEST_EFFORT,
                              durability=DurabilityPolicy.VOLATILE)

#: ``/touch``: every begin/end matters, so reliable with room for a burst of moves.
TOUCH = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                   reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.VOLATILE)

#: ``/cut``: rare, each stroke matters.
CUT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                 reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)

#: ``/diagnostics``: the ROS convention (reliable, volatile, depth 10).
DIAGNOSTICS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

#: ``/palpate_sim/applied``: one record per step; a recorder must see every one.
APPLIED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)

#: ``/palpate_sim/touch_force/<id>``: the newest force matters; reliable so every reader matches.
FORCE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                   reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.VOLATILE)

#: ``/palpate_sim/keyframe``: every keyframe matters to a recorder (reliable); a few seconds of
#: them (one a second) stay in the history for a reader that falls behind; volatile, because a
#: keyframe older than the reader's first applied record is of no use to it.
KEYFRAME = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=4,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)

#: ``/probes``: an ADD that begins a probe and every DELETE matter (reliable); room for a burst of
#: moves from several devices (consecutive moves of one probe coalesce in the sim).
PROBES = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)

#: ``/palpate_sim/probe_force``: one topic for every probe, so up to 16 messages a frame
#: (``dual_model_sim.contact.MAX_PROBES``): four frames of them.
PROBE_FORCE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=64,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

#: ``/palpate_sim/anchors``: latched like the model, so a late joiner (a bridge, RViz) draws the
#: anchors of the current model.
ANCHORS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
