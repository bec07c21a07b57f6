"""MAVLink 2 signing between vehicle-sim processes and clients over real UDP: a signed pymavlink client
flies, an unsigned impostor gets nothing."""
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol.codec import mavlink, new_mav
from protocol.endpoint import ROUTE_HOLD_S
from protocol.signing import MAVLINK_EPOCH_UNIX_S, create_key_file
from tests.helpers import command_long_msg, free_consecutive_ports
from tests.protocol.test_signing import radio_status_msg

ROOT = Path(__file__).resolve().parents[2]
KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))
VEHICLE = ("127.0.0.1", 14580)
GCS = ("127.0.0.1", 14540)
ATTACKER = ("10.6.6.6", 14540)


@pytest.mark.realtime
def _pymavlink_mav(key: bytes | None, link_id: int = 5):
    mav = new_mav(255, 190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = int((time.time() - MAVLINK_EPOCH_UNIX_S) * 100_000)
    return mav


def _signed_vehicle_sim(tmp_path, duration_s: float):
    """One signed vehicle-sim vehicle on free ports: (key, vehicle port, ground-station port, process)."""
    key_path = tmp_path / "fleet.key"
    key = create_key_file(key_path)
    base = free_consecutive_ports(2)
    vport, gport = base, base + 1
    vehicle = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "1", "--vehicle-port", str(vport),
                                "--gcs-port", str(gport), "--duration", str(duration_s), "--quiet",
                                "--signing-key", str(key_path)], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    return key, vport, gport, vehicle


def test_vehicle_sim_signed_over_udp_with_a_pymavlink_client(tmp_path):
    key, vport, gport, vehicle = _signed_vehicle_sim(tmp_path, 20)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", gport))
        sock.settimeout(0.2)
        signed = _pymavlink_mav(key)          # pymavlink's own signing and verification
        unsigned = _pymavlink_mav(None)
        stranger = _pymavlink_mav(bytes(32))
        deadline = time.monotonic() + 15.0
        frames, acks, armed_seen = [], [], None
        step = "listen"

        def send(mav, msg):
            sock.sendto(msg.pack(mav), ("127.0.0.1", vport))

        while time.monotonic() < deadline and step != "done":
            try:
                data, _ = sock.recvfrom(4096)
            except socket.timeout:
                continue
            frames.append(data)
            msg = signed.decode(bytearray(data))  # raises on a bad or missing signature
            if msg.get_type() == "COMMAND_ACK":
                acks.append((msg.command, msg.result))
            if msg.get_type() == "HEARTBEAT":
                armed_seen = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if step == "listen":
                    # Unsigned and wrong-key ARM first, then a signed request behind them: when its
                    # ACK comes back, the vehicle has already handled (and refused) both.
                    arm = command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=1)
                    send(unsigned, arm)
                    send(stranger, arm)
                    send(signed, command_long_msg(1, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                  mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target_component=1))
                    step = "refused"
                elif step == "armed" and armed_seen:
                    step = "done"
            if step == "refused" and (mavlink.MAV_CMD_REQUEST_MESSAGE, 0) in acks:
                assert not any(c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM for c, _ in acks)
                assert armed_seen is False
                send(signed, command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=1))
                step = "armed"
        assert step == "done", f"stuck at {step}; acks {acks}"
        assert (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) in acks
        assert all(f[2] & 0x01 for f in frames) and signed.signing.badsig_count == 0
        assert signed.signing.goodsig_count == len(frames)
    finally:
        sock.close()
        vehicle.terminate()
        _, err = vehicle.communicate(timeout=10)
    assert vehicle.returncode in (0, -15), err


@pytest.mark.realtime
def test_vehicle_sim_gives_no_telemetry_or_acks_to_an_unsigned_impostor_over_udp(tmp_path):
    """Over real UDP: a signed vehicle-sim vehicle, a genuine signed client (pymavlink) that goes
    silent for more than ROUTE_HOLD_S (an outage), and an attacker without the key that keeps
    sending unsigned RADIO_STATUS (allow-listed) as sysid 255 from another port. The attacker gets
    nothing from the vehicle; when the genuine client speaks again, its ACK comes back to it."""
    key, vport, gport, vehicle = _signed_vehicle_sim(tmp_path, 30)
    genuine_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        genuine_sock.bind(("127.0.0.1", gport))
        attacker_sock.bind(("127.0.0.1", 0))
        signed = _pymavlink_mav(key)
        attacker = _pymavlink_mav(None)
        to_attacker: list[bytes] = []
        to_genuine: list[str] = []  # message types, in order
        acks: list[tuple[int, int]] = []

        def poll(timeout_s: float) -> None:
            """Wait up to timeout_s for datagrams; take what our vehicle sent to either socket (other
            test runs on this machine may use nearby ports: their strays are not our vehicle's)."""
            ready, _, _ = select.select([genuine_sock, attacker_sock], [], [], max(timeout_s, 0.0))
            for sock in ready:
                data, source = sock.recvfrom(4096)
                if source != ("127.0.0.1", vport):
                    continue
                if sock is attacker_sock:
                    to_attacker.append(data)
                    continue
                msg = signed.decode(bytearray(data))  # raises on a bad or missing signature
                to_genuine.append(msg.get_type())
                if msg.get_type() == "COMMAND_ACK":
                    acks.append((msg.command, msg.result))

        def send_genuine(command: int, *params: float) -> None:
            genuine_sock.sendto(command_long_msg(1, command, *params, target_component=1).pack(signed),
                                ("127.0.0.1", vport))

        def wait_for(condition, timeout_s: float, impostor_every_s: float | None = None) -> bool:
            """Poll until condition() holds (True) or timeout_s passes (False); with impostor_every_s
            the attacker sends an unsigned RADIO_STATUS as sysid 255 that often meanwhile."""
            now = time.monotonic()
            deadline, next_impostor = now + timeout_s, now
            while not condition():
                now = time.monotonic()
                if now >= deadline:
                    return False
                wake = deadline
                if impostor_every_s is not None:
                    if now >= next_impostor:
                        attacker_sock.sendto(radio_status_msg().pack(attacker), ("127.0.0.1", vport))
                        attacker.seq = (attacker.seq + 1) & 0xFF
                        next_impostor = now + impostor_every_s
                    wake = min(wake, next_impostor)
                poll(wake - now)
            return True

        assert wait_for(lambda: "HEARTBEAT" in to_genuine, 15.0), "no HEARTBEAT from the vehicle"
        first = (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_ACCEPTED)
        send_genuine(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert wait_for(lambda: first in acks, 5.0), f"no ACK to the genuine client's first command: {acks}"
        # The genuine client is silent from here on; the impostor talks, past the route's hold time.
        silent_since, heard_before = time.monotonic(), len(to_genuine)
        wait_for(lambda: time.monotonic() - silent_since > ROUTE_HOLD_S + 1.5, 10.0, impostor_every_s=0.2)
        heard_while_silent = len(to_genuine) - heard_before  # its telemetry goes on (udpout to its port)
        # The genuine client speaks again (the impostor goes on): the vehicle's socket is FIFO, so
        # its ACK comes after the vehicle handled every impostor frame sent before the command.
        second = (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)
        # (PX4 answers FAILED for HEARTBEAT's interval: a streamed message it knows.)
        send_genuine(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1e6)
        answered = wait_for(lambda: second in acks, 5.0, impostor_every_s=0.2)
        poll(0.0)  # whatever loopback already holds for the impostor
        assert to_attacker == [], f"the impostor received {len(to_attacker)} datagrams from the vehicle"
        assert answered, f"the genuine client's ACK did not come back to it: {acks}"
        assert heard_while_silent > 0 and signed.signing.badsig_count == 0
    finally:
        genuine_sock.close()
        attacker_sock.close()
        vehicle.terminate()
        _, err = vehicle.communicate(timeout=10)
    assert vehicle.returncode in (0, -15), err
