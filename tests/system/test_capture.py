"""What actually goes over the wire: a live flight captured on loopback and decoded by Wireshark.

Three simulated vehicles (`python -m vehicle_sim`) and the ground station (`python -m gcs`) fly a
short formation over loopback UDP while dumpcap captures `lo` with a BPF filter for the flight's
ports. tshark decodes the capture with the Lua dissector that pymavlink's generator writes from its
own message definitions (tools/wireshark.py). One flight serves every test here:

* vehicles 1 and 2 have ideal links: setpoint rate, frame, type_mask and targets, sequence numbers
  advancing by exactly 1, the GCS heartbeat at 1 Hz, telemetry at the intervals the GCS asked for;
* vehicle 3's uplink drops datagrams (Bernoulli, seeded): the loss seen on the wire is checked
  against the configured probability with an exact binomial bound;
* the ground station's own `--pcap` decodes to the same packets, and marks exactly the datagrams
  the fault model dropped with TTL 0.

The dissector does not verify MAVLink CRCs, so the test does (pymavlink's x25 with CRC_EXTRA).
"""
from __future__ import annotations

import math
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from gcs.mission import EXTENDED_SYS_STATE_HZ
from gcs.scenario import Scenario, load
from gcs.station import MASK_POSITION, MASK_POSITION_VELOCITY
from protocol.codec import mavlink
from protocol.endpoint import EndpointConfig
from tests.helpers import Sender, free_consecutive_ports
from tests.tshark import LiveCapture, frame_numbers, mavlink_fields, tshark
from tools import wireshark

pytestmark = [pytest.mark.tshark, pytest.mark.realtime]
ROOT = Path(__file__).resolve().parents[2]

N = 3
LOSSY_SYSID = 3
UPLINK_LOSS = 0.2
FORMATION_S = 3.0
TOLERANCE = 0.10          # rates and intervals: within 10 %
ALPHA = 1e-3              # binomial check: rejects a correct loss model 1 time in 1000
PROBE_ID = (250, 250)     # heartbeats sent before the fleet starts, to prove the capture was live
PORTS_FROM = 24500           # below Linux ephemeral ports (32768+) and clear of protocol/layout.py

# The paper's circle with three vehicles, low (a short climb and landing) and briefly in formation.
# ATTITUDE is requested at 20 Hz, not the vehicles' default 10 Hz, so that the request shows.
SCENARIO_TOML = f"""
name = "capture_3"
duration_s = {FORMATION_S}
altitude_m = 2.0
seed = 7
[law]
preset = "default"
sensing_range_m = 3.0
[reference]
type = "circle"
radius_m = 3.0
rate_rad_s = 0.1
[rates]
setpoint_hz = 20
position_hz = 50
attitude_hz = 20
[[vehicles]]
spawn_ne_m = [0.0, 2.0]
bias_ne_m = [0.0, 2.0]
leader = true
[[vehicles]]
spawn_ne_m = [-2.0, 0.0]
bias_ne_m = [-2.0, 0.0]
[[vehicles]]
spawn_ne_m = [2.0, 0.0]
bias_ne_m = [2.0, 0.0]
[links.vehicle.{LOSSY_SYSID}.uplink]
loss = {UPLINK_LOSS}
"""

SP = "mavlink_proto.SET_POSITION_TARGET_LOCAL_NED_"
FIELDS = [
    "frame.number", "frame.time_epoch", "ip.ttl", "udp.srcport", "udp.dstport", "udp.payload",
    "mavlink_proto.magic", "mavlink_proto.length", "mavlink_proto.sequence", "mavlink_proto.sysid",
    "mavlink_proto.compid", "mavlink_proto.msgid", "mavlink_proto.crc",
    SP + "target_system", SP + "target_component", SP + "coordinate_frame", SP + "type_mask",
    SP + "x", SP + "y", SP + "z", SP + "vx", SP + "vy",
    "mavlink_proto.HEARTBEAT_type", "mavlink_proto.COMMAND_LONG_command",
    "mavlink_proto.cmd_MAV_CMD_SET_MESSAGE_INTERVAL_param1", "mavlink_proto.cmd_MAV_CMD_SET_MESSAGE_INTERVAL_param2",
    "mavlink_proto.COMMAND_ACK_command", "mavlink_proto.COMMAND_ACK_result",
]
# What must agree between the live capture and the ground station's pcap (the payload bytes cover the rest).
SAME_FIELDS = ["udp.srcport", "udp.dstport", "mavlink_proto.sysid", "mavlink_proto.compid",
               "mavlink_proto.sequence", "mavlink_proto.msgid", SP + "type_mask", SP + "x", SP + "y", "udp.payload"]


@dataclass
class Packet:
    """One captured datagram holding one MAVLink message, as tshark decoded it."""
    t_s: float
    src: int
    dst: int
    sysid: int
    compid: int
    seq: int
    msgid: int
    row: dict

    @classmethod
    def of(cls, row: dict) -> "Packet":
        return cls(float(row["frame.time_epoch"]), int(row["udp.srcport"]), int(row["udp.dstport"]),
                   int(row["mavlink_proto.sysid"]), int(row["mavlink_proto.compid"]),
                   int(row["mavlink_proto.sequence"]), int(row["mavlink_proto.msgid"]), row)

    def num(self, field: str) -> float:
        text = self.row[field]
        return int(text, 0) if text.startswith("0x") else float(text)


@dataclass
class Flight:
    scenario: Scenario
    gcs_ports: list[int]       # the ground station listens on gcs_ports[i] for vehicle i
    vehicle_ports: list[int]   # vehicle i listens (and sends from) vehicle_ports[i]
    probe_port: int
    lua: Path
    live_path: Path
    gcs_pcap_path: Path
    live_rows: list[dict]
    gcs_rows: list[dict]
    capture_dropped: int
    probes_sent: int
    gcs_out: str
    end_probe_port: int = 0   # closing probes: the capture has caught up with everything before them

    @property
    def ports(self) -> list[int]:
        return [*self.gcs_ports, *self.vehicle_ports, self.probe_port, self.end_probe_port]

    def live(self) -> list[Packet]:
        """The flight's packets on the wire (the probes left out)."""
        return [Packet.of(r) for r in self.live_rows
                if int(r["udp.dstport"]) not in (self.probe_port, self.end_probe_port)]

    def uplink(self, sysid: int, packets: list[Packet] | None = None) -> list[Packet]:
        i = sysid - 1
        return [p for p in (packets or self.live()) if (p.src, p.dst) == (self.gcs_ports[i], self.vehicle_ports[i])]

    def downlink(self, sysid: int, packets: list[Packet] | None = None) -> list[Packet]:
        i = sysid - 1
        return [p for p in (packets or self.live()) if (p.src, p.dst) == (self.vehicle_ports[i], self.gcs_ports[i])]


def start_vehicles(scenario: Scenario, gcs_port: int, vehicle_port: int) -> subprocess.Popen:
    spawn = ";".join(f"{v.spawn_ne_m[0]},{v.spawn_ne_m[1]}" for v in scenario.vehicles)
    return subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", str(scenario.n), "--spawn", spawn,
                             "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port),
                             "--duration", "60", "--quiet"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def probe_socket(port: int) -> socket.socket:
    """Bound to the probe port for the whole capture, so that no other process's traffic can use it."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    return s


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Flight:
    tmp = tmp_path_factory.mktemp("capture")
    lua = wireshark.dissector(tmp / "dissector-cache")
    scenario_path = tmp / "capture_3.toml"
    scenario_path.write_text(SCENARIO_TOML)
    scenario = load(scenario_path)
    assert scenario.n == N
    # Away from where other tests look for ports (36000 up) and from ephemeral source ports: only this
    # flight's traffic matches the capture filter.
    base = free_consecutive_ports(2 * N + 2, first=PORTS_FROM)
    gcs_ports = [base + k for k in range(N)]
    vehicle_ports = [base + N + k for k in range(N)]
    probe_port, end_probe_port = base + 2 * N, base + 2 * N + 1
    live_path, run_dir = tmp / "live.pcapng", tmp / "run"
    capture = LiveCapture(live_path, [*gcs_ports, *vehicle_ports, probe_port, end_probe_port])
    probe, sender = probe_socket(probe_port), Sender(*PROBE_ID)
    end_probe = probe_socket(end_probe_port)
    capture.start(probe=lambda: probe.sendto(sender.heartbeat(), ("127.0.0.1", probe_port)))
    try:
        vehicles = start_vehicles(scenario, gcs_ports[0], vehicle_ports[0])
        try:
            conns = [arg for p in gcs_ports for arg in ("--connect", f"udpin:127.0.0.1:{p}")]
            gcs = subprocess.run([sys.executable, "-m", "gcs", str(scenario_path), "--out", str(run_dir), "--pcap",
                                  "--no-dashboard", *conns], cwd=ROOT, capture_output=True, text=True, timeout=60)
        finally:
            vehicles.terminate()
            _, vehicle_err = vehicles.communicate(timeout=10)
        # The ground station's pcap holds what it received up to its exit: the live capture must
        # have taken in all of that before it stops.
        stats = capture.stop(probe=lambda: end_probe.sendto(sender.heartbeat(), ("127.0.0.1", end_probe_port)))
    finally:
        capture.close()
        probe.close()
        end_probe.close()
    assert gcs.returncode == 0, gcs.stdout + gcs.stderr + vehicle_err
    assert "phase done: all landed" in gcs.stdout, gcs.stdout
    ports = [*gcs_ports, *vehicle_ports, probe_port, end_probe_port]
    live_rows = mavlink_fields(live_path, lua, ports, FIELDS)
    gcs_rows = mavlink_fields(run_dir / "flight.pcap", lua, ports, FIELDS)
    assert len(live_rows) == stats.captured
    return Flight(scenario, gcs_ports, vehicle_ports, probe_port, lua, live_path, run_dir / "flight.pcap",
                  live_rows, gcs_rows, stats.dropped, capture.probes_sent, gcs.stdout, end_probe_port)


# --- helpers ------------------------------------------------------------------------------------

def rate_hz(times_s: list[float]) -> float:
    """Mean rate of a periodic stream: intervals / span (robust to one late packet)."""
    assert len(times_s) >= 3, times_s
    return (len(times_s) - 1) / (times_s[-1] - times_s[0])


def seq_steps(packets: list[Packet]) -> list[int]:
    return [(b.seq - a.seq) % 256 for a, b in zip(packets, packets[1:])]


def binomial_acceptance(n: int, p: float, alpha: float) -> tuple[int, int]:
    """Smallest [lo, hi] with P(X < lo) <= alpha/2 and P(X > hi) <= alpha/2 for X ~ Binomial(n, p)."""
    pmf = [math.comb(n, k) * p ** k * (1 - p) ** (n - k) for k in range(n + 1)]
    lo, tail = 0, 0.0
    while tail + pmf[lo] <= alpha / 2:
        tail += pmf[lo]
        lo += 1
    hi, tail = n, 0.0
    while tail + pmf[hi] <= alpha / 2:
        tail += pmf[hi]
        hi -= 1
    return lo, hi


def formation_mask(scenario: Scenario) -> int:
    """The type_mask the station sends in formation (gcs/station.py): velocity feed-forward or not."""
    return MASK_POSITION_VELOCITY if scenario.law.feedforward != "none" else MASK_POSITION


CLEAN = [s for s in range(1, N + 1) if s != LOSSY_SYSID]


# --- the capture itself --------------------------------------------------------------------------

def test_capture_was_live_before_the_fleet_and_lost_nothing(flight):
    probes = [k for k, r in enumerate(flight.live_rows) if int(r["udp.dstport"]) == flight.probe_port]
    assert probes == list(range(len(probes))) and 1 <= len(probes) <= flight.probes_sent  # all before the fleet
    assert {(Packet.of(flight.live_rows[k]).sysid, Packet.of(flight.live_rows[k]).compid) for k in probes} == {PROBE_ID}
    assert flight.capture_dropped == 0  # kernel drops would look like link loss
    assert len(flight.live()) > 2000


def test_every_datagram_is_one_well_formed_mavlink2_message(flight):
    assert frame_numbers(flight.live_path, "_ws.malformed || _ws.expert.severity >= warning || !mavlink_proto",
                         checksums=False, extra=wireshark.decode_as_args(flight.ports, flight.lua)) == []
    bad = []
    for row in flight.live_rows:
        data = bytes.fromhex(row["udp.payload"])
        length = int(row["mavlink_proto.length"])
        if "|" in row["mavlink_proto.msgid"] or row["mavlink_proto.magic"] != "0xfd" or len(data) != 12 + length:
            bad.append((row["frame.number"], "not one unsigned MAVLink 2 message"))
            continue
        msgid = int(row["mavlink_proto.msgid"])
        crc = mavlink.x25crc(data[1:10 + length])
        crc.accumulate(bytes([mavlink.mavlink_map[msgid].crc_extra]))
        if crc.crc != int(row["mavlink_proto.crc"], 16):
            bad.append((row["frame.number"], f"CRC {row['mavlink_proto.crc']} != {crc.crc:#06x}"))
    assert bad == []


def test_senders_are_the_fleet_and_the_ground_station(flight):
    senders = {(p.src, p.sysid, p.compid) for p in flight.live()}
    gcs = flight.scenario.gcs  # our ids: the scenario's [gcs] (here the defaults)
    expected = ({(flight.vehicle_ports[i], i + 1, 1) for i in range(N)}
                | {(flight.gcs_ports[i], gcs.system_id, gcs.component_id) for i in range(N)})
    assert senders == expected
    # every datagram goes between a vehicle and its own ground-station port
    pairs = {(p.src, p.dst) for p in flight.live()}
    assert pairs == ({(g, v) for g, v in zip(flight.gcs_ports, flight.vehicle_ports)}
                     | {(v, g) for g, v in zip(flight.gcs_ports, flight.vehicle_ports)})


# --- setpoints -----------------------------------------------------------------------------------

def setpoints(flight: Flight, sysid: int, packets: list[Packet] | None = None) -> list[Packet]:
    return [p for p in flight.uplink(sysid, packets) if p.msgid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED]


@pytest.mark.parametrize("sysid", range(1, N + 1))
def test_setpoints_are_addressed_local_ned_hold_then_formation_masks(flight, sysid):
    sps = setpoints(flight, sysid)
    assert sps, f"no SET_POSITION_TARGET_LOCAL_NED to vehicle {sysid}"
    assert {(p.num(SP + "target_system"), p.num(SP + "target_component")) for p in sps} == {(sysid, 1)}
    assert {p.num(SP + "coordinate_frame") for p in sps} == {mavlink.MAV_FRAME_LOCAL_NED}
    # Streamed as a position hold until the whole fleet is in offboard, then the formation's targets.
    masks = [p.num(SP + "type_mask") for p in sps]
    want = formation_mask(flight.scenario)
    n_hold = masks.index(want) if want in masks else len(masks)
    assert n_hold > 0 and masks == [MASK_POSITION] * n_hold + [want] * (len(masks) - n_hold), \
        f"type_mask sequence to vehicle {sysid}: {[hex(m) for m in dict.fromkeys(masks)]}, expected {want:#06x}"
    formation = sps[n_hold:]
    assert all(p.num(SP + "z") == -flight.scenario.altitude_m for p in sps)
    assert any(p.num(SP + "vx") != 0.0 for p in formation)  # the feed-forward velocity is really there


@pytest.mark.parametrize("sysid", CLEAN)
def test_setpoint_rate_in_formation_matches_the_scenario(flight, sysid):
    want = formation_mask(flight.scenario)
    formation = [p for p in setpoints(flight, sysid) if p.num(SP + "type_mask") == want]
    rate = rate_hz([p.t_s for p in formation])
    hz = flight.scenario.rates.setpoint_hz
    assert rate == pytest.approx(hz, rel=TOLERANCE), f"vehicle {sysid}: {rate:.2f} Hz, scenario {hz} Hz"
    # ... for as long as the formation phase lasts
    assert len(formation) / hz == pytest.approx(flight.scenario.duration_s, rel=TOLERANCE)


def test_lossy_vehicle_setpoints_were_sent_at_the_rate_per_the_stations_pcap(flight):
    """Dropped setpoints never reach the wire; the station's pcap has them (TTL 0) with their times."""
    want = formation_mask(flight.scenario)
    sent = [p for p in setpoints(flight, LOSSY_SYSID, [Packet.of(r) for r in flight.gcs_rows])
            if p.num(SP + "type_mask") == want]
    assert rate_hz([p.t_s for p in sent]) == pytest.approx(flight.scenario.rates.setpoint_hz, rel=TOLERANCE)


# --- sequence numbers, heartbeat, message intervals ----------------------------------------------

def test_sequence_numbers_advance_by_one_on_ideal_links(flight):
    streams = [(name, link(sysid)) for sysid in CLEAN
               for name, link in ((f"GCS->{sysid}", flight.uplink), (f"{sysid}->GCS", flight.downlink))]
    streams.append((f"{LOSSY_SYSID}->GCS", flight.downlink(LOSSY_SYSID)))  # only its uplink is lossy
    for name, packets in streams:
        steps = seq_steps(packets)
        assert len(packets) > 100 and set(steps) == {1}, f"{name}: steps {sorted(set(steps))}"
    # the vehicles' streams are long enough to wrap past 255
    assert all(len(packets) > 256 for name, packets in streams if name.endswith("->GCS"))


def test_lossy_uplink_sequence_has_gaps_but_no_duplicates_or_reordering(flight):
    steps = seq_steps(flight.uplink(LOSSY_SYSID))
    assert 0 not in steps                    # no duplicate
    assert max(steps) <= 10                  # gaps, not reordering (a step back shows as ~255)
    assert any(s > 1 for s in steps)


@pytest.mark.parametrize("sysid", CLEAN)
def test_ground_station_heartbeat_is_1_hz(flight, sysid):
    beats = [p for p in flight.uplink(sysid) if p.msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT]
    assert {p.num("mavlink_proto.HEARTBEAT_type") for p in beats} == {mavlink.MAV_TYPE_GCS}
    configured_hz = 1.0 / EndpointConfig(flight.scenario.gcs.system_id, 0).heartbeat_interval_s
    assert configured_hz == 1.0
    assert len(beats) >= 8
    assert rate_hz([p.t_s for p in beats]) == pytest.approx(configured_hz, rel=TOLERANCE)


@pytest.mark.parametrize("sysid", range(1, N + 1))
def test_telemetry_arrives_at_the_intervals_the_station_requested(flight, sysid):
    packets = flight.live()
    commands = [p for p in flight.uplink(sysid, packets) if p.msgid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG
                and p.num("mavlink_proto.COMMAND_LONG_command") == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    prefix = "mavlink_proto.cmd_MAV_CMD_SET_MESSAGE_INTERVAL_"
    requested = {int(p.num(prefix + "param1")): p.num(prefix + "param2") for p in commands}
    rates = flight.scenario.rates
    assert requested == {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1e6 / rates.position_hz,
                         mavlink.MAVLINK_MSG_ID_ATTITUDE: 1e6 / rates.attitude_hz,
                         mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1e6 / EXTENDED_SYS_STATE_HZ}
    acks = [p for p in flight.downlink(sysid, packets) if p.msgid == mavlink.MAVLINK_MSG_ID_COMMAND_ACK
            and p.num("mavlink_proto.COMMAND_ACK_command") == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert acks and {p.num("mavlink_proto.COMMAND_ACK_result") for p in acks} == {mavlink.MAV_RESULT_ACCEPTED}
    t_ack = acks[-1].t_s
    for msgid, interval_us in requested.items():
        times = [p.t_s for p in flight.downlink(sysid, packets) if p.msgid == msgid and p.t_s > t_ack]
        measured_us = 1e6 / rate_hz(times)
        assert measured_us == pytest.approx(interval_us, rel=TOLERANCE), \
            f"vehicle {sysid} {mavlink.mavlink_map[msgid].msgname}: every {measured_us:.0f} us, asked {interval_us:.0f}"


# --- the fault model seen from outside -----------------------------------------------------------

def test_uplink_loss_on_the_wire_matches_the_configured_probability(flight):
    """Each datagram between the first and last one seen is lost independently with p = UPLINK_LOSS:
    the sequence gaps in between are Binomial(n, p)."""
    packets = flight.uplink(LOSSY_SYSID)
    lost = sum(s - 1 for s in seq_steps(packets))
    n = len(packets) - 2 + lost  # the first and last seen are delivered by definition
    lo, hi = binomial_acceptance(n, UPLINK_LOSS, ALPHA)
    assert lo <= lost <= hi, f"{lost} of {n} lost ({lost / n:.1%}); p={UPLINK_LOSS} accepts {lo}..{hi}"


# --- the ground station's own pcap ----------------------------------------------------------------

def _key(row: dict) -> tuple:
    return tuple(row[f] for f in SAME_FIELDS)


@pytest.mark.parametrize("sysid", range(1, N + 1))
def test_station_pcap_decodes_to_what_went_over_the_wire(flight, sysid):
    gcs_packets = [Packet.of(r) for r in flight.gcs_rows]
    delivered = [p for p in gcs_packets if p.row["ip.ttl"] != "0"]
    # Everything it sent that was not dropped is on the wire, in order, and nothing else it sent is.
    assert [_key(p.row) for p in flight.uplink(sysid, delivered)] == [_key(p.row) for p in flight.uplink(sysid)]
    # What it received is the stretch of the vehicle's stream from when its socket opened until it closed.
    received = [_key(p.row) for p in flight.downlink(sysid, delivered)]
    on_wire = [_key(p.row) for p in flight.downlink(sysid)]
    assert received, f"nothing from vehicle {sysid} in the station's pcap"
    start = on_wire.index(received[0])
    assert on_wire[start:start + len(received)] == received


def test_station_pcap_ttl_0_records_are_exactly_the_gaps_on_the_wire(flight):
    gcs_packets = [Packet.of(r) for r in flight.gcs_rows]
    dropped = [p for p in gcs_packets if p.row["ip.ttl"] == "0"]
    assert {(p.src, p.dst) for p in dropped} == {(flight.gcs_ports[LOSSY_SYSID - 1],
                                                  flight.vehicle_ports[LOSSY_SYSID - 1])}
    # The station's record of that uplink, dropped ones included, is its whole stream: no gaps ...
    sent = flight.uplink(LOSSY_SYSID, gcs_packets)
    assert set(seq_steps(sent)) == {1}
    # ... and without the TTL 0 records it is what the wire carried, so those are exactly the gaps.
    wire = flight.uplink(LOSSY_SYSID)
    assert [_key(p.row) for p in sent if p.row["ip.ttl"] != "0"] == [_key(p.row) for p in wire]
    assert len(dropped) == sum(s - 1 for s in seq_steps(wire)) + _outside(sent, wire)


def _outside(sent: list[Packet], wire: list[Packet]) -> int:
    """Dropped datagrams before the first or after the last one that reached the wire."""
    first = next(k for k, p in enumerate(sent) if p.row["ip.ttl"] != "0")
    last = max(k for k, p in enumerate(sent) if p.row["ip.ttl"] != "0")
    return first + (len(sent) - 1 - last)


@pytest.mark.tshark
def test_the_generated_dissector_has_the_fields_the_capture_tests_read(tmp_path):
    lua = wireshark.dissector(tmp_path)
    registered = {line.split("\t")[2] for line in tshark("-G", "fields", "-X", f"lua_script:{lua}").splitlines()
                  if line.startswith("F\t")}
    assert {f for f in FIELDS if f.startswith("mavlink_proto.")} <= registered
    assert "mavlink_proto.SET_POSITION_TARGET_LOCAL_NED_type_mask" in registered
