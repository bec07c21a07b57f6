"""The streamed telemetry providers against the numpy-per-field versions they replaced: the same
field values and the same bytes on the wire, over a flight (ground, takeoff, offboard, RTL) and at
extreme states (clamped speeds, headings either side of north, NaN setpoint components)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from protocol import modes
from protocol.codec import mavlink, new_mav
from tests.simrig import SimRig
from vehicle_sim.setpoints import MASK_POSITION_VELOCITY, MASK_VELOCITY

HOME_AMSL = 488.0


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, int(round(v_m_s * 100))))


def ref_attitude(ap, now):
    roll, pitch, yaw = ap.fleet.euler_rad[ap.i].tolist()
    p, q, r = ap.fleet.omega_body_rad_s[ap.i].tolist()
    return mavlink.MAVLink_attitude_message(ap.time_boot_ms(now), roll, pitch, yaw, p, q, r)


def ref_local_position_ned(ap, now):
    x, y, z = ap.p_local().tolist()
    vx, vy, vz = ap.fleet.v_ned[ap.i].tolist()
    return mavlink.MAVLink_local_position_ned_message(ap.time_boot_ms(now), x, y, z, vx, vy, vz)


def ref_global_position_int(ap, now):
    x, y, z = ap.p_local().tolist()
    lat, lon, alt = ap.origin.to_geodetic(x, y, z)
    vx, vy, vz = ap.fleet.v_ned[ap.i].tolist()
    hdg = int(round(math.degrees(float(ap.fleet.euler_rad[ap.i, 2])) * 100)) % 36000
    return mavlink.MAVLink_global_position_int_message(
        ap.time_boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        int(round(-z * 1000)), _cm(vx), _cm(vy), _cm(vz), hdg)


def ref_position_target_local_ned(ap, now):
    f, i = ap.fleet, ap.i
    pos, vel, acc = f.sp_pos_ned[i], f.sp_vel_ned[i], f.sp_acc_ned[i]
    mask = 0
    for first_bit, values in ((0, pos), (3, vel), (6, acc)):
        for k in range(3):
            if not math.isfinite(values[k]):
                mask |= 1 << (first_bit + k)
    mask |= 1 << 11
    clean = [0.0 if not math.isfinite(v) else float(v) for v in (*pos, *vel, *acc)]
    return mavlink.MAVLink_position_target_local_ned_message(
        ap.time_boot_ms(now), mavlink.MAV_FRAME_LOCAL_NED, mask, *clean, float(f.sp_yaw_rad[i]), 0.0)


PAIRS = (("attitude", ref_attitude), ("local_position_ned", ref_local_position_ned),
         ("global_position_int", ref_global_position_int),
         ("position_target_local_ned", ref_position_target_local_ned))


def assert_providers_match(ap, now) -> int:
    for name, ref in PAIRS:
        got, want = getattr(ap, name)(now), ref(ap, now)
        for field in want.fieldnames:
            a, b = getattr(got, field), getattr(want, field)
            assert type(a) is type(b) and (a == b or (a != a and b != b)), (name, field, a, b)
        assert got.pack(new_mav(ap.system_id, 1)) == want.pack(new_mav(ap.system_id, 1)), name
    return len(PAIRS)


@pytest.fixture(scope="module")
def flown():
    """A PX4 vehicle (spawned off the origin) checked every few ticks through a whole flight."""
    rig = SimRig(2, spawn_ned=[[0.0, 0.0, 0.0], [12.5, -7.25, -0.5]])
    ap = rig.autopilot(2)
    checks = 0

    def fly(seconds):
        nonlocal checks
        for _ in range(int(seconds / 0.05)):
            rig.run(0.05)
            checks += assert_providers_match(ap, rig.now() + 0.0123)

    fly(0.5)
    assert rig.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME_AMSL + 4,
                       sysid=2).accepted
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, sysid=2).accepted
    fly(6.0)
    for k in range(40):
        rig.setpoint(x=3.0, y=-2.0, z=-4.0, vx=0.5, vy=-0.25, mask=MASK_POSITION_VELOCITY, sysid=2,
                     yaw=-3.0)  # yaw just west of south: heading wraps
        fly(0.05)
    assert rig.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                       modes.PX4_OFFBOARD, 0, sysid=2, settle_s=0.0).accepted
    for k in range(60):
        rig.setpoint(vx=1.0 if k < 30 else -1.0, vz=-0.2, mask=MASK_VELOCITY, sysid=2, yaw=3.0)
        fly(0.05)
    assert ap.nav == "external"
    assert rig.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, sysid=2).accepted
    fly(1.0)
    return rig, ap, checks


def test_providers_match_the_reference_through_a_flight(flown):
    rig, ap, checks = flown
    assert checks > 400
    assert ap.nav in ("rtl", "land")


def test_providers_match_at_extreme_states(flown):
    rig, ap, _ = flown
    f, i, now = ap.fleet, ap.i, rig.now()
    saved = f.state[i].copy(), f.sp_pos_ned[i].copy(), f.sp_vel_ned[i].copy(), f.sp_acc_ned[i].copy()
    try:
        for v_ned, yaw in (((400.0, -400.0, 0.004999), -1e-12), ((-327.675, 327.675, -0.005), math.pi),
                           ((1e-9, -0.0, 0.0), -math.pi), ((0.0, 0.0, 0.0), 2 * math.pi - 1e-9)):
            f.v_ned[i] = v_ned
            f.euler_rad[i, 2] = yaw
            f.p_ned[i] = (-1234.5678, 9876.54321, -321.0)
            f.sp_pos_ned[i] = (np.nan, 1.0, -0.0)
            f.sp_vel_ned[i] = (0.0, np.nan, np.inf)
            f.sp_acc_ned[i] = (-np.inf, 2.5, np.nan)
            assert_providers_match(ap, now)
            if v_ned[0] == 400.0:  # the extremes were really there: clamped speed, local frame
                assert ap.global_position_int(now).vx == 32767
                assert ap.local_position_ned(now).x == -1234.5678 - 12.5
                assert ap.position_target_local_ned(now).type_mask == 0x800 | 0b1_0111_0001  # bits 0, 4, 5, 6, 8 not finite
    finally:
        f.state[i], f.sp_pos_ned[i], f.sp_vel_ned[i], f.sp_acc_ned[i] = saved
