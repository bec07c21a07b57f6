"""Seeded total blackouts on the virtual clock: the full ground station and four PX4 vehicles lose
every link at a random moment of the formation phase for a random time long enough for their
failsafes (offboard loss -> land or Position at once, PX4's fallback; datalink loss -> land). Every run must end with every
vehicle landed and disarmed, and the ground station must have noticed and reported each vehicle's
failsafe (summary.json "failsafes", and a mission event)."""
from dataclasses import replace

import numpy as np
import pytest

from gcs.scenario import load
from tools.batch import run_batch

# Non-default failsafe parameters: 0.6 s without setpoints is offboard loss; even seeds then land at
# once (PX4's offboard fallback has no COM_FAIL_ACT_T hold), odd seeds hold in Position and land only
# on 5 s without a GCS heartbeat (datalink loss, after 1.2 s of hold). Fast landings keep each run short.
COMMON = {"COM_OF_LOSS_T": 0.6, "COM_FAIL_ACT_T": 1.2, "NAV_DLL_ACT": 3, "COM_DL_LOSS_T": 5,
          "MPC_LAND_SPEED": 2.5, "MPC_TKO_SPEED": 3.0, "COM_DISARM_LAND": 0.5}
LAND_ON_OFFBOARD_LOSS = {**COMMON, "COM_OBL_RC_ACT": 4}
HOLD_ON_OFFBOARD_LOSS = {**COMMON, "COM_OBL_RC_ACT": 0}
# Formation flight after the link returns: time to hear every vehicle and to bring back those that
# only held (they return to OFFBOARD as soon as setpoints arrive again, or the request is retried 2 s on).
FORMATION_AFTER_OUTAGE_S = 5.0


def blackout(seed: int) -> tuple[float, float]:
    """(start_s, end_s) of the total outage, virtual time; the formation phase starts before 3.5 s."""
    rng = np.random.default_rng(seed)
    start = 4.0 + rng.uniform(0.0, 3.0)
    return start, start + rng.uniform(1.0, 7.5)


def blackout_scenario(seed: int):
    base = load("scenarios/paper_4_circle.toml")
    start, end = blackout(seed)
    return base.with_overrides(
        name=f"blackout_{seed}", seed=seed, altitude_m=2.5,
        vehicle_params=HOLD_ON_OFFBOARD_LOSS if seed % 2 else LAND_ON_OFFBOARD_LOSS,
        links={"default": {"outages": [[start, end]]}, "vehicle": {}},
        duration_s=end + FORMATION_AFTER_OUTAGE_S - 2.0,
        mission=replace(base.mission, land_timeout_s=30.0))


@pytest.mark.parametrize("seed", range(20))
def test_blackout_ends_landed_and_every_failsafe_is_reported(seed):
    scenario = blackout_scenario(seed)
    start, end = blackout(seed)
    result = run_batch(scenario, write=False)
    summary = result.summary
    formation_start = result.station.mission.formation_start_s
    assert formation_start is not None and formation_start < start, summary["mission"]["events"]
    # Every vehicle ends on the ground, disarmed (what the simulator itself says).
    for ap in result.host.autopilots:
        assert not ap.armed and ap.on_ground, (ap.sysid, summary["mission"])
        # the blackout outlasted COM_OF_LOSS_T: each one failed safe (PX4: land, or Position = hold)
        assert ap.counters["failsafe_land"] + ap.counters["failsafe_position"] >= 1
    assert summary["mission"]["phase"] == "done", summary["mission"]
    # The ground station noticed the failsafes it can see once the link is back, and reported them.
    # PX4 leaves no trace of some: a vehicle that held returns to OFFBOARD as soon as setpoints
    # arrive again (failsafe.cpp: the user still means OFFBOARD), and its STATUSTEXT was lost in the
    # blackout. One that landed and disarmed shows OFFBOARD again (UserModeIntention::onDisarm),
    # but disarmed without being told: that the ground station must report.
    t0 = result.station.mission.started_s
    reported = {f["sysid"] for f in summary["failsafes"]}
    down_in_blackout = {ap.system_id for ap in result.host.autopilots
                        if any(text.startswith("Disarmed by") and t <= end for t, _, text in ap.statustexts)}
    assert down_in_blackout <= reported, (down_in_blackout, summary["failsafes"])
    for f in summary["failsafes"]:
        assert start - t0 < f["t_s"] and f["kind"] in ("mode_change", "statustext", "disarmed")
        if f["kind"] == "mode_change":
            assert f["mode"] in ("POSCTL", "AUTO.LOITER", "AUTO.LAND"), f
    # Whoever did not land on its own came back into the formation: by itself, or asked back.
    for ap, vm in zip(result.host.autopilots, result.station.mission.vehicles.values()):
        assert ap.counters["failsafe_land"] >= 1 or vm.rejoins >= 1 or ap.counters["offboard_regained"] >= 1, \
            (ap.sysid, vm.events)
    events = [text for _, text in summary["mission"]["events"]]
    for sysid in reported | down_in_blackout:
        assert any(text.startswith(f"vehicle {sysid} failsafe: ") for text in events), events


def test_the_seeds_cover_offboard_loss_landing_rejoin_and_datalink_loss_landing():
    lengths = np.array([end - start for start, end in map(blackout, range(20))])
    odd = np.arange(20) % 2 == 1
    assert (lengths[~odd] > COMMON["COM_OF_LOSS_T"]).sum() >= 5  # PX4 lands at once on offboard loss
    assert (lengths[odd] > COMMON["COM_DL_LOSS_T"]).sum() >= 3 and (lengths[odd] < COMMON["COM_DL_LOSS_T"]).sum() >= 3
