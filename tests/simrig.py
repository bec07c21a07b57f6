"""A virtual-clock rig for vehicle tests: a VehicleHost and a ground-station endpoint on the
in-memory network, with the small operations a test needs (commands, setpoint streams, telemetry)."""
from __future__ import annotations

import math
from collections import defaultdict

from protocol import layout
from protocol.clock import VirtualScheduler
from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.netsim import DEFAULT_EPOCH_S, VirtualNetwork
from protocol.signing import Signing
from vehicle_sim.host import HostConfig, VehicleHost
from vehicle_sim.setpoints import MASK_POSITION


class SimRig:
    def __init__(self, count: int = 1, autopilot: str = "px4", seed: int = 1, gcs_heartbeat: bool = True,
                 gcs_signing_key: bytes | None = None, **host_kw) -> None:
        """gcs_signing_key: the ground-station endpoint signs and verifies with it (the vehicles do
        when host_kw has signing_key)."""
        self.sched = VirtualScheduler()
        self.gcs_signing = Signing(gcs_signing_key, self.sched, DEFAULT_EPOCH_S) if gcs_signing_key else None
        self.net = VirtualNetwork(self.sched, seed=seed)
        self.host = VehicleHost(HostConfig(count=count, autopilot=autopilot, **host_kw), self.sched)
        self.host.attach_virtual(self.net)
        self.gcs = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=1.0 if gcs_heartbeat else None,
                                           command_timeout_s=0.3, command_retries=3,
                                           signing=self.gcs_signing.link() if self.gcs_signing else None))
        self.last: dict[tuple[int, str], object] = {}
        self.received: dict[tuple[int, str], list] = defaultdict(list)
        self.arrivals: list[tuple[int, str]] = []  # (sysid, type) of every message, in arrival order
        first = ("127.0.0.1", layout.gcs_port(0))
        self.gcs_runner = self.net.attach(self.gcs, first, self._on)
        for i in range(1, count):  # one GCS endpoint listens on every vehicle's GCS port
            self.net.alias(("127.0.0.1", layout.gcs_port(i)), first)
        self.host.start()

    def _on(self, msgs, src) -> None:
        for m in msgs:
            key = (m.get_srcSystem(), m.get_type())
            self.last[key] = m
            self.received[key].append((self.sched.time(), m))
            self.arrivals.append(key)

    def now(self) -> float:
        return self.sched.time()

    def run(self, seconds: float) -> None:
        self.sched.run_for(seconds)

    def msg(self, kind: str, sysid: int = 1):
        return self.last.get((sysid, kind))

    def count(self, kind: str, sysid: int = 1, since: float = -math.inf) -> int:
        return sum(1 for t, _ in self.received[(sysid, kind)] if t >= since)

    def statustexts(self, sysid: int = 1) -> list[str]:
        """The texts received, chunked ones (STATUSTEXT.id != 0) joined as a ground station does."""
        texts, chunks = [], {}
        for _, m in self.received[(sysid, "STATUSTEXT")]:
            if not m.id:
                texts.append(m.text)
                continue
            parts = chunks.setdefault(m.id, [])
            parts.append(m.text)
            if len(m.text) < 50:  # the last chunk (NUL-terminated, so shorter)
                texts.append("".join(chunks.pop(m.id)))
        return texts

    def command(self, command: int, *params: float, sysid: int = 1, settle_s: float = 0.5):
        pending = self.gcs_runner.command_long(sysid, 1, command, list(params))
        self.run(settle_s)
        return pending.result

    def send(self, msg, sysid: int = 1) -> None:
        self.gcs_runner.send(msg, sysid)

    def setpoint(self, x=0.0, y=0.0, z=-5.0, vx=0.0, vy=0.0, vz=0.0, mask=MASK_POSITION, sysid=1,
                 frame=mavlink.MAV_FRAME_LOCAL_NED, target_system=None, yaw=0.0) -> None:
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            int(self.now() * 1000), sysid if target_system is None else target_system, 1, frame, mask,
            x, y, z, vx, vy, vz, 0, 0, 0, yaw, 0), sysid)

    def stream(self, seconds: float, rate_hz: float = 20.0, **setpoint) -> None:
        """Stream the same setpoint for `seconds` (a setpoint then a wait, rate_hz times a second)."""
        for _ in range(int(round(seconds * rate_hz))):
            self.setpoint(**setpoint)
            self.run(1.0 / rate_hz)

    def position(self, sysid: int = 1) -> tuple[float, float, float]:
        lp = self.msg("LOCAL_POSITION_NED", sysid)
        return lp.x, lp.y, lp.z

    def mode(self, sysid: int = 1) -> str:
        from protocol.modes import mode_name
        hb = self.msg("HEARTBEAT", sysid)
        return mode_name(hb.autopilot, hb.custom_mode)

    def armed(self, sysid: int = 1) -> bool:
        return bool(self.msg("HEARTBEAT", sysid).base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def autopilot(self, sysid: int = 1):
        return self.host.autopilots[sysid - 1]
