"""The predictor's gains, asked of each vehicle by its autopilot's parameter names."""
import math

from gcs.delay import TrackingModel
from gcs.fleet import ARDUPILOT, PX4, UNKNOWN, VehicleTrack
from gcs.vehicle_model import MAX_REQUESTS, REQUEST_EVERY_S, VehicleModels
from protocol.codec import mavlink

REAL32, INT32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32


def value(name: str, v: float, param_type: int = REAL32):
    return mavlink.MAVLink_param_value_message(name.encode(), v, param_type, 100, 0)


def test_asks_by_the_autopilots_names_until_answered_then_stops():
    models = VehicleModels()
    px4, ardu = VehicleTrack(1, profile=PX4), VehicleTrack(2, profile=ARDUPILOT)
    asked = [m.param_id for m in models.requests(px4, 0.0)]
    assert sorted(asked) == ["MPC_ACC_HOR_MAX", "MPC_XY_P", "MPC_XY_VEL_P_ACC"]
    assert sorted(m.param_id for m in models.requests(ardu, 0.0)) == ["PSC_POSXY_P", "PSC_VELXY_P"]
    assert models.requests(px4, REQUEST_EVERY_S / 2) == []  # not again so soon
    models.heard(px4, value("MPC_XY_P", 1.2))
    models.heard(px4, value("MPC_XY_VEL_P_ACC", 4.0))
    assert [m.param_id for m in models.requests(px4, REQUEST_EVERY_S)] == ["MPC_ACC_HOR_MAX"]
    models.heard(px4, value("MPC_ACC_HOR_MAX", 3.0))
    assert models.requests(px4, 10 * REQUEST_EVERY_S) == []
    assert models.model(1) == TrackingModel(1.2, 4.0, 3.0)
    assert models.report(1)["from_vehicle"] == ["accel_max_m_s2", "position_gain_1_s", "velocity_gain_1_s"]
    assert models.requests(VehicleTrack(3, profile=UNKNOWN), 0.0) == []


def test_a_vehicle_that_never_answers_is_asked_a_bounded_number_of_times_and_keeps_the_defaults():
    models = VehicleModels()
    track = VehicleTrack(1, profile=PX4)
    rounds = sum(1 for k in range(100) if models.requests(track, k * REQUEST_EVERY_S))
    assert rounds == MAX_REQUESTS
    assert models.model(1) == TrackingModel() and models.report(1)["from_vehicle"] == []


def test_implausible_or_mistyped_values_are_not_believed():
    models = VehicleModels()
    track = VehicleTrack(1, profile=PX4)
    for bad in (value("MPC_XY_P", 0.0), value("MPC_XY_P", -1.0), value("MPC_XY_P", math.nan),
                value("MPC_XY_P", 1e9), value("MPC_XY_P", 2.0, INT32), value("MPC_XY_PX", 2.0)):
        models.heard(track, bad)
    assert models.model(1) == TrackingModel()
