"""gcs/session.py on the virtual clock, driven directly (no vehicles: the station waits for them)
or through run_batch: how a run ends when a log, the summary file or the flight itself fails.
The end-to-end tests (tests/system/test_shutdown_keeps_logs.py, test_gcs_realtime.py) cover the same paths with vehicles."""
from __future__ import annotations

import csv
import errno
import json
import os

import pytest

from gcs.fleet import Fleet
from gcs.outcome import EXIT_LOG_ERROR, exit_status
from gcs.rundir import make_run_dir
from gcs.runlog import VEHICLE_COLUMNS
from gcs.scenario import load
from gcs.session import RunSession, link_totals
from protocol.clock import VirtualScheduler
from protocol.netsim import DEFAULT_EPOCH_S
from protocol.runner import PathStats
from tools.batch import run_batch

SCENARIO = load("scenarios/paper_4_circle.toml")


def fly_without_vehicles(run_dir, seconds: float = 40.0, **session_args) -> tuple[RunSession, dict]:
    """A session whose station waits for vehicles that never come (it aborts at wait_timeout_s)."""
    session = RunSession(SCENARIO, make_run_dir(run_dir, SCENARIO.name), clock="virtual", **session_args)
    sched = VirtualScheduler()
    session.begin(sched, DEFAULT_EPOCH_S)
    station = session.make_station(sched, Fleet(sched, SCENARIO.geo_origin), lambda track: None)
    station.start()
    while not station.mission.finished and sched.time() < seconds:
        sched.run_for(1.0)
    return session, session.finish()


def test_a_log_failing_mid_run_ends_it_as_log_error_with_a_complete_summary(tmp_path):
    _, normal = fly_without_vehicles(tmp_path / "normal")
    assert normal["ended"] == "aborted" and "log_errors" not in normal  # nobody came

    run_dir = tmp_path / "full"
    run_dir.mkdir()
    os.symlink("/dev/full", run_dir / "formation.csv")
    said = []
    session, summary = fly_without_vehicles(run_dir, flush_every_s=1.0, say=said.append)
    assert summary["ended"] == "log_error" and exit_status(summary) == EXIT_LOG_ERROR
    assert set(summary) == set(normal) | {"log_errors"}  # every other field is still there
    assert summary["log_errors"] == [{"log": "formation.csv", "errno": errno.ENOSPC,
                                      "error": "No space left on device",
                                      "dropped_writes": summary["log_errors"][0]["dropped_writes"]}]
    # The first flush (1 s in) failed: the station stopped waiting at once instead of at 30 s.
    t_s, text = summary["mission"]["events"][-1]
    assert text == "phase done: cannot write formation.csv: No space left on device" and t_s <= 2.0
    assert said == [f"cannot write {run_dir / 'formation.csv'}: No space left on device (errno 28); "
                    f"landing the fleet, the other logs are kept"]
    assert json.loads((run_dir / "summary.json").read_text()) == json.loads(json.dumps(summary))
    with open(run_dir / "metrics.csv", newline="") as f:
        assert next(csv.reader(f)) == VEHICLE_COLUMNS  # the other table was written and closed


def test_a_log_failing_before_the_station_exists_asks_the_driver_to_stop(tmp_path):
    os.symlink("/dev/full", tmp_path / "flight.tlog")
    session = RunSession(SCENARIO, tmp_path, clock="virtual")
    stops = []
    session.on_stop = lambda: stops.append("stop")
    session.tlog.write_frame(DEFAULT_EPOCH_S, b"\xfd" + bytes(20))
    session.tlog.flush()
    assert stops == ["stop"] and session.guard.failed("flight.tlog")
    assert session.finish() == {}  # nothing flew: no summary, the logs closed
    assert not (tmp_path / "summary.json").exists()


def test_a_summary_file_that_cannot_be_written_is_in_the_returned_summary(tmp_path):
    (tmp_path / "summary.json").mkdir()  # os.replace cannot put a file there
    _, summary = fly_without_vehicles(tmp_path)
    assert [e["log"] for e in summary["log_errors"]] == ["summary.json"]
    assert summary["log_errors"][0]["errno"] == errno.EISDIR
    assert exit_status(summary) == EXIT_LOG_ERROR  # not "aborted" (1): the record of the run is missing
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_an_exception_in_a_batch_flight_still_leaves_closed_logs_and_a_summary_that_says_so(tmp_path):
    def broken_observer(result):
        if result.station.mission.phase == "formation":
            raise ZeroDivisionError("observer broke in formation flight")

    scenario = SCENARIO.with_overrides(duration_s=5.0)
    with pytest.raises(ZeroDivisionError):
        run_batch(scenario, tmp_path, observe=broken_observer)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ended"] == "error" and summary["clock"] == "virtual"
    assert summary["error"] == "ZeroDivisionError: observer broke in formation flight"
    assert summary["mission"]["phase"] == "formation" and len(summary["vehicles"]) == scenario.n
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert all(len(r) == len(VEHICLE_COLUMNS) for r in rows) and rows[-1][1] == "formation"


class Counted:
    def __init__(self, pairs, lost_by_sequence=None) -> None:
        self.pairs, self.lost = pairs, lost_by_sequence

    def path_stats(self):
        return self.pairs

    def lost_by_sequence(self):
        return self.lost


def test_link_totals_sum_the_directions_and_weigh_latency_by_delivered_datagrams():
    a_up, a_down = PathStats(sent=10, delivered=8, lost=2, delay_sum_s=0.08), PathStats(sent=5, delivered=5)
    b_up = PathStats(sent=4, delivered=4, duplicated=1, delay_sum_s=0.4)
    totals = link_totals(Counted([(a_up, a_down), (b_up, None)]))
    assert totals["uplink"] == {"sent": 14, "received": 12, "lost": 2, "duplicated": 1,
                                "mean_latency_ms": round(0.48 / 12 * 1e3, 3)}
    assert totals["downlink"] == {"sent": 5, "received": 5, "lost": 0, "duplicated": 0, "mean_latency_ms": 0.0}
    assert link_totals(Counted([], lost_by_sequence=3))["downlink"] == {
        "sent": 0, "received": 0, "lost": 0, "duplicated": 0, "mean_latency_ms": 0.0, "lost_by_sequence": 3}


def test_formation_batch_exits_4_on_an_unexpected_error_with_its_logs_closed(tmp_path, capsys):
    """As `gcs` does (gcs/outcome.py): a link plug-in (user code) that raises in formation flight."""
    from tests.system.test_shutdown_keeps_logs import scenario_file
    from tools.formation_cli import main as formation

    path = scenario_file(tmp_path, '[links.default.uplink]\nmodel = "tests.faulty_link:RaisesAfter"\nafter_s = 9.0\n')
    rc = formation(["batch", str(path), "--out", str(tmp_path / "run"), "--no-plots", "--duration", "5"])
    err = capsys.readouterr().err
    assert rc == 4, err
    assert f"formation: unexpected error; logs closed in {tmp_path / 'run'}" in err and "broken at t = 9" in err
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["ended"] == "error" and summary["error"].startswith("RuntimeError: faulty_link plug-in")
