"""MAVSDK (the C++ MAVLink stack, Python binding ≥ 4) as ground station against mavguide-sim.

MAVSDK discovers the simulator as an autopilot, reads telemetry and health, requests
AUTOPILOT_VERSION (Info) and HOME_POSITION, arms, and runs an offboard velocity-body session
(its own 20 Hz setpoint re-sending keeps PX4's offboard signal alive).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import pytest

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.info import InfoAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402


async def until(get: Callable[[], Awaitable[Any]], pred: Callable[[Any], bool], timeout_s: float) -> Any:
    """Poll ``get()`` until ``pred`` holds; fails the test after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < end:
        value = await get()
        if pred(value):
            return value
        await asyncio.sleep(0.05)
    raise AssertionError(f"condition not met within {timeout_s} s; last value {value!r}")


@contextlib.asynccontextmanager
async def connect(port: int) -> AsyncIterator[Any]:
    """A MAVSDK ground station listening on ``port``; yields the first autopilot it finds."""
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        yield system


def test_mavsdk_px4_discovery_telemetry_arm_offboard(sim_factory):
    sim = sim_factory(autopilot="px4", system_id=1)
    port = sim.target[1]  # the simulator streams here; MAVSDK listens on it (udpin)

    async def flight() -> None:
        async with connect(port) as system:
            assert await system.autopilot_type() == Autopilot.PX4
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            info = InfoAsync(system)
            # AUTOPILOT_VERSION answered (MAVSDK requests it with MAV_CMD_REQUEST_MESSAGE)
            ver = await until(info.get_version, lambda v: v.flight_sw_major > 0, 5.0)
            assert (ver.flight_sw_major, ver.flight_sw_minor) == (1, 15)
            # every health flag MAVSDK derives from SYS_STATUS and HOME_POSITION comes up
            flags = ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok",
                     "is_magnetometer_calibration_ok", "is_local_position_ok", "is_global_position_ok",
                     "is_home_position_ok", "is_armable")
            await until(tel.health, lambda h: all(getattr(h, f) for f in flags), 5.0)
            assert await tel.flight_mode() == FlightMode.HOLD
            assert await tel.armed() is False
            assert await tel.landed_state() == LandedState.ON_GROUND
            att = await tel.attitude_euler()
            assert att.yaw_deg == pytest.approx(90.0, abs=0.5)  # ψ_ENU = 0: facing east
            pv = await tel.position_velocity_ned()
            # the EKF origin is not the start point: sim.origin_offset_m, sim.ground_z_m (defaults)
            pos = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
            assert pos == pytest.approx((4.0, -3.0, 0.6), abs=0.1)

            await act.arm()
            await until(tel.armed, bool, 2.0)
            await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, -1.0, 0.0))  # climb
            await off.start()
            await until(tel.flight_mode, lambda f: f == FlightMode.OFFBOARD, 2.0)
            # to 3.1 m above the ground (z 0.6): PX4's velocity integral later takes back what the
            # truth's 1.6 vertical gain climbed beyond the setpoint's integral (~0.5 m here), so the
            # hold below still has 2 m under it (spool-up 1 s + the takeoff ramp + 2.5 m: ~5 s)
            await until(tel.position_velocity_ned, lambda p: p.position.down_m < -2.5, 7.0)
            await until(tel.landed_state, lambda s: s == LandedState.IN_AIR, 2.0)

            start = (await tel.position_velocity_ned()).position
            await off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))  # forward = east
            await asyncio.sleep(2.0)
            end = (await tel.position_velocity_ned()).position
            assert end.east_m - start.east_m > 1.5
            assert abs(end.north_m - start.north_m) < 0.2

            yaw0 = (await tel.attitude_euler()).yaw_deg
            await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 30.0))  # +30 °/s: clockwise
            await asyncio.sleep(1.5)
            yaw1 = (await tel.attitude_euler()).yaw_deg
            assert 15.0 < (yaw1 - yaw0 + 540.0) % 360.0 - 180.0 < 60.0

            await off.stop()
            await until(tel.flight_mode, lambda f: f == FlightMode.HOLD, 2.0)
            pv = await until(
                tel.position_velocity_ned,
                lambda p: math.hypot(p.velocity.north_m_s, p.velocity.east_m_s) < 0.1, 4.0,
            )
            assert pv.position.down_m < -1.5  # holding in the air

    asyncio.run(asyncio.wait_for(flight(), 40.0))


def test_mavsdk_ardupilot_guided_offboard(sim_factory, hover):
    sim = sim_factory(autopilot="ardupilot", config=hover(z_m=2.0, yaw_enu_rad=math.pi / 2))
    port = sim.target[1]

    async def flight() -> None:
        async with connect(port) as system:
            assert await system.autopilot_type() == Autopilot.ARDUPILOT
            tel, off = TelemetryAsync(system), OffboardAsync(system)
            await until(tel.armed, bool, 3.0)  # airborne start: armed, LOITER
            att = await until(tel.attitude_euler, lambda a: a.timestamp_us > 0, 3.0)
            assert att.yaw_deg == pytest.approx(0.0, abs=0.5)  # ψ_ENU = π/2: facing north
            await off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
            await off.start()  # MAVSDK maps Offboard to ArduCopter GUIDED
            await until(tel.flight_mode, lambda f: f == FlightMode.OFFBOARD, 2.0)
            start = (await tel.position_velocity_ned()).position
            await asyncio.sleep(2.0)
            end = (await tel.position_velocity_ned()).position
            assert end.north_m - start.north_m > 1.5  # forward = north
            assert abs(end.east_m - start.east_m) < 0.2
            await off.stop()
            await until(tel.flight_mode, lambda f: f != FlightMode.OFFBOARD, 2.0)

    asyncio.run(asyncio.wait_for(flight(), 40.0))
