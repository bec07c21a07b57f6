"""The ground station's per-cycle records and receive path: buffered table rows reach the files on
flush/close (and a file that cannot be written goes through the LogGuard), attitude maxima folded
in batches equal the per-cycle computation, telemetry kept as floats reads back as arrays, and
message objects of other classes than the dialect's are still dispatched by their type name."""
from __future__ import annotations

import csv
import errno
import math
import os
from pathlib import Path

import numpy as np
import pytest

from gcs.fleet import Fleet
from gcs.logguard import LogGuard
from gcs.runlog import ROWS_PER_WRITE, VEHICLE_COLUMNS, RunRecorder
from gcs.scenario import load
from gcs.station import GroundStation
from protocol.clock import VirtualScheduler
from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from tests.helpers import Sender

SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "paper_4_circle.toml"
PERIOD_S = 0.05


class Stand:
    """A real Fleet fed real MAVLink bytes for the scenario's vehicles, and a GroundStation over it
    whose cycle is driven by hand (no links: nothing is sent)."""

    def __init__(self, run_dir: Path | None, guard: LogGuard | None = None, seed: int = 7) -> None:
        self.scenario = load(SCENARIO)
        self.sched = VirtualScheduler()
        offsets = {v.sysid: np.array([*v.spawn_ne_m, 0.0]) for v in self.scenario.vehicles}
        self.fleet = Fleet(self.sched, spawn_offsets_ned_m=offsets)
        self.recorder = RunRecorder(run_dir, self.scenario, guard=guard)
        self.station = GroundStation(self.scenario, self.sched, self.fleet, lambda t: None, self.recorder)
        self.ep = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None))
        self.senders = {v.sysid: Sender(v.sysid, 1) for v in self.scenario.vehicles}
        self.rng = np.random.default_rng(seed)
        self.attitudes: list[tuple[list[int], np.ndarray]] = []  # what each formation cycle saw
        self.cycles = 0

    def feed(self, sysid: int, msg) -> None:
        source = ("127.0.0.1", 14580 + sysid)
        now = self.sched.time()
        self.fleet.handle(self.ep.receive_datagram(self.senders[sysid].pack(msg), source, now), source, None)

    def step(self, heard: list[int]) -> None:
        """One cycle: the `heard` sysids send telemetry (the first time, a heartbeat), then record."""
        self.sched.run_for(PERIOD_S)
        t_ms = int(self.sched.time() * 1000)
        for sysid in heard:
            if sysid not in self.fleet.vehicles:
                self.feed(sysid, mavlink.MAVLink_heartbeat_message(2, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3))
            x, y, z = self.rng.normal(0.0, 20.0, 3)
            self.feed(sysid, mavlink.MAVLink_local_position_ned_message(t_ms, x, y, z, 0.5, -0.5, 0.0))
            roll, pitch, yaw = self.rng.normal(0.0, 0.3, 3)
            self.feed(sysid, mavlink.MAVLink_attitude_message(t_ms, roll, pitch, yaw, 0.0, 0.0, 0.0))
        now = self.sched.time()
        self.station.mission.started_s = self.station.mission.started_s or now
        self.station.mission.phase = "formation"
        p, _, z, age = self.fleet.snapshot(self.station.sysids, now)
        tracks = self.fleet.tracks(self.station.sysids)
        index = [k for k, t in enumerate(tracks) if t is not None]
        self.attitudes.append((index, np.array([tracks[k].attitude_rad[:2] for k in index]).reshape(-1, 2)))
        self.recorder.cycle(self.station, now, p, z, age)
        self.cycles += 1


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))[1:]


def test_attitude_maxima_folded_in_batches_equal_the_per_cycle_maxima_bit_for_bit():
    stand = Stand(None)
    sysids = stand.station.sysids
    for c in range(1500):  # more samples than one fold, and vehicles joining late
        stand.step([s for k, s in enumerate(sysids) if c >= 40 * k and stand.rng.random() < 0.9 or c > 1400])
    n = len(sysids)
    ref_roll, ref_pitch, ref_tilt = np.zeros(n), np.zeros(n), np.zeros(n)
    for index, att_rad in stand.attitudes:  # what the recorder computed per cycle before it batched
        if not index:
            continue
        att_deg = np.degrees(att_rad)
        roll, pitch = np.abs(att_deg[:, 0]), np.abs(att_deg[:, 1])
        tilt = np.degrees(np.arccos(np.clip(np.cos(np.radians(roll)) * np.cos(np.radians(pitch)), -1.0, 1.0)))
        ref_roll[index] = np.maximum(ref_roll[index], roll)
        ref_pitch[index] = np.maximum(ref_pitch[index], pitch)
        ref_tilt[index] = np.maximum(ref_tilt[index], tilt)
    rec = stand.recorder
    assert rec.max_roll_deg.tobytes() == ref_roll.tobytes()
    assert rec.max_pitch_deg.tobytes() == ref_pitch.tobytes()
    assert rec.max_tilt_deg.tobytes() == ref_tilt.tobytes()
    assert (ref_tilt > 10.0).all()  # every vehicle was heard and tilted


def test_buffered_rows_reach_the_files_on_flush_and_close(tmp_path):
    stand = Stand(tmp_path)
    n = stand.scenario.n
    cycles = ROWS_PER_WRITE // n // 2  # fewer rows than one write: all of them still in the buffer
    for _ in range(cycles):
        stand.step(stand.station.sysids)
    stand.recorder.flush()
    rows = _rows(tmp_path / "metrics.csv")
    assert len(rows) == cycles * n and len(_rows(tmp_path / "formation.csv")) == cycles
    # The cells as the table defines them: roll in degrees to 3 decimals, the sysids in order.
    last_index, last_att = stand.attitudes[-1]
    assert [float(r[VEHICLE_COLUMNS.index("roll_deg")]) for r in rows[-n:]] == \
        [round(v, 3) for v in np.degrees(last_att[:, 0]).tolist()]
    assert [int(r[VEHICLE_COLUMNS.index("sysid")]) for r in rows[-n:]] == stand.station.sysids
    for _ in range(3 * ROWS_PER_WRITE // n + 1):  # past a few writes, then a partial buffer
        stand.step(stand.station.sysids)
    stand.recorder.close()
    assert len(_rows(tmp_path / "metrics.csv")) == stand.cycles * n
    assert len(_rows(tmp_path / "formation.csv")) == stand.cycles


def test_a_table_that_cannot_be_written_fails_through_the_guard_when_its_buffer_is_drained(tmp_path):
    os.symlink("/dev/full", tmp_path / "metrics.csv")  # every flush answers ENOSPC
    failures = []
    guard = LogGuard(lambda name, exc: failures.append((name, exc.errno)))
    stand = Stand(tmp_path, guard)
    for _ in range(5):
        stand.step(stand.station.sysids)
    assert failures == []  # still buffered
    stand.recorder.flush()
    assert failures == [("metrics.csv", errno.ENOSPC)]
    for _ in range(2 * ROWS_PER_WRITE):  # later writes of that table are dropped, the other goes on
        stand.step(stand.station.sysids)
    stand.recorder.close()
    assert failures == [("metrics.csv", errno.ENOSPC)] and guard.dropped["metrics.csv"] > 0
    assert len(_rows(tmp_path / "formation.csv")) == stand.cycles


def test_telemetry_kept_as_floats_reads_back_as_read_only_arrays():
    stand = Stand(None)
    stand.step([1])
    t = stand.fleet.vehicles[1]
    assert t.p_local_ned_m.tolist() == list(t.position_local_ned_m)
    assert t.v_ned_m_s.tolist() == [0.5, -0.5, 0.0] and t.attitude_rad.tolist() == list(t.attitude_rpy_rad)
    first = t.p_local_ned_m
    assert t.p_local_ned_m is first  # built once per message
    with pytest.raises(ValueError):
        first[0] = 0.0  # the state is the tuple: writing into a view of it would be lost
    stand.step([1])
    assert t.p_local_ned_m is not first and t.p_local_ned_m.tolist() == list(t.position_local_ned_m)
    t.p_local_ned_m = np.array([1.0, 2.0, 3.0])
    assert t.position_local_ned_m == (1.0, 2.0, 3.0)
    p, _, z, _ = stand.fleet.snapshot([1, 2], stand.sched.time())
    spawn = stand.scenario.vehicles[0].spawn_ne_m
    assert p[0].tolist() == [1.0 + spawn[0], 2.0 + spawn[1]] and z[0] == 3.0
    assert math.isnan(p[1, 0]) and math.isnan(z[1])  # never heard


class _Heartbeat(mavlink.MAVLink_heartbeat_message):
    """A message object of a class the dispatch table does not list (an application subclass)."""


def test_a_message_of_another_class_is_dispatched_by_its_type_name():
    fleet = Fleet(VirtualScheduler())
    msg = _Heartbeat(2, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3, 3)
    msg.pack(Sender(9, 1).mav)  # sets the header (source ids) as a decoded message has it
    fleet.handle([msg], ("127.0.0.1", 14590), None)
    assert fleet.vehicles[9].mode == "GUIDED" and fleet.vehicles[9].profile == "ardupilot"


def test_cells_turned_into_text_once_are_the_bytes_csv_writes():
    import io

    from gcs.runlog import _cell, _fmt
    rng = np.random.default_rng(3)
    values = [_fmt(float(v)) for v in rng.normal(0.0, 300.0, 500)] + [_fmt(np.float64(12.345678)), 0.0, -0.0, 7, ""]

    def text(row):
        out = io.StringIO()
        csv.writer(out).writerow(row)
        return out.getvalue()
    assert text(values) == text([_cell(v) for v in values])
