"""A third-party-style client: fly one simulated vehicle with plain pymavlink.mavutil.

Run as its own process (mavutil keeps process-wide dialect state and reads MAVLINK20 from the
environment): `python tests/mavutil_client.py --port GCS_PORT --profile px4|ardupilot`. Prints one
JSON object per step on stdout; exits non-zero on the first failure.
"""
import argparse
import json
import math
import os
import sys
import time

os.environ["MAVLINK20"] = "1"  # our vehicles speak MAVLink 2 only
from pymavlink import mavutil  # noqa: E402

STEP_TIMEOUT_S = 25.0


def report(step, **fields):
    print(json.dumps({"step": step, **fields}), flush=True)


class Client:
    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190, dialect="ardupilotmega")
        self.mav = self.conn.mav
        self.last_hb_sent = 0.0
        self.latest = {}
        self.counts = {}

    def pump(self, timeout_s: float = 0.05):
        """Receive for up to timeout_s, keeping a 1 Hz GCS heartbeat going."""
        now = time.monotonic()
        if now - self.last_hb_sent >= 1.0:
            self.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self.last_hb_sent = now
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is not None and msg.get_type() != "BAD_DATA":
            self.latest[msg.get_type()] = msg
            self.counts[msg.get_type()] = self.counts.get(msg.get_type(), 0) + 1
        return msg

    def wait(self, predicate, what: str, timeout_s: float = STEP_TIMEOUT_S):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.pump()
            if msg is not None and predicate(msg):
                return msg
        raise SystemExit(f"timed out waiting for {what}")

    def command(self, command: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(5):
            self.mav.command_long_send(self.conn.target_system, 1, command, attempt, *p)
            try:
                ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                                f"ACK of {command}", 1.0)
                return ack.result
            except SystemExit:
                continue
        raise SystemExit(f"no ACK for command {command}")

    def setpoint(self, x, y, z):
        self.mav.set_position_target_local_ned_send(0, self.conn.target_system, 1,
                                                    mavutil.mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, x, y, z,
                                                    0, 0, 0, 0, 0, 0, 0, 0)

    def stream_until(self, x, y, z, predicate, what, timeout_s=STEP_TIMEOUT_S):
        deadline = time.monotonic() + timeout_s
        next_sp = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_sp:
                self.setpoint(x, y, z)
                next_sp = time.monotonic() + 0.05
            self.pump(0.01)
            if predicate():
                return
        raise SystemExit(f"timed out: {what}")

    def position(self):
        lp = self.latest.get("LOCAL_POSITION_NED")
        return (lp.x, lp.y, lp.z) if lp else (math.nan,) * 3

    def armed(self):
        hb = self.latest.get("HEARTBEAT")
        return bool(hb and hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--profile", choices=("px4", "ardupilot"), required=True)
    args = ap.parse_args()
    c = Client(args.port)
    L = mavutil.mavlink

    hb = c.conn.wait_heartbeat(timeout=STEP_TIMEOUT_S)
    if hb is None:
        raise SystemExit("no heartbeat")
    report("heartbeat", sysid=hb.get_srcSystem(), compid=hb.get_srcComponent(), autopilot=hb.autopilot,
           type=hb.type, mavlink2=c.conn.mavlink20())

    result = c.command(L.MAV_CMD_SET_MESSAGE_INTERVAL, L.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000)
    c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", "position")
    c.counts["LOCAL_POSITION_NED"] = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.0:
        c.pump(0.02)
    report("interval", result=result, rate_hz=c.counts["LOCAL_POSITION_NED"] / (time.monotonic() - t0))
    # EXTENDED_SYS_STATE (landed state): PX4 streams it; ArduCopter only when asked (it is in no stream group)
    c.command(L.MAV_CMD_SET_MESSAGE_INTERVAL, L.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 200000)

    name = "MIS_TAKEOFF_ALT" if args.profile == "px4" else "WPNAV_SPEED_UP"
    c.mav.param_request_read_send(c.conn.target_system, 1, name.encode(), -1)
    before = c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, "param read")
    new_value = 5.0 if args.profile == "px4" else 150.0
    c.mav.param_set_send(c.conn.target_system, 1, name.encode(), new_value, L.MAV_PARAM_TYPE_REAL32)
    after = c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, "param set")
    report("param", name=name, before=before.param_value, after=after.param_value, count=after.param_count)

    if args.profile == "px4":
        takeoff = c.command(L.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        arm = c.command(L.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    else:
        mode = c.command(L.MAV_CMD_DO_SET_MODE, L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        arm = c.command(L.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        takeoff = c.command(L.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
        report("guided", result=mode)
    c.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -4.8, "takeoff to 5 m")
    report("takeoff", arm=arm, takeoff=takeoff, z=c.position()[2])

    t_stream = time.monotonic()
    c.stream_until(0, 0, -5, lambda: time.monotonic() - t_stream > 1.5, "pre-stream")
    if args.profile == "px4":
        offboard = c.command(L.MAV_CMD_DO_SET_MODE, L.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        # keep streaming while waiting for the next heartbeat: a pause of COM_OF_LOSS_T is a failsafe
        c.stream_until(0, 0, -5, lambda: (c.latest["HEARTBEAT"].custom_mode >> 16) & 0xFF == 6,
                       "heartbeat in OFFBOARD", 3.0)
        report("offboard", result=offboard, custom_mode=c.latest["HEARTBEAT"].custom_mode)
    target = (3.0, 2.0, -5.0)
    c.stream_until(*target, lambda: math.dist(c.position(), target) < 0.3, "arrive at the target")
    report("arrived", position=c.position())

    land = c.command(L.MAV_CMD_NAV_LAND)
    deadline = time.monotonic() + STEP_TIMEOUT_S
    while time.monotonic() < deadline and (c.armed() or c.position()[2] < -0.05):
        c.pump()
    state = c.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == L.MAV_LANDED_STATE_ON_GROUND,
                   "landed state ON_GROUND", 5.0)
    report("landed", result=land, armed=c.armed(), z=c.position()[2], landed_state=state.landed_state)
    return 0


if __name__ == "__main__":
    sys.exit(main())
