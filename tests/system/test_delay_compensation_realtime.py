"""The delay-aware law in real time: 100 ms each way through `formation linkem`, over real UDP, between
the ground station and four simulated vehicles with clocks of their own, against the batch figure."""
import asyncio
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from gcs.formation import LawParams
from gcs.realtime import RealtimeRun
from gcs.scenario import load, locate
from tests.helpers import free_consecutive_ports
from tools.batch import run_batch

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[2]
DELAY_MS = 100.0
FORMATION_S = 40.0
CLOCKS = {"clock_spread_s": 30.0, "clock_drift_ppm": 50.0}


def scenario():
    base = load(locate("paper_4_circle"))
    return base.with_overrides(duration_s=FORMATION_S, law=LawParams.delay_aware(base.law.sensing_range_m),
                               mission=replace(base.mission, **CLOCKS))


def test_delay_aware_law_holds_the_circle_through_linkem_at_100_ms_each_way(tmp_path):
    sc = scenario()
    n = sc.n
    base = free_consecutive_ports(3 * n)
    listen, vehicle_side, vehicle_port = base, base + n, base + 2 * n
    spawn = ";".join(f"{v.spawn_ne_m[0]},{v.spawn_ne_m[1]}" for v in sc.vehicles)
    procs = [subprocess.Popen(
        [sys.executable, "-m", "vehicle_sim", "--count", str(n), "--spawn", spawn, "--gcs-port", str(vehicle_side),
         "--vehicle-port", str(vehicle_port), "--clock-spread", "30", "--clock-drift", "50", "--clock-seed", "1",
         "--duration", "150", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    for k in range(n):  # one emulated link per vehicle, as the batch run's links.default
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "tools", "linkem", "--listen", f"udpin:127.0.0.1:{listen + k}",
             "--to", f"udpout:127.0.0.1:{vehicle_port + k}?bind=127.0.0.1:{vehicle_side + k}",
             "--uplink", f"delay_ms={DELAY_MS:g}", "--downlink", f"delay_ms={DELAY_MS:g}", "--seed", str(k),
             "--stats-every", "0", "--duration", "150"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True))
    try:
        conns = [f"udpout:127.0.0.1:{listen + k}" for k in range(n)]
        summary = asyncio.run(asyncio.wait_for(RealtimeRun(sc, conns, tmp_path).run(), 120))
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.communicate(timeout=10)
    assert summary["ended"] == "completed", (summary["ended"], summary["mission"]["abort_reason"])
    assert summary["law"]["delay_compensation"] == "predict"
    for v in summary["vehicles"]:
        timing = v["link_timing"]
        # 200 ms of emulated round trip, plus what real sockets, two processes and the loop add.
        assert 195.0 <= timing["rtt_min_ms"] <= 240.0, timing
        assert 95.0 <= timing["uplink_ms"] <= 130.0 and 95.0 <= timing["downlink_ms"] <= 130.0, timing
        assert v["tracking_model"]["from_vehicle"], v["tracking_model"]
    # The same flight on the virtual clock, links.default at 100 ms each way: the band real time must hold.
    batch = run_batch(sc.with_overrides(links={"default": {"delay_ms": DELAY_MS}}), write=False).summary
    rms_rt, rms_batch = summary["formation_rms_error_m"], batch["formation_rms_error_m"]
    assert rms_batch < 0.15
    assert rms_rt <= rms_batch + 0.1, (rms_rt, rms_batch)
