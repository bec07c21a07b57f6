"""Scenario files: the paper's scenarios load; each kind of mistake is reported with its field."""
from pathlib import Path

import pytest

import scenarios as shipped
from gcs.scenario import ScenarioError, from_dict, load, locate

ROOT = Path(__file__).resolve().parents[2]

MINIMAL = {"vehicles": [{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0], "leader": True},
                        {"spawn_ne_m": [2, 0], "bias_ne_m": [2, 0]}]}


def with_(**changes):
    data = {k: (list(v) if isinstance(v, list) else v) for k, v in MINIMAL.items()}
    data.update(changes)
    return data


@pytest.mark.parametrize("name,n,d", [("paper_4_circle", 4, 3.0), ("paper_4_wide", 4, 8.0),
                                      ("paper_4_bias_change", 4, 6.5), ("paper_6_triangle", 6, 8.5)])
def test_paper_scenarios_load(name, n, d):
    s = load(f"scenarios/{name}.toml")
    assert s.name == name and s.n == n and s.law.sensing_range_m == d
    assert s.leaders.sum() == 1 and s.leaders[0]
    assert s.warnings == ()
    r, r_dot = s.reference().at(0.0)
    assert tuple(r) == pytest.approx((0.0, 3.0)) and tuple(r_dot) == pytest.approx((0.3, 0.0))


def test_defaults_are_filled_in():
    s = from_dict(MINIMAL)
    assert (s.duration_s, s.altitude_m, s.rates.setpoint_hz, s.seed) == (180.0, 5.0, 20.0, 1)
    assert s.law.preset == "default" and s.sysids == [1, 2]
    assert s.as_dict()["law"]["neighbor_mode"] == "hysteresis"


@pytest.mark.parametrize("data,message", [
    ({}, "vehicles: missing"),
    (with_(vehicles=[{"spawn_ne_m": [0, 0], "leader": True}]), r"vehicles\[0\].bias_ne_m: missing"),
    (with_(duration_s="long"), "duration_s: expected a number, got str 'long'"),
    (with_(duration_s=-5), "duration_s: must be > 0"),
    (with_(altitude=5), "altitude: unknown key"),
    (with_(vehicles=[{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0]}, {"spawn_ne_m": [3, 0], "bias_ne_m": [3, 0]}]),
     "vehicles: no leader"),
    (with_(vehicles=[{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0], "leader": "yes"}]),
     r"vehicles\[0\].leader: expected true or false, got 'yes'"),
    (with_(vehicles=[{"spawn_ne_m": [0, 0, 1], "bias_ne_m": [0, 0], "leader": True}]),
     r"vehicles\[0\].spawn_ne_m: expected \[x, y\]"),
    (with_(vehicles=[{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0], "leader": True, "colour": "red"}]),
     r"vehicles\[0\].colour: unknown key"),
    (with_(vehicles=[{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0], "leader": True, "sysid": 3},
                     {"spawn_ne_m": [2, 0], "bias_ne_m": [2, 0], "sysid": 3}]), "sysid 3 is used twice"),
    (with_(vehicles=[{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0], "leader": True},
                     {"spawn_ne_m": [0.2, 0], "bias_ne_m": [2, 0]}]), r"vehicles\[1\].spawn_ne_m: within 0.5 m"),
    (with_(law={"neighbor_mode": "telepathy"}), "law: .*neighbor_mode must be one of"),
    (with_(law={"range": 3}), r"law: unknown key\(s\) \['range'\]"),
    (with_(reference={"type": "spiral"}), "reference.type: unknown reference type 'spiral'"),
    (with_(reference={"type": "circle", "radius_m": "three"}), "reference.radius_m"),
    (with_(rates={"setpoint_hz": 1}), "rates.setpoint_hz: must be > 2"),
    (with_(mission={"autopilot": "inav"}), "mission.autopilot: must be one of px4, ardupilot"),
    (with_(links={"default": {"loss": 1.5}}), "links.default.loss"),
    (with_(links={"default": {"los": 0.1}}), "links.default.los"),
    (with_(links={"vehicle": {"7": {"loss": 0.1}}}), "links.vehicle.7: no vehicle with that sysid"),
    (with_(bias_changes=[{"t_s": 10, "biases_ne_m": [[0, 0]]}]), r"bias_changes\[0\].biases_ne_m: expected 2"),
    (with_(bias_changes=[{"t_s": 10, "transition_s": 10, "biases_ne_m": [[0, 0], [3, 0]]},
                         {"t_s": 15, "biases_ne_m": [[0, 0], [4, 0]]}]), r"bias_changes\[1\].t_s: starts before"),
    (with_(vehicle_params={"COM_OF_LOSS_T": "1"}), "vehicle_params: expected a table of NAME = number"),
])
def test_mistakes_name_the_field(data, message):
    with pytest.raises(ScenarioError, match=message):
        from_dict(data)


def test_sensing_range_leaving_a_vehicle_alone_is_a_warning():
    s = from_dict(with_(law={"sensing_range_m": 1.5}))
    assert len(s.warnings) == 2
    assert "vehicles[1] (sysid 2): no neighbour within the sensing range 1.5 m" in s.warnings[1]
    assert "holds until one comes in range" in s.warnings[1]


def test_a_command_line_names_a_file_or_a_shipped_scenario(tmp_path, monkeypatch):
    assert locate() == ROOT / "scenarios" / "paper_4_circle.toml"
    assert locate("faults/outage_6s") == locate("faults/outage_6s.toml") == ROOT / "scenarios/faults/outage_6s.toml"
    assert "paper_6_triangle" in shipped.names() and len(shipped.names()) == len(list(shipped.DIR.rglob("*.toml")))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper_6_triangle").write_text("")  # a file of that name, here: the file wins
    assert locate("paper_6_triangle") == Path("paper_6_triangle")
    assert load(locate("paper_4_wide")).name == "paper_4_wide"
    for unknown in ("paper_9", "../pyproject", "scenarios/none.toml"):
        with pytest.raises(ScenarioError, match=f"{unknown}: no such file, and no shipped scenario of that name "
                                                r"\(shipped: distributed/mesh_faults_6_triangle, .*faults/bursts, .*paper_6_triangle\)"):
            locate(unknown)


def test_bad_files(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read the scenario file"):
        load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(bad)


def test_per_vehicle_links_merge_over_the_default():
    s = from_dict(with_(links={"default": {"delay_ms": 50, "uplink": {"loss": 0.1}},
                               "vehicle": {"2": {"loss": 0.3, "uplink": {"duplicate": 0.01}}}}))
    assert s.link_config(1) == {"delay_ms": 50, "uplink": {"loss": 0.1}}
    assert s.link_config(2) == {"delay_ms": 50, "loss": 0.3, "uplink": {"loss": 0.1, "duplicate": 0.01}}


def test_the_ground_station_system_id_is_configurable_and_checked():
    assert load("scenarios/paper_4_circle.toml").gcs.system_id == 255
    s = from_dict(with_(gcs={"system_id": 254}))
    assert (s.gcs.system_id, s.gcs.component_id) == (254, 190) and s.as_dict()["gcs"]["system_id"] == 254
    with pytest.raises(ScenarioError, match="gcs.system_id: 2 is also a vehicle's sysid"):
        from_dict(with_(gcs={"system_id": 2}))
    with pytest.raises(ScenarioError, match="gcs: system_id and component_id must be 1..255"):
        from_dict(with_(gcs={"system_id": 300}))
    with pytest.raises(ScenarioError, match="gcs"):
        from_dict(with_(gcs={"sysid": 254}))  # unknown key
    with pytest.raises(ScenarioError, match="also a vehicle"):
        s.with_gcs_system_id(1)


def test_a_ground_station_on_another_system_id_flies_the_fleet():
    from tools.batch import run_batch
    s = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=3.0).with_gcs_system_id(254)
    result = run_batch(s, write=False)
    assert result.summary["mission"]["phase"] == "done"
    for ep in result.host.endpoints:  # every vehicle heard the ground station as system 254 only
        assert (254, 190) in ep.peers and not any(sysid == 255 for sysid, _ in ep.peers)
