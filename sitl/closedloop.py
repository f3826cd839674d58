"""Closed-loop flight of one vehicle on its true state: the core's test bench.

This is the controller and the dynamics alone, at 1 kHz, with no sensors, no
estimator and no MAVLink; the full vehicle lives in :mod:`sitl.world`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from mavform.flight.control import LQRController, Reference
from sitl.dynamics import Quad


def fly(controller: LQRController, quad: Quad, reference: Reference | Callable[[float], Reference],
        duration: float, dt: float = 0.001, record_every: int = 1):
    """Fly ``quad`` with ``controller`` for ``duration`` s.

    Parameters
    ----------
    reference : Reference or callable ``t -> Reference``
    record_every : int
        Keep one sample in this many steps.

    Returns
    -------
    dict with ``t`` (K,), ``x`` (K, 12) true states, ``mu`` (K, 4) motor commands.
    """
    steps = int(round(duration / dt))
    ref_fn = reference if callable(reference) else (lambda t, r=reference: r)
    ts, xs, mus = [], [], []
    sigma_of = controller.mixer.sigma_of
    for k in range(steps):
        t = k * dt
        x = quad.state
        mu = controller.step(x, ref_fn(t))
        quad.step(sigma_of(mu), dt)
        if k % record_every == 0:
            ts.append(t)
            xs.append(x)
            mus.append(mu)
    return {"t": np.array(ts), "x": np.array(xs), "mu": np.array(mus)}
