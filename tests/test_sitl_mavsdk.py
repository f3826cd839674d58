"""MAVSDK (the pip package, through mavsdk.asyncio) flies `mavform sitl` as it flies PX4 SITL."""

import asyncio
import math

import pytest

from sitlproc import sitl

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    OffboardAsync, OffboardError, PositionNedYaw, VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

SPEED = 4.0


async def connect(port):
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    sdk = Mavsdk(cfg)
    await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await sdk.first_autopilot(timeout_s=10.0)
    assert system is not None, "no autopilot discovered"
    return sdk, system


async def first(gen, pred=lambda v: True, timeout=10.0):
    async def _f():
        async for v in gen:
            if pred(v):
                return v
    return await asyncio.wait_for(_f(), timeout)


async def position(tel):
    return (await first(tel.subscribe_position_velocity_ned())).position


async def wait_at(tel, target, tol=0.3, timeout=20.0):
    def near(pv):
        p = pv.position
        return math.dist((p.north_m, p.east_m, p.down_m), target) < tol
    return await first(tel.subscribe_position_velocity_ned(), near, timeout)


@pytest.mark.timeout(180)
async def test_mavsdk_full_flight():
    with sitl(1, speed=SPEED) as s:
        sdk, system = await connect(s["api"])
        try:
            action, tel, off = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
            health = await first(tel.subscribe_health(),
                                 lambda h: h.is_global_position_ok and h.is_home_position_ok, 20)
            assert health.is_local_position_ok and health.is_armable
            assert await first(tel.subscribe_health_all_ok(), lambda ok: ok, 20)
            home0 = await first(tel.subscribe_home())
            # Offboard refused before any setpoint: MAVSDK says so itself.
            with pytest.raises(OffboardError):
                await off.start()
            await action.arm()
            assert await first(tel.subscribe_armed(), lambda a: a)
            await action.set_takeoff_altitude(1.5)
            assert abs(await action.get_takeoff_altitude() - 1.5) < 1e-6
            await action.takeoff()
            p0 = await position(tel)
            await wait_at(tel, (p0.north_m, p0.east_m, -1.5), timeout=20)
            p = await position(tel)
            await off.set_position_ned(PositionNedYaw(p.north_m, p.east_m, p.down_m, 0.0))
            await off.start()
            assert await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
            # A 5 m move with a 180 deg turn.
            target = (p.north_m + 5.0, p.east_m, -2.0)
            await off.set_position_ned(PositionNedYaw(*target, 180.0))
            await wait_at(tel, target, tol=0.3, timeout=30)
            await asyncio.sleep(4.0 / SPEED)
            att = await first(tel.subscribe_attitude_euler())
            assert abs(abs(att.yaw_deg) - 180.0) < 10.0
            await wait_at(tel, target, tol=0.3, timeout=5)
            # Land with a 1 m/s down velocity setpoint; the vehicle detects it and disarms.
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 1.0, 180.0))
            assert await first(tel.subscribe_landed_state(),
                               lambda ls: ls == LandedState.ON_GROUND, 30)
            assert await first(tel.subscribe_armed(), lambda a: not a, 30) is False
            home = await first(tel.subscribe_home())
            moved = math.dist((home.latitude_deg * 111e3, home.longitude_deg * 75e3),
                              (home0.latitude_deg * 111e3, home0.longitude_deg * 75e3))
            assert moved < 2.0
        finally:
            sdk.destroy()
