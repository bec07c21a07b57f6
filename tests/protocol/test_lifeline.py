"""protocol.lifeline (a pipe only the parent writes to: EOF = the parent is gone) and what
vehicle-sim does when it closes (vehicle_sim.orphaned)."""
import asyncio
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from protocol.clock import VirtualScheduler
from protocol.lifeline import Lifeline, check_fd, watch
from tests.helpers import free_consecutive_ports, realtime_test
from vehicle_sim.orphaned import wind_down

ROOT = Path(__file__).resolve().parents[2]


@realtime_test(timeout_s=5.0)
async def test_cutting_the_lifeline_is_seen_by_the_watcher_once():
    line = Lifeline()
    childs_copy = os.dup(line.child_fd)  # what pass_fds gives a child
    line.started()
    gone = asyncio.Event()
    calls = []
    watch(asyncio.get_running_loop(), childs_copy, lambda: (calls.append(1), gone.set()))
    await asyncio.sleep(0.05)  # loop turns: nothing yet, the write end is open
    assert not calls
    line.cut()
    await gone.wait()
    await asyncio.sleep(0.05)
    assert calls == [1]
    line.cut()  # idempotent
    os.close(childs_copy)


def test_a_descriptor_that_is_not_a_pipe_is_refused_with_what_to_do(tmp_path):
    with pytest.raises(ValueError, match="not an open file descriptor.*pass_fds"):
        check_fd(987)
    with open(tmp_path / "f", "w") as f:
        with pytest.raises(ValueError, match="not a pipe"):
            check_fd(f.fileno())


def autopilots(*states):
    return [SimpleNamespace(armed=armed, on_ground=ground) for armed, ground in states]


def test_wind_down_waits_the_grace_for_flying_vehicles_and_no_longer():
    sched, why = VirtualScheduler(), []
    aps = autopilots((True, False), (False, True))
    wind_down(sched, aps, 5.0, lambda text: why.append((sched.time(), text)))
    sched.run_for(10.0)
    assert why == [(5.0, "stopped after the 5 s grace with 1 of 2 vehicles still armed")]


def test_wind_down_ends_once_every_vehicle_is_disarmed_on_the_ground():
    sched, why = VirtualScheduler(), []
    aps = autopilots((True, False), (False, True))
    wind_down(sched, aps, 5.0, lambda text: why.append((sched.time(), text)))
    sched.call_at(2.0, lambda: aps[0].__dict__.update(armed=False, on_ground=True))  # its failsafe landed it
    sched.run_for(10.0)
    assert len(why) == 1 and why[0][0] == pytest.approx(2.0, abs=0.11)
    assert why[0][1] == "all 2 vehicles disarmed on the ground"


def test_vehicle_sim_on_the_ground_stops_as_soon_as_its_lifeline_is_cut():
    line = Lifeline()
    base = free_consecutive_ports(2, first=28000 + 8 * (os.getpid() % 200))  # clear of other worktrees' tests
    sim = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "1", "--quiet", "--gcs-port", str(base),
                            "--vehicle-port", str(base + 1), "--duration", "60", "--lifeline-fd", str(line.child_fd)],
                           cwd=ROOT, pass_fds=[line.child_fd], stderr=subprocess.PIPE, text=True)
    line.started()
    line.cut()  # as if we had been killed
    try:
        _, err = sim.communicate(timeout=30)  # imports take most of it; the 60 s --duration would fail this
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.communicate()
    assert sim.returncode == 0, err
    assert err == (f"vehicle-sim: the process that started it is gone (lifeline fd {line.child_fd} closed); "
                   f"all 1 vehicles disarmed on the ground\n")


def test_vehicle_sim_refuses_a_lifeline_that_is_no_pipe():
    out = subprocess.run([sys.executable, "-m", "vehicle_sim", "--count", "1", "--lifeline-fd", "987"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.startswith("vehicle-sim: --lifeline-fd 987: not an open file descriptor")
