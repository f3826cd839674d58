"""The real world's disturbances against closed forms: steady-tilt terminal velocity,
ground effect, the Dryden spectra, the wind and mass offsets of the paper's LQR, the
motors' scatter and the battery; and the profiles that set them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavform.core import jit
from mavform.core.model import IVX, QuadParams, linearize
from mavform.flight.control import LQRController, Reference, design_gains
from sitl.closedloop import fly
from sitl.disturbances import (
    PROFILE_DIR,
    Effects,
    Profile,
    ProfileError,
    Turbulence,
    dryden_filter,
    load_profile,
    parse_profile,
)
from sitl.dynamics import Quad
from sitl.fw import disturb, physics
from sitl.fw.state import Fleet

P = QuadParams()
HOVER = (0.5, 0.5, -1.0)
K_D, K_Z = 1.2e-4, 2.3e-4


def forces(q: Quad, sigma) -> tuple:
    """(tau1, tau2, tau3, thrust) of the step's Eq. 4 at rotor speeds ``sigma``."""
    return jit.call(physics.forces, q._arg, q._i, *[float(v) for v in sigma])


def airframe(effects: Effects, params: QuadParams = P, dt: float = 0.001) -> tuple:
    """(fleet, quad) of one vehicle with ``effects``."""
    f = Fleet(1)
    q = Quad(params, array=f.af, row=0)
    effects.apply(f, 0, dt)
    return f, q


# ------------------------------------------------------------------ ground effect
@pytest.mark.parametrize("z_over_r", [0.5, 1.0, 2.0])
def test_ground_effect_is_cheeseman_bennett(z_over_r):
    R = 0.1
    f, q = airframe(Effects(ground_effect=True, rotor_radius=R, gear_height=0.0))
    q.set_hover((0.0, 0.0, -z_over_r * R))
    jit.call(physics.ground_factor, q._arg, 0)
    want = 1.0 / (1.0 - (1.0 / (4.0 * z_over_r)) ** 2)
    assert f.af["ge"][0] == pytest.approx([want] * 4, rel=1e-12)
    s = P.hover_sigma
    assert forces(q, [s] * 4)[3] == pytest.approx(want * P.hover_thrust, rel=1e-12)


def test_ground_effect_fades_with_height_and_is_capped_on_the_floor():
    f, q = airframe(Effects(ground_effect=True))
    q.set_hover((0.0, 0.0, -2.0))
    jit.call(physics.ground_factor, q._arg, 0)
    assert f.af["ge"][0] == pytest.approx([1.0] * 4, abs=2e-4)
    q.set_state([0.0] * 12)                           # landed: rotors at gear_height
    jit.call(physics.ground_factor, q._arg, 0)
    assert np.all(f.af["ge"][0] <= physics.GE_MAX + 1e-12)


# --------------------------------------------------------- steady-tilt terminal speed
@pytest.mark.parametrize("kind", ["linear", "rotor"])
def test_terminal_velocity_at_a_steady_tilt(kind):
    """Held at a 5 deg pitch with the weight carried (a damper on the vertical speed
    only), the vehicle reaches v = m g tan(theta) / D: D the linear drag, or for
    rotor drag 4 sigma (k_d cos^2 + k_z sin^2) of the tilted rotors."""
    th = math.radians(5.0)
    eff = Effects(linear_drag=0.3) if kind == "linear" else Effects(rotor_drag=(K_D, K_Z))
    f, q = airframe(eff)
    s = math.sqrt(P.m * P.g / math.cos(th) / (4.0 * P.kF))
    q.set_state([0.0, 0.0, -5.0, 0.0, th, 0.0] + [0.0] * 6)
    q.sigma = [s] * 4
    q.on_ground = False
    D = 0.3 if kind == "linear" else 4.0 * s * (K_D * math.cos(th) ** 2 + K_Z * math.sin(th) ** 2)
    for _ in range(25000):
        q.ext_force = [0.0, 0.0, -50.0 * P.m * q.vel[2]]
        q.step([s] * 4)
    v = -q.vel[0]
    assert v == pytest.approx(P.m * P.g * math.tan(th) / D, rel=2e-3)
    assert abs(q.euler[1] - th) < 1e-9                 # the drag's moments cancel


# ------------------------------------------------------------------------ Dryden
def _dryden_series(turb: Turbulence, dt: float, n: int, seed: int = 3) -> np.ndarray:
    f, q = airframe(Effects(turbulence=turb), dt=dt)
    rng = np.random.default_rng(seed)
    out = np.empty((n, 3))
    args = (jit.arg(f.turb), q._arg, jit.arg(f.imu), f.noise, 0)
    width = f.noise.shape[1]
    for k in range(n):
        if f.imu["ni"][0] + disturb.DRAWS > width:
            f.noise[0] = rng.standard_normal(width)
            f.imu["ni"][0] = 0
        jit.call(disturb.turbulence, *args)
        out[k] = f.af["turb"][0]
    return out


def dryden_psd(w, sigma, L, V, lateral):
    """One-sided spectrum (per rad/s) of MIL-F-8785C's Dryden model."""
    x = L * w / V
    if lateral:
        return sigma**2 * L / (math.pi * V) * (1 + 3 * x**2) / (1 + x**2) ** 2
    return sigma**2 * 2 * L / (math.pi * V) / (1 + x**2)


@pytest.mark.parametrize("lateral", [False, True])
def test_dryden_filter_variance_is_sigma_squared_at_any_step(lateral):
    from scipy.linalg import solve_discrete_lyapunov

    for dt in (0.001, 0.01, 0.1):
        phi, chol, h = dryden_filter(0.3, 1.5, 0.5, dt, lateral)
        X = solve_discrete_lyapunov(phi, chol @ chol.T)       # the stationary covariance
        assert h @ X @ h == pytest.approx(0.09, rel=1e-6), dt


def test_dryden_spectrum_matches_the_analytic_one():
    from scipy.signal import welch

    sigma, scale, V, dt = (0.3, 0.25, 0.15), (1.5, 1.5, 1.0), 0.5, 0.02
    g = _dryden_series(Turbulence(sigma, scale, V, 0.0), dt, 200000)
    for k in range(3):
        assert g[:, k].std() == pytest.approx(sigma[k], rel=0.06)
        fr, pxx = welch(g[:, k], fs=1 / dt, nperseg=4096)
        band = (fr > 0.02) & (fr < 2.0)
        want = 2 * math.pi * dryden_psd(2 * math.pi * fr[band], sigma[k], scale[k], V, k > 0)
        ratio = pxx[band] / want
        # Welch's estimate scatters by ~1/sqrt(97 segments) per bin: compare octaves.
        edges = np.geomspace(0.02, 2.0, 8)
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (fr[band] >= lo) & (fr[band] < hi)
            assert np.mean(ratio[sel]) == pytest.approx(1.0, abs=0.15), (k, lo)


def test_turbulence_axes_follow_the_mean_wind():
    # u only, heading 90 deg: the gust blows along NED y.
    g = _dryden_series(Turbulence((0.3, 0.0, 0.0), (1.5, 1.5, 1.5), 1.0, math.pi / 2), 0.01,
                       5000)
    assert np.abs(g[:, 0]).max() < 1e-12 and g[:, 1].std() > 0.1


# ----------------------------------------------------- offsets of the paper's LQR
def _steady_offset(force_ned):
    """Where the linearised closed loop settles under a constant force (N, NED)."""
    K = design_gains(P).K
    A, B = linearize(P)
    d = np.zeros(12)
    d[IVX:IVX + 3] = np.asarray(force_ned) / P.m
    return np.linalg.solve(A - B @ K, -d)[:3]


def test_wind_offset_is_drag_times_wind_over_the_stiffness():
    """0.5 m/s of wind through rotor drag (4 sigma_h k_d = 0.23 N s/m) pushes the hover
    downwind by D w / Kp: measured against the linear closed loop's prediction."""
    w = 0.5
    f, q = airframe(Effects(rotor_drag=(K_D, K_Z), wind=(w, 0.0, 0.0)))
    q.set_hover(HOVER)
    D = 4.0 * P.hover_sigma * K_D
    want = _steady_offset((D * w, 0.0, 0.0))[0]
    assert want == pytest.approx(0.041, abs=0.002)             # the figure
    r = fly(LQRController(design_gains(P), params=P), q, Reference(pos=HOVER), 25.0,
            record_every=10)
    got = r["x"][r["t"] > 20.0, 0].mean() - HOVER[0]
    assert got == pytest.approx(want, rel=0.02)


def test_mass_offset_is_dm_g_over_kpz():
    heavy = P.with_(m=P.m * 1.05)
    f, q = airframe(Effects(), params=heavy)
    q.set_hover(HOVER)
    K = design_gains(P).K
    want = 0.05 * P.m * P.g / abs(K[3, 2])
    assert _steady_offset((0.0, 0.0, 0.05 * P.m * P.g))[2] == pytest.approx(want, rel=1e-9)
    r = fly(LQRController(design_gains(P), params=P), q, Reference(pos=HOVER), 15.0,
            record_every=10)
    got = r["x"][r["t"] > 10.0, 2].mean() - HOVER[2]
    assert got == pytest.approx(want, rel=0.02)


# ------------------------------------------------------------- motors and battery
def test_motor_scatter_and_com_offset_in_eq4():
    eff = Effects(kf_scale=(1.03, 0.97, 1.0, 1.0), km_scale=(1.0, 1.0, 1.1, 1.0),
                  com=(0.004, -0.002, 0.0))
    f, q = airframe(eff)
    s = P.hover_sigma
    t1, t2, t3, T = forces(q, [s] * 4)
    f0 = P.kF * s * s
    assert T == pytest.approx(4 * f0, rel=1e-12)
    assert t2 == pytest.approx(P.l * f0 * 0.06 - T * 0.004, rel=1e-9)       # front - back
    assert t1 == pytest.approx(T * -0.002, rel=1e-9)
    assert t3 == pytest.approx(P.kM * s * s * 0.1, rel=1e-9)


def test_motor_time_constants_scatter():
    f, q = airframe(Effects(tau_scale=(0.5, 1.0, 2.0, 1.0)))
    q.step([400.0] * 4, 0.02)
    tau = 0.02 * np.array([0.5, 1.0, 2.0, 1.0])
    assert q.sigma.tolist() == pytest.approx((400.0 * (1 - np.exp(-0.02 / tau))).tolist(),
                                             rel=1e-12)


def test_battery_sag_lowers_the_speed_of_a_fixed_command():
    from sitl.commander.vehicle import Vehicle, VehicleConfig

    v = Vehicle(VehicleConfig(effects=Effects(battery_sag=True)))
    v._battery(0.01)
    assert v.quad.volt_scale == pytest.approx(v.battery_voltage / (4 * (4.2 - 0.004 * 10.4)))
    v.set_battery(0.2)
    v._battery(0.01)
    assert v.quad.volt_scale < 0.9
    v.quad.step([300.0] * 4, 1.0)                     # 50 motor time constants
    assert v.quad.sigma[0] == pytest.approx(300.0 * v.quad.volt_scale, rel=1e-9)
    w = Vehicle(VehicleConfig())
    w.set_battery(0.2)
    w._battery(0.01)
    assert w.quad.volt_scale == 1.0                   # the ideal world has no sag


# -------------------------------------------------------------------- profiles
def test_builtin_profiles_load_and_draw_per_vehicle():
    names = sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))
    assert {"ideal", "lab", "outdoor", "paper"} <= set(names)
    for n in names:
        load_profile(n)
    ideal = load_profile("ideal")
    eff, true = ideal.draw(0, 1)
    assert eff == Effects() and true == P
    lab = load_profile("lab")
    a1, t1 = lab.draw(0, 1)
    a2, _ = lab.draw(0, 2)
    b1, u1 = lab.draw(0, 1)
    assert a1 == b1 and t1 == u1 and a1 != a2
    assert all(abs(x - 1) <= 0.03 for x in a1.kf_scale)
    assert abs(t1.m / P.m - 1) <= 0.05
    assert a1.turbulence.sigma == (0.3, 0.3, 0.15)
    out, _ = load_profile("outdoor").draw(0, 1)
    assert math.hypot(*out.wind[:2]) == pytest.approx(4.29, abs=0.01)  # W20 5 m/s at 10 ft
    assert out.turbulence.sigma[0] > out.turbulence.sigma[2] > 0


def test_low_altitude_turbulence_is_mil_f_8785c():
    mean, t = Turbulence.low_altitude(5.0, 2.0)
    h = 10.0                                           # ft: the model's floor
    k = 0.177 + 0.000823 * h
    assert t.sigma[2] == pytest.approx(0.5)
    assert t.sigma[0] == pytest.approx(0.5 / k**0.4)
    assert t.scale[0] == pytest.approx(h / k**1.2 * 0.3048)
    assert t.scale[2] == pytest.approx(h * 0.3048)
    assert mean == pytest.approx(5.0 * math.log(h / 0.15) / math.log(20 / 0.15))


@pytest.mark.parametrize("text, msg", [
    ("[airframe]\nrotor_drag = [1e-4]\n", "airframe.rotor_drag: expected a list of 2 numbers"),
    ("[airframe]\nlinear_drag = -1\n", "airframe.linear_drag: must be >= 0"),
    ("[wind]\ngust = 3\n", "unknown key wind.gust"),
    ("[weather]\nrain = 1\n", "unknown section [weather]"),
    ("[motors]\nbattery_sag = 1\n", "motors.battery_sag: expected true or false"),
    ("[mocap]\ndropout = 1.0\n", "mocap.dropout must be < 1"),
    ("[wind]\nspeed = 0\n", "must be > 0"),
    ("[airframe\n", "not TOML"),
    ("[radio]\nbaud = -1\n", "radio.baud: must be a number >= 0"),
    ("[radio]\nbaud = \"fast\"\n", "radio.baud: 'fast' is not a baud rate"),
    ("[radio]\nloss = 1.0\n", "radio.loss must be < 1"),
    ("[radio]\nbuffer = 10\n", "radio.buffer must be >= 280"),
    ("[radio]\nlatency = -0.1\n", "radio.latency: must be >= 0"),
    ("[radio]\nrange = 3\n", "unknown key radio.range"),
])
def test_bad_profiles_are_refused_in_one_line(tmp_path, text, msg):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ProfileError) as e:
        load_profile(p)
    assert msg in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)


def test_unknown_profile_name_lists_the_known_ones():
    with pytest.raises(ProfileError, match="no profile 'nope' .*lab"):
        load_profile("nope")
    assert load_profile(None) == Profile()
    assert parse_profile({"name": "x"}).name == "x"


def test_cli_refuses_a_bad_profile_in_one_line(tmp_path):
    import subprocess
    import sys

    for cmd in (["demo"], ["sitl", "--duration", "1"]):
        r = subprocess.run([sys.executable, "-m", "mavform", *cmd, "--profile", "nope"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert "--profile: no profile 'nope'" in r.stderr and r.stderr.count("\n") == 1


def test_sitl_world_of_a_profile_has_its_effects():
    import argparse

    from mavform.cli import sitl as cli_sitl

    p = argparse.ArgumentParser()
    cli_sitl.add_arguments(p)
    w = cli_sitl.build_world(p.parse_args(["--vehicles", "2", "--profile", "lab"]))
    af = w.fleet.af
    assert af["aero_on"].tolist() == [1, 1] and af["ground_on"].tolist() == [1, 1]
    assert not np.array_equal(af["kf_scale"][0], af["kf_scale"][1])
    assert w.fleet.turb["on"].tolist() == [1, 1]
    assert w.cfg.mocap.pos_noise == 0.001
    assert all(v.params["MFM_CTRL_INT"] == 1 for v in w.vehicles)


def test_demo_in_the_lab_profile(tmp_path):
    import json

    from mavform.sim.demo import DemoOptions, run_demo

    s = run_demo(DemoOptions(plan="hover", profile="lab", duration=25.0, out=str(tmp_path),
                             plots=False, workers=1))
    assert json.loads((tmp_path / "manifest.json").read_text())["profile"] == "lab"
    assert s["collisions"] == 0
    assert 0.001 < s["follower_rms_m"] < 0.05


def test_demo_in_the_paper_profile_chases_with_a_lag(tmp_path):
    from mavform.sim.demo import DemoOptions, run_demo

    s = run_demo(DemoOptions(plan="box", profile="paper", duration=40.0, out=str(tmp_path),
                             plots=False, workers=1))
    assert s["lag_s"] > 0.4                    # no feed-forward: the follower trails
    assert s["follower_rms_m"] > 0.1 and s["collisions"] == 0


# ------------------------------------------------------------------ MOCAP's flaws
def _mocap(imp, bodies=((0.0, 0.0, -1.0),), seconds=200.0, seed=5):
    """Frames of a 50 Hz MOCAP watching still bodies for ``seconds``."""
    from sitl.sensors import MocapSystem

    m = MocapSystem(np.random.default_rng(seed), pos_noise=0.0, att_noise_deg=0.0, t0=0.0,
                    volume=None, imperfections=imp)
    for k, p in enumerate(bodies):
        m.add_body(k + 1, (lambda p=p: (p, (1.0, 0.0, 0.0, 0.0))))
    out = []
    for i in range(int(seconds * 1000)):
        out += m.step(i * 0.001)
    return out


def test_mocap_latency_jitter_keeps_frames_in_order():
    from sitl.sensors import MocapImperfections

    fr = _mocap(MocapImperfections(latency_jitter=0.004), seconds=60.0)
    lat = np.array([f.t_received - f.t_capture for f in fr])
    assert [f.seq for f in fr] == sorted(f.seq for f in fr)
    assert lat.min() >= 0.010 - 1e-9
    # Half-normal: mean extra 4 ms x sqrt(2/pi) (on the 1 ms grid: +0.5 ms).
    assert lat.mean() - 0.010 == pytest.approx(0.004 * math.sqrt(2 / math.pi) + 0.0005, abs=4e-4)


def test_mocap_bias_drifts_with_its_sigma_and_time_constant():
    from sitl.sensors import MocapImperfections

    fr = _mocap(MocapImperfections(bias=0.001, bias_tau=2.0), seconds=400.0)
    z = np.array([f.bodies[1].pos[0] for f in fr])
    assert z.std() == pytest.approx(0.001, rel=0.15)
    lag = 100                                            # 2 s at 50 Hz: e^-1
    r = np.corrcoef(z[:-lag], z[lag:])[0, 1]
    assert r == pytest.approx(math.exp(-1.0), abs=0.1)


def test_mocap_occlusion_bursts_and_their_rate_near_another_body():
    from sitl.sensors import MocapImperfections

    imp = MocapImperfections(occlusion_rate=0.5, occlusion_mean=0.2, occlusion_near=0.5,
                             occlusion_near_gain=4.0)
    far = _mocap(imp, bodies=((0.0, 0.0, -1.0), (3.0, 0.0, -1.0)), seconds=400.0)
    near = _mocap(imp, bodies=((0.0, 0.0, -1.0), (0.3, 0.0, -1.0)), seconds=400.0)

    def lost(frames):
        return np.mean([not f.bodies[1].tracked for f in frames])

    def stationary(rate):                  # the Markov chain's share of lost frames
        a, b = 1 - math.exp(-rate / 50), 1 - math.exp(-1 / (0.2 * 50))
        return a / (a + b)

    assert lost(far) == pytest.approx(stationary(0.5), rel=0.2)
    assert lost(near) == pytest.approx(stationary(2.0), rel=0.2)
    runs = np.diff(np.flatnonzero(np.diff([f.bodies[1].tracked for f in far])))
    assert runs[::2].mean() * 0.02 == pytest.approx(0.2, rel=0.35) or \
        runs[1::2].mean() * 0.02 == pytest.approx(0.2, rel=0.35)    # bursts ~0.2 s


def test_mocap_rigid_body_jumps():
    from sitl.sensors import MocapImperfections

    fr = _mocap(MocapImperfections(jump_rate=0.1, jump_size=0.04, jump_frames=3), seconds=400.0)
    off = np.array([np.linalg.norm(np.subtract(f.bodies[1].pos, (0.0, 0.0, -1.0))) for f in fr])
    jumped = off > 1e-9
    assert np.allclose(off[jumped], 0.04)
    starts = np.flatnonzero(np.diff(jumped.astype(int)) == 1)
    assert len(starts) == pytest.approx(0.1 * 400, rel=0.35)
    assert jumped.sum() == pytest.approx(3 * len(starts), abs=3)


def test_profile_sets_the_mocap_flaws():
    kw = load_profile("lab").mocap()
    imp = kw["imperfections"]
    assert imp.latency_jitter == 0.002 and imp.occlusion_near == 0.5 and kw["pos_noise"] == 0.001
    assert load_profile("ideal").mocap()["imperfections"] == type(imp)()


def test_imu_vibration_is_a_line_at_the_rotor_speed():
    """A hovering airframe's accelerometer shows each rotor's imbalance at its spin
    rate (sigma / 2 pi Hz) with the set amplitude."""
    from scipy.signal import periodogram

    from sitl.sensors import Imu

    f, q = airframe(Effects())
    q.set_hover(HOVER)
    imu = Imu(np.random.default_rng(1), gyro_noise=0.0, accel_noise=0.0, gyro_bias=0.0,
              accel_bias=0.0, vibration=(0.5, 0.02), hover_sigma=P.hover_sigma,
              array=f.imu, row=0, noise=f.noise)
    rec = imu.record
    amp = (rec["vib_a"] * np.exp(1j * rec["phase"])[:, None]).sum(axis=0)   # one line, 4 rotors
    acc = np.array([imu.sample(q)[1] for _ in range(4000)])
    fr, p = periodogram(acc - acc.mean(axis=0), fs=1000.0, axis=0, scaling="spectrum")
    peak = fr[np.argmax(p.sum(axis=1))]
    assert peak == pytest.approx(P.hover_sigma / (2 * math.pi), abs=0.5)          # ~76.7 Hz
    rms = np.sqrt(((acc - acc.mean(axis=0)) ** 2).sum(axis=1).mean())
    assert rms == pytest.approx(math.sqrt((np.abs(amp) ** 2).sum() / 2), rel=0.01)
    assert np.allclose(np.linalg.norm(rec["vib_a"], axis=1), 0.5)
    assert imu.record["vib_on"] == 1
    quiet = Imu(np.random.default_rng(1), array=np.zeros(1, imu.record.dtype), row=0)
    assert quiet.record["vib_on"] == 0


# ------------------------------------------------------------------------ downwash
def _wash_fleet(poses, thrust=P.hover_thrust, on=(True, True, True)):
    f = Fleet(len(poses))
    for i, p in enumerate(poses):
        q = Quad(P, array=f.af, row=i)
        Effects(downwash=on[i]).apply(f, i)
        q.set_hover(p)
        f.af["thrust"][i] = thrust
    return f


@pytest.mark.parametrize("dz, r", [(0.5, 0.0), (1.0, 0.0), (1.8, 0.0), (1.0, 0.3), (0.1, 0.0)])
def test_downwash_is_the_momentum_theory_jet(dz, r):
    """The force on a vehicle ``dz`` below and ``r`` beside another is the jet's formula
    (sitl.fw.physics.downwash); the upper one and a level one feel nothing."""
    f = _wash_fleet([(0.0, 0.0, -2.0), (r, 0.0, -2.0 + dz), (3.0, 0.0, -2.0)])
    physics.downwash(f.af)
    T, R = P.hover_thrust, 0.1
    b = P.l + R + physics.WASH_SPREAD * dz
    want = min(T, T * 4 * math.pi * R * R / (math.pi * b * b)) * math.exp(-r * r / (b * b))
    assert f.af["wash"][1] == pytest.approx([0.0, 0.0, want], rel=1e-12)
    assert f.af["wash"][0].tolist() == [0.0, 0.0, 0.0]            # nothing pushes it up
    assert f.af["wash"][2].tolist() == [0.0, 0.0, 0.0]            # level: not in the jet


def test_downwash_magnitudes_and_switch():
    """29 % of the weight 1 m below, 18 % 2 m below; nothing on a vehicle without the
    effect, or under one with no thrust (on the floor)."""
    for dz, share in ((1.0, 0.29), (2.0, 0.18)):
        f = _wash_fleet([(0.0, 0.0, -2.5), (0.0, 0.0, -2.5 + dz)])
        physics.downwash(f.af)
        assert f.af["wash"][1, 2] / (P.m * P.g) == pytest.approx(share, abs=0.01)
    f = _wash_fleet([(0.0, 0.0, -2.0), (0.0, 0.0, -1.0)], on=(True, False))
    physics.downwash(f.af)
    assert f.af["wash"][1].tolist() == [0.0, 0.0, 0.0]
    f = _wash_fleet([(0.0, 0.0, -2.0), (0.0, 0.0, -1.0)], thrust=0.0)
    physics.downwash(f.af)
    assert f.af["wash"][1].tolist() == [0.0, 0.0, 0.0]


def test_downwash_sags_the_lower_vehicle_by_f_over_kpz():
    """A constant jet force on the lower vehicle reaches its dynamics: the paper's LQR
    settles F / Kp_z lower (the closed form, as for a mass error)."""
    f = _wash_fleet([(HOVER[0], HOVER[1], -2.5), HOVER])
    physics.downwash(f.af)
    F = float(f.af["wash"][1, 2])
    assert F > 0.5
    q = Quad(P, array=f.af, row=1)
    want = _steady_offset((0.0, 0.0, F))[2]
    r = fly(LQRController(design_gains(P), params=P), q, Reference(pos=HOVER), 15.0,
            record_every=10)
    got = r["x"][r["t"] > 10.0, 2].mean() - HOVER[2]
    assert got == pytest.approx(want, rel=0.02)


def test_downwash_of_a_crazyflie_is_neural_swarms():
    """The same formula on a Crazyflie pair (l = 46 mm, R = 23 mm, 34 g) against
    Neural-Swarm's measured force (Shi et al. 2020, Fig. 3: about 10, 8, 6, 4 g at 0.2,
    0.3, 0.4, 0.5 m below): within 30 %."""
    cf = P.with_(m=0.034, l=0.046)
    for dz, grams in ((0.2, 10.0), (0.3, 8.0), (0.4, 6.0), (0.5, 4.0)):
        f = Fleet(2)
        for i, z in enumerate((-1.0, -1.0 + dz)):
            Quad(cf, array=f.af, row=i).set_hover((0.0, 0.0, z))
            Effects(downwash=True, rotor_radius=0.023).apply(f, i)
            f.af["thrust"][i] = cf.m * cf.g
        physics.downwash(f.af)
        assert f.af["wash"][1, 2] / cf.g * 1e3 == pytest.approx(grams, rel=0.3), dz
