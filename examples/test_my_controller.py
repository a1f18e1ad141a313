"""A lab's own controller node, tested against the heart model in pytest: ``pytest examples/``.

``ApexPresser`` is the kind of node a lab writes: it reads the model from ``/dual_model``,
presses the heart's apex 5 mm towards the base on ``/touch``, and holds it.  The tests
run it beside palpate's builder and sim (the ``palpate_node_set`` fixture of the
installed pytest plugin: all three in one in-process executor, over real Fast DDS) and
assert how far the base of the heart moves.

The embedded phantom's long axis is +z: apex at the bottom, base (atria, vessels) on top.
"""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.node import Node
from std_msgs.msg import UInt8MultiArray
from visualization_msgs.msg import InteractiveMarkerFeedback

from msgs_py import codecs, names, qos

PRESS_M = 0.005
#: The base: particles in the top tenth of the heart's height.
BASE_FRACTION = 0.1


class ApexPresser(Node):
    """Presses the lowest surface point of the model ``depth_m`` up along +z, over ``ramp_s``,
    and holds it there, sending its target every tick as a device streams its position."""

    def __init__(self, *, depth_m: float = PRESS_M, ramp_s: float = 0.5, **kwargs) -> None:
        super().__init__("apex_presser", **kwargs)
        self.depth_m, self.ramp_s = depth_m, ramp_s
        self.apex: np.ndarray | None = None
        self.version: int | None = None
        self.pressed = False  # the target has reached the full depth
        self._started_at: float | None = None
        self._touch = self.create_publisher(InteractiveMarkerFeedback, names.TOUCH, qos.TOUCH)
        self.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_model, qos.MODEL)
        self.create_timer(0.02, self._on_tick)

    def _on_model(self, msg: UInt8MultiArray) -> None:
        if self.apex is None:
            model = codecs.model_from_msg(msg)
            self.apex = model.vertices[np.argmin(model.vertices[:, 2])].astype(np.float64)
            self.version = model.version

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_tick(self) -> None:
        if self.apex is None or self._touch.get_subscription_count() == 0:
            return
        if self._started_at is None:
            self._started_at = self._now()
            self._touch.publish(codecs.touch_to_msg("begin", "apex", self.apex, model_version=self.version))
        fraction = min(1.0, (self._now() - self._started_at) / self.ramp_s)
        target = self.apex + [0.0, 0.0, fraction * self.depth_m]
        self._touch.publish(codecs.touch_to_msg("move", "apex", target, model_version=self.version))
        self.pressed = fraction >= 1.0


def _press(heart) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the presser on ``heart``; (moved [m] per particle after 1.5 s, base mask, particles at the apex)."""
    rest = heart.model.particles
    controller = heart.add(ApexPresser(context=heart.context))
    heart.wait_until(lambda: controller.pressed, timeout=10.0, what="the controller's full press")
    frames = heart.wait_poses(90, timeout=15.0)  # 1.5 s at 60 Hz
    moved = np.linalg.norm(frames[-1][:, :3] - rest, axis=1)
    height = rest[:, 2].max() - rest[:, 2].min()
    base = rest[:, 2] > rest[:, 2].max() - BASE_FRACTION * height
    at_apex = np.argsort(np.linalg.norm(rest - controller.apex, axis=1))[:4]
    return moved, base, at_apex


def test_a_held_heart_pressed_5_mm_at_the_apex_keeps_its_base_within_1_mm(palpate_node_set):
    # The sim holds the heart as the body does (solver.anchor auto, its default): by its vessels'
    # ends (the phantom's base) and the pericardium, which lets the surface slide.
    moved, base, at_apex = _press(palpate_node_set)
    assert moved[at_apex].mean() > 0.6 * PRESS_M  # the press reached the wall...
    assert moved[base].max() < 1e-3               # ...and the base stays put


@pytest.mark.palpate(sim={"solver.anchor": "none"})
def test_a_free_heart_pressed_at_the_apex_moves_as_a_whole(palpate_node_set):
    # With anchor none nothing holds the heart (the paper's model): the press pushes all of it, base included.
    moved, base, at_apex = _press(palpate_node_set)
    assert moved[at_apex].mean() > 0.6 * PRESS_M
    assert moved[base].mean() > 0.5 * PRESS_M
