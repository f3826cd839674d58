"""The 1 kHz tick of one vehicle, composed from the stages, and :func:`fleet_run` over
many: clock, IMU, estimator prediction, the on-board position sensor and its fusion
(when it has one), control as the commander's control mode says (:data:`CONTROL`),
the air's turbulence and the rotors' speed noise, motors, rigid body and floor.

Record :data:`CMD`: what the commander (:class:`sitl.commander.vehicle.Vehicle`) tells
the step (armed, the control mode, the companion's setpoints and their times, landing
parameters) and what the step reports back (motor commands, the mode it flew, the
reference).
"""

from __future__ import annotations

import numpy as np

from mavform.flight import stages as flight
from sitl.fw import disturb, estimate, physics, sense

JIT = ("control", "tick", "fleet_run")

#: The step's control modes (what each flies: :attr:`sitl.commander.modes.NavState.control`).
CONTROL = {"position": 0, "offboard": 1, "land": 2, "descend": 3}
C_POSITION, C_OFFBOARD, C_LAND, C_DESCEND = 0, 1, 2, 3
#: What the step flew last (``CMD.flown``).
FLOWN = ("idle", "position", "rates", "actuators")
F_IDLE, F_POSITION, F_RATES, F_ACTUATORS = 0, 1, 2, 3
COMMANDER_EVERY = 10       # the commander runs after every 10th tick (100 Hz)

V3 = ("f8", 3)
CMD = np.dtype([
    ("t", "f8"), ("dt", "f8"), ("tick", "i8"), ("armed", "i8"), ("crashed", "i8"),
    ("landed", "i8"), ("ctrl", "i8"), ("flown", "i8"), ("mu", "i8", 4),
    ("has_act", "i8"), ("t_act", "f8"), ("act", "f8", 4), ("ext_tout", "f8"),
    ("ext_active", "i8"),
    ("has_rates", "i8"), ("t_rates", "f8"), ("rates", V3), ("thrust", "f8"),
    ("t_pos", "f8"), ("of_loss_t", "f8"),
    ("land_xy", "f8", 2), ("home_z", "f8"), ("land_speed", "f8"), ("vel_dn_max", "f8"),
    ("ref_pos", V3), ("ref_vel", V3), ("ref_acc", V3), ("ref_yaw", "f8"), ("ref_yaw_rate", "f8"),
    ("ref_jerk", V3),
], align=True)


def control(C, SH, K, E, i):
    """The motor commands of this tick into ``C.mu`` (see :data:`CONTROL`)."""
    c = C[i]
    if not c.armed:
        c.flown = F_IDLE
        flight.fill(c.mu, 0)
        return
    t = c.t
    x = estimate.state12(E, i)
    mode = c.ctrl
    if mode == C_OFFBOARD:
        if c.has_act and t - c.t_act <= c.ext_tout:
            c.ext_active = 1
            c.flown = F_ACTUATORS
            mx = K[i].mu_hi
            for m in range(4):
                v = c.act[m] * mx
                mu = round(v) if v == v else 0
                c.mu[m] = 0 if mu < 0 else (mx if mu > mx else mu)
            return
        if c.has_rates and c.t_rates >= c.t_pos and t - c.t_rates <= c.of_loss_t:
            c.flown = F_RATES
            flight.rate_control(K, i, x, c.rates[0], c.rates[1], c.rates[2], c.thrust)
            flight.copy1(c.mu, K[i].mu)
            return
    c.flown = F_POSITION
    if mode == C_DESCEND:
        c.ref_pos[0], c.ref_pos[1], c.ref_pos[2] = x[0], x[1], x[2]
        c.ref_vel[0], c.ref_vel[1], c.ref_vel[2] = 0.0, 0.0, c.land_speed
        flight.fill(c.ref_acc, 0.0)
        flight.fill(c.ref_jerk, 0.0)
        c.ref_yaw_rate = 0.0
        if c.landed:
            flight.fill(c.mu, 0)
            return
    else:
        s = SH[i]
        if mode == C_LAND:
            if not c.landed:
                flight.shaper_target(SH, i, t, c.land_xy[0], c.land_xy[1], c.home_z + 1.0,
                                     0.0, 0.0, 0.0, 0.0, 0.0, 0.0, s.yaw, 0.0)
            s.vel_dn = c.land_speed
        else:
            s.vel_dn = c.vel_dn_max
        if c.landed and not flight.shaper_wants_climb(SH, i, x[2], 0.05):
            # On the ground, not asked to climb: idle, the reference held here.
            flight.shaper_move_to(SH, i, x[0], x[1], x[2], 0.0, 0.0, 0.0, x[3], True)
            flight.ctrl_reset(K, i)
            flight.fill(c.mu, 0)
            return
        flight.shaper_step(SH, i, t, c.dt)
        flight.copy1(c.ref_pos, s.ref_pos)
        flight.copy1(c.ref_vel, s.ref_vel)
        flight.copy1(c.ref_acc, s.ref_acc)
        flight.copy1(c.ref_jerk, s.ref_jerk)
        c.ref_yaw = s.ref_yaw
        c.ref_yaw_rate = s.ref_yaw_rate
    flight.lqr_step(K, i, x, (c.ref_pos[0], c.ref_pos[1], c.ref_pos[2]),
                    (c.ref_vel[0], c.ref_vel[1], c.ref_vel[2]),
                    (c.ref_acc[0], c.ref_acc[1], c.ref_acc[2]), c.ref_yaw, c.ref_yaw_rate,
                    (c.ref_jerk[0], c.ref_jerk[1], c.ref_jerk[2]))
    flight.copy1(c.mu, K[i].mu)


def tick(A, I, S, E, SH, K, C, T, NZ, i):
    """One 1 ms tick of vehicle ``i``."""
    c = C[i]
    c.t += c.dt
    t = c.t
    sense.imu_sample(I, A, NZ, i)
    m = I[i]
    estimate.predict(E, i, t, m.gyro[0], m.gyro[1], m.gyro[2],
                     m.accel[0], m.accel[1], m.accel[2])
    if S[i].on:
        sense.sensor_step(S, I, A, E, NZ, i, t)
    c.tick += 1
    if c.crashed:
        c.armed = 0
        c.flown = F_IDLE
        flight.fill(c.mu, 0)
    else:
        control(C, SH, K, E, i)
    disturb.turbulence(T, A, I, NZ, i)
    disturb.motor_noise(T, A, I, NZ, i, c.armed)
    if c.armed:
        k = K[i]
        physics.integrate(A, i, k.alpha * c.mu[0] + k.beta, k.alpha * c.mu[1] + k.beta,
                          k.alpha * c.mu[2] + k.beta, k.alpha * c.mu[3] + k.beta, c.dt)
    else:
        physics.integrate(A, i, 0.0, 0.0, 0.0, 0.0, c.dt)


def fleet_run(A, I, S, E, SH, K, C, T, NZ, rows, k):
    """Advance the vehicles ``rows`` by up to ``k`` ticks. Stops after a commander tick
    (every :data:`COMMANDER_EVERY`th; the rows share the phase) and before a tick for
    which a row lacks random numbers. Returns ``(ticks done, 1 if a row needs more
    random numbers)``."""
    need = sense.DRAWS_PER_TICK
    width = NZ.shape[1]
    for done in range(k):
        for r in range(rows.shape[0]):
            if I[rows[r]].ni + need > width:
                return done, 1
        for r in range(rows.shape[0]):
            tick(A, I, S, E, SH, K, C, T, NZ, rows[r])
        if C[rows[0]].tick % COMMANDER_EVERY == 0:
            return done + 1, 0
    return k, 0
