"""MAVSDK (the pip package, through mavsdk.asyncio) flies `mavform sitl` as it flies PX4 SITL."""

import asyncio
import math

import pytest

from mavform.testing.sitl import sitl

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    OffboardAsync,
    OffboardError,
    PositionNedYaw,
    VelocityNedYaw,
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


@pytest.mark.timeout(180)
async def test_mavsdk_goto_location_then_return_climbs_and_lands_home():
    """``goto_location`` (DO_REPOSITION): Hold at the new point; ``return_to_launch``:
    PX4's Return climbs to RTL_RETURN_ALT above home first, flies home and lands."""
    with sitl(1, speed=SPEED, extra=["--param", "RTL_RETURN_ALT=3", "--param",
                                     "RTL_DESCEND_ALT=3"]) as s:
        sdk, system = await connect(s["api"])
        try:
            action, tel = ActionAsync(system), TelemetryAsync(system)
            await first(tel.subscribe_health_all_ok(), lambda ok: ok, 20)
            home = await first(tel.subscribe_home())
            await action.set_takeoff_altitude(1.5)
            await action.arm()
            await action.takeoff()
            p0 = await position(tel)
            await wait_at(tel, (p0.north_m, p0.east_m, -1.5), timeout=20)
            assert await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            # 3 m north, 2 m east of home, 2 m above it.
            lat = home.latitude_deg + 3.0 / 111195.0
            lon = home.longitude_deg + 2.0 / (111195.0 * math.cos(math.radians(home.latitude_deg)))
            await action.goto_location(lat, lon, home.absolute_altitude_m + 2.0, 90.0)
            target = (p0.north_m + 3.0, p0.east_m + 2.0, -2.0)
            await wait_at(tel, target, tol=0.15, timeout=30)
            assert await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            att = await first(tel.subscribe_attitude_euler())
            assert abs(att.yaw_deg - 90.0) < 10.0
            # Return: up to 3 m above home first, then home, then down and disarmed.
            await action.return_to_launch()
            top = await first(tel.subscribe_position_velocity_ned(),
                              lambda pv: pv.position.down_m < -2.9, 20)
            assert math.dist((top.position.north_m, top.position.east_m), target[:2]) < 0.3
            await wait_at(tel, (p0.north_m, p0.east_m, -3.0), tol=0.2, timeout=30)
            assert await first(tel.subscribe_armed(), lambda a: not a, 40) is False
            p = await position(tel)
            assert math.dist((p.north_m, p.east_m), (p0.north_m, p0.east_m)) < 0.2
        finally:
            sdk.destroy()


@pytest.mark.timeout(120)
async def test_mavsdk_on_a_mocap_only_vehicle_needs_the_origin_to_arm_in_hold():
    """External vision only (no origin): MAVSDK's arm() in Hold is refused, as on a
    MOCAP-only PX4; after ``set_gps_global_origin`` Hold is armable and MAVSDK's
    health reports a home; no GPS is reported (``is_global_position_ok`` stays False)."""
    from mavsdk.asyncio.plugins.action import ActionError
    from mavsdk.asyncio.plugins.mocap import (
        AngleBody,
        Covariance,
        MocapAsync,
        PositionBody,
        VisionPositionEstimate,
    )

    with sitl(1, speed=1.0, vision="external") as s:
        sdk, system = await connect(s["api"])
        try:
            action, tel, mocap = ActionAsync(system), TelemetryAsync(system), MocapAsync(system)
            stop = asyncio.Event()

            async def forward():
                while not stop.is_set():
                    await mocap.set_vision_position_estimate(VisionPositionEstimate(
                        0, PositionBody(0.5, -1.0, 0.0), AngleBody(0.0, 0.0, 0.0),
                        Covariance([math.nan]), 0))
                    await asyncio.sleep(0.02)

            task = asyncio.ensure_future(forward())
            try:
                await first(tel.subscribe_health(), lambda h: h.is_local_position_ok, 20)
                assert await first(tel.subscribe_flight_mode()) == FlightMode.HOLD
                with pytest.raises(ActionError):
                    await action.arm()
                await action.set_gps_global_origin(47.397742, 8.545594, 488.0)
                h = await first(tel.subscribe_health(), lambda h: h.is_armable, 10)
                assert not h.is_global_position_ok           # vision, not a GPS
                await action.arm()
                assert await first(tel.subscribe_armed(), lambda a: a)
                await action.disarm()
            finally:
                stop.set()
                await task
        finally:
            sdk.destroy()


@pytest.mark.timeout(180)
async def test_mavsdk_mission_upload_download_fly_and_return():
    """The mission protocol as PX4 speaks it: MAVSDK uploads three waypoints, downloads
    them back, flies them in AUTO.MISSION (each reached within its acceptance radius,
    MISSION_ITEM_REACHED for each, ``is_mission_finished``), then returns and lands."""
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan

    with sitl(1, speed=SPEED, extra=["--param", "RTL_RETURN_ALT=2", "--param",
                                     "RTL_DESCEND_ALT=2"]) as s:
        sdk, system = await connect(s["api"])
        try:
            action, tel, mission = ActionAsync(system), TelemetryAsync(system), \
                MissionAsync(system)
            await first(tel.subscribe_health_all_ok(), lambda ok: ok, 20)
            home = await first(tel.subscribe_home())
            k = 1.0 / 111195.0
            klon = k / math.cos(math.radians(home.latitude_deg))
            legs = ((2.0, 0.0), (2.0, 2.0), (0.0, 2.0))
            items = [MissionItem(home.latitude_deg + n * k, home.longitude_deg + e * klon, 1.5,
                                 1.0, False, math.nan, math.nan, MissionItem.CameraAction.NONE,
                                 0.5, math.nan, 0.15, math.nan, math.nan,
                                 MissionItem.VehicleAction.NONE) for n, e in legs]
            await mission.upload_mission(MissionPlan(items))
            back = await mission.download_mission()
            assert len(back.mission_items) == 3
            for a, b in zip(back.mission_items, items):
                assert abs(a.latitude_deg - b.latitude_deg) < 1e-6
                assert abs(a.relative_altitude_m - 1.5) < 0.01
            await action.arm()
            await mission.start_mission()
            assert await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.MISSION)
            # From the ground PX4 climbs first, then flies each corner in turn.
            top = await first(tel.subscribe_position_velocity_ned(),
                              lambda pv: pv.position.down_m < -1.4, 20)
            assert math.dist((top.position.north_m, top.position.east_m), (0.5, -1.0)) < 0.1
            reached = []
            for i, (n, e) in enumerate(legs):                   # every corner visited
                await wait_at(tel, (n + 0.5, e - 1.0, -1.5), tol=0.2, timeout=30)
                prog = await first(mission.subscribe_mission_progress(),
                                   lambda pr: pr.current >= i, 10)
                reached.append(prog.current)
            assert reached == sorted(reached)
            for _ in range(100):
                if await mission.is_mission_finished():
                    break
                await asyncio.sleep(0.1)
            assert await mission.is_mission_finished()
            await action.return_to_launch()
            await first(tel.subscribe_position_velocity_ned(),
                        lambda pv: pv.position.down_m < -1.9, 20)
            assert await first(tel.subscribe_armed(), lambda a: not a, 60) is False
            p = await position(tel)
            assert math.dist((p.north_m, p.east_m), (0.5, -1.0)) < 0.2
        finally:
            sdk.destroy()
