"""The ready-made fault scenarios (scenarios/faults/): each produces the behaviour the vehicles'
failsafe parameters promise, and the formation's outcome is checked."""

from gcs.scenario import load
from tools.batch import run_batch


def fly(name):
    result = run_batch(load(f"scenarios/faults/{name}.toml"), write=False)
    assert result.summary["mission"]["phase"] == "done", result.summary["mission"]
    return result


def vehicle(result, sysid):
    return next(v for v in result.summary["vehicles"] if v["sysid"] == sysid)


def failsafes(result, sysid):
    return {k: v for k, v in result.host.autopilots[sysid - 1].counters.items() if k.startswith("failsafe")}


def test_outage_below_the_offboard_timeout_causes_no_failsafe():
    r = fly("outage_0p5s")
    assert failsafes(r, 2) == {} and vehicle(r, 2)["rejoins"] == 0
    assert r.summary["formation_rms_error_m"] <= 0.3


def test_outage_above_the_offboard_timeout_holds_then_rejoins():
    r = fly("outage_1p5s")
    assert failsafes(r, 2) == {"failsafe_position": 1}  # PX4: COM_OBL_RC_ACT 0 -> Position (holds), no RC needed
    # ... and back to OFFBOARD by itself as soon as setpoints arrive again (failsafe.cpp mode fallback)
    assert r.host.autopilots[1].counters["offboard_regained"] == 1
    assert r.summary["formation_rms_error_m"] <= 0.3  # last 60 s, after the outage


def test_outage_above_the_datalink_timeout_lands_that_vehicle_until_the_link_returns():
    """PX4 v1.14: datalink loss (NAV_DLL_ACT = 3) lands at once (the preset's COM_FAIL_ACT_T = 0), and
    a land failsafe ends when the link returns (failsafe.cpp fromNavDllOrRclActParam: only RTL waits
    for a mode change or disarm): the link is back after 6 s, 1 s into the descent, so vehicle 2
    returns to OFFBOARD and flies on with the others."""
    r = fly("outage_6s")
    ap = r.host.autopilots[1]
    assert failsafes(r, 2) == {"failsafe_position": 1, "failsafe_land": 1}  # offboard loss, then datalink loss
    assert "Failsafe: datalink lost, land" in [text for _, _, text in ap.statustexts]
    assert ap.failsafe is None and ap.counters["offboard_regained"] == 1
    for sysid in (1, 3, 4):
        assert vehicle(r, sysid)["rms_error_m"] <= 0.3


def test_one_direction_loss():
    r = fly("uplink_loss")
    up = r.network.paths[(("127.0.0.1", 14540 + 2), ("127.0.0.1", 14580 + 2))].stats
    down = r.network.paths[(("127.0.0.1", 14580 + 2), ("127.0.0.1", 14540 + 2))].stats
    assert 0.25 < up.lost / up.sent < 0.35 and down.lost == 0
    assert r.summary["formation_rms_error_m"] <= 0.3


def test_burst_loss():
    r = fly("bursts")
    down = r.summary["links"]["downlink"]
    assert 0.06 < down["lost"] / down["sent"] < 0.12
    assert r.summary["formation_rms_error_m"] <= 0.35


def test_reordering():
    r = fly("reorder")
    gcs_peers = [p for runner in r.network.nodes.values() if hasattr(runner, "endpoint") and
                 runner.endpoint.system_id == 255 for p in runner.endpoint.peers.values()]
    assert sum(p.reordered for p in gcs_peers) > 100
    assert sum(t.out_of_order for t in r.station.fleet.vehicles.values()) > 100  # older positions dropped
    # The same delays without reordering: the formation error comes from the delay (mean 60 ms each
    # way costs ~0.45 m here, a finding for the delay study), reordering adds little on top.
    fifo = load("scenarios/faults/reorder.toml")
    fifo = fifo.with_overrides(links={"default": {"delay_ms": 20, "jitter_ms": 80}, "vehicle": {}})
    fifo_rms = run_batch(fifo, write=False).summary["formation_rms_error_m"]
    assert r.summary["formation_rms_error_m"] <= 1.1 * fifo_rms
    assert r.summary["formation_rms_error_m"] < 0.7


def test_duplication():
    r = fly("duplicate")
    assert r.summary["links"]["uplink"]["duplicated"] > 0.05 * r.summary["links"]["uplink"]["sent"]
    vehicle_peers = [p for ap in r.host.autopilots for p in ap.ep.peers.values()]
    assert sum(p.duplicates for p in vehicle_peers) > 100  # seen as duplicates, not as new packets
    assert r.summary["formation_rms_error_m"] <= 0.3
