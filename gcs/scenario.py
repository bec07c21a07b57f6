"""Scenario files (TOML): vehicles, formation law, reference, biases, rates, links, mission.

    name = "paper_4_circle"
    duration_s = 180
    altitude_m = 5.0
    seed = 1
    [law]                 # gcs.formation.LawParams: preset = "default" | "paper" | "delay_aware", then overrides
    sensing_range_m = 3.0
    [reference]           # gcs.references.from_config: type = "circle" | "line" | ...
    type = "circle"
    [[vehicles]]          # one table per vehicle, in sysid order (sysid = 1, 2, ...)
    spawn_ne_m = [0, 2]   # where it starts, common frame (x north, y east), metres
    bias_ne_m = [0, 2]    # d_i0
    leader = true
    [[bias_changes]]      # optional, paper Fig. 12
    t_s = 90
    transition_s = 10
    biases_ne_m = [[0, 3], [-3, 0], [0, -3], [3, 0]]
    [rates]               # setpoint_hz (default 20, > 2), position_hz (50), attitude_hz (10)
    [mission]             # autopilot, timeouts, yaw; components = ["camera", "companion"] on every
                          # simulated vehicle (also "gimbal"); clock_spread_s, clock_drift_ppm: the
                          # simulated vehicles' own clocks (boot instants, crystal drift)
    [links.default]       # protocol.faults shorthand/chain, plus uplink/downlink overrides
    [links.vehicle.2]     # per vehicle (by sysid), on top of links.default
    [vehicle_params]      # autopilot parameters for the simulated vehicles, e.g. COM_OF_LOSS_T = 1.0
    [metrics]             # steady_window_s (60), converged_m (0.5), min_held_share (0.5: the share of
                          # the formation phase the formation must be held for the run to count as flown)
    [signing]             # MAVLink 2 signing: key_file = "fleet.key" (relative to this file),
                          # allow_unsigned = ["RADIO_STATUS"] (messages accepted unsigned)
    [gcs]                 # system_id (255) and component_id (190) of the ground station: set another
                          # system_id when QGroundControl or MAVProxy (also 255) share the fleet
    [architecture]        # mode = "centralized" (the ground station runs the law, default) | "distributed"
                          # (an onboard companion per vehicle runs it, gcs/companion.py); local_link: the
                          # companion <-> autopilot link's faults (as links.default)
                          # extrapolate_neighbours (true): companions move mesh data forward by its age
    [mesh]                # the inter-vehicle radio (protocol/mesh.py): comm_range_m (default the law's
                          # sensing range d, plus its hysteresis margin), rate_hz (10), distance_loss,
                          # [mesh.links.default], [mesh.links.pair."1-2"] (what 2 hears of 1), [mesh.ground]

Every error names the field and the problem; unknown keys are errors.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

import scenarios as shipped
from protocol.components import parse_kinds
from protocol.faults import build_link
from protocol.geo import GeoOrigin
from protocol.mesh import MeshSpec
from protocol.signing import DEFAULT_ALLOW_UNSIGNED, KeyFileError, load_key_file, message_ids

from .biases import BiasSchedule
from .failover import FailoverSpec
from .formation import LawParams
from .references import from_config as reference_from_config


class ScenarioError(ValueError):
    """A scenario is invalid; the message starts with the field path."""


class _Table:
    """Reads one TOML table, checking types, ranges and unknown keys, naming fields in errors."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, Mapping):
            raise ScenarioError(f"{where}: expected a table, got {type(data).__name__} {data!r}")
        self.data = dict(data)
        self.where = where
        self.used: set[str] = set()

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def get(self, key: str, default: Any = None, required: bool = False) -> Any:
        self.used.add(key)
        if key not in self.data:
            if required:
                raise ScenarioError(f"{self.path(key)}: missing")
            return default
        return self.data[key]

    def number(self, key: str, default: float | None = None, *, required: bool = False, min_value: float = -math.inf,
               max_value: float = math.inf, exclusive_min: bool = False) -> float:
        value = self.get(key, default, required)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ScenarioError(f"{self.path(key)}: expected a number, got {type(value).__name__} {value!r}")
        if value < min_value or (exclusive_min and value == min_value) or value > max_value:
            low = f"> {min_value:g}" if exclusive_min else f">= {min_value:g}"
            raise ScenarioError(f"{self.path(key)}: must be {low} and <= {max_value:g}, got {value!r}")
        return float(value)

    def integer(self, key: str, default: int | None = None, *, min_value: int = 0) -> int:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < min_value:
            raise ScenarioError(f"{self.path(key)}: expected an integer >= {min_value}, got {value!r}")
        return value

    def boolean(self, key: str, default: bool = False) -> bool:
        value = self.get(key, default)
        if not isinstance(value, bool):
            raise ScenarioError(f"{self.path(key)}: expected true or false, got {value!r}")
        return value

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None,
               required: bool = False) -> str | None:
        value = self.get(key, default, required)
        if value is None:
            return None
        if not isinstance(value, str):
            raise ScenarioError(f"{self.path(key)}: expected a string, got {value!r}")
        if choices and value not in choices:
            raise ScenarioError(f"{self.path(key)}: must be one of {', '.join(choices)}, got {value!r}")
        return value

    def vec2(self, key: str, default: Any = None, required: bool = False) -> np.ndarray:
        value = self.get(key, default, required)
        if (not isinstance(value, (list, tuple)) or len(value) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
            raise ScenarioError(f"{self.path(key)}: expected [x, y] in metres, got {value!r}")
        return np.array(value, float)

    def table(self, key: str) -> "_Table":
        return _Table(self.get(key, {}), self.path(key))

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ScenarioError(f"{self.path(unknown[0])}: unknown key (known here: {', '.join(sorted(self.used))})")


@dataclass(frozen=True)
class VehicleSpec:
    sysid: int
    spawn_ne_m: np.ndarray
    bias_ne_m: np.ndarray
    leader: bool
    connect: str | None = None
    """Connection string for the ground station to reach this vehicle (default: PX4 layout)."""


@dataclass(frozen=True)
class Rates:
    setpoint_hz: float = 20.0
    """SET_POSITION_TARGET_LOCAL_NED rate per vehicle, and the formation cycle (PX4 needs > 2 Hz)."""
    position_hz: float = 50.0
    """LOCAL_POSITION_NED requested from every vehicle."""
    attitude_hz: float = 10.0
    """ATTITUDE requested from every vehicle."""


@dataclass(frozen=True)
class MissionSpec:
    autopilot: str = "px4"
    """Behaviour of the simulated vehicles ('px4' or 'ardupilot'); real vehicles say theirs."""
    wait_timeout_s: float = 30.0
    takeoff_timeout_s: float = 40.0
    land_timeout_s: float = 60.0
    yaw_rad: float = 0.0
    """Heading every vehicle holds (NED yaw)."""
    components: tuple[str, ...] = ()
    """Other MAVLink components on every simulated vehicle ('camera', 'gimbal', 'companion'), each with
    its own HEARTBEAT under the vehicle's sysid, as real vehicles carry them."""
    clock_spread_s: float = 0.0
    """Simulated vehicles booted up to this long before the run (each its own time_boot_ms and TIMESYNC
    clock, drawn from the seed), as no two real vehicles boot together."""
    clock_drift_ppm: float = 0.0
    """Each simulated vehicle's clock runs fast or slow by up to this many parts per million."""


@dataclass(frozen=True)
class MetricsSpec:
    steady_window_s: float = 60.0
    """Formation RMS error is reported over this last part of the formation phase."""
    converged_m: float = 0.5
    """Convergence time: when the formation RMS error first falls below this and stays below."""
    min_held_share: float = 0.5
    """A run flew its formation (exit status 0) only if, over its whole formation phase, the
    formation was held (two or more vehicles in it) for at least this share of the time."""


@dataclass(frozen=True)
class SigningSpec:
    key_file: str | None = None
    """Path of the fleet's 32-byte key (`formation keygen`); None: no signing. Relative paths are
    resolved against the scenario file's directory when it is loaded."""
    allow_unsigned: tuple[str, ...] = DEFAULT_ALLOW_UNSIGNED
    """Messages accepted without a signature when signing is on (by name)."""

    @property
    def enabled(self) -> bool:
        return self.key_file is not None

    def key(self) -> bytes | None:
        """The key bytes (read now, with the file's permissions checked), or None."""
        if self.key_file is None:
            return None
        try:
            return load_key_file(self.key_file)
        except KeyFileError as exc:
            raise ScenarioError(f"signing.key_file: {exc}") from None


@dataclass(frozen=True)
class GcsSpec:
    system_id: int = 255
    """The ground station's MAVLink system id. QGroundControl and MAVProxy default to 255 too: two
    stations with one id look like one to a vehicle (its ACKs go to whichever spoke last)."""
    component_id: int = 190
    """MAV_COMP_ID_MISSIONPLANNER."""


ARCHITECTURES = ("centralized", "distributed")


@dataclass(frozen=True)
class ArchitectureSpec:
    mode: str = "centralized"
    """Where the formation law runs: "centralized", in the ground station, which streams every
    vehicle's setpoints; "distributed", on board every vehicle (gcs/companion.py), from what it hears
    of its neighbours over the mesh, the ground station supervising."""
    local_link: dict = field(default_factory=dict)
    """Distributed: the link between each vehicle's companion and its autopilot (protocol.faults,
    as links.default: uplink = companion -> autopilot); default ideal."""
    extrapolate_neighbours: bool = True
    """Distributed: the companions move each neighbour's position forward by its reported velocity
    over its data's age (the law's `extrapolate`). Mesh data is a broadcast period old by design
    (10 Hz: 50 ms on average); taken as it is, the 4-UAV circle's RMS error is 0.31 m instead of
    0.08 m (docs/distributed-study.md). Not with delay_compensation = "predict"."""

    @property
    def distributed(self) -> bool:
        return self.mode == "distributed"


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    seed: int
    duration_s: float
    altitude_m: float
    law: LawParams
    reference_config: dict
    vehicles: tuple[VehicleSpec, ...]
    bias_changes: tuple[tuple[float, np.ndarray, float], ...]
    rates: Rates
    mission: MissionSpec
    metrics: MetricsSpec
    links: dict
    vehicle_params: dict
    geo_origin: GeoOrigin
    failover: FailoverSpec = FailoverSpec()
    signing: SigningSpec = SigningSpec()
    gcs: GcsSpec = GcsSpec()
    architecture: ArchitectureSpec = ArchitectureSpec()
    mesh: MeshSpec | None = None
    """The inter-vehicle mesh (distributed mode; parsed and kept in either mode)."""
    base_dir: str | None = None
    warnings: tuple[str, ...] = field(default=())

    @property
    def n(self) -> int:
        return len(self.vehicles)

    @property
    def sysids(self) -> list[int]:
        return [v.sysid for v in self.vehicles]

    @property
    def biases(self) -> np.ndarray:
        return np.array([v.bias_ne_m for v in self.vehicles])

    @property
    def leaders(self) -> np.ndarray:
        return np.array([v.leader for v in self.vehicles])

    @property
    def spawns(self) -> np.ndarray:
        return np.array([v.spawn_ne_m for v in self.vehicles])

    def reference(self):
        return reference_from_config(self.reference_config, "reference", self.base_dir)

    def bias_schedule(self) -> BiasSchedule:
        return BiasSchedule(self.biases, [(t, b, tr) for t, b, tr in self.bias_changes])

    def link_config(self, sysid: int) -> dict:
        """links.default merged with links.vehicle.<sysid> (per-vehicle keys win)."""
        base = dict(self.links.get("default", {}))
        extra = self.links.get("vehicle", {}).get(str(sysid), {})
        for key, value in extra.items():
            if key in ("uplink", "downlink") and isinstance(value, Mapping):
                base[key] = {**base.get(key, {}), **value}
            else:
                base[key] = value
        return base

    def as_dict(self) -> dict:
        """The scenario as resolved (defaults filled in), JSON-safe: written to every run directory."""
        return {
            "name": self.name, "description": self.description, "seed": self.seed, "duration_s": self.duration_s,
            "altitude_m": self.altitude_m, "law": self.law.as_dict(), "reference": self.reference_config,
            "vehicles": [{"sysid": v.sysid, "spawn_ne_m": v.spawn_ne_m.tolist(), "bias_ne_m": v.bias_ne_m.tolist(),
                          "leader": v.leader, **({"connect": v.connect} if v.connect else {})} for v in self.vehicles],
            "bias_changes": [{"t_s": t, "biases_ne_m": b.tolist(), "transition_s": tr} for t, b, tr in self.bias_changes],
            "rates": vars(self.rates), "mission": vars(self.mission), "metrics": vars(self.metrics),
            "links": self.links, "vehicle_params": self.vehicle_params,
            "geo_origin": [self.geo_origin.lat_deg, self.geo_origin.lon_deg, self.geo_origin.alt_amsl_m],
            "failover": {**vars(self.failover), "order": list(self.failover.order)},
            "signing": {"key_file": self.signing.key_file, "allow_unsigned": list(self.signing.allow_unsigned)},
            "gcs": vars(self.gcs),
            "architecture": {"mode": self.architecture.mode, "local_link": self.architecture.local_link,
                             "extrapolate_neighbours": self.architecture.extrapolate_neighbours},
            **({"mesh": self.mesh.as_dict()} if self.mesh is not None else {}),
        }

    def with_gcs_system_id(self, system_id: int) -> "Scenario":
        """The same scenario with the ground station on another system id (validated as in files)."""
        if not 1 <= system_id <= 255:
            raise ScenarioError(f"gcs.system_id: must be 1..255, got {system_id}")
        if system_id in self.sysids:
            raise ScenarioError(f"gcs.system_id: {system_id} is also a vehicle's sysid")
        return self.with_overrides(gcs=GcsSpec(system_id, self.gcs.component_id))

    def with_signing_key(self, key_file: str | Path) -> "Scenario":
        """The same scenario signed with `key_file` (checked now), keeping its allow-list."""
        spec = SigningSpec(str(Path(key_file).expanduser()), self.signing.allow_unsigned)
        spec.key()
        return self.with_overrides(signing=spec)

    def with_overrides(self, **changes) -> "Scenario":
        return replace(self, **changes)

    def with_architecture(self, mode: str, where: str = "--architecture") -> "Scenario":
        """The same scenario flown `mode` ("centralized" | "distributed"; a command line's override),
        its local_link and extrapolation settings kept."""
        if mode not in ARCHITECTURES:
            raise ScenarioError(f"{where}: expected one of {', '.join(ARCHITECTURES)}, got {mode!r}")
        if mode == "distributed" and self.signing.enabled:
            raise ScenarioError(f"{where}: distributed flight with [signing] is not supported yet (the companions "
                                f"do not sign)")
        return replace(self, architecture=replace(self.architecture, mode=mode))


def load(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    return from_dict(data, default_name=path.stem, base_dir=str(path.parent))


def locate(name_or_path: str | Path | None = None) -> Path:
    """The scenario file a command line names: an existing file, else a shipped scenario by name
    (`paper_6_triangle`, `faults/outage_6s`; scenarios/__init__.py); None: the shipped default."""
    if name_or_path is None:
        return shipped.DIR / f"{shipped.DEFAULT}.toml"
    path = Path(name_or_path)
    if path.is_file():
        return path
    found = shipped.path(str(name_or_path))
    if found is None:
        raise ScenarioError(f"{name_or_path}: no such file, and no shipped scenario of that name "
                            f"(shipped: {', '.join(shipped.names())})")
    return found


def from_dict(data: Mapping[str, Any], default_name: str = "scenario", base_dir: str | None = None) -> Scenario:
    top = _Table(data, "")
    name = top.string("name", default_name)
    description = top.string("description", "")
    seed = top.integer("seed", 1)
    duration = top.number("duration_s", 180.0, min_value=0.0, exclusive_min=True)
    altitude = top.number("altitude_m", 5.0, min_value=0.5, max_value=500.0)
    try:
        law = LawParams.from_dict(top.get("law", {}), "law")
    except ScenarioError:
        raise
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    ref_config = top.get("reference", {"type": "circle"})
    try:
        reference_from_config(ref_config, "reference", base_dir)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    vehicles = _vehicles(top.get("vehicles", None))
    n = len(vehicles)
    bias_changes = _bias_changes(top.get("bias_changes", []), n)
    rates_t = top.table("rates")
    rates = Rates(setpoint_hz=rates_t.number("setpoint_hz", 20.0, min_value=2.0, exclusive_min=True, max_value=200.0),
                  position_hz=rates_t.number("position_hz", 50.0, min_value=1.0, max_value=500.0),
                  attitude_hz=rates_t.number("attitude_hz", 10.0, min_value=0.0, max_value=500.0))
    rates_t.done()
    mission_t = top.table("mission")
    mission = MissionSpec(autopilot=mission_t.string("autopilot", "px4", ("px4", "ardupilot")),
                          wait_timeout_s=mission_t.number("wait_timeout_s", 30.0, min_value=0.0, exclusive_min=True),
                          takeoff_timeout_s=mission_t.number("takeoff_timeout_s", 40.0, min_value=0.0, exclusive_min=True),
                          land_timeout_s=mission_t.number("land_timeout_s", 60.0, min_value=0.0, exclusive_min=True),
                          yaw_rad=mission_t.number("yaw_rad", 0.0, min_value=-math.pi, max_value=math.pi),
                          components=_components(mission_t.get("components", []), mission_t.path("components")),
                          clock_spread_s=mission_t.number("clock_spread_s", 0.0, min_value=0.0, max_value=86_400.0),
                          clock_drift_ppm=mission_t.number("clock_drift_ppm", 0.0, min_value=0.0, max_value=1000.0))
    mission_t.done()
    metrics_t = top.table("metrics")
    metrics = MetricsSpec(steady_window_s=metrics_t.number("steady_window_s", 60.0, min_value=0.0, exclusive_min=True),
                          converged_m=metrics_t.number("converged_m", 0.5, min_value=0.0, exclusive_min=True),
                          min_held_share=metrics_t.number("min_held_share", 0.5, min_value=0.0, max_value=1.0))
    metrics_t.done()
    links = _links(top.get("links", {}), {v.sysid for v in vehicles})
    failover = _failover(top.table("failover"), {v.sysid for v in vehicles})
    signing = _signing(top.table("signing"), base_dir)
    gcs_t = top.table("gcs")
    gcs = GcsSpec(system_id=gcs_t.integer("system_id", 255, min_value=1),
                  component_id=gcs_t.integer("component_id", 190, min_value=1))
    gcs_t.done()
    if gcs.system_id > 255 or gcs.component_id > 255:
        raise ScenarioError(f"gcs: system_id and component_id must be 1..255, got {gcs.system_id}, "
                            f"{gcs.component_id}")
    if gcs.system_id in {v.sysid for v in vehicles}:
        raise ScenarioError(f"gcs.system_id: {gcs.system_id} is also a vehicle's sysid")
    architecture = _architecture(top.table("architecture"))
    try:
        # Default radio range: what the law listens to, d (eq. 3), plus the hysteresis margin an
        # existing edge survives to; a radio cut at d breaks every edge hysteresis keeps.
        heard_m = law.sensing_range_m + (law.hysteresis_margin_m if law.neighbor_mode == "hysteresis" else 0.0)
        mesh = MeshSpec.from_config(top.get("mesh", {}), heard_m, {v.sysid for v in vehicles}, "mesh",
                                    ground_sysids=(gcs.system_id,))  # the ground station's radio
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if architecture.distributed and signing.enabled:
        raise ScenarioError("architecture.mode: distributed flight with [signing] is not supported yet (the "
                            "companions do not sign); fly it centralized or without signing")
    params = top.get("vehicle_params", {})
    if not isinstance(params, Mapping) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  for v in params.values()):
        raise ScenarioError(f"vehicle_params: expected a table of NAME = number, got {params!r}")
    origin_t = top.get("geo_origin", None)
    geo = GeoOrigin()
    if origin_t is not None:
        if (not isinstance(origin_t, list) or len(origin_t) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin_t)):
            raise ScenarioError(f"geo_origin: expected [lat_deg, lon_deg, alt_amsl_m], got {origin_t!r}")
        geo = GeoOrigin(*map(float, origin_t))
    top.done()
    scenario = Scenario(name=name, description=description, seed=seed, duration_s=duration, altitude_m=altitude,
                        law=law, reference_config=dict(ref_config), vehicles=vehicles,
                        bias_changes=bias_changes, rates=rates, mission=mission, metrics=metrics, links=links,
                        vehicle_params=dict(params), geo_origin=geo, failover=failover, signing=signing,
                        gcs=gcs, architecture=architecture, mesh=mesh, base_dir=base_dir)
    return scenario.with_overrides(warnings=tuple(_warnings(scenario)))


def _vehicles(raw: Any) -> tuple[VehicleSpec, ...]:
    if raw is None:
        raise ScenarioError("vehicles: missing (give one [[vehicles]] table per vehicle)")
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(f"vehicles: expected a non-empty list of tables, got {raw!r}")
    if len(raw) > 254:
        raise ScenarioError(f"vehicles: {len(raw)} vehicles, a MAVLink network addresses at most 254")
    out = []
    for k, item in enumerate(raw):
        t = _Table(item, f"vehicles[{k}]")
        sysid = t.integer("sysid", k + 1, min_value=1)
        if sysid > 254:
            raise ScenarioError(f"vehicles[{k}].sysid: must be 1..254 (255 is the ground station), got {sysid}")
        spec = VehicleSpec(sysid=sysid, spawn_ne_m=t.vec2("spawn_ne_m", required=True),
                           bias_ne_m=t.vec2("bias_ne_m", required=True), leader=t.boolean("leader", False),
                           connect=t.string("connect", None))
        t.done()
        out.append(spec)
    sysids = [v.sysid for v in out]
    if len(set(sysids)) != len(sysids):
        dup = next(s for s in sysids if sysids.count(s) > 1)
        raise ScenarioError(f"vehicles: sysid {dup} is used twice")
    if not any(v.leader for v in out):
        raise ScenarioError("vehicles: no leader (set leader = true on at least one vehicle: "
                            "only leaders receive the reference trajectory)")
    spawns = np.array([v.spawn_ne_m for v in out])
    close = np.linalg.norm(spawns[:, None, :] - spawns[None, :, :], axis=2) < 0.5  # all pairs at once
    a_idx, b_idx = np.nonzero(np.triu(close, k=1))
    if len(a_idx):
        a, b = int(a_idx[0]), int(b_idx[0])  # the first pair in (a, b) order, as a loop would find it
        raise ScenarioError(f"vehicles[{b}].spawn_ne_m: within 0.5 m of vehicles[{a}] (they would collide)")
    return tuple(out)


def _bias_changes(raw: Any, n: int) -> tuple:
    if not isinstance(raw, list):
        raise ScenarioError(f"bias_changes: expected a list of tables, got {raw!r}")
    out = []
    for k, item in enumerate(raw):
        t = _Table(item, f"bias_changes[{k}]")
        t_s = t.number("t_s", required=True, min_value=0.0)
        transition = t.number("transition_s", 0.0, min_value=0.0)
        biases = t.get("biases_ne_m", required=True)
        arr = np.array(biases, dtype=float) if isinstance(biases, list) else None
        if arr is None or arr.shape != (n, 2) or not np.isfinite(arr).all():
            raise ScenarioError(f"bias_changes[{k}].biases_ne_m: expected {n} [x, y] pairs (one per vehicle), "
                                f"got {biases!r}")
        t.done()
        if out and t_s < out[-1][0] + out[-1][2]:
            raise ScenarioError(f"bias_changes[{k}].t_s: starts before the previous change has finished")
        out.append((t_s, arr, transition))
    return tuple(out)


def _components(raw: Any, where: str) -> tuple[str, ...]:
    try:
        return parse_kinds(raw, where)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def _links(raw: Any, sysids: set[int]) -> dict:
    t = _Table(raw, "links")
    default = t.get("default", {})
    per_vehicle = t.get("vehicle", {})
    t.done()
    _check_link(default, "links.default")
    if not isinstance(per_vehicle, Mapping):
        raise ScenarioError(f"links.vehicle: expected tables keyed by sysid, got {per_vehicle!r}")
    for key, cfg in per_vehicle.items():
        if not str(key).isdigit() or int(key) not in sysids:
            raise ScenarioError(f"links.vehicle.{key}: no vehicle with that sysid (sysids: "
                                f"{', '.join(map(str, sorted(sysids)))})")
        _check_link(cfg, f"links.vehicle.{key}")
    return {"default": dict(default), "vehicle": {str(k): dict(v) for k, v in per_vehicle.items()}}


def _check_link(config: Any, where: str) -> None:
    """A link's fault models build (protocol.faults.build_link), or a ScenarioError naming the field."""
    try:
        build_link(config, where)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def _architecture(t: _Table) -> ArchitectureSpec:
    mode = t.string("mode", "centralized", ARCHITECTURES)
    extrapolate = t.boolean("extrapolate_neighbours", True)
    local = t.get("local_link", {})
    if not isinstance(local, Mapping):
        raise ScenarioError(f"architecture.local_link: expected a table, got {local!r}")
    _check_link(local, "architecture.local_link")
    t.done()
    return ArchitectureSpec(mode, dict(local), extrapolate)


def _failover(t: _Table, sysids: set[int]) -> FailoverSpec:
    order = t.get("order", [])
    if not isinstance(order, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in order):
        raise ScenarioError(f"failover.order: expected a list of sysids, got {order!r}")
    unknown = [v for v in order if v not in sysids]
    if unknown:
        raise ScenarioError(f"failover.order: no vehicle with sysid {unknown[0]}")
    try:
        spec = FailoverSpec(enabled=t.boolean("enabled", False), rule=t.string("rule", "lowest_sysid"),
                            order=tuple(order), lost_after_s=t.number("lost_after_s", 1.0),
                            rejoin=t.string("rejoin", "follower"))
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    t.done()
    return spec


def _signing(t: _Table, base_dir: str | None) -> SigningSpec:
    key_file = t.string("key_file", None)
    allow = t.get("allow_unsigned", list(DEFAULT_ALLOW_UNSIGNED))
    if not isinstance(allow, list) or not all(isinstance(v, str) for v in allow):
        raise ScenarioError(f"signing.allow_unsigned: expected a list of message names, got {allow!r}")
    try:
        message_ids(allow, "signing.allow_unsigned")
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    t.done()
    if key_file is None:
        return SigningSpec(None, tuple(allow))
    path = Path(key_file).expanduser()
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    spec = SigningSpec(str(path), tuple(allow))
    spec.key()  # fail now, naming the field, rather than when the vehicles are already waiting
    return spec


def _warnings(s: Scenario) -> list[str]:
    """Legal but probably unintended: a vehicle with no neighbour within the sensing range at start;
    a datalink-loss failsafe that defeats distributed flight's point."""
    out = []
    if s.architecture.distributed and s.vehicle_params.get("NAV_DLL_ACT", 0) > 0:
        # PX4's datalink loss watches for a ground station's HEARTBEAT (MAV_TYPE_GCS); a companion's
        # is an onboard controller's, so losing the ground station still trips it.
        out.append(f"vehicle_params.NAV_DLL_ACT = {s.vehicle_params['NAV_DLL_ACT']:g}: in distributed flight the "
                   f"vehicles still fail safe when the ground station is lost (docs/distributed-study.md); "
                   f"0, PX4's default, lets the formation fly on")
    spawns = s.spawns
    d = s.law.sensing_range_m
    for k, v in enumerate(s.vehicles):
        dist = np.linalg.norm(spawns - spawns[k], axis=1)
        dist[k] = np.inf
        if s.law.neighbor_mode != "fixed" and dist.min() > d and s.n > 1:
            out.append(f"vehicles[{k}] (sysid {v.sysid}): no neighbour within the sensing range "
                       f"{d:g} m at the start (nearest {dist.min():.2f} m)"
                       + ("" if v.leader else ": it holds until one comes in range"))
    return out
