"""The real-time mesh relay process (tools/mesh_relay.py) over real UDP on loopback."""
import json
import re
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol import fastcodec
from protocol.codec import FrameParser, mavlink
from protocol.geo import GeoOrigin
from protocol.lifeline import Lifeline
from tests.helpers import Sender, command_long_msg, heartbeat_msg

ROOT = Path(__file__).resolve().parents[2]
GEO = GeoOrigin()
WAIT_S = 10.0  # generous bound on every wait; the waits end as soon as the datagram or line is there


class Radio:
    """A mesh node: a UDP socket of its own and a MAVLink codec under its sysid."""

    def __init__(self, sysid: int, relay: tuple[str, int]):
        self.sysid = sysid
        self.relay = relay
        self.sender = Sender(sysid, 191 if sysid != 255 else 190)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(WAIT_S)

    def send(self, msg) -> bytes:
        data = fastcodec.pack(msg, self.sender.mav)
        self.sender.mav.seq = (self.sender.mav.seq + 1) & 0xFF
        self.sock.sendto(data, self.relay)
        return data

    def position(self, north_m, east_m, down_m) -> bytes:
        lat, lon, alt = GEO.to_geodetic(north_m, east_m, down_m)
        return self.send(mavlink.MAVLink_global_position_int_message(
            0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0))

    def heartbeat(self) -> bytes:
        return self.send(heartbeat_msg(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID))

    def recv(self) -> tuple[bytes, tuple]:
        return self.sock.recvfrom(4096)

    def recv_messages(self, n: int) -> list:
        """The next n datagrams, each checked to come from the relay, as (sysid, type) of their frames."""
        out = []
        for _ in range(n):
            data, src = self.recv()
            assert src == self.relay
            out += [(m.get_srcSystem(), m.get_type()) for m in FrameParser().feed(data)]
        return out

    def close(self):
        self.sock.close()


def start_relay(tmp_path, *args, lifeline=None):
    cmd = [sys.executable, "-m", "tools.mesh_relay", "--port", "0", "--stats", str(tmp_path / "mesh.json"), *args]
    pass_fds = ()
    if lifeline is not None:
        cmd += ["--lifeline-fd", str(lifeline.child_fd)]
        pass_fds = (lifeline.child_fd,)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            pass_fds=pass_fds, start_new_session=True)
    if lifeline is not None:
        lifeline.started()
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        ready = sel.select(WAIT_S)
    line = proc.stdout.readline() if ready else ""
    match = re.fullmatch(r"mesh relay listening on 127\.0\.0\.1:(\d+)\n", line)
    if match is None:
        proc.kill()
        pytest.fail(f"no ready line: {line!r} {proc.communicate()}")
    return proc, ("127.0.0.1", int(match[1]))


def stop(proc, sig=signal.SIGTERM):
    if sig is not None and proc.poll() is None:
        proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=WAIT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


def test_delivers_in_range_only_and_writes_stats_on_sigterm(tmp_path):
    proc, relay = start_relay(tmp_path, "--range-m", "10", "--seed", "3")
    radios = {s: Radio(s, relay) for s in (1, 2, 3, 255)}
    try:
        radios[1].position(0, 0, 0)
        radios[2].position(3, 4, 0)      # 5 m from 1
        assert radios[1].recv_messages(1) == [(2, "GLOBAL_POSITION_INT")]
        radios[3].position(30, 0, 0)     # 30 m from both
        radios[255].heartbeat()          # the ground station: everyone hears it
        for s in (1, 2, 3):
            assert radios[s].recv_messages(1) == [(255, "HEARTBEAT")]
        sent = radios[1].heartbeat()
        data, src = radios[2].recv()
        assert (data, src) == (sent, relay)  # forwarded byte for byte, from the relay's address
        assert radios[255].recv_messages(1) == [(1, "HEARTBEAT")]  # learned from its heartbeat, no range
        radios[255].send(command_long_msg(3, mavlink.MAV_CMD_DO_SET_MODE, 1))  # only 3: targeted
        # What 3 heard since the ground heartbeat: the command and nothing of 1's (out of range).
        assert radios[3].recv_messages(1) == [(255, "COMMAND_LONG")]
        rc, err = stop(proc)
    finally:
        for r in radios.values():
            r.close()
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, err
    report = json.loads((tmp_path / "mesh.json").read_text())
    pairs = report["pairs"]
    assert pairs["1->2"]["delivered"] == 1 and pairs["2->1"]["delivered"] == 1
    assert pairs["1->3"]["out_of_range"] == 1 and pairs["1->3"]["sent"] == 0
    assert pairs["3->1"]["out_of_range"] == 1 and pairs["3->2"]["out_of_range"] == 1
    assert pairs["255->3"]["delivered"] == 2
    assert report["seed"] == 3 and report["spec"]["comm_range_m"] == 10.0
    assert set(report["nodes"]) == {"1", "2", "3", "255"} and report["nodes"]["255"]["ground"]
    assert report["nodes"]["2"]["position_ned_m"] == pytest.approx([3, 4, 0], abs=0.02)


def test_scenario_mesh_table_delay_and_pair_loss(tmp_path):
    scenario = tmp_path / "mesh4.toml"
    scenario.write_text((ROOT / "scenarios" / "paper_4_circle.toml").read_text() + """
[mesh]
comm_range_m = 10.0
[mesh.links.default]
delay_ms = 150
[mesh.links.pair."2-1"]
loss = 1.0
""")
    proc, relay = start_relay(tmp_path, "--scenario", str(scenario))
    radios = {s: Radio(s, relay) for s in (1, 2)}
    try:
        radios[1].position(0, 0, 0)
        t0 = time.monotonic()
        radios[2].position(1, 0, 0)     # 1 does not hear 2 at all (pair 2-1 loss 1)
        radios[1].heartbeat()
        assert radios[2].recv_messages(1) == [(1, "HEARTBEAT")]
        assert time.monotonic() - t0 >= 0.14  # the default 150 ms, on the relay's loop clock
        rc, err = stop(proc, signal.SIGINT)
        radios[1].sock.settimeout(0.0)
        with pytest.raises(BlockingIOError):
            radios[1].recv()
    finally:
        for r in radios.values():
            r.close()
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, err
    report = json.loads((tmp_path / "mesh.json").read_text())
    assert report["seed"] == 1 and report["pairs"]["2->1"] == {**report["pairs"]["2->1"], "sent": 1, "lost": 1}
    assert report["pairs"]["1->2"]["mean_delay_ms"] == pytest.approx(150.0)


def test_exits_when_its_parent_is_gone(tmp_path):
    line = Lifeline()
    proc, relay = start_relay(tmp_path, "--range-m", "5", lifeline=line)
    radio = Radio(1, relay)
    try:
        radio.heartbeat()
        line.cut()  # as if the parent had died
        rc, err = stop(proc, sig=None)
    finally:
        radio.close()
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, err
    assert "lifeline fd" in err
    report = json.loads((tmp_path / "mesh.json").read_text())
    assert report["datagrams"] == 1 and report["nodes"]["1"]["position_ned_m"] is None


@pytest.mark.parametrize("args, message", [
    (["--range-m", "0"], "mesh.comm_range_m: must be a positive number"),
    ([], "--range-m: needed without --scenario"),
    (["--range-m", "5", "--lifeline-fd", "999"], "--lifeline-fd 999: not an open file descriptor"),
])
def test_bad_input_exit_2(tmp_path, args, message):
    proc = subprocess.run([sys.executable, "-m", "tools.mesh_relay", "--port", "0", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=WAIT_S * 3)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr


def test_bad_mesh_table_exit_2(tmp_path):
    scenario = tmp_path / "bad.toml"
    scenario.write_text((ROOT / "scenarios" / "paper_4_circle.toml").read_text()
                        + '\n[mesh.links.pair."1-9"]\nloss = 0.1\n')
    proc = subprocess.run([sys.executable, "-m", "tools", "mesh-relay", "--scenario", str(scenario), "--port", "0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=WAIT_S * 3)
    assert proc.returncode == 2
    assert "mesh.links.pair.1-9: no vehicle with sysid 9" in proc.stderr, proc.stderr
