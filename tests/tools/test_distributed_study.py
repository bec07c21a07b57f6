"""The distributed-vs-centralized study's core on a tiny plan: every group flies, the true-state measure
sees the ground-station outage in centralized mode (OFFBOARD lost, failsafe) and not in distributed."""
import numpy as np

from tools.studies import distributed_study as ds


def tiny_plan() -> ds.Plan:
    return ds.Plan(duration_s=8.0, seeds=1, paper_duration_s=8.0, scenarios=("paper_4_circle",),
                   sweep_scenarios=("paper_4_circle",), gcs_delays_ms=(0, 100), gcs_losses=(0.0,), outages_s=(0.0, 2.0),
                   mesh_delays_ms=(0,), mesh_losses=(0.0,), distance_loss_at_range=(0.0,), comm_ranges_m=(4.0,),
                   mesh_rates_hz=(10.0,))


def test_tiny_study_shape_and_the_outage_seen_from_the_true_states(tmp_path):
    plan = tiny_plan()
    records = ds.run_plan(plan, jobs=1, cache=tmp_path, log=lambda *a, **k: None)
    groups = {(r["task"]["group"], r["task"]["mode"]) for r in records}
    for mode in ds.MODES:
        for group in ("paper", "baseline", "gcs_delay", "gcs_loss", "gcs_outage", "gcs_loss_30s", "gcs_loss_30s_dll"):
            assert (group, mode) in groups
    assert ("mesh_outage", "distributed") in groups and ("mesh_outage", "centralized") not in groups
    assert set(plan.formation_start_s) == set(ds.MODES)
    base = next(r for r in records if r["task"]["group"] == "baseline" and r["task"]["mode"] == "distributed")
    t = np.asarray(base["true"]["t_formation_s"])
    assert len(t) > 50 and np.all(np.diff(t) > 0) and t[-1] <= 8.0 + 1e-6
    assert np.asarray(base["true"]["errors_m"]).shape == (len(t), 4)
    results = ds.summarize(records)
    for mode in ds.MODES:
        p = results["paper"][mode]["paper_4_circle"]
        assert p["n_runs"] == 1 and 0.0 < p["true_rms_m"] < 1.0 and len(p["true_vehicle_rms_m"]) == 4
        assert set(results["paper_4_circle:gcs_delay"][mode]) == {"0", "100"}
        assert results["paper_4_circle:gcs_outage"][mode]["2.0"]["true_rms_outage_window_m"] is not None
    loss = ds.gcs_loss_analysis(records, plan)
    central, onboard = loss["gcs_loss_30s"]["centralized"][0], loss["gcs_loss_30s"]["distributed"][0]
    # Without the ground station the centralized vehicles lose their setpoints and fail safe (COM_OF_LOSS_T 1 s)...
    assert central["left_offboard"] and all("failsafe_position" in c for c in central["autopilot_failsafes"].values())
    assert central["offboard_share_during"] < 1.0
    # ...the distributed ones do not notice.
    assert onboard["left_offboard"] == {} and onboard["offboard_share_during"] == 1.0
    assert abs(onboard["change"]) < 0.1
    # A cached plan is read back, not flown again.
    flown = []
    again = ds.run_plan(tiny_plan(), jobs=1, cache=tmp_path, log=lambda *a, **k: flown.append(a))
    assert flown == [] and [r["task"] for r in again] == [r["task"] for r in records]
