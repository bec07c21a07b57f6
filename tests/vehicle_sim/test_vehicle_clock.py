"""Each simulated vehicle's own clock: boot instants and drift, the same in its stamps and in TIMESYNC."""
import pytest

from protocol.codec import mavlink
from tests.simrig import SimRig
from vehicle_sim.host import HostConfig


def test_clocks_are_zero_by_default_and_drawn_per_vehicle_index_otherwise():
    assert HostConfig(count=3).vehicle_clock(2) == (0.0, 0.0)
    config = HostConfig(count=4, clock_spread_s=30.0, clock_drift_ppm=50.0, clock_seed=9)
    clocks = [config.vehicle_clock(k) for k in range(4)]
    assert len(set(clocks)) == 4
    assert all(0.0 <= booted <= 30.0 and abs(ppm) <= 50.0 for booted, ppm in clocks)
    # The same vehicle gets the same clock whichever host runs it.
    other = HostConfig(count=2, first_index=2, clock_spread_s=30.0, clock_drift_ppm=50.0, clock_seed=9)
    assert other.vehicle_clock(3) == clocks[3]
    with pytest.raises(ValueError, match="clock_drift_ppm"):
        HostConfig(count=1, clock_drift_ppm=-1.0)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_timesync_answers_with_the_clock_that_stamps_telemetry(autopilot):
    rig = SimRig(count=2, autopilot=autopilot, clock_spread_s=20.0, clock_drift_ppm=100.0, clock_seed=3)
    rig.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                  mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000, 0, 0, 0, 0, 0))
    rig.run(5.0)
    booted, ppm = rig.host.config.vehicle_clock(0)
    ap = rig.autopilot()
    now = rig.now()
    assert ap.since_boot_s(now) == pytest.approx((now + booted) * (1 + ppm * 1e-6), abs=1e-9)
    rig.send(mavlink.MAVLink_timesync_message(0, 123456789))
    rig.run(0.05)
    answer = [m for _, m in rig.received[(1, "TIMESYNC")] if m.tc1 != 0][-1]
    assert answer.ts1 == 123456789
    if autopilot == "px4":
        stamp_s = rig.msg("LOCAL_POSITION_NED").time_boot_ms * 1e-3
    else:  # ArduCopter streams nothing unasked, but sends its own TIMESYNC requests, stamped by its clock
        stamp_s = [m for _, m in rig.received[(1, "TIMESYNC")] if m.tc1 == 0][-1].ts1 * 1e-9
        assert stamp_s > booted
    # One clock for all: the answer and the newest stamp differ by less than the time between them.
    assert 0.0 <= answer.tc1 * 1e-9 - stamp_s < (10.5 if autopilot == "ardupilot" else 0.05)
    assert answer.tc1 * 1e-9 > booted  # since boot, not since the simulation started
