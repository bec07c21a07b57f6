"""Each vehicle's position-loop gains, read from its own parameters, for the delay predictor.

`gcs.delay` flies a model of every vehicle's horizontal position loop (v_sp = v_ff + K_p e,
a = K_v (v_sp - v), |a| <= a_max). Its gains are the vehicle's: asked for with PARAM_REQUEST_READ
once the vehicle is heard (again every REQUEST_EVERY_S, at most MAX_REQUESTS times), by the names
its autopilot uses. A gain never answered keeps the default (gcs.delay.TrackingModel, PX4 names),
and the report says which gains came from where.
"""
from __future__ import annotations

import math

from protocol.codec import mavlink
from protocol.params import param_id_text

from .delay import TrackingModel
from .fleet import ARDUPILOT, PX4, VehicleTrack

# TrackingModel field -> parameter name, per autopilot (ArduPilot's AC_PosControl: the same cascade,
# its horizontal acceleration limit is not a parameter of its own in every version: the default stays).
PARAM_NAMES = {
    PX4: {"position_gain_1_s": "MPC_XY_P", "velocity_gain_1_s": "MPC_XY_VEL_P_ACC",
          "accel_max_m_s2": "MPC_ACC_HOR_MAX"},
    ARDUPILOT: {"position_gain_1_s": "PSC_POSXY_P", "velocity_gain_1_s": "PSC_VELXY_P"},
}
REQUEST_EVERY_S = 1.0
MAX_REQUESTS = 10
# Values outside these are not believed (a corrupt or hostile PARAM_VALUE would make the model chatter):
# PX4's own ranges widened (MPC_XY_P 0-2, MPC_XY_VEL_P_ACC 1.2-5, MPC_ACC_HOR_MAX 2-15), ArduPilot's inside.
PLAUSIBLE = {"position_gain_1_s": (0.01, 10.0), "velocity_gain_1_s": (0.1, 50.0), "accel_max_m_s2": (0.1, 50.0)}


class VehicleModels:
    """The tracking model of each vehicle of a fleet, as its parameters become known."""

    def __init__(self, default: TrackingModel = TrackingModel()) -> None:
        self.default = default
        self._values: dict[int, dict[str, float]] = {}  # sysid -> field -> value heard
        self._asked: dict[int, tuple[float, int]] = {}  # sysid -> (last asked, times)

    def requests(self, track: VehicleTrack, now: float) -> list:
        """PARAM_REQUEST_READs still to send to this vehicle now (empty when all known or given up)."""
        names = PARAM_NAMES.get(track.profile)
        if names is None:
            return []
        known = self._values.get(track.system_id, {})
        missing = [name for field, name in names.items() if field not in known]
        last, times = self._asked.get(track.system_id, (-math.inf, 0))
        if not missing or times >= MAX_REQUESTS or now - last < REQUEST_EVERY_S:
            return []
        self._asked[track.system_id] = (now, times + 1)
        return [mavlink.MAVLink_param_request_read_message(track.system_id, track.component_id,
                                                           name.encode(), -1) for name in missing]

    def heard(self, track: VehicleTrack, m) -> None:
        """A PARAM_VALUE from the vehicle's autopilot."""
        names = PARAM_NAMES.get(track.profile, {})
        name = param_id_text(m.param_id)
        for field, wanted in names.items():
            value = float(m.param_value)
            low, high = PLAUSIBLE[field]
            if name == wanted and m.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and low <= value <= high:
                self._values.setdefault(track.system_id, {})[field] = value

    def model(self, sysid: int) -> TrackingModel:
        values = self._values.get(sysid)
        if not values:
            return self.default
        return TrackingModel(**{**vars(self.default), **values})

    def report(self, sysid: int) -> dict:
        """{field: value, "from_vehicle": [fields read from it]} for summary.json."""
        model = self.model(sysid)
        return {**vars(model), "from_vehicle": sorted(self._values.get(sysid, {}))}
