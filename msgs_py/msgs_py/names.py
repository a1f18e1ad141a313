"""Topic, service and node names of the palpate wire contract (the only place they are spelled)."""

from __future__ import annotations

#: Latched dual model: ``std_msgs/UInt8MultiArray`` holding the ``.npz`` file bytes.
DUAL_MODEL = "/dual_model"
#: Particle poses at the simulation rate: ``sensor_msgs/PointCloud2``.
PARTICLE_POSES = "/particle_poses"
#: Touch events: ``visualization_msgs/InteractiveMarkerFeedback``.
TOUCH = "/touch"
#: Cut strokes: ``nav_msgs/Path``.
CUT = "/cut"
#: RViz interactive-marker feedback the bridge passes through to ``/touch`` (its default).
RVIZ_FEEDBACK = "/palpate_rviz/feedback"
#: Status of every node: ``diagnostic_msgs/DiagnosticArray``.
DIAGNOSTICS = "/diagnostics"
#: Probes (rigid spheres and capsules that press the deformed surface): ``visualization_msgs/MarkerArray``
#: of SPHERE / CYLINDER markers, what RViz draws (conventions: ``msgs_py.probes``).
PROBES = "/probes"

#: Sim node services (``std_srvs/Trigger``), private to the node.
CLEAR_PINS = "~/clear_pins"
RESET = "~/reset"
#: Builder node service (``std_srvs/Trigger``): undo the last cut.
UNDO_CUT = "~/undo_cut"

#: Default node names.
BUILDER_NODE = "palpate_builder"
SIM_NODE = "palpate_sim"
BRIDGE_NODE = "palpate_bridge"

#: Frame of the dual model's rest particles (metres).
DEFAULT_FRAME_ID = "palpate_model"

#: Sim node topics, private to the node (``/palpate_sim/...``):
#: per step, what the step applied (``std_msgs/String``, JSON; see docs/ros.md).
APPLIED = "~/applied"
#: The reaction force of each active touch and pin, ``geometry_msgs/WrenchStamped`` at the
#: pose rate, one topic per touch id: ``~/touch_force/<token>`` (see :func:`touch_force_topic`).
TOUCH_FORCE = "~/touch_force"
#: The sim's complete state at one step (``std_msgs/UInt8MultiArray``, an ``.npz`` payload; see
#: docs/ros.md and ``dual_model_sim.keyframes``): what a replay starts from mid-recording.
KEYFRAME = "~/keyframe"
#: The force every probe applies to the heart, ``geometry_msgs/WrenchStamped`` at the pose rate, one
#: topic for all probes (``header.frame_id`` names the probe: ``msgs_py.probes.probe_force_frame``).
PROBE_FORCE = "~/probe_force"
#: Where the sim holds the heart as the body does (``visualization_msgs/MarkerArray``, latched; one
#: SPHERE_LIST per anchor, conventions: ``msgs_py.anchors``); each anchor's reaction force is a
#: pin's, on ``~/touch_force/<anchor id>``.
ANCHORS = "~/anchors"


def private_service(node_name: str, service: str, namespace: str = "/") -> str:
    """Fully qualified name of a node-private service (``~/x`` → ``/ns/node/x``)."""
    if not service.startswith("~/"):
        raise ValueError(f"service {service!r} is not node-private (no '~/' prefix)")
    prefix = namespace.rstrip("/")
    return f"{prefix}/{node_name}/{service[2:]}"


def touch_id_token(touch_id: str) -> str:
    """The topic-name token of a touch id: the id itself when it is letters and digits
    starting with a letter (``haptic0``), else ``_`` + the hex of its UTF-8 bytes
    (``page:1`` → ``_706167653a31``).  Unique both ways, and a valid ROS name token."""
    if not isinstance(touch_id, str) or not touch_id:
        raise ValueError("touch id must be a non-empty string")
    if touch_id.isascii() and touch_id[0].isalpha() and touch_id.isalnum():
        return touch_id
    return "_" + touch_id.encode().hex()


def touch_force_topic(touch_id: str, node_name: str = SIM_NODE, namespace: str = "/") -> str:
    """Fully qualified force topic of one touch: ``/palpate_sim/touch_force/<token>``."""
    return f"{namespace.rstrip('/')}/{node_name}/{TOUCH_FORCE[2:]}/{touch_id_token(touch_id)}"


def anchors_topic(node_name: str = SIM_NODE, namespace: str = "/") -> str:
    """Fully qualified topic of the sim's anchors: ``/palpate_sim/anchors``."""
    return f"{namespace.rstrip('/')}/{node_name}/{ANCHORS[2:]}"


def probe_force_topic(node_name: str = SIM_NODE, namespace: str = "/") -> str:
    """Fully qualified topic of the probes' forces: ``/palpate_sim/probe_force``."""
    return f"{namespace.rstrip('/')}/{node_name}/{PROBE_FORCE[2:]}"


def touch_id_from_token(token: str) -> str:
    """The touch id of a force topic's last token (the inverse of :func:`touch_id_token`)."""
    if token.startswith("_"):
        try:
            return bytes.fromhex(token[1:]).decode()
        except (ValueError, UnicodeDecodeError):
            raise ValueError(f"force topic token {token!r} is not '_' + the hex of a UTF-8 touch id") from None
    if not token:
        raise ValueError("empty force topic token")
    return token
