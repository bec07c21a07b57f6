"""MAVSDK (the native binding, `pip install mavsdk` 4.x) flies our vehicle-sim over real UDP the way
its users do: MAVSDK's canonical offboard example, arm, one position setpoint, offboard.start() at
once, fly there, land. PX4 admits OFFBOARD on one fresh setpoint (offboardCheck.cpp), so must we."""
import asyncio
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import free_consecutive_ports

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
except ImportError as e:  # the test extra not installed (pip install -e '.[test]')
    pytest.skip(f"mavsdk (the native MAVSDK binding, 4.x) is not importable: {e}", allow_module_level=True)

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[2]
TARGET_NED = (2.0, 1.0, -3.0)


async def _first(generator, done, timeout_s: float, what: str):
    """The first item of a MAVSDK subscription for which done(item) holds, within timeout_s."""
    async def wait():
        async for item in generator:
            if done(item):
                return item
    try:
        return await asyncio.wait_for(wait(), timeout_s)
    except TimeoutError:
        pytest.fail(f"no {what} within {timeout_s} s")
    finally:
        await generator.aclose()


async def _fly(gcs_port: int) -> dict:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        action, offboard, telemetry = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        await _first(telemetry.subscribe_health(), lambda h: h.is_local_position_ok and h.is_home_position_ok, 15.0,
                     "local and home position")
        # MAVSDK's examples/offboard_position_ned.py: arm, one setpoint, start
        await action.arm()
        await offboard.set_position_ned(PositionNedYaw(*TARGET_NED, 0.0))
        await offboard.start()  # must not fail: one fresh setpoint is all PX4 asks for
        mode = await _first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0, "OFFBOARD")
        at = await _first(telemetry.subscribe_position_velocity_ned(),
                          lambda p: math.dist((p.position.north_m, p.position.east_m, p.position.down_m),
                                              TARGET_NED) < 0.3, 20.0, "arrival at the commanded position")
        await offboard.stop()
        await action.land()
        await _first(telemetry.subscribe_armed(), lambda armed: not armed, 40.0, "disarm after landing")
        return {"mode": mode, "at": (at.position.north_m, at.position.east_m, at.position.down_m)}


def test_mavsdk_offboard_example_flies_our_px4(tmp_path):
    gcs_port = free_consecutive_ports(2, first=45000)
    vehicle = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "1", "--gcs-port", str(gcs_port),
                                "--vehicle-port", str(gcs_port + 1), "--duration", "120", "--quiet"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        flown = asyncio.run(asyncio.wait_for(_fly(gcs_port), 90.0))
    finally:
        vehicle.terminate()
        _, err = vehicle.communicate(timeout=10)
    assert vehicle.returncode == 0, err
    assert flown["mode"] == FlightMode.OFFBOARD
    assert math.dist(flown["at"], TARGET_NED) < 0.3
