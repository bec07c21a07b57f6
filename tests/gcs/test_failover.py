"""Leader failover: a follower takes over r(t) when the leader's link is cut, deterministically."""
import numpy as np
import pytest

from gcs.failover import Failover, FailoverSpec
from gcs.scenario import ScenarioError, from_dict, load
from tools.batch import run_batch

OUTAGE = [[40.0, 70.0]]  # run time: the formation phase starts at ~5 s


def scenario_with(failover: dict | None):
    base = load("scenarios/paper_4_circle.toml")
    changes = {"duration_s": 100.0, "links": {"default": {}, "vehicle": {"1": {"outages": OUTAGE}}}}
    if failover is not None:
        from gcs.failover import FailoverSpec as Spec
        changes["failover"] = Spec(**failover)
    return base.with_overrides(**changes)


def errors_during_outage(result):
    rec = result.station.recorder
    t = np.array(rec.t_formation)
    err = np.array(rec.errors)
    start = result.station.mission.formation_start_s
    window = (t > OUTAGE[0][0] - start + 10) & (t < OUTAGE[0][1] - start)
    followers = err[window][:, 1:]
    return float(np.sqrt(np.nanmean(followers ** 2)))


def test_failover_promotes_a_follower_and_keeps_tracking_the_reference():
    result = run_batch(scenario_with({"enabled": True, "rule": "lowest_sysid", "lost_after_s": 1.0}), write=False)
    report = result.summary["failover"]
    texts = [text for _, text in report["events"]]
    assert any("leader 1 lost: 2 promoted" in t for t in texts), texts
    assert any("leader 1 back: rejoins as a follower" in t for t in texts), texts
    assert report["leaders_now"] == [2]
    assert len(report["reform_times_s"]) == 1 and report["reform_times_s"][0] < 20.0
    without = run_batch(scenario_with(None), write=False)
    # With nobody receiving r(t) the followers stop tracking it; with failover they keep on.
    assert errors_during_outage(result) < 0.5
    assert errors_during_outage(without) > 2 * errors_during_outage(result)
    assert result.summary["mission"]["phase"] == "done"


def test_failover_is_deterministic_for_a_seed():
    spec = {"enabled": True, "rule": "nearest_to_reference", "lost_after_s": 1.0, "rejoin": "leader"}
    a = run_batch(scenario_with(spec), write=False).summary
    b = run_batch(scenario_with(spec), write=False).summary
    assert a["failover"] == b["failover"] and a["formation_rms_error_m"] == b["formation_rms_error_m"]
    assert a["failover"]["leaders_now"] == [1]  # rejoin = leader: the old leader leads again
    assert any("leads again" in text for _, text in a["failover"]["events"])


def test_rules_choose_as_documented():
    sysids = [1, 2, 3, 4]
    p = np.array([[0, 5], [-2, 3], [0, 1], [2, 3]], float)
    biases = np.array([[0, 2], [-2, 0], [0, -2], [2, 0]], float)
    r = np.array([0.0, 3.0])
    ages = np.array([9.0, 0.1, 0.1, 0.1])  # the leader (1) is stale
    leaders = np.array([True, False, False, False])
    for rule, order, expected in (("lowest_sysid", (), 2), ("order", (4, 3), 4), ("nearest_to_reference", (), 3)):
        if rule == "nearest_to_reference":
            p = p.copy()
            p[1] += [1.0, 0.0]  # 2 and 4 off their slot, 3 exactly on it
            p[3] += [0.5, 0.0]
        f = Failover(FailoverSpec(True, rule, order), sysids, leaders)
        now = f.update(10.0, p, ages, r, biases)
        assert list(np.nonzero(now)[0] + 1) == [expected], rule


def test_failover_config_errors():
    data = {"vehicles": [{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0], "leader": True},
                         {"spawn_ne_m": [2, 0], "bias_ne_m": [2, 0]}]}
    with pytest.raises(ScenarioError, match="failover.rule: must be one of"):
        from_dict({**data, "failover": {"enabled": True, "rule": "random"}})
    with pytest.raises(ScenarioError, match="failover.order: no vehicle with sysid 9"):
        from_dict({**data, "failover": {"rule": "order", "order": [9]}})
    with pytest.raises(ScenarioError, match="failover.delay: unknown key"):
        from_dict({**data, "failover": {"delay": 1}})
