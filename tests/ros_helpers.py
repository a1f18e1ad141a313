"""In-process ROS 2 test harness: one Context + executor per test, spinning against deadlines.

The core lives in the installed :mod:`palpate.testing` (and its pytest plugin), so this
suite runs on the same harness a lab's tests get: each test's domain id comes from the
plugin's ``palpate_domain`` fixture (a file lock per id, held for the test's duration), so
tests of this suite that run at the same time on one machine (in other processes too)
never share a domain and never hear each other.
Import the fixture into a test module with ``from ros_helpers import ros  # noqa: F401``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any, NoReturn

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402

from palpate.testing import RosSession, acquire_domain_id, release_domain_id  # noqa: E402, F401 (re-exported)


def test_domain_id() -> int:
    """A DDS domain id that no other process holds, until :func:`release_domain_id` or the
    end of the process (``palpate.testing.acquire_domain_id``)."""
    return acquire_domain_id()


test_domain_id.__test__ = False  # not a test


class Ros(RosSession):
    """A private rclpy context, executor and helper node for one test; a wait that times out
    fails the test."""

    def timed_out(self, message: str) -> NoReturn:
        pytest.fail(message)


@pytest.fixture
def ros(palpate_domain: int) -> Iterator[Ros]:
    harness = Ros(palpate_domain)
    try:
        yield harness
    finally:
        harness.close()


class Collector:
    """Keeps every message a subscription receives (with the receive time)."""

    def __init__(self) -> None:
        self.messages: list[Any] = []
        self.times: list[float] = []

    def __call__(self, msg: Any) -> None:
        self.messages.append(msg)
        self.times.append(time.monotonic())

    def __len__(self) -> int:
        return len(self.messages)

    @property
    def last(self) -> Any:
        return self.messages[-1] if self.messages else None


def subscribe(ros: Ros, msg_type: Any, topic: str, qos: Any) -> Collector:
    collector = Collector()
    ros.node.create_subscription(msg_type, topic, collector, qos)
    return collector


def logged(node: Node) -> list[str]:
    """Capture the warnings a node's bad-input log writes (patches its ``BadInputLog``)."""
    lines: list[str] = []
    bad = getattr(node, "_bad", None)
    if bad is not None:
        original = bad._warn

        def warn(text: str) -> None:
            lines.append(text)
            original(text)

        bad._warn = warn
    return lines


# --------------------------------------------------------------------------- the bridge node


def publish_model_and_poses(ros: Ros, model) -> None:
    """Publish ``model`` on ``/dual_model`` (latched) and its rest poses at 30 Hz from the
    test's node, as the builder and the sim would."""
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import UInt8MultiArray

    from msgs_py import codecs, names, qos

    model_pub = ros.node.create_publisher(UInt8MultiArray, names.DUAL_MODEL, qos.MODEL)
    model_pub.publish(codecs.model_to_msg(model))
    poses_pub = ros.node.create_publisher(PointCloud2, names.PARTICLE_POSES, qos.POSES)
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (model.n_particles, 1))

    def publish():
        poses_pub.publish(codecs.poses_to_msg(model.particles, identity, model_version=model.version))

    ros.node.create_timer(1 / 30, publish)


def start_bridge(ros: Ros, **overrides: Any):
    """A bridge node in the test's context (page on a free port, numba ray casts), spun by its executor."""
    from rclpy.parameter import Parameter

    from touch_bridge.bridge_node import BridgeNode

    # keep_alive_s 0: the tests that compare /touch sequences see no keep-alives in between
    params = {"port": 0, "rviz_feedback_topic": "/palpate_test/feedback", "raycast_backend": "numba",
              "keep_alive_s": 0.0, **overrides}
    node = BridgeNode(context=ros.context, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    return ros.add(node)


# --------------------------------------------------------------------------- a stand-in solver


class FakeSimulation:
    """A minimal, deterministic stand-in for ``dual_model_sim.solver.Simulation``.

    Same interface; a touch drags its ``touch_particles`` nearest particles rigidly by
    the finger's displacement, a pin keeps them there, release snaps them back.  Node
    plumbing tests use it when the real solver is absent.
    """

    def __init__(self, model: Any, params: Any) -> None:
        self.model = model
        self.params = params
        self.rest = np.asarray(model.particles, dtype=np.float64).copy()
        self.positions = self.rest.copy()
        self.orientations = np.tile([0.0, 0.0, 0.0, 1.0], (self.rest.shape[0], 1))
        self.touches: dict[str, dict[str, Any]] = {}
        self.pins: dict[str, dict[str, Any]] = {}
        self.steps = 0

    def _nearest(self, point: np.ndarray) -> np.ndarray:
        k = min(int(getattr(self.params, "touch_particles", 4)), self.rest.shape[0])
        return np.argsort(np.linalg.norm(self.rest - point, axis=1))[:k]

    def touch_begin(self, touch_id: str, point: Any) -> None:
        if touch_id in self.touches:
            raise ValueError(f"touch {touch_id!r} already active")
        point = np.asarray(point, dtype=np.float64)
        self.touches[touch_id] = {"point": point, "target": point.copy(), "particles": self._nearest(point)}

    def touch_move(self, touch_id: str, target: Any) -> None:
        state = self.touches.get(touch_id) or self.pins.get(touch_id)
        if state is None:
            raise KeyError(touch_id)
        state["target"] = np.asarray(target, dtype=np.float64)

    def touch_end(self, touch_id: str) -> None:
        if touch_id not in self.touches:
            raise KeyError(touch_id)
        self.touches.pop(touch_id)

    def pin(self, touch_id: str) -> None:
        state = self.touches.get(touch_id)
        if state is None:
            raise KeyError(touch_id)
        self.pins[touch_id] = state

    def unpin(self, touch_id: str) -> None:
        if touch_id not in self.pins:
            raise KeyError(touch_id)
        self.pins.pop(touch_id)

    def clear_pins(self) -> None:
        self.pins.clear()

    def reset(self) -> None:
        self.positions = self.rest.copy()
        self.touches.clear()
        self.pins.clear()

    def set_params(self, params: Any) -> None:
        self.params = params

    def step(self) -> None:
        self.steps += 1
        self.positions = self.rest.copy()
        for state in list(self.pins.values()) + list(self.touches.values()):
            self.positions[state["particles"]] = self.rest[state["particles"]] + (state["target"] - state["point"])

    def forces(self) -> dict[str, np.ndarray]:
        """A spring of 1 N/m from each touch's point to its target (plumbing tests only)."""
        return {tid: state["target"] - state["point"] for tid, state in {**self.touches, **self.pins}.items()}


def real_solver_available() -> bool:
    try:
        from dual_model_sim.solver import Simulation  # noqa: F401
    except ImportError:
        return False
    return True


def simulation_factory() -> Callable[[Any, Any], Any]:
    """The real ``Simulation`` when it imports, else :class:`FakeSimulation`."""
    try:
        from dual_model_sim.solver import Simulation
    except ImportError:
        return FakeSimulation
    return Simulation
