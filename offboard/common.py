"""What every offboard/ script shares: connect, wait until ready, take off, land, abort.

The scripts are MAVSDK examples in spirit (asyncio, ``mavsdk.asyncio``, one task
each) and run against a real PX4 or ``mavform sitl``. This module keeps their
safety path in one place:

* :func:`main_wrapper` runs a script's ``async main(args)``; Ctrl-C (SIGINT) or
  SIGTERM cancels it, an exception ends it, and either way the script's own
  ``abort`` coroutine runs (land and wait for the touchdown), then the process
  exits 130 (interrupted), 1 (error, one line on stderr) or 0. A second Ctrl-C
  during the landing gives up at once and leaves the vehicle to its failsafes.
* :func:`connect` returns a connected autopilot or raises a one-line error. With
  ``--signing-key FILE`` (:func:`add_signing_argument`) MAVSDK talks through a
  MAVLink 2 signing relay (:mod:`mavform.signproxy`) in a thread of this process:
  MAVSDK itself cannot sign.
* :func:`wait_ready` waits for a local position: what a MOCAP-only PX4 can give
  (it has no global position; MAVSDK's ``health_all_ok`` would wait forever).
* :func:`arm_and_takeoff` arms the way such a PX4 allows: a setpoint, OFFBOARD,
  arm, then a climb in OFFBOARD (never AUTO.TAKEOFF, never arming in Hold).
* :func:`script_parser`, :func:`add_link_arguments`, :func:`open_vehicle`,
  :func:`land_and_release` and :func:`abort_vehicle` are the one-vehicle scripts'
  shared frame: the parser with ``--connect``, then ``--timeout`` and
  ``--signing-key``, connect + plugins + readiness, the landing at the end, the abort.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import sys
import time
from pathlib import Path

# Run from a checkout without installing: make `mavform` importable.
_ROOT = Path(__file__).resolve().parent.parent
if str(_ROOT) not in sys.path and (_ROOT / "mavform").is_dir():
    sys.path.insert(0, str(_ROOT))

DEFAULT_URL = "udpin://0.0.0.0:14540"


class ScriptError(Exception):
    """A one-line reason to stop (and land)."""


def say(name: str, text: str) -> None:
    print(f"{name}: {text}", file=sys.stderr, flush=True)


#: Signing relays started by :func:`connect`, by vehicle URL (see :func:`release_link`).
RELAYS: dict = {}


def add_link_arguments(p) -> None:
    """What :func:`open_vehicle` (and :func:`connect`) read besides ``--connect``:
    ``--timeout S`` and ``--signing-key FILE``."""
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="connection timeout (s); readiness waits 3x this")
    add_signing_argument(p)


def add_setpoint_rate(p) -> None:
    """``--rate HZ``, the offboard setpoint stream; :func:`check_setpoint_rate` checks it."""
    p.add_argument("--rate", type=float, default=20.0, metavar="HZ",
                   help="setpoint rate (PX4 needs > 2 Hz; 20-50 Hz is usual)")


def check_setpoint_rate(p, args) -> None:
    if not 2.0 < args.rate <= 100.0:
        p.error(f"--rate must be in (2, 100] Hz, got {args.rate}")


def add_sim_speed(p, effect: str) -> None:
    """``--sim-speed F`` for :class:`PlanClock`; ``effect`` says what it speeds up."""
    p.add_argument("--sim-speed", type=float, default=1.0, metavar="F",
                   help=f"the simulator's --speed ({effect})")


def add_signing_argument(p) -> None:
    """The ``--signing-key FILE`` flag every script has."""
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing with this 32-byte key (the vehicle's): MAVSDK cannot "
                        "sign, so an in-process relay (mavform.signproxy) verifies the vehicle's "
                        "frames and signs MAVSDK's; MAVSDK talks to it on 127.0.0.1")


def start_relay(url: str, key_file: str, name: str):
    """A started :class:`mavform.signproxy.SigningRelay` for the vehicle on ``url``."""
    from mavform.link import load_signing_key
    from mavform.signproxy import SigningRelay

    try:
        key = load_signing_key(key_file)
        relay = SigningRelay(url, key, log=lambda text: say(name, f"signing relay: {text}"))
    except ValueError as exc:
        raise ScriptError(f"--signing-key: {exc}") from None
    RELAYS[url] = relay
    return relay


def release_link(url: str) -> None:
    """Stop the signing relay of ``url`` (if any), freeing the vehicle's port."""
    relay = RELAYS.pop(url, None)
    if relay is not None:
        relay.close()


async def connect(url: str, timeout: float = 10.0, name: str = "offboard",
                  signing_key: str | None = None):
    """``(Mavsdk, System)`` for the first autopilot on ``url`` (MAVSDK URL form).

    With ``signing_key`` (a key file), MAVSDK talks to a signing relay on 127.0.0.1,
    which runs in a thread of this process and talks signed to the vehicle on ``url``.
    """
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    relay = start_relay(url, signing_key, name) if signing_key else None
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await sdk.add_any_connection(relay.client_url if relay else url)
    except Exception as exc:
        sdk.destroy()
        release_link(url)
        raise ScriptError(f"cannot open {url}: {exc}") from None
    if relay is not None:
        relay.start()
    system = await sdk.first_autopilot(timeout_s=timeout)
    if system is None:
        sdk.destroy()
        why = relay.summary() if relay is not None else ""
        release_link(url)
        raise ScriptError(f"no autopilot on {url} within {timeout:g} s" +
                          (f" ({why})" if why else ""))
    say(name, f"connected to an autopilot on {url}" +
        (" (MAVLink signing through the in-process relay)" if relay else ""))
    return sdk, system


async def first(gen, pred=lambda v: True, timeout: float = 10.0, what: str = "telemetry"):
    """The first value of an async generator for which ``pred`` holds."""
    async def _f():
        async for v in gen:
            if pred(v):
                return v
    try:
        return await asyncio.wait_for(_f(), timeout)
    except TimeoutError:
        raise ScriptError(f"timed out after {timeout:g} s waiting for {what}") from None


async def position_velocity(tel, timeout: float = 5.0):
    """((n, e, d) m, (vn, ve, vd) m/s) from LOCAL_POSITION_NED."""
    pv = await first(tel.subscribe_position_velocity_ned(), timeout=timeout,
                     what="local position")
    p, v = pv.position, pv.velocity
    return (p.north_m, p.east_m, p.down_m), (v.north_m_s, v.east_m_s, v.down_m_s)


async def wait_ready(tel, timeout: float = 30.0, name: str = "offboard") -> None:
    """Local position valid (no global position needed). Not MAVSDK's ``is_armable``:
    PX4's prearm bit is about the *current* mode, and in Hold a MOCAP-only PX4 without
    an origin is not armable though OFFBOARD is; arming is judged by its ACK."""
    await first(tel.subscribe_health(), lambda h: h.is_local_position_ok,
                timeout, "a local position (is MOCAP/vision reaching the vehicle?)")
    say(name, "vehicle ready (local position ok)")


async def act(coro, what: str):
    """Await a MAVSDK action; a failure becomes a one-line :class:`ScriptError`.

    A timeout without ``--signing-key`` says that the vehicle may require signing
    (a PX4 with a key drops unsigned commands and parameter writes without a reply).
    """
    from mavsdk.asyncio.plugins.action import ActionError
    from mavsdk.asyncio.plugins.offboard import OffboardError

    try:
        return await coro
    except (ActionError, OffboardError) as exc:
        result = getattr(exc.result, "name", str(exc.result))
        hint = ""
        if result in ("TIMEOUT", "PARAMETER_ERROR") and not RELAYS:
            hint = (": no reply from the vehicle (if it requires MAVLink 2 signing, "
                    "give --signing-key FILE)")
        raise ScriptError(f"{what} failed: {result}{hint}") from None


async def arm_and_takeoff(offboard, action, tel, altitude: float, timeout: float = 30.0,
                          name: str = "offboard", climb_speed: float = 0.5) -> tuple:
    """Arm and climb ``altitude`` m above where the vehicle stands, in OFFBOARD; returns
    the ground position (n, e, d). The vehicle is left in OFFBOARD, holding there.

    The PX4 way for a MOCAP-only vehicle (what the ground stations do): a setpoint
    first, OFFBOARD (accepted while disarmed), then arm, judged by the ACK. Not
    AUTO.TAKEOFF, and not arming in Hold: Hold needs a global position, which a PX4
    on vision alone has only once someone sent it an origin. The climb is a ramp at
    ``climb_speed`` m/s (PX4 would fly a setpoint step at MPC_Z_VEL_MAX_UP, 3 m/s).
    """
    from mavsdk.asyncio.plugins.offboard import PositionNedYaw

    ground, _ = await position_velocity(tel)
    att = await first(tel.subscribe_attitude_euler(), what="attitude")
    yaw = att.yaw_deg
    n, e, d = ground
    await offboard.set_position_ned(PositionNedYaw(n, e, d, yaw))
    await act(offboard.start(), "switching to OFFBOARD")
    await act(action.arm(), "arming")
    say(name, f"armed in OFFBOARD; climbing to {altitude:.2f} m")
    target = d - altitude
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    z = d
    while z > target:
        z = max(target, d - climb_speed * (loop.time() - t0))
        await offboard.set_position_ned(PositionNedYaw(n, e, z, yaw))
        await asyncio.sleep(0.05)
    await first(tel.subscribe_position_velocity_ned(),
                lambda pv: abs(pv.position.down_m - target) < 0.1 and
                abs(pv.velocity.down_m_s) < 0.2, timeout, "the takeoff height")
    return ground


async def land_and_wait(action, tel, timeout: float = 60.0, name: str = "offboard") -> None:
    """Land and wait for the touchdown and the disarm."""
    from mavsdk.asyncio.plugins.telemetry import LandedState

    await action.land()
    say(name, "landing")
    await first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, timeout,
                "the touchdown")
    await first(tel.subscribe_armed(), lambda a: not a, timeout, "the disarm")
    say(name, "landed and disarmed")


async def in_air(tel) -> bool:
    try:
        return await first(tel.subscribe_in_air(), timeout=2.0, what="in-air state")
    except ScriptError:
        return True  # unknown: assume the worst


async def abort_land(system, name: str, why: str) -> None:
    """The abort path: land (straight from OFFBOARD: a MOCAP-only PX4 without an origin
    refuses Hold) and wait, if in the air."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    action, tel = ActionAsync(system), TelemetryAsync(system)
    say(name, f"aborting ({why})")
    if not await in_air(tel):
        try:
            await action.disarm()
        except Exception:
            pass
        return
    await land_and_wait(action, tel, name=name)


def script_parser(doc: str, connect_help: str | None = "MAVSDK connection URL"):
    """A script's parser: the first paragraph of its docstring ``doc`` as the description,
    defaults in the help and, unless ``connect_help`` is None, ``--connect URL``."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    if connect_help is not None:
        p.add_argument("--connect", default=DEFAULT_URL, metavar="URL", help=connect_help)
    return p


async def open_vehicle(args, name: str, state: dict) -> tuple:
    """Connect to ``args.connect`` (``args.timeout``, ``args.signing_key``), remember the
    link in ``state`` (``sdk``, ``system``: what :func:`abort_vehicle` lands), and wait
    up to 3 x ``args.timeout`` for a local position. Returns ``(sdk, system, action,
    telemetry, offboard)``; keep the Offboard plugin referenced while flying on it (it
    re-sends the last setpoint at 20 Hz; a collected plugin stops: offboard loss)."""
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    sdk, system = await connect(args.connect, args.timeout, name, args.signing_key)
    state.update(sdk=sdk, system=system)
    action, tel, off = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
    await wait_ready(tel, args.timeout * 3, name)
    return sdk, system, action, tel, off


async def land_and_release(action, tel, name: str, state: dict) -> None:
    """The end of a flight from :func:`open_vehicle`: land, wait for the disarm, let go
    of the link and forget it (nothing left for :func:`abort_vehicle`)."""
    await land_and_wait(action, tel, name=name)
    state["sdk"].destroy()
    state.clear()


async def abort_vehicle(state: dict, name: str, why: str) -> None:
    """The abort of a script that connected with :func:`open_vehicle`: land the vehicle
    in ``state`` (if any, and if in the air) and let go of the link."""
    system = state.get("system")
    if system is not None:
        await abort_land(system, name, why)
        state["sdk"].destroy()


def deg(rad: float) -> float:
    return math.degrees(rad)


def main_wrapper(name: str, main, abort, args) -> int:
    """Run ``main(args)``; on Ctrl-C, SIGTERM or an error run ``abort(why)``; exit code."""

    async def runner() -> int:
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()
        try:
            loop.add_signal_handler(signal.SIGTERM, task.cancel)
        except (NotImplementedError, RuntimeError):
            pass
        why, code = None, 0
        try:
            await main(args)
        except asyncio.CancelledError:
            why, code = "interrupted", 130
            if hasattr(task, "uncancel"):
                task.uncancel()   # the landing below must be able to wait
        except ScriptError as exc:
            why, code = str(exc), 1
        except Exception as exc:
            why, code = f"{type(exc).__name__}: {exc}", 1
        if why is not None:
            if code == 1:
                say(name, f"error: {why}")
            try:
                await abort(why)
            except asyncio.CancelledError:
                say(name, "second interrupt: giving up, the vehicle's failsafes take over")
            except Exception as exc:
                say(name, f"abort failed: {type(exc).__name__}: {exc}")
        return code

    try:
        return asyncio.run(runner())
    except KeyboardInterrupt:
        return 130


class PlanClock:
    """Plan time for a sped-up simulator: ``speed`` plan seconds per wall second."""

    def __init__(self, speed: float = 1.0):
        if not (math.isfinite(speed) and speed > 0):
            raise ScriptError(f"--sim-speed must be > 0, got {speed}")
        self.speed = float(speed)
        self.t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self.t0) * self.speed

    async def sleep(self, plan_s: float) -> None:
        await asyncio.sleep(plan_s / self.speed)


def vec3(text: str) -> tuple[float, float, float]:
    """argparse type: X,Y,Z."""
    try:
        v = tuple(float(c) for c in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z, got {text!r}") from None
    if len(v) != 3 or not all(math.isfinite(c) for c in v):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z, got {text!r}")
    return v
