"""A host for many simulated vehicles: one Fleet stepped together, one autopilot and one MAVLink
endpoint per vehicle, on a virtual or a real-time scheduler.

The host's tick order, written down once: at every control tick (default 100 Hz) the host (1)
integrates the physics up to the tick's time in fixed steps (500 Hz by default; inside them the
fleet keeps its own order, controllers then physics, written in vehicle_sim.kernels.fleet_step),
then (2) runs every autopilot's update (land detection, behaviours, failsafes, setpoints into the
fleet arrays), then (3) hands the frames of the vehicles' other components (camera, gimbal,
companion) to their vehicle's endpoint, and (4) polls every endpoint's timers (telemetry streams,
heartbeats) and flushes. Incoming MAVLink is handled as it arrives.

Several hosts can serve one fleet: each takes a contiguous block of vehicle indices
(`first_index`), so sysids and ports stay those of the whole fleet's layout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from protocol import layout
from protocol.clock import Scheduler
from protocol.codec import mavlink
from protocol.components import parse_kinds
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.geo import GeoOrigin
from protocol.netsim import DEFAULT_EPOCH_S
from protocol.signing import DEFAULT_ALLOW_UNSIGNED, KEY_LEN, Signing, message_ids
from protocol.ticktiming import TickStats

from .ardupilot import ArduPilotProfile
from .autopilot import Autopilot, StateRows
from .components import SimComponent
from .fleet import Fleet, decimation
from .params import ControlGains, QuadParams
from .px4 import PX4Profile

PROFILES = {"px4": PX4Profile, "ardupilot": ArduPilotProfile}


def grid_spawn(count: int, spacing_m: float = 3.0) -> np.ndarray:
    """Default spawn points: a square grid on the ground, north-east of the origin."""
    side = max(1, math.ceil(math.sqrt(count)))
    return np.array([[(k // side) * spacing_m, (k % side) * spacing_m, 0.0] for k in range(count)])


@dataclass(frozen=True)
class HostConfig:
    count: int
    """Vehicles on this host."""
    first_index: int = 0
    """Index of this host's first vehicle in the whole fleet (sysid = index + 1)."""
    autopilot: str = "px4"
    """'px4' or 'ardupilot' behaviour."""
    spawn_ned: Sequence[Sequence[float]] | None = None
    """World NED spawn points (m), one per vehicle; default `grid_spawn`."""
    physics_rate_hz: float = 500.0
    control_rate_hz: float = 100.0
    """Host tick: autopilot logic and the rate physics is caught up at."""
    geo_origin: GeoOrigin = GeoOrigin()
    """Geodetic position of the world frame's origin."""
    params: dict[str, float] = field(default_factory=dict)
    """Autopilot parameter overrides applied to every vehicle (e.g. {'COM_OF_LOSS_T': 1.0})."""
    rates_hz: dict[str, float] = field(default_factory=dict)
    """Default telemetry rates by message name (e.g. {'LOCAL_POSITION_NED': 50}); 0 disables."""
    quad: QuadParams = QuadParams()
    gains: ControlGains = ControlGains()
    signing_key: bytes | None = field(default=None, repr=False)
    """MAVLink 2 signing key (32 bytes, protocol.signing.load_key_file): every vehicle signs what it
    sends and drops unsigned or badly signed frames. None: no signing."""
    allow_unsigned: tuple[str, ...] = DEFAULT_ALLOW_UNSIGNED
    """With signing: messages accepted unsigned (by name)."""
    components: tuple[str, ...] = ()
    """Other MAVLink components on every vehicle ('camera', 'gimbal', 'companion'; vehicle_sim/components.py),
    forwarded over the vehicle's link."""
    codec: str = "fast"
    """The vehicles' MAVLink codec choice (protocol.endpoint.EndpointConfig.codec)."""
    clock_spread_s: float = 0.0
    """Each vehicle booted up to this long before the host started (its time_boot_ms and TIMESYNC
    clock read that much more), drawn per vehicle index from `clock_seed`: no two real vehicles
    share a boot instant, and the ground station must estimate each offset (protocol/timesync.py)."""
    clock_drift_ppm: float = 0.0
    """Each vehicle's crystal runs fast or slow by up to this many parts per million (drawn likewise)."""
    clock_seed: int = 0
    """Seeds the clocks' draws (with the vehicle index: the same vehicle gets the same clock on any host)."""
    onboard_links: bool = False
    """A second MAVLink link per vehicle for its companion computer (on 14280 + i, the port of PX4
    SITL's onboard payload instance, protocol.layout.onboard_port): its own endpoint, sequence numbers
    and stream table
    (HEARTBEAT 1 Hz and HOME_POSITION 0.5 Hz until the companion asks for more), so the ground
    station's streams stay off it and the companion's off the ground station's link. Off: the one
    link of every run before."""

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"count must be at least 1, got {self.count}")
        if self.first_index < 0 or self.first_index + self.count > layout.MAX_VEHICLES:
            raise ValueError(f"vehicles {self.first_index}..{self.first_index + self.count - 1} exceed "
                             f"the {layout.MAX_VEHICLES} a MAVLink network can address")
        if self.autopilot not in PROFILES:
            raise ValueError(f"autopilot must be one of {sorted(PROFILES)}, got {self.autopilot!r}")
        if self.spawn_ned is not None and len(self.spawn_ned) != self.count:
            raise ValueError(f"{len(self.spawn_ned)} spawn points given for {self.count} vehicles")
        for name, hz in self.rates_hz.items():
            if not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
                raise ValueError(f"rates: no MAVLink message called {name!r}")
            if not (isinstance(hz, (int, float)) and 0 <= hz <= 1000):
                raise ValueError(f"rates: {name} must be 0..1000 Hz, got {hz!r}")
        if self.signing_key is not None and len(self.signing_key) != KEY_LEN:
            raise ValueError(f"signing_key must be {KEY_LEN} bytes, got {len(self.signing_key)}")
        message_ids(self.allow_unsigned, "allow_unsigned")
        parse_kinds(self.components)
        decimation(self.physics_rate_hz, self.control_rate_hz, "control_rate_hz")
        if not (0.0 <= self.clock_spread_s <= 86_400.0):
            raise ValueError(f"clock_spread_s must be 0..86400 s, got {self.clock_spread_s!r}")
        if not (0.0 <= self.clock_drift_ppm <= 1000.0):
            raise ValueError(f"clock_drift_ppm must be 0..1000, got {self.clock_drift_ppm!r}")

    def vehicle_clock(self, index: int) -> tuple[float, float]:
        """(seconds booted before the host started, drift in ppm) of vehicle `index`: (0, 0) unless set."""
        if self.clock_spread_s == 0.0 and self.clock_drift_ppm == 0.0:
            return 0.0, 0.0
        rng = np.random.default_rng([self.clock_seed, index])
        return float(rng.uniform(0.0, self.clock_spread_s)), float(rng.uniform(-1.0, 1.0) * self.clock_drift_ppm)


class VehicleHost:
    """`epoch_unix_s`: UNIX time of the scheduler's zero, for signing timestamps (the virtual
    clock's by default; on the asyncio loop, time.time() - loop.time())."""

    def __init__(self, config: HostConfig, scheduler: Scheduler, epoch_unix_s: float = DEFAULT_EPOCH_S) -> None:
        self.config = config
        self.scheduler = scheduler
        # One signing timestamp and verifier for the whole host; vehicle k signs on link id k.
        self.signing = (Signing(config.signing_key, scheduler, epoch_unix_s, config.allow_unsigned)
                        if config.signing_key is not None else None)
        spawn = np.asarray(config.spawn_ned if config.spawn_ned is not None else grid_spawn(config.count), float)
        if spawn.shape[1] == 2:
            spawn = np.column_stack([spawn, np.zeros(len(spawn))])
        self.fleet = Fleet(config.count, params=config.quad, gains=config.gains, spawn_ned=spawn,
                           physics_rate_hz=config.physics_rate_hz)
        self.state_rows = StateRows(self.fleet.state)  # the state as floats, once per tick (see _tick)
        profile = PROFILES[config.autopilot]
        self.endpoints: list[Endpoint] = []
        self.autopilots: list[Autopilot] = []
        now = scheduler.time()
        for k in range(config.count):
            index = config.first_index + k
            ep = Endpoint(EndpointConfig(layout.system_id(index), mavlink.MAV_COMP_ID_AUTOPILOT1,
                                         heartbeat_interval_s=None, mav_type=mavlink.MAV_TYPE_QUADROTOR,
                                         autopilot=profile.mav_autopilot,
                                         signing=self.signing.link() if self.signing else None,
                                         codec=config.codec), now)
            ap = Autopilot(k, self.fleet, ep, scheduler, profile, config.geo_origin, config.params, self.state_rows,
                           config.vehicle_clock(index))
            ap.profile.update_period_s = 1.0 / config.control_rate_hz
            for name, hz in config.rates_hz.items():
                ep.set_message_interval(getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), 1e6 / hz if hz > 0 else -1, now)
            ep.streams.stagger(k / config.count)  # spread the fleet's telemetry over the ticks
            self.endpoints.append(ep)
            self.autopilots.append(ap)
        # The onboard links, made after every main link (so signing link ids of those stay as without).
        self.onboard_endpoints: list[Endpoint] = []
        if config.onboard_links:
            for k, (main, ap) in enumerate(zip(self.endpoints, self.autopilots)):
                ep = Endpoint(EndpointConfig(main.system_id, main.component_id, heartbeat_interval_s=None,
                                             mav_type=mavlink.MAV_TYPE_QUADROTOR, autopilot=profile.mav_autopilot,
                                             signing=self.signing.link() if self.signing else None,
                                             codec=config.codec), now)
                ap.attach_onboard(ep, now)
                ep.streams.stagger(k / config.count)
                self.onboard_endpoints.append(ep)
        # Each vehicle's other components, sending through its endpoint (their frames signed on its link id).
        self.components: list[list[SimComponent]] = [
            [SimComponent(kind, ep.system_id, now, ep.config.signing.sign if ep.config.signing else None, ep.layouts)
             for kind in config.components] for ep in self.endpoints] if config.components else []
        self.runners: list = []
        self._updates = [ap.update for ap in self.autopilots]  # bound once, called every tick
        self._steps_per_tick = decimation(config.physics_rate_hz, config.control_rate_hz, "control_rate_hz")
        self._tick_s = 1.0 / config.control_rate_hz
        self._start_s = now
        self._ticks = 0
        self.physics_steps = 0
        self.tick_stats = TickStats(self._tick_s)
        self._timer = None
        self._running = False

    def index_of(self, k: int) -> int:
        return self.config.first_index + k

    # ------------------------------------------------------------------ attaching links
    def attach_virtual(self, network, host: str = "127.0.0.1", gcs_host: str = "127.0.0.1",
                       companion_host: str = "127.0.0.1") -> None:
        """Each vehicle on its own address of a VirtualNetwork, PX4 SITL port layout; with onboard
        links also on (host, onboard_port(i)), sending to its companion at companion_port(i)."""
        for k, (ep, ap) in enumerate(zip(self.endpoints, self.autopilots)):
            index = self.index_of(k)
            ep.add_remote((gcs_host, layout.gcs_port(index)))
            self.runners.append(network.attach(ep, (host, layout.vehicle_port(index)), ap.on_messages,
                                               timers=False))
        for k, (ep, ap) in enumerate(zip(self.onboard_endpoints, self.autopilots)):
            index = self.index_of(k)
            ep.add_remote((companion_host, layout.companion_port(index)))
            self.runners.append(network.attach(ep, (host, layout.onboard_port(index)), ap.on_onboard_messages,
                                               timers=False))

    def attach_virtual_shared(self, network, address, gcs_address) -> None:
        """Every vehicle on one address (shared link), sending to `gcs_address` (main links only)."""
        shared = network.attach_shared(address)
        for ep, ap in zip(self.endpoints, self.autopilots):
            ep.add_remote(gcs_address)
            self.runners.append(shared.add(ep, ap.on_messages, timers=False))

    def add_runner(self, runner) -> None:
        """A runner opened with timers=False: the host's tick drives its timers."""
        self.runners.append(runner)

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        self._running = True
        self._start_s = self.scheduler.time()
        self._ticks = 0
        self._schedule()

    def stop(self) -> None:
        self._running = False
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _schedule(self) -> None:
        self._timer = self.scheduler.call_at(self._start_s + (self._ticks + 1) * self._tick_s, self._tick)

    def _tick(self) -> None:
        if not self._running:
            return
        self._ticks += 1
        now = self.scheduler.time()
        due_s = self._start_s + self._ticks * self._tick_s
        fleet = self.fleet
        # Physics catches up to the tick's due time (real time may wake us late).
        target_steps = self._ticks * self._steps_per_tick
        if target_steps > self.physics_steps:
            fleet.step(target_steps - self.physics_steps)
            self.physics_steps = target_steps
        for update, on_ground in zip(self._updates, fleet.on_ground.tolist()):  # bools converted once
            update(now, on_ground)
        # The telemetry providers read the state as floats converted once for the whole fleet.
        self.state_rows.rows = fleet.state.tolist()
        for ep, components in zip(self.endpoints, self.components):  # none unless configured
            for component in components:
                for frame in component.poll(now):
                    ep.forward(frame)
        try:
            for runner in self.runners:
                runner.poll(now)
        finally:
            self.state_rows.rows = None
        self.tick_stats.record(due_s, now, self.scheduler.time())
        self._schedule()

    @property
    def late_ticks(self) -> int:
        """Ticks that started after the next one was due (real time only; see TickStats)."""
        return self.tick_stats.late

    @property
    def sim_time_s(self) -> float:
        return self.physics_steps / self.config.physics_rate_hz
