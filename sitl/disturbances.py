"""The real world's disturbances of one airframe, and the profiles that set them.

:class:`Effects` is what one simulated airframe has (its drag coefficients, its
motors' scatter, the wind and turbulence it flies in...): :meth:`Effects.apply`
writes it into the vehicle's rows of the fleet arrays, where the step's stages use
it (:mod:`sitl.fw.physics`, :mod:`sitl.fw.disturb`; their docstrings give each
model's formula and source). Everything is off by default: the ``ideal`` world.

A :class:`Profile` (a TOML file, ``sitl/profiles/*.toml``; :func:`load_profile`)
describes a kind of world as ranges (3 % motor scatter, 5 % mass error...), and
:meth:`Profile.draw` turns it into one vehicle's :class:`Effects` and true
airframe, from a seed and the vehicle's system id only, so a vehicle's draw does
not depend on the fleet it flies in, nor on the order vehicles are built.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavform.core.model import QuadParams

#: Where the profiles that come with mavform are (``mavform demo --profile NAME``):
#: package data, so an installed wheel has them; ``examples/profiles`` links here.
PROFILE_DIR = Path(__file__).resolve().parent / "profiles"
FT = 0.3048                         # m per foot (MIL-F-8785C's low-altitude formulas)


#: Named baud rates: a SiK-class telemetry radio's default, a common UART rate, a
#: fast one (e.g. a Microhard/Doodle link on a 921600 UART), and no limit (Wi-Fi, UDP).
BAUD_PRESETS = {"57600": 57600, "115200": 115200, "921600": 921600, "udp": 0, "wifi": 0,
                "none": 0}


def parse_baud(v, where: str = "baud") -> int:
    """A baud rate: a number > 0, or 0 / "udp" / "wifi" / "none" for no limit."""
    if isinstance(v, str):
        key = v.strip().lower()
        if key in BAUD_PRESETS:
            return BAUD_PRESETS[key]
        try:
            v = float(key)
        except ValueError:
            raise ValueError(f"{where}: {v!r} is not a baud rate (a number, or "
                             f"{', '.join(repr(k) for k in BAUD_PRESETS if not k.isdigit())})"
                             ) from None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise ValueError(f"{where}: must be a number >= 0 (0: no limit), got {v!r}")
    if 0 < v < 300:
        raise ValueError(f"{where}: {v!r} baud is too slow for MAVLink (>= 300, or 0: no limit)")
    return int(round(v))


class ProfileError(ValueError):
    """A profile file or value that cannot be used (one line: file, key, why)."""


# ----------------------------------------------------------------- turbulence
@dataclass(frozen=True)
class Turbulence:
    """Dryden turbulence (MIL-F-8785C): standard deviations ``sigma`` (u along the
    mean wind, v across, w vertical; m/s), scale lengths ``scale`` (m), the speed
    ``speed`` at which the air passes the vehicle (m/s: the mean wind, or the room's
    circulation indoors) and the mean wind's heading (rad, NED: the u axis)."""

    sigma: tuple = (0.0, 0.0, 0.0)
    scale: tuple = (1.5, 1.5, 1.5)
    speed: float = 1.0
    heading: float = 0.0

    @classmethod
    def low_altitude(cls, w20: float, altitude: float, heading: float = 0.0):
        """(steady wind speed, turbulence) at ``altitude`` (m) for the wind speed ``w20``
        (m/s) at 20 ft: MIL-F-8785C's low-altitude model (h < 1000 ft), the mean wind
        by its log profile (z0 = 0.15 ft)."""
        h = max(altitude / FT, 10.0)                  # ft; the model is for h >= 10 ft
        k = 0.177 + 0.000823 * h
        sw = 0.1 * w20
        su = sw / k ** 0.4
        lu = h / k ** 1.2 * FT
        mean = w20 * math.log(h / 0.15) / math.log(20.0 / 0.15)
        return mean, cls((su, su, sw), (lu, lu, h * FT), max(mean, 0.5), heading)


def dryden_filter(sigma: float, scale: float, speed: float, dt: float, lateral: bool):
    """One Dryden axis as a 2-state filter discretised exactly at ``dt``: (phi, chol,
    h) with ``x' = phi x + chol n`` (n standard normal) and the gust ``h . x``.

    Longitudinal: ``H(s) = sigma sqrt(2L/(pi V)) / (1 + T s)``; lateral and vertical:
    ``H(s) = sigma sqrt(L/(pi V)) (1 + sqrt(3) T s) / (1 + T s)^2``, ``T = L / V``,
    driven by white noise of intensity pi (one-sided spectra in rad/s, whose integral
    is sigma^2). The discrete covariance is Van Loan's."""
    from scipy.linalg import expm

    T = scale / speed
    if lateral:
        F = np.array([[0.0, 1.0], [-1.0 / T**2, -2.0 / T]])
        G = np.array([0.0, 1.0])
        H = sigma * math.sqrt(scale / (math.pi * speed)) * np.array([1.0 / T**2,
                                                                     math.sqrt(3.0) / T])
    else:
        F = np.array([[-1.0 / T, 0.0], [0.0, -1.0 / T]])
        G = np.array([1.0, 0.0])
        H = sigma * math.sqrt(2.0 * scale / (math.pi * speed)) * np.array([1.0 / T, 0.0])
    # Van Loan: expm([[-F, Q], [0, F^T]] dt) holds phi and the discrete covariance.
    M = np.zeros((4, 4))
    M[:2, :2], M[:2, 2:], M[2:, 2:] = -F, math.pi * np.outer(G, G), F.T
    E = expm(M * dt)
    phi = E[2:, 2:].T
    Q = phi @ E[:2, 2:]
    Q = 0.5 * (Q + Q.T)
    l00 = math.sqrt(max(Q[0, 0], 0.0))
    l10 = Q[1, 0] / l00 if l00 > 0 else 0.0
    l11 = math.sqrt(max(Q[1, 1] - l10 * l10, 0.0))
    return phi, np.array([[l00, 0.0], [l10, l11]]), H


# -------------------------------------------------------------------- effects
@dataclass
class Effects:
    """The disturbances of one airframe (see :mod:`sitl.fw.physics` for the models).

    rotor_drag : (k_d, k_z) kg/rad; parasitic_drag : (c_x, c_y, c_z) N/(m/s)^2;
    linear_drag : N s/m; ground_effect, rotor_radius (m), gear_height (m: the
    rotors over the floor when landed); kf_scale, km_scale, tau_scale : per motor;
    speed_noise : rad/s on each rotor's command; battery_sag : thrust falls with the
    pack's voltage; com : centre-of-mass offset (body FRD, m); wind : steady (NED,
    m/s); turbulence : :class:`Turbulence` or None; downwash : this airframe feels the
    jets of the vehicles above it (:func:`sitl.fw.physics.downwash`).
    """

    rotor_drag: tuple = (0.0, 0.0)
    parasitic_drag: tuple = (0.0, 0.0, 0.0)
    linear_drag: float = 0.0
    ground_effect: bool = False
    rotor_radius: float = 0.1
    gear_height: float = 0.05
    kf_scale: tuple = (1.0, 1.0, 1.0, 1.0)
    km_scale: tuple = (1.0, 1.0, 1.0, 1.0)
    tau_scale: tuple = (1.0, 1.0, 1.0, 1.0)
    speed_noise: float = 0.0
    battery_sag: bool = False
    com: tuple = (0.0, 0.0, 0.0)
    wind: tuple = (0.0, 0.0, 0.0)
    turbulence: Turbulence | None = None
    downwash: bool = False

    def apply(self, fleet, row: int, dt: float = 0.001) -> None:
        """Write these effects into vehicle ``row`` of ``fleet`` (its airframe and
        turbulence rows)."""
        a = fleet.af[row]
        a["k_d"], a["k_z"] = self.rotor_drag
        a["c_d"] = self.parasitic_drag
        a["aero_on"] = int(any(self.rotor_drag) or any(self.parasitic_drag))
        a["drag"] = self.linear_drag
        a["ground_on"] = int(self.ground_effect)
        a["ge"] = 1.0
        a["rotor_r"], a["gear_h"] = self.rotor_radius, self.gear_height
        a["kf_scale"], a["km_scale"], a["tau_scale"] = self.kf_scale, self.km_scale, self.tau_scale
        a["com"] = self.com
        a["wind"] = self.wind
        a["wash_on"], a["wash"] = int(self.downwash), 0.0
        a["lag_dt"] = math.nan                      # the motors' lags again, per motor
        t = fleet.turb[row]
        t["motor_noise"] = self.speed_noise
        a["sig_noise"] = 0.0
        tb = self.turbulence
        t["on"] = int(tb is not None and any(tb.sigma))
        t["x"] = 0.0
        if t["on"]:
            for k in range(3):
                phi, chol, h = dryden_filter(tb.sigma[k], tb.scale[k], tb.speed, dt, k > 0)
                t["phi"][k], t["chol"][k], t["h"][k] = phi, chol, h
            t["cos"], t["sin"] = math.cos(tb.heading), math.sin(tb.heading)


# -------------------------------------------------------------------- profiles
#: A profile's sections and keys: (default, kind). Kinds: "f" number >= 0, "b" bool,
#: "v2"/"v3" lists of numbers >= 0, "w3" a list of 3 numbers (any sign), "baud" a
#: baud rate (a number, or 0 / "udp" for no limit: :func:`parse_baud`).
#: ``[radio]``: the MAVLink radio of the co-simulation (:mod:`mavform.sim.radio`):
#: latency and jitter (s), loss (probability), baud, buffer (bytes), and the ground
#: station's clock minus the vehicle's (s, ``clock_offset``); no section: no radio.
SCHEMA = {
    "airframe": {"rotor_drag": ((0.0, 0.0), "v2"), "parasitic_drag": ((0.0, 0.0, 0.0), "v3"),
                 "linear_drag": (0.0, "f"), "ground_effect": (False, "b"),
                 "rotor_radius": (0.1, "f"), "gear_height": (0.05, "f"),
                 "downwash": (False, "b")},
    "wind": {"steady": ((0.0, 0.0, 0.0), "w3"), "turbulence": ((0.0, 0.0, 0.0), "v3"),
             "scale": ((1.5, 1.5, 1.5), "v3"), "speed": (1.0, "f"), "w20": (0.0, "f"),
             "altitude": (1.0, "f"), "heading_deg": (0.0, "w")},
    "motors": {"kf_scatter": (0.0, "f"), "km_scatter": (0.0, "f"), "tau_scatter": (0.0, "f"),
               "speed_noise": (0.0, "f"), "battery_sag": (False, "b")},
    "mismatch": {"mass": (0.0, "f"), "inertia": (0.0, "f"), "com": (0.0, "f")},
    "mocap": {"rate_hz": (50.0, "f"), "latency": (0.010, "f"), "pos_noise": (0.0005, "f"),
              "att_noise_deg": (0.1, "f"), "dropout": (0.0, "f"),
              # sitl.sensors.MocapImperfections
              "latency_jitter": (0.0, "f"), "bias": (0.0, "f"), "bias_tau": (10.0, "f"),
              "occlusion_rate": (0.0, "f"), "occlusion_mean": (0.2, "f"),
              "occlusion_near": (0.0, "f"), "occlusion_near_gain": (5.0, "f"),
              "jump_rate": (0.0, "f"), "jump_size": (0.05, "f"), "jump_frames": (3.0, "f")},
    "imu": {"bias_walk": ((0.0, 0.0), "v2"), "vibration": ((0.0, 0.0), "v2")},
    "radio": {"latency": (0.0, "f"), "jitter": (0.0, "f"), "loss": (0.0, "f"), "baud": (0, "baud"),
              "buffer": (4096.0, "f"), "clock_offset": (0.0, "f")},
}


#: The effects of an error budget: a name and the (section, key) pairs it switches on.
EFFECTS = {
    "drag": [("airframe", k) for k in ("rotor_drag", "parasitic_drag", "linear_drag")],
    "ground effect": [("airframe", k) for k in ("ground_effect", "rotor_radius", "gear_height")],
    "downwash": [("airframe", k) for k in ("downwash", "rotor_radius")],
    # The air acts on the airframe only through its drag: the wind comes with it.
    "wind and turbulence": [("wind", k) for k in SCHEMA["wind"]] + [
        ("airframe", k) for k in ("rotor_drag", "parasitic_drag", "linear_drag")],
    "motor scatter": [("motors", k) for k in ("kf_scatter", "km_scatter", "tau_scatter")],
    "motor noise": [("motors", "speed_noise")],
    "battery sag": [("motors", "battery_sag")],
    "model mismatch": [("mismatch", k) for k in SCHEMA["mismatch"]],
    "MOCAP": [("mocap", k) for k in SCHEMA["mocap"]],
    "IMU bias walk": [("imu", "bias_walk")],
    "IMU vibration": [("imu", "vibration")],
    "radio": [("radio", k) for k in SCHEMA["radio"]],
}


@dataclass
class Profile:
    """A kind of world: the sections of :data:`SCHEMA`, as ``{section: {key: value}}``,
    plus PX4 parameter overrides (``[params]``) and ground-station settings
    (``[station]``, :class:`mavform.station.groundstation.StationConfig` fields)."""

    name: str = "ideal"
    description: str = ""
    values: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    station: dict = field(default_factory=dict)

    def only(self, effect: str | None) -> "Profile":
        """This profile with one effect of :data:`EFFECTS` (None: none) and everything
        else ideal; its parameters and station settings (the controller) kept."""
        keys = EFFECTS[effect] if effect is not None else []
        vals: dict = {}
        for sec, key in keys:
            if key in self.values.get(sec, {}):
                vals.setdefault(sec, {})[key] = self.values[sec][key]
        return Profile(f"{self.name}: {effect or 'none'}", self.description, vals,
                       dict(self.params), dict(self.station))

    def has(self, effect: str) -> bool:
        """True when this profile sets any key of ``effect`` (:data:`EFFECTS`)."""
        return any(key in self.values.get(sec, {}) for sec, key in EFFECTS[effect])

    def get(self, section: str, key: str):
        return self.values.get(section, {}).get(key, SCHEMA[section][key][0])

    def draw(self, seed: int, sysid: int, model: QuadParams = QuadParams()):
        """(:class:`Effects`, true airframe) of vehicle ``sysid`` in this world."""
        g = self.get
        rng = np.random.default_rng([int(seed), int(sysid), 0x5D15])

        def scatter(frac, n=4):
            return tuple(float(v) for v in 1.0 + frac * rng.uniform(-1.0, 1.0, n))

        kf, km, tau = (scatter(g("motors", k)) for k in ("kf_scatter", "km_scatter",
                                                          "tau_scatter"))
        dm, dj = (float(g("mismatch", k) * rng.uniform(-1.0, 1.0)) for k in ("mass", "inertia"))
        com = tuple(float(v) for v in g("mismatch", "com") * rng.uniform(-1.0, 1.0, 3))
        heading = math.radians(g("wind", "heading_deg"))
        steady = tuple(float(v) for v in g("wind", "steady"))
        turb = None
        if g("wind", "w20") > 0:
            mean, turb = Turbulence.low_altitude(g("wind", "w20"), g("wind", "altitude"),
                                                 heading)
            steady = (steady[0] + mean * math.cos(heading), steady[1] + mean * math.sin(heading),
                      steady[2])
        elif any(g("wind", "turbulence")):
            turb = Turbulence(tuple(g("wind", "turbulence")), tuple(g("wind", "scale")),
                              g("wind", "speed"), heading)
        eff = Effects(
            rotor_drag=tuple(g("airframe", "rotor_drag")),
            parasitic_drag=tuple(g("airframe", "parasitic_drag")),
            linear_drag=g("airframe", "linear_drag"), ground_effect=g("airframe", "ground_effect"),
            rotor_radius=g("airframe", "rotor_radius"), gear_height=g("airframe", "gear_height"),
            kf_scale=kf, km_scale=km, tau_scale=tau, speed_noise=g("motors", "speed_noise"),
            battery_sag=g("motors", "battery_sag"), com=com, wind=steady, turbulence=turb,
            downwash=g("airframe", "downwash"))
        true = model
        if dm or dj:
            true = model.with_(m=model.m * (1 + dm), J1=model.J1 * (1 + dj),
                               J2=model.J2 * (1 + dj), J3=model.J3 * (1 + dj))
        return eff, true

    def vehicle(self, seed: int, sysid: int, **kw) -> dict:
        """The :class:`sitl.commander.vehicle.VehicleConfig` keywords of vehicle ``sysid``
        in this world: ``kw`` with its drawn :class:`Effects` and true airframe (drawn
        about ``true_params`` when one is given, e.g. a deliberate mass error), the
        profile's parameters and IMU settings under the caller's (``params``, ``imu``)."""
        model = kw.get("model") or QuadParams()
        eff, true = self.draw(seed, sysid, kw.get("true_params") or model)
        return {**kw, "sysid": sysid, "effects": eff, "true_params": None if true == model
                else true, "params": {**self.params, **kw.get("params", {})},
                "imu": {**self.imu(), **kw.get("imu", {})}}

    def mocap(self) -> dict:
        """The :class:`sitl.world.MocapConfig` keywords of this world."""
        from sitl.sensors import MocapImperfections

        kw = {k: self.get("mocap", k) for k in SCHEMA["mocap"]}
        imp = {f: kw.pop(f) for f in MocapImperfections.__dataclass_fields__}
        imp["jump_frames"] = int(imp["jump_frames"])
        return {**kw, "imperfections": MocapImperfections(**imp)}

    def radio(self) -> dict | None:
        """The :class:`mavform.sim.radio.RadioConfig` keywords of this world's MAVLink
        radio; None when the profile has no ``[radio]`` (a perfect link)."""
        if "radio" not in self.values:
            return None
        d = {k: self.get("radio", k) for k in SCHEMA["radio"]}
        d["buffer"] = int(d["buffer"])
        return d

    def imu(self) -> dict:
        """Keyword overrides for :class:`sitl.sensors.Imu`."""
        return {k: tuple(self.get("imu", k)) for k in SCHEMA["imu"] if any(self.get("imu", k))}


def _value(where: str, kind: str, v):
    def num(x, signed=False):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ProfileError(f"{where}: expected a finite number, got {x!r}")
        if not signed and x < 0:
            raise ProfileError(f"{where}: must be >= 0, got {x!r}")
        return float(x)

    if kind == "baud":
        try:
            return parse_baud(v, where)
        except ValueError as exc:
            raise ProfileError(str(exc)) from None
    if kind == "b":
        if not isinstance(v, bool):
            raise ProfileError(f"{where}: expected true or false, got {v!r}")
        return v
    if kind in ("f", "w"):
        return num(v, kind == "w")
    n = int(kind[1])
    if not isinstance(v, list) or len(v) != n:
        raise ProfileError(f"{where}: expected a list of {n} numbers, got {v!r}")
    return tuple(num(x, kind[0] == "w") for x in v)


def parse_profile(data: dict, source: str = "<profile>") -> Profile:
    """A :class:`Profile` from a TOML table; unknown sections or keys, wrong types
    and out-of-range values are refused with one line naming ``source`` and the key."""
    p = Profile(name=str(data.get("name", Path(source).stem)),
                description=str(data.get("description", "")))
    for sec, table in data.items():
        if sec in ("name", "description"):
            continue
        if not isinstance(table, dict):
            raise ProfileError(f"{source}: [{sec}] must be a table")
        if sec in ("params", "station"):
            getattr(p, sec).update(table)
            continue
        if sec not in SCHEMA:
            raise ProfileError(f"{source}: unknown section [{sec}] (known: "
                               f"{', '.join([*SCHEMA, 'params', 'station'])})")
        for key, v in table.items():
            if key not in SCHEMA[sec]:
                raise ProfileError(f"{source}: unknown key {sec}.{key} (known: "
                                   f"{', '.join(SCHEMA[sec])})")
            p.values.setdefault(sec, {})[key] = _value(f"{source}: {sec}.{key}",
                                                       SCHEMA[sec][key][1], v)
    if p.get("mocap", "dropout") >= 1.0:
        raise ProfileError(f"{source}: mocap.dropout must be < 1")
    if p.get("radio", "loss") >= 1.0:
        raise ProfileError(f"{source}: radio.loss must be < 1")
    if p.get("radio", "buffer") < 280:
        raise ProfileError(f"{source}: radio.buffer must be >= 280 bytes (one MAVLink 2 frame)")
    if min(p.get("mocap", k) for k in ("rate_hz", "bias_tau", "occlusion_mean")) <= 0 or \
            p.get("wind", "speed") <= 0 or min(p.get("wind", "scale")) <= 0 or \
            p.get("airframe", "rotor_radius") <= 0:
        raise ProfileError(f"{source}: mocap.rate_hz, mocap.bias_tau, mocap.occlusion_mean, "
                           "wind.speed, wind.scale and airframe.rotor_radius must be > 0")
    if p.get("mocap", "jump_frames") != int(p.get("mocap", "jump_frames")):
        raise ProfileError(f"{source}: mocap.jump_frames must be a whole number")
    return p


def load_profile(name_or_path: str | Path | Profile | None) -> Profile:
    """A profile by name (``ideal``, ``lab``, ``paper``, ``outdoor``: the files in
    :data:`PROFILE_DIR`) or from a TOML file; None is ``ideal``."""
    if isinstance(name_or_path, Profile):
        return name_or_path
    if name_or_path is None:
        return Profile()
    text = str(name_or_path)
    path = Path(text)
    if not path.suffix and not path.exists():
        path = PROFILE_DIR / f"{text}.toml"
        if not path.exists():
            known = sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))
            raise ProfileError(f"no profile {text!r} (known: {', '.join(known) or 'none'}; "
                               "or give a .toml file)")
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not TOML ({exc})") from None
    return parse_profile(data, str(path))
