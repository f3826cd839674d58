"""sitl.fusion: the compiled vision fusion gives the Python fusion's floats, bit for bit.

Twin vehicles (see test_kernel.py) fly the same flight; twin ``a`` fuses the common
case with the compiled core, twin ``b`` always in Python, and after every chunk of
ticks the full state of both (estimator, delay buffer, correction log, covariances
and everything the vehicle step touches) must be equal. The ground station's
vision stream goes through what makes the Python code take over: position jumps
(gate failures, then the reset after the timeout), attitude jumps (the attitude
rejected while the position fuses), frames without a quaternion and an outage
(re-acquisition).
"""

from __future__ import annotations

import math

import pytest
from test_kernel import Twins, _fly_offboard, full_state

from sitl import fusion
from sitl.api import VisionMeasurement

needs_core = pytest.mark.skipif(fusion.load() is None, reason="numba not available")


class VisionTwins(Twins):
    """Twins whose vision stream can be perturbed; ``b`` fuses in Python only."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.b.est.compiled_fusion = False
        self.jump = (0.0, 0.0, 0.0)
        self.yaw_jump = 0.0
        self.no_quat = False
        self.outage = False

    def _ground_station(self):
        tick = self.a._tick
        if tick // 20 == self._last_gs:
            return
        self._last_gs = tick // 20
        for v in self.v:
            q = v.quad
            if not self.outage:
                pos = tuple(c + d for c, d in zip(q.pos, self.jump))
                w, x, y, z = q.q
                h = 0.5 * self.yaw_jump
                # rotate about NED z by yaw_jump: (cos h, 0, 0, sin h) * q
                quat = None if self.no_quat else (
                    math.cos(h) * w - math.sin(h) * z, math.cos(h) * x - math.sin(h) * y,
                    math.cos(h) * y + math.sin(h) * x, math.cos(h) * z + math.sin(h) * w)
                v.vision(v.t, VisionMeasurement(t_sample=v.t - 0.005, pos=pos, quat=quat))
            if self.sp is not None:
                v.offboard_position(v.t, self.sp)


@needs_core
def test_compiled_fusion_equals_the_python_fusion_through_jumps_and_outages():
    tw = VisionTwins(seed=11)
    _fly_offboard(tw, [((1.0, 0.5, -1.5), 0.8, 2.0)])
    n0 = tw.a.est.compiled_count
    assert n0 > 100 and tw.b.est.compiled_count == 0
    tw.jump = (0.3, 0.0, 0.0)                   # position gate fails, then reset
    tw.run(0.6)
    tw.jump = (0.0, 0.0, 0.0)
    tw.run(1.0)
    tw.yaw_jump = 0.2                           # attitude rejected, position fused
    tw.run(0.2)
    tw.yaw_jump = 0.0
    tw.no_quat = True                           # position only (Python)
    tw.run(0.3)
    tw.no_quat = False
    tw.outage = True                            # vision timeout, then re-acquisition
    tw.run(0.5)
    tw.outage = False
    tw.run(1.5)
    assert full_state(tw.a) == full_state(tw.b)
    ea = tw.a.est
    assert ea.reset_count >= 2 and ea.att_rejected_count > 0 and ea.rejected_count > 0
    assert ea.compiled_count > n0 + 50          # the core went on after each perturbation
    assert abs(tw.a.quad.pos[0] - 1.0) < 0.1    # and the vehicle flies where it should
