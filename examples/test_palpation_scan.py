"""A lab's palpation controller, tested against the heart model in pytest: ``pytest examples/``.

``RasterPalpator`` is the node a lab writes to examine tissue by touch.  It reads the model
from ``/dual_model`` and presses a raster of points on the left ventricle's free wall one at a
time with a probe sphere: a ``visualization_msgs/MarkerArray`` on ``/probes`` (a SPHERE
marker, which RViz draws as it is), from just outside the surface ``DEPTH_M`` in along the
inward normal, held until the force the sim publishes for it on ``/palpate_sim/probe_force``
(``geometry_msgs/WrenchStamped``) settles; then it deletes the marker, waits for the sim's
last zero force and for the tissue to spring back, and moves to the next point.  A point's
stiffness is the force along the press over the depth, N/m.

The test runs it beside palpate's builder and sim (the ``palpate_node_set`` fixture of the
installed pytest plugin, over real Fast DDS) on the embedded phantom, held in the chest by
the sim's tether, and checks the scan against the same presses made in the library
(``dual_model_sim.palpation``: the same solver, model and parameters, each press from the
same rest state).  The embedded phantom's free wall faces -x (away from the right ventricle).
"""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from std_msgs.msg import UInt8MultiArray
from visualization_msgs.msg import MarkerArray

from dual_model_sim import palpation
from dual_model_sim.params import SolverParams
from msgs_py import codecs, names, probes, qos
from msgs_py.values import PROBE_ADD, PROBE_DELETE, ProbeCommand

#: The probe: at least the particles' spacing (the default model: ~4 mm between particles).
RADIUS_M = 4e-3
DEPTH_M = 2e-3
#: A 3 x 3 raster, 5 mm apart, centred on the free wall at the left ventricle's height.
PITCH_M, HALF_WIDTH_M = 5e-3, 5e-3
LV_LABEL = 1
#: The sim's parameters for the scan (the tether holds the heart, in place of the node's default anchors
#: and pericardium, as the library's map below; damping settles a press in ~1 s).
SIM = {"solver.anchor": "none", "solver.tether": True, "solver.tether_compliance": 1e-4, "solver.damping": 30.0}


class RasterPalpator(Node):
    """Presses ``points`` (n, 3) along ``normals`` (n, 3, inward) one after another, by probe markers.

    After :attr:`done`, :attr:`stiffness` (n,) N/m and :attr:`forces` (n, 3) N hold the
    settled readings.  ``ramp_s``: the press's duration; ``settle_rtol``: two readings
    ``check_s`` apart agree this well; ``relax_s``: the wait after the lift-off.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, *, radius: float = RADIUS_M,
                 depth: float = DEPTH_M, ramp_s: float = 0.3, check_s: float = 0.25, settle_rtol: float = 5e-3,
                 relax_s: float = 0.5, **kwargs) -> None:
        super().__init__("raster_palpator", **kwargs)
        self.points, self.normals = np.asarray(points, dtype=np.float64), np.asarray(normals, dtype=np.float64)
        self.radius, self.depth = radius, depth
        self.ramp_s, self.check_s, self.settle_rtol, self.relax_s = ramp_s, check_s, settle_rtol, relax_s
        self.stiffness = np.full(len(self.points), np.nan)
        self.forces = np.zeros((len(self.points), 3))
        self.done = False
        self._surface: tuple[np.ndarray, np.ndarray] | None = None
        self._index, self._phase, self._since = 0, "approach", 0.0
        self._last_check: float | None = None
        self._previous: float | None = None
        self._newest: dict[str, np.ndarray] = {}
        self._markers = self.create_publisher(MarkerArray, names.PROBES, qos.PROBES)
        self.create_subscription(UInt8MultiArray, names.DUAL_MODEL, self._on_model, qos.MODEL)
        self.create_subscription(WrenchStamped, names.probe_force_topic(), self._on_force, qos.PROBE_FORCE)
        self.create_timer(1.0 / 60.0, self._on_tick)

    def _on_model(self, msg: UInt8MultiArray) -> None:
        if self._surface is None:
            model = codecs.model_from_msg(msg)
            self._surface = (np.asarray(model.vertices, dtype=np.float64), np.asarray(model.faces))

    def _on_force(self, msg: WrenchStamped) -> None:
        probe, force = probes.probe_force_from_msg(msg)
        self._newest[probe] = force

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _probe(self, kind: str, centre: np.ndarray | None = None) -> None:
        command = (ProbeCommand(PROBE_ADD, "palpation", self._index, centre=centre, radius=self.radius)
                   if kind == PROBE_ADD else ProbeCommand(PROBE_DELETE, "palpation", self._index))
        self._markers.publish(probes.probes_to_msg([command]))

    def _on_tick(self) -> None:
        if self.done or self._surface is None or self._markers.get_subscription_count() == 0:
            return
        now, i = self._now(), self._index
        point, normal = self.points[i], self.normals[i]
        name = f"palpation/{i}"
        if self._phase == "approach":
            # first touch on the surface the probe meets, then 10 % of a radius back
            self._touch = palpation.touching_centre(*self._surface, point, normal, self.radius)
            self._start = self._touch - 0.1 * self.radius * normal
            self._probe(PROBE_ADD, self._start)
            self._phase, self._since = "press", now
        elif self._phase == "press":
            fraction = min(1.0, (now - self._since) / self.ramp_s)
            travel = fraction * (self.depth + 0.1 * self.radius)
            self._probe(PROBE_ADD, self._start + travel * normal)
            if fraction >= 1.0:
                self._phase, self._last_check, self._previous = "hold", now, None
        elif self._phase == "hold":
            if now - self._last_check < self.check_s or name not in self._newest:
                return
            self._last_check = now
            force = self._newest[name]
            stiffness = float(force @ normal) / self.depth
            if self._previous is not None and abs(stiffness - self._previous) <= self.settle_rtol * abs(stiffness):
                self.stiffness[i], self.forces[i] = stiffness, force
                self._probe(PROBE_DELETE)
                self._phase = "lift"
            self._previous = stiffness
        elif self._phase == "lift":
            if np.linalg.norm(self._newest[name]) == 0.0:  # the sim's last zero after the probe ended
                self._phase, self._since = "relax", now
        elif self._phase == "relax" and now - self._since >= self.relax_s:
            self._index += 1
            self._phase = "approach"
            self.done = self._index == len(self.points)


def free_wall_raster(model) -> np.ndarray:
    """The raster's points: rays along +x onto the LV's outer surface around its centre's height."""
    lv = model.vertices[model.vertex_label == LV_LABEL]
    centre = np.array([lv[:, 0].min() - 0.02, *np.median(lv[:, 1:], axis=0)])
    return palpation.surface_raster(model, centre, [1.0, 0.0, 0.0], half_width=HALF_WIDTH_M, pitch=PITCH_M,
                                    labels=[LV_LABEL])


@pytest.mark.palpate(sim=SIM)
def test_a_raster_scan_of_the_free_wall_through_the_node_set_matches_the_library(palpate_node_set):
    heart = palpate_node_set
    points = free_wall_raster(heart.model)
    normals = palpation.press_normals(heart.model.vertices, heart.model.faces, points, RADIUS_M)
    assert len(points) == 9
    scanner = heart.add(RasterPalpator(points, normals, context=heart.context))
    heart.wait_until(lambda: scanner.done, timeout=180.0, what="the scan's nine presses")

    # every press pushed into the tissue and read a stiffness
    assert np.all(np.isfinite(scanner.stiffness)) and np.all(scanner.stiffness > 0)
    assert np.all(np.einsum("ij,ij->i", scanner.forces, normals) > 0)
    # the same presses in the library, each from the rest state: the scan agrees point by point
    params = SolverParams(tether=True, tether_compliance=SIM["solver.tether_compliance"],
                          damping=SIM["solver.damping"])
    reference = palpation.stiffness_map(heart.model, points, normals=normals, radius=RADIUS_M, depth=DEPTH_M,
                                        params=params)
    np.testing.assert_allclose(scanner.stiffness, reference.stiffness, rtol=0.10)
