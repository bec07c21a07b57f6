"""The multi-vehicle host: layout, several hosts per fleet, the command line, clean shutdown."""
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from protocol import layout
from protocol.clock import VirtualScheduler
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.netsim import VirtualNetwork
from vehicle_sim.autopilot import StateRows
from vehicle_sim.fleet import Fleet
from vehicle_sim.host import HostConfig, VehicleHost

ROOT = Path(__file__).resolve().parents[2]


def test_port_layout_never_collides_for_a_full_network():
    gcs = [layout.gcs_port(i) for i in range(layout.MAX_VEHICLES)]
    veh = [layout.vehicle_port(i) for i in range(layout.MAX_VEHICLES)]
    assert len(set(gcs + veh)) == 2 * layout.MAX_VEHICLES
    assert (gcs[0], veh[0], gcs[39], veh[39]) == (14540, 14580, 14579, 14619)  # PX4 SITL's own
    assert max(gcs + veh) < 32768  # below Linux's ephemeral range
    with pytest.raises(ValueError, match="0..253"):
        layout.gcs_port(254)


def test_two_hosts_serve_one_fleet_with_distinct_ids():
    sched = VirtualScheduler()
    net = VirtualNetwork(sched)
    hosts = [VehicleHost(HostConfig(count=2, first_index=0), sched),
             VehicleHost(HostConfig(count=2, first_index=2, spawn_ned=[[10, 0, 0], [10, 3, 0]]), sched)]
    gcs = Endpoint(EndpointConfig(255, 190))
    first = ("127.0.0.1", layout.gcs_port(0))
    net.attach(gcs, first)
    for i in range(1, 4):
        net.alias(("127.0.0.1", layout.gcs_port(i)), first)
    for h in hosts:
        h.attach_virtual(net)
        h.start()
    sched.run_until(2.0)
    assert sorted(gcs.peers) == [(1, 1), (2, 1), (3, 1), (4, 1)]
    assert gcs.peers[(3, 1)].address == ("127.0.0.1", layout.vehicle_port(2))


def test_telemetry_reads_the_rows_its_host_converted_for_the_tick():
    """StateRows: live reads between ticks; the host's one conversion during a tick (so every
    provider of that tick sees the same numbers); every autopilot of a host reads the host's."""
    f = Fleet(2, spawn_ned=[[0.0, 0.0, 0.0], [3.0, 0.0, -2.0]])
    rows = StateRows(f.state)
    assert rows.row(1) == f.state[1].tolist() and type(rows.row(1)[0]) is float
    rows.rows = f.state.tolist()
    f.p_ned[1] = [5.0, 5.0, -5.0]  # during the tick the conversion is what is read
    assert rows.row(1)[:3] == [3.0, 0.0, -2.0]
    rows.rows = None
    assert rows.row(1)[:3] == [5.0, 5.0, -5.0]
    sched = VirtualScheduler()
    host = VehicleHost(HostConfig(count=3), sched)
    assert all(ap._state_rows is host.state_rows for ap in host.autopilots)
    host.start()
    sched.run_until(0.05)
    assert host.state_rows.rows is None  # only held while the endpoints are polled
    assert host.autopilots[2].local_position_ned(sched.time()).x == 0.0


def test_host_config_errors_are_clear():
    with pytest.raises(ValueError, match="exceed the 254"):
        HostConfig(count=10, first_index=250)
    with pytest.raises(ValueError, match="autopilot must be one of"):
        HostConfig(count=1, autopilot="inav")
    with pytest.raises(ValueError, match="2 spawn points given for 3"):
        HostConfig(count=3, spawn_ned=[[0, 0, 0], [1, 0, 0]])
    with pytest.raises(ValueError, match="no MAVLink message called 'LOCAL_POS'"):
        HostConfig(count=1, rates_hz={"LOCAL_POS": 5})


def run_cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "vehicle_sim", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_cli_help_and_errors():
    help_text = run_cli("--help").stdout
    assert "--count" in help_text and "14580" in help_text and "--shared" in help_text
    bad = run_cli("--count", "300")
    assert bad.returncode == 2 and "--count must be 1..254" in bad.stderr
    bad = run_cli("--count", "2", "--spawn", "0,0;1")
    assert bad.returncode == 2 and "--spawn point 2" in bad.stderr
    bad = run_cli("--count", "1", "--param", "NO_SUCH_PARAM=1", "--duration", "1")
    assert bad.returncode == 2 and "unknown parameter 'NO_SUCH_PARAM'" in bad.stderr


def test_cli_port_in_use_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        bad = run_cli("--count", "1", "--vehicle-port", str(port), "--duration", "1")
    assert bad.returncode == 2 and "cannot open the vehicle ports" in bad.stderr
