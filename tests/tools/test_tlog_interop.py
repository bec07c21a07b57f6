"""The .tlog of a real run, read by pymavlink's own tools: `mavlogdump.py` (text and CSV) and
`mavutil.mavlink_connection`. The expected values never come from reading the tlog ourselves:
counts come from what the other end of each link counted on receipt (the vehicles count what the
ground station sent them, the ground station what each vehicle sent), setpoints and positions from
the station's metrics.csv, times from the run's virtual clock.

One short batch run (paper_4_circle, 3 s of formation, virtual clock, ideal links) serves all tests.
tests/protocol/test_recording.py covers the writer's byte layout on hand-made packets; this is the whole chain.
"""
from __future__ import annotations

import bisect
import csv
import os
import re
import subprocess
import sys
from collections import Counter

import pytest

from gcs.scenario import load
from protocol.codec import mavlink
from protocol.modes import mode_name
from protocol.netsim import DEFAULT_EPOCH_S
from tools.batch import run_batch

MASK_POSITION, MASK_POSITION_VELOCITY = 0x0DF8, 0x0DC0  # DESIGN.md section 4
CSV_DIGITS_TOL = 2e-4  # metrics.csv keeps 4 decimals


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=3.0)
    result = run_batch(scenario, tmp_path_factory.mktemp("tlog-run"))
    assert result.summary["mission"]["phase"] == "done"
    assert result.summary["links"]["uplink"]["lost"] == result.summary["links"]["downlink"]["lost"] == 0
    return result


def type_names(by_msgid: Counter) -> Counter:
    return Counter({mavlink.mavlink_map[msgid].msgname: n for msgid, n in by_msgid.items()})


def received_by_vehicle(flown) -> dict[int, Counter]:
    """What each vehicle got from the ground station, by type, as the vehicle counted it."""
    out = {}
    gcs = flown.station.scenario.gcs  # our ids: the scenario's [gcs]
    for ep in flown.host.endpoints:
        out[ep.system_id] = type_names(ep.peers[(gcs.system_id, gcs.component_id)].by_type)
    return out


def received_from_vehicle(flown) -> dict[int, Counter]:
    """What the ground station got from each vehicle, by type, as its endpoint counted it on receipt."""
    out = {}
    for sysid, track in flown.station.fleet.vehicles.items():
        out[sysid] = type_names(track.runner.endpoint.peers[(sysid, 1)].by_type)
    return out


def mavlogdump(*args: str) -> str:
    # TZ=UTC: the text format prints local time.
    proc = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", *args], capture_output=True,
                          text=True, timeout=60, env=dict(os.environ, TZ="UTC"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def run_us(t_unix_s: float) -> int:
    """A log time as whole µs of run time (the tlog stores µs; a float UNIX time resolves ~0.24 µs)."""
    return round((t_unix_s - DEFAULT_EPOCH_S) * 1e6)


def metrics_rows(flown) -> list[dict[str, str]]:
    """metrics.csv; its t_s counts from the station's first cycle (mission.started_s on the run clock)."""
    with open(flown.run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


TEXT_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d\d): (\w+) \{.*\} srcSystem=(\d+) srcComponent=(\d+)$")


def test_mavlogdump_text_lists_every_packet_each_end_received(flown):
    out = mavlogdump("--show-source", str(flown.run_dir / "flight.tlog"))
    counts: dict[int, Counter] = {}
    stamps = []
    for line in out.splitlines():
        m = TEXT_LINE.match(line)
        assert m, f"mavlogdump line not in its text format: {line[:200]}"
        stamps.append(m.group(1))
        counts.setdefault(int(m.group(3)), Counter())[m.group(2)] += 1

    from_vehicles = received_from_vehicle(flown)
    to_vehicles = received_by_vehicle(flown)
    gcs_sysid = flown.station.scenario.gcs.system_id
    assert set(counts) == {1, 2, 3, 4, gcs_sysid}
    for sysid, expected in from_vehicles.items():
        assert counts[sysid] == expected, sysid
        # ...and that is all the vehicle sent: nothing lost between it and the log.
        assert sum(expected.values()) == flown.host.endpoints[sysid - 1].packets_sent
    sent_by_gcs = sum(to_vehicles.values(), Counter())
    assert counts[gcs_sysid] == sent_by_gcs
    assert counts[gcs_sysid]["SET_POSITION_TARGET_LOCAL_NED"] == flown.station.setpoints_sent
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "COMMAND_ACK"} <= set(counts[1])
    assert {"HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"} <= set(counts[gcs_sysid])
    # Local time of the run's virtual clock: t = 0 is 2026-01-01T00:00:00Z.
    assert stamps == sorted(stamps)
    assert stamps[0].startswith("2026-01-01 00:00:0") and stamps[-1] <= "2026-01-01 00:00:%05.2f" % (
        flown.network.scheduler.time() + 0.01)


def test_mavlogdump_csv_setpoints_are_the_targets_the_station_computed(flown):
    name = "SET_POSITION_TARGET_LOCAL_NED"
    out = mavlogdump("--format", "csv", "--types", name, str(flown.run_dir / "flight.tlog"))
    reader = csv.DictReader(out.splitlines())
    rows = [{k.removeprefix(name + "."): float(v) for k, v in row.items()} for row in reader]
    assert len(rows) == flown.station.setpoints_sent

    spawn = {v.sysid: v.spawn_ne_m for v in flown.station.scenario.vehicles}
    t0_s = flown.station.mission.started_s
    metrics = {(int(r["sysid"]), round((t0_s + float(r["t_s"])) * 1000)): r for r in metrics_rows(flown)}
    per_vehicle, formation = Counter(), 0
    for sp in rows:
        sysid, t_ms = int(sp["target_system"]), int(sp["time_boot_ms"])
        per_vehicle[sysid] += 1
        # The tlog time is the run's clock; time_boot_ms is the same clock in whole ms.
        assert 0 <= run_us(sp["timestamp"]) - t_ms * 1000 <= 1000  # both truncate to whole ms
        row = metrics.get((sysid, t_ms)) or metrics[(sysid, t_ms + 1)]  # int() truncates, the csv rounds
        assert (sp["target_component"], sp["coordinate_frame"]) == (1, mavlink.MAV_FRAME_LOCAL_NED)
        assert sp["z"] == pytest.approx(-flown.station.scenario.altitude_m)
        if row["phase"] == "formation" and row["target_x_m"]:
            formation += 1
            assert sp["type_mask"] == MASK_POSITION_VELOCITY, (sp, row)
            # The station's common-frame target, in the vehicle's own local frame (origin = its spawn).
            assert sp["x"] == pytest.approx(float(row["target_x_m"]) - spawn[sysid][0], abs=CSV_DIGITS_TOL)
            assert sp["y"] == pytest.approx(float(row["target_y_m"]) - spawn[sysid][1], abs=CSV_DIGITS_TOL)
        else:
            assert sp["type_mask"] == MASK_POSITION and (sp["vx"], sp["vy"]) == (0, 0)
    assert per_vehicle == Counter({s: c[name] for s, c in received_by_vehicle(flown).items()})
    n, rate_hz = len(spawn), 1 / flown.station.period_s
    assert formation == pytest.approx(n * rate_hz * flown.station.scenario.duration_s, abs=n)
    assert [r["timestamp"] for r in rows] == sorted(r["timestamp"] for r in rows)


def test_mavutil_reads_positions_and_modes_the_station_saw_on_the_run_clock(flown, read_with_mavutil):
    msgs = read_with_mavutil(flown.run_dir / "flight.tlog")
    assert len(msgs) == sum(sum(c.values()) for c in received_from_vehicle(flown).values()) + sum(
        sum(c.values()) for c in received_by_vehicle(flown).values())
    stamps = [m._timestamp for m in msgs]
    assert stamps == sorted(stamps)
    assert DEFAULT_EPOCH_S <= stamps[0] and stamps[-1] <= DEFAULT_EPOCH_S + flown.network.scheduler.time()

    spawn = {v.sysid: v.spawn_ne_m for v in flown.station.scenario.vehicles}
    gcs_sysid = flown.station.scenario.gcs.system_id
    positions: dict[int, list] = {}
    modes: dict[int, list[str]] = {}
    for m in msgs:
        sysid = m.get_srcSystem()
        if m.get_type() == "LOCAL_POSITION_NED":
            # Vehicle clocks start with the run: the log time is time_boot_ms plus the sub-ms rest.
            assert 0 <= run_us(m._timestamp) - m.time_boot_ms * 1000 <= 1000
            positions.setdefault(sysid, []).append(m)
        elif m.get_type() == "HEARTBEAT" and sysid != gcs_sysid:
            name = mode_name(m.autopilot, m.custom_mode)
            if not modes.get(sysid) or modes[sysid][-1] != name:
                modes.setdefault(sysid, []).append(name)
        elif m.get_type() == "HEARTBEAT":
            assert (m.type, m.autopilot) == (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID)

    # Each metrics row holds the newest LOCAL_POSITION_NED the station had at that time, in the common frame.
    # One that arrived at the very µs of the cycle may have come just before it or just after.
    arrival_us = {s: [run_us(p._timestamp) for p in ps] for s, ps in positions.items()}
    checked = 0
    seen_modes: dict[int, list[str]] = {}
    t0_s = flown.station.mission.started_s
    for row in metrics_rows(flown):
        sysid, t_us = int(row["sysid"]), round((t0_s + float(row["t_s"])) * 1e6)
        if not seen_modes.get(sysid) or seen_modes[sysid][-1] != row["mode"]:
            seen_modes.setdefault(sysid, []).append(row["mode"])
        before = bisect.bisect_left(arrival_us[sysid], t_us)
        upto = bisect.bisect_right(arrival_us[sysid], t_us)
        candidates = positions[sysid][max(before - 1, 0):upto]
        if not row["x_m"] or not candidates:
            continue
        logged = {(round(p.x + spawn[sysid][0], 4), round(p.y + spawn[sysid][1], 4), round(p.z, 4)) for p in candidates}
        held = (float(row["x_m"]), float(row["y_m"]), float(row["z_m"]))
        assert any(pos == pytest.approx(held, abs=CSV_DIGITS_TOL) for pos in logged), (sysid, row["t_s"], logged)
        checked += 1
    assert checked > 0.9 * len(metrics_rows(flown))
    # The modes the log shows are the ones the station went through (the log runs on past the last row).
    for sysid, names in seen_modes.items():
        assert modes[sysid][:len(names)] == names, sysid
        assert {"OFFBOARD", "AUTO.LAND"} <= set(names), names
