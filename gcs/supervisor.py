"""The ground station as supervisor of a distributed formation (gcs/companion.py runs the law).

Over the mesh (the ground station is one more radio on it, without a range limit) it
  - uploads the formation to every companion (gcs/formation_upload.py), resending until the
    companion's HEARTBEAT shows the upload's crc;
  - starts the formation phase: MAV_CMD_MISSION_START (COMMAND_INT) naming t = 0 as a UNIX instant,
    so every companion flies the same r(t) even if one hears the command a retry later;
  - stops it at the end (MAV_CMD_DO_PAUSE_CONTINUE, param1 = 0) before the mission lands the fleet;
  - overhears what the companions say: their status, the targets they command
    (POSITION_TARGET_GLOBAL_INT, into the metrics' target columns), their formation time (FORM_T,
    what a restarted ground station resumes from) and the mesh's link quality per pair (a TUNNEL
    report to us, gcs/mesh_report.py: what companion i hears of j).
A companion whose HEARTBEAT says ACTIVE with our crc flies its vehicle: the ground station stops
streaming setpoints to that vehicle (gcs/station.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.codec import mavlink

from . import formation_upload, mesh_report
from .companion import COMPID

UPLOAD_RETRY_S = 2.0
COMMAND_RETRY_S = 1.0
STATUS_STALE_S = 3.0  # a companion HEARTBEAT older than this: its state is not known now
TARGET_STALE_S = 1.5  # a reported target older than this is not shown as the vehicle's (they come at 2 Hz)


@dataclass
class CompanionTrack:
    sysid: int
    crc: int | None = None
    active: bool = False
    heard_s: float = -math.inf  # its last HEARTBEAT
    formation_t_s: float | None = None  # its FORM_T, and when it was heard
    formation_t_heard_s: float = -math.inf
    target_ne_m: tuple[float, float] = (math.nan, math.nan)
    target_v_ne_m_s: tuple[float, float] = (0.0, 0.0)
    target_heard_s: float = -math.inf
    links: dict[int, list] = field(default_factory=dict)  # neighbour sysid -> [quality, age_s, heard_s]
    last_upload_s: float = -math.inf
    start_pending: object = None
    start_acked: bool = False
    start_result: int | None = None
    stop_pending: object = None
    stop_sent_s: float = -math.inf
    handed_over_s: float | None = None  # when the ground station first left it to its companion


class Supervisor:
    def __init__(self, scenario, scheduler, epoch_unix_s: float) -> None:
        self.scenario = scenario
        self.scheduler = scheduler
        self.epoch_unix_s = epoch_unix_s
        self.crc, self.chunks = formation_upload.encode(scenario.as_dict())
        self.companions = {sysid: CompanionTrack(sysid) for sysid in scenario.sysids}
        self.mesh = None  # the mesh link's runner (bind)
        self.start_unix_s: float | None = None
        self.resumed_at_s: float | None = None
        self.uploads_sent = 0
        self.events: list[tuple[float, str]] = []

    def bind(self, mesh_runner) -> None:
        self.mesh = mesh_runner
        mesh_runner.on_messages = self.on_mesh

    def _note(self, text: str) -> None:
        self.events.append((round(self.scheduler.time(), 3), text))

    # ------------------------------------------------------------------ what the companions say
    def on_mesh(self, msgs, source) -> None:
        now = self.scheduler.time()
        for m in msgs:
            header = m._header
            if header.srcComponent != COMPID:
                continue
            track = self.companions.get(header.srcSystem)
            if track is None:
                continue  # not one of ours
            name = m.get_type()
            if name == "HEARTBEAT":
                track.crc, track.heard_s = m.custom_mode, now
                track.active = m.system_status == mavlink.MAV_STATE_ACTIVE and m.custom_mode == self.crc
            elif name == "POSITION_TARGET_GLOBAL_INT":
                north, east, _ = self.scenario.geo_origin.to_ned(m.lat_int * 1e-7, m.lon_int * 1e-7, m.alt)
                track.target_ne_m, track.target_v_ne_m_s, track.target_heard_s = (north, east), (m.vx, m.vy), now
            elif name == "NAMED_VALUE_FLOAT":
                self._named_value(track, m, now)
            elif name == "TUNNEL":
                for j, quality, age_s in mesh_report.decode(m) or ():
                    track.links[j] = [quality, age_s, now]

    def _named_value(self, track: CompanionTrack, m, now: float) -> None:
        name = m.name if isinstance(m.name, str) else m.name.decode(errors="replace")
        name = name.rstrip("\0")
        if name == "FORM_T":
            track.formation_t_s, track.formation_t_heard_s = float(m.value), now

    # ------------------------------------------------------------------ questions the station asks
    def fresh(self, sysid: int, now: float) -> bool:
        return now - self.companions[sysid].heard_s <= STATUS_STALE_S

    def uploaded(self, sysid: int) -> bool:
        return self.companions[sysid].crc == self.crc

    def all_uploaded(self) -> bool:
        return all(self.uploaded(s) for s in self.companions)

    def not_uploaded(self) -> list[int]:
        return [s for s in self.companions if not self.uploaded(s)]

    def flies(self, sysid: int, now: float) -> bool:
        """Its companion flies the vehicle (ACTIVE with our formation, heard lately)."""
        track = self.companions[sysid]
        return track.active and self.fresh(sysid, now)

    def targets(self, sysids, now: float) -> tuple[np.ndarray, np.ndarray]:
        """The targets the companions last said they command (common frame); NaN when not heard lately."""
        p = np.full((len(sysids), 2), np.nan)
        v = np.zeros((len(sysids), 2))
        for k, sysid in enumerate(sysids):
            track = self.companions[sysid]
            if now - track.target_heard_s <= TARGET_STALE_S:
                p[k], v[k] = track.target_ne_m, track.target_v_ne_m_s
        return p, v

    def resumable_t_s(self, now: float) -> float | None:
        """Every companion flies our formation: the formation's time now (a restarted ground
        station resumes there), else None."""
        times = []
        for sysid, track in self.companions.items():
            if not self.flies(sysid, now) or track.formation_t_s is None:
                return None
            times.append(track.formation_t_s + (now - track.formation_t_heard_s))
        return max(times) if times else None

    # ------------------------------------------------------------------ what the station does
    def step(self, now: float, phase: str, formation_start_s: float | None) -> None:
        """Once per ground-station cycle: uploads before the formation, the start command at its
        start, the stop command after it."""
        if self.mesh is None:
            return
        if phase in ("waiting", "takeoff"):
            self._upload(now)
        elif phase == "formation":
            if self.start_unix_s is None:
                self.start_unix_s = formation_start_s + self.epoch_unix_s
            self._start_all(now)
        elif phase in ("landing", "done", "aborted") and self.start_unix_s is not None:
            self._stop_all(now)

    def _upload(self, now: float) -> None:
        for sysid, track in self.companions.items():
            if track.crc == self.crc or now - track.last_upload_s < UPLOAD_RETRY_S:
                continue
            track.last_upload_s = now
            for msg in formation_upload.tunnel_messages(self.chunks, sysid, COMPID):
                self.mesh.send(msg, sysid)
            self.uploads_sent += 1

    def _start_all(self, now: float) -> None:
        seconds = math.floor(self.start_unix_s)
        micros = int(round((self.start_unix_s - seconds) * 1e6))
        for sysid, track in self.companions.items():
            pending = track.start_pending
            if pending is not None and pending.result is not None:
                track.start_result = pending.result.mav_result
                track.start_acked = pending.result.accepted
                track.start_pending = pending = None
            if track.start_acked:
                if track.handed_over_s is None and self.flies(sysid, now):
                    track.handed_over_s = now
                continue
            if pending is None:
                track.start_pending = self.mesh.command_int(sysid, COMPID, mavlink.MAV_CMD_MISSION_START,
                                                            mavlink.MAV_FRAME_MISSION, [0, 0, 0, 0], seconds, micros)

    def _stop_all(self, now: float) -> None:
        for sysid, track in self.companions.items():
            if not (track.active and self.fresh(sysid, now)) or now - track.stop_sent_s < COMMAND_RETRY_S:
                continue
            track.stop_sent_s = now
            track.stop_pending = self.mesh.command_long(sysid, COMPID, mavlink.MAV_CMD_DO_PAUSE_CONTINUE, [0])

    def adopt(self, t_formation_s: float, now: float) -> None:
        """A restarted ground station took over a formation in flight at its time t."""
        self.start_unix_s = now - t_formation_s + self.epoch_unix_s
        self.resumed_at_s = now
        for track in self.companions.values():
            track.start_acked, track.handed_over_s = True, now
        self._note(f"resumed supervision of the formation in flight at t = {t_formation_s:.1f} s")

    # ------------------------------------------------------------------ the summary
    def mesh_links(self, now: float) -> list[dict]:
        """Per directed pair j -> i as companion i reports it: quality, age, report age."""
        out = []
        for sysid, track in self.companions.items():
            for j, (quality, age_s, heard_s) in sorted(track.links.items()):
                out.append({"from": j, "to": sysid, "quality": _round(quality), "age_s": _round(age_s),
                            "reported_s_ago": _round(now - heard_s)})
        return out

    def as_dict(self, now: float) -> dict:
        return {
            "formation_crc": f"{self.crc:08x}", "upload_chunks": len(self.chunks), "uploads_sent": self.uploads_sent,
            "resumed_at_s": self.resumed_at_s,
            "companions": [{"sysid": s, "holds_formation": t.crc == self.crc, "active": t.active,
                            "start_acked": t.start_acked, "start_result": t.start_result,
                            "handed_over_s": _round(t.handed_over_s), "last_heard_s_ago": _round(now - t.heard_s)}
                           for s, t in self.companions.items()],
            "mesh_links": self.mesh_links(now),
            "events": [list(e) for e in self.events],
        }


def _round(value, digits: int = 3):
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)
