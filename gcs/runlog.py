"""A run's records: per-cycle metrics tables (CSV) and `summary.json`.

    metrics.csv    one row per vehicle per cycle: time, phase, position (common frame), generated
                   target, error to r(t) + d_i0, neighbours, attitude, mode, telemetry age (since it
                   arrived), link loss, then the vehicle's clock as estimated from TIMESYNC
                   (protocol/timesync.py): the sample's age since it was taken, the clock offset, the
                   uplink and downlink latencies (empty until the first exchange)
    formation.csv  one row per cycle: r(t), formation RMS/max error, edges, components, algebraic
                   connectivity, minimum separation, edge additions/breaks, followers without target

summary.json fields (names are stable; scripts read them):
    scenario, law, clock, seed, duration_s, n_vehicles,
    vehicles: [{sysid, role, rms_error_m, final_error_m, max_tilt_deg, max_roll_deg, max_pitch_deg, rejoins,
               in_formation_s, left_formation: [{t_s, why}], rejoined_t_s, components: [{sysid, compid, type,
               autopilot, address, first_heard_t_s, last_heard_t_s, heartbeats}], link_timing {offset_ms,
               rtt_min_ms, rtt_last_ms, uplink_ms, downlink_ms, exchanges, rejected} (protocol/timesync.py),
               tracking_model {position_gain_1_s, velocity_gain_1_s, accel_max_m_s2, from_vehicle} (with
               law.delay_compensation = "predict": the model its prediction flew, gcs/vehicle_model.py)}],
    formation {flown, verdict, phase_s, phase_completed, held_s, held_share, min_held_share,
               fleet_in_formation_s}: whether the run flew its formation (gcs/membership.py; times are
               formation-phase seconds), other_components: [...] (heard, of systems that are not vehicles),
    formation_rms_error_m, steady_window_s, convergence_time_s, min_separation_m, edge_breaks,
    edge_additions, max_components, links {uplink, downlink: {sent, received, lost, duplicated,
    mean_latency_ms}}, setpoint_rate_hz, cycle_timing {period_ms, runs, late, late_fraction,
    lateness_ms, duration_ms: {p50, p95, p99, max}} (real time: snapshot to last setpoint out),
    wall_time_s, realtime_factor, mission {phase, abort_reason,
    events}, failover {enabled, rule, rejoin, leaders_now, events, reform_times_s}, warnings,
    duplicate_sysids {sysid: [addresses that claimed it]} (two systems with one id; empty if none),
    ended: how the run ended (gcs/outcome.py): completed (the formation was flown) | not_flown | aborted |
    refused (pre-flight check: nothing was armed) | sigint | sigterm | sighup | log_error | error,
    interrupted (signals received, real time), log_errors: [{log, errno, error, dropped_writes}] (a log
    that could not be written: it stopped, the fleet was landed; for the two tables a dropped write
    is a batch of up to 256 buffered rows), error (last line of an unexpected exception's traceback),
    failsafes: [{sysid, t_s, kind, ...}]   failsafes the vehicles declared, as the ground station saw
                   them; t_s is run time (as in metrics.csv); kind "mode_change" (left OFFBOARD/GUIDED
                   uncommanded: + mode, armed) or "statustext" (+ text),
    signing {...} (see gcs/signing_report.py)
"""
from __future__ import annotations

import csv
import math
from collections import deque
from pathlib import Path

import numpy as np

VEHICLE_COLUMNS = ["t_s", "phase", "formation_t_s", "sysid", "role", "x_m", "y_m", "z_m", "target_x_m",
                   "target_y_m", "error_m", "n_neighbors", "neighbors", "roll_deg", "pitch_deg", "mode", "armed",
                   "telemetry_age_s", "loss_ratio", "sample_age_s", "clock_offset_ms", "uplink_ms", "downlink_ms"]
CYCLE_COLUMNS = ["t_s", "phase", "formation_t_s", "r_x_m", "r_y_m", "rms_error_m", "max_error_m", "n_edges",
                 "n_components", "n_leaderless_components", "algebraic_connectivity", "min_separation_m",
                 "edges_added", "edges_broken", "n_without_target"]
ROWS_PER_WRITE = 256  # table rows buffered before they go to the file (flush/close drain them)
ATTITUDES_PER_PASS = 4096  # attitude samples buffered before the tilt maxima are brought up to date
_NO_TIMING = ["", "", "", ""]  # the clock columns before the vehicle's first TIMESYNC answer
_RAD2DEG = 180.0 / math.pi  # the factor np.degrees multiplies by: the same rounding


def _fmt(value, digits: int = 4):
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if not math.isfinite(value) else round(value, digits)
    return value


class RunRecorder:
    """Writes the metrics tables as the run goes, and builds summary.json at the end."""

    def __init__(self, run_dir: Path | None, scenario, every_n_cycles: int = 1, history: bool = True,
                 guard=None) -> None:
        """history: keep every formation cycle's errors in memory (t_formation, errors, rms, min_sep,
        components) for analysis after the run. Without it memory stays bounded however long the
        run (the summary needs only the last steady window and running extremes), as a long
        real-time flight or a soak needs."""
        self.scenario = scenario
        self.history = history
        self.guard = guard  # gcs.logguard.LogGuard: a table that cannot be written stops, the run goes on
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.every = max(1, every_n_cycles)
        self._files = []
        self._vehicle_csv = self._cycle_csv = None
        if self.run_dir is not None:
            self._vehicle_csv = self._open("metrics.csv", VEHICLE_COLUMNS)
            self._cycle_csv = self._open("formation.csv", CYCLE_COLUMNS)
        n = scenario.n
        self.t_formation: list[float] = []
        self.errors: list[np.ndarray] = []
        self.rms: list[float] = []
        self.min_sep: list[float] = []
        self.components: list[int] = []
        # What the summary needs, kept bounded: (t, errors) of the last steady window, and running values.
        self._recent: deque[tuple[float, np.ndarray]] = deque()
        self._flown_s = 0.0
        self._cycles_in_formation = 0
        self._any_unconverged = False
        self._converged_at_s: float | None = None
        self._min_sep_m = math.inf
        self._max_components: int | None = None
        self.edge_breaks = 0
        self.edge_additions = 0
        self._max_roll_deg = np.zeros(n)
        self._max_pitch_deg = np.zeros(n)
        self._max_tilt_deg = np.zeros(n)
        # Formation-phase attitudes not yet in the maxima: vehicle indices and (roll, pitch) in rad.
        self._attitude_index: list[int] = []
        self._attitude_rp_rad: list[tuple[float, float]] = []
        self.setpoints_at_formation_start: int | None = None
        self.setpoints_at_formation_end: int | None = None
        self._n = 0
        self._pending = {"metrics.csv": [], "formation.csv": []}  # rows not yet handed to the writer
        self._neighbor_key = None  # (adjacency, sysids, graph bytes) of the cached neighbour strings
        self._neighbor_strings: list[str] = []

    # The attitude maxima over the formation phase, up to date whenever read.
    @property
    def max_roll_deg(self) -> np.ndarray:
        self._update_attitude_maxima()
        return self._max_roll_deg

    @property
    def max_pitch_deg(self) -> np.ndarray:
        self._update_attitude_maxima()
        return self._max_pitch_deg

    @property
    def max_tilt_deg(self) -> np.ndarray:
        self._update_attitude_maxima()
        return self._max_tilt_deg

    def _update_attitude_maxima(self) -> None:
        """Fold the buffered attitudes into the maxima: one numpy pass for many cycles (maxima do
        not depend on the grouping, and each value goes through the same element-wise steps)."""
        if not self._attitude_index:
            return
        index = np.array(self._attitude_index, dtype=np.intp)
        att_deg = np.degrees(np.array(self._attitude_rp_rad, float).reshape(-1, 2))
        self._attitude_index, self._attitude_rp_rad = [], []
        roll, pitch = np.abs(att_deg[:, 0]), np.abs(att_deg[:, 1])
        tilt = np.degrees(np.arccos(np.clip(np.cos(np.radians(roll)) * np.cos(np.radians(pitch)), -1.0, 1.0)))
        np.maximum.at(self._max_roll_deg, index, roll)
        np.maximum.at(self._max_pitch_deg, index, pitch)
        np.maximum.at(self._max_tilt_deg, index, tilt)

    def _open(self, name: str, columns: list[str]):
        f = open(self.run_dir / name, "w", newline="")
        self._files.append((name, f))
        writer = csv.writer(f)
        writer.writerow(columns)
        return writer

    def _write_rows(self, name: str, writer, rows: list) -> None:
        if self.guard is None:
            writer.writerows(rows)
        else:
            self.guard.call(name, writer.writerows, rows)

    def _drain(self) -> None:
        """Hand every buffered row to its writer (through the guard, as each write)."""
        for name, writer in (("metrics.csv", self._vehicle_csv), ("formation.csv", self._cycle_csv)):
            rows = self._pending[name]
            if rows and writer is not None:
                self._pending[name] = []
                self._write_rows(name, writer, rows)

    def cycle(self, station, now: float, p, z, age) -> None:
        self._n += 1
        mission = station.mission
        phase = mission.phase
        t_run = now - (mission.started_s or now)
        ft = station.formation_time_s
        formation = phase == "formation"
        cyc = station.last_cycle if formation else None
        metrics = cyc.metrics if cyc is not None else None
        sysids = station.sysids
        tracks = station.fleet.tracks(sysids)
        heard = [k for k, t in enumerate(tracks) if t is not None]
        attitudes = [tracks[k].attitude_rpy_rad for k in heard]
        if formation and heard:
            self._attitude_index += heard
            self._attitude_rp_rad += [(a[0], a[1]) for a in attitudes]
            if len(self._attitude_index) >= ATTITUDES_PER_PASS:
                self._update_attitude_maxima()
        if formation and metrics is not None:
            if self.setpoints_at_formation_start is None:
                self.setpoints_at_formation_start = station.setpoints_sent
            self.setpoints_at_formation_end = station.setpoints_sent
            self._note_formation_cycle(ft, metrics)
            self.edge_breaks += len(metrics.edges_broken)
            self.edge_additions += len(metrics.edges_added)
        if self._vehicle_csv is None or (self._n - 1) % self.every:
            return
        # Cells repeated on every row: turned into their text once per cycle, not once per row.
        ft_out = _cell(_fmt(ft)) if ft is not None else ""
        t_out = _cell(_fmt(t_run))
        if heard:
            self._vehicle_rows(station, now, t_out, phase, ft_out, heard, tracks, attitudes, cyc, metrics,
                               formation, p, z, age)
        if metrics is not None:
            r = station.r_ne_m
            row = [t_out, phase, ft_out, _fmt(float(r[0])), _fmt(float(r[1])),
                   _fmt(metrics.rms_error_m), _fmt(metrics.max_error_m), metrics.n_edges, metrics.n_components,
                   metrics.n_leaderless_components, _fmt(metrics.algebraic_connectivity),
                   _fmt(metrics.min_separation_m), len(metrics.edges_added), len(metrics.edges_broken),
                   metrics.n_without_target]
        else:
            row = [t_out, phase, ft_out] + [""] * (len(CYCLE_COLUMNS) - 3)
        self._append("formation.csv", row)

    def _vehicle_rows(self, station, now, t_out, phase, ft_out, heard, tracks, attitudes, cyc, metrics,
                      formation, p, z, age) -> None:
        """metrics.csv rows of the vehicles heard: the cells as `_fmt` makes them, from Python floats
        (one tolist() per quantity; the table has a row per vehicle per cycle)."""
        sysids = station.sysids
        p_rows, z_list, age_list = p.tolist(), z.tolist(), age.tolist()
        targets = station.targets_common.tolist() if formation else None
        errors = metrics.errors_m.tolist() if metrics is not None else None
        n_neighbors = cyc.targets.n_neighbors.tolist() if cyc is not None else None
        neighbors = self._neighbors(cyc.adjacency, sysids) if cyc is not None else None
        leaders = np.asarray(station.leaders).tolist()
        rows = self._pending["metrics.csv"]
        for k, (roll, pitch, _) in zip(heard, attitudes):
            track = tracks[k]
            x, y = p_rows[k]
            zk, a = z_list[k], age_list[k]
            roll, pitch = roll * _RAD2DEG, pitch * _RAD2DEG
            tx, ty = (_num(targets[k][0]), _num(targets[k][1])) if targets is not None else ("", "")
            stats = track.link_stats()
            clock, taken_s = track.clock, track.position_taken_s(now)
            if taken_s is not None:
                timing = [_num(now - taken_s, 4), _num(clock.offset_s * 1e3, 3), _num(clock.uplink_s * 1e3, 3),
                          _num(clock.downlink_s * 1e3, 3)]
            else:
                timing = _NO_TIMING
            rows.append([
                t_out, phase, ft_out, sysids[k], "leader" if leaders[k] else "follower",
                _num(x), _num(y), _num(zk), tx, ty, _num(errors[k]) if errors is not None else "",
                n_neighbors[k] if n_neighbors is not None else "", neighbors[k] if neighbors is not None else "",
                _num(roll, 3), _num(pitch, 3), track.mode, int(track.armed), _num(a, 3),
                _fmt(stats.loss_ratio) if stats else "", *timing])
        if len(rows) >= ROWS_PER_WRITE:
            self._drain()

    def _neighbors(self, adjacency, sysids) -> list[str]:
        """Each vehicle's neighbours as "sysid;sysid", kept while the graph stays the same (most cycles)."""
        key = self._neighbor_key
        if key is not None and key[0] is adjacency and key[1] is sysids:
            return self._neighbor_strings
        graph = (adjacency.n, adjacency.dst.tobytes(), adjacency.src.tobytes())
        if key is None or key[1] is not sysids or key[2] != graph:
            names = [str(s) for s in sysids]
            self._neighbor_strings = [";".join([names[j] for j in js]) for js in adjacency.to_lists()]
        self._neighbor_key = (adjacency, sysids, graph)
        return self._neighbor_strings

    def _append(self, name: str, row: list) -> None:
        rows = self._pending[name]
        rows.append(row)
        if len(rows) >= ROWS_PER_WRITE:
            self._drain()

    def _note_formation_cycle(self, ft: float, metrics) -> None:
        errors = metrics.errors_m.copy()
        if self.history:
            self.t_formation.append(ft)
            self.errors.append(errors)
            self.rms.append(metrics.rms_error_m)
            self.min_sep.append(metrics.min_separation_m)
            self.components.append(metrics.n_components)
        self._cycles_in_formation += 1
        self._flown_s = ft
        self._recent.append((ft, errors))
        while self._recent[0][0] < ft - self.scenario.metrics.steady_window_s:
            self._recent.popleft()
        # Convergence: the first cycle below the band after the last one that was not (0 if never out).
        if not (metrics.rms_error_m < self.scenario.metrics.converged_m):
            self._any_unconverged = True
            self._converged_at_s = None
        elif self._converged_at_s is None:
            self._converged_at_s = ft if self._any_unconverged else 0.0
        if math.isfinite(metrics.min_separation_m):
            self._min_sep_m = min(self._min_sep_m, metrics.min_separation_m)
        self._max_components = max(self._max_components or 0, int(metrics.n_components))

    def flush(self) -> None:
        self._drain()
        for name, f in self._files:
            if self.guard is None:
                f.flush()
            else:
                self.guard.call(name, f.flush)

    def close(self) -> None:
        if self._files:
            self._drain()
        files, self._files = self._files, []
        for name, f in files:
            if self.guard is None:
                f.close()
            else:
                self.guard.close(name, f.close)

    # ------------------------------------------------------------------ summary
    def summary(self, station, *, wall_time_s: float, clock: str, links: dict | None = None) -> dict:
        s = self.scenario
        flown = self._flown_s if self._cycles_in_formation else 0.0
        # The steady-state window is the scenario's, unless the flight was too short for it to
        # exclude the initial transient: then the last third of the flight (stated in the summary).
        # Either way it lies within the last steady_window_s, which is what _recent keeps.
        window = s.metrics.steady_window_s if flown >= 2 * s.metrics.steady_window_s else round(flown / 3.0, 3)
        steady_errors = np.array([e for t, e in self._recent if t >= max(0.0, flown - window)]).reshape(-1, s.n)

        def rms_of(values):
            values = values[np.isfinite(values)]
            return float(np.sqrt(np.mean(values ** 2))) if len(values) else None

        last_errors = self._recent[-1][1] if self._recent else None
        mission = station.mission
        t0 = mission.started_s or 0.0
        vehicles = []
        for k, v in enumerate(s.vehicles):
            final = float(last_errors[k]) if last_errors is not None else math.nan
            vehicles.append({
                "sysid": v.sysid, "role": "leader" if v.leader else "follower",
                "rms_error_m": _round(rms_of(steady_errors[:, k]) if len(steady_errors) else None),
                "final_error_m": _round(final if math.isfinite(final) else None),
                "max_tilt_deg": _round(float(self.max_tilt_deg[k])),
                "max_roll_deg": _round(float(self.max_roll_deg[k])),
                "max_pitch_deg": _round(float(self.max_pitch_deg[k])),
                "rejoins": station.mission.vehicles[v.sysid].rejoins,
                **station.membership.vehicle_report(k),
                "components": _components(station.fleet.vehicles.get(v.sysid), t0),
                **_timing(station, v.sysid),
            })
        convergence = self._converged_at_s if self._cycles_in_formation else None
        if station.mission.resumed_at_s is not None and not self._any_unconverged:
            convergence = None  # resumed in flight and never out of the band since: not seen converging
        sent = (self.setpoints_at_formation_end or 0) - (self.setpoints_at_formation_start or 0)
        setpoint_rate = sent / flown / s.n if flown > 0 else None
        sim_s = station.scheduler.time() - (station.mission.started_s or 0.0)
        return {
            "scenario": s.name,
            "law": s.law.as_dict(),
            "clock": clock,
            "seed": s.seed,
            "duration_s": _round(flown),
            "n_vehicles": s.n,
            "vehicles": vehicles,
            "formation_rms_error_m": _round(rms_of(steady_errors.ravel()) if len(steady_errors) else None),
            "steady_window_s": window,
            "convergence_time_s": _round(convergence),
            "converged_below_m": s.metrics.converged_m,
            "min_separation_m": _round(self._min_sep_m if math.isfinite(self._min_sep_m) else None),
            "edge_breaks": self.edge_breaks,
            "edge_additions": self.edge_additions,
            "max_components": self._max_components,
            "links": links or {},
            "setpoint_rate_hz": _round(setpoint_rate),
            "cycle_timing": station.cycle_stats.as_dict(),
            "wall_time_s": _round(wall_time_s),
            "realtime_factor": _round(sim_s / wall_time_s if wall_time_s > 0 else None),
            "formation": station.membership.report(mission.formation_completed, s.duration_s, mission.abort_reason),
            "resumed": _resumed(station),
            "other_components": [c.as_dict(t0) for c in station.fleet.other_components()],
            "mission": {"phase": station.mission.phase, "abort_reason": station.mission.abort_reason,
                        "refused": mission.refused,
                        "events": station.mission.events,
                        "vehicles": {str(k): vm.events for k, vm in station.mission.vehicles.items()}},
            "failover": station.failover.report(),
            "failsafes": list(station.mission.failsafes),
            "warnings": list(s.warnings),
            "duplicate_sysids": {str(k): list(v) for k, v in getattr(station.fleet, "duplicate_sysids", {}).items()},
        }


def _resumed(station) -> dict | None:
    """A ground station that took over a formation in flight (distributed mode, restarted): when, in
    the formation's time (the companions' FORM_T) and in this run's, and how long it supervised.
    The summary's metrics, membership and `ended` are of that stretch; duration_s is the formation's
    time at its end, as the companions count it. None for a run that started its formation itself."""
    mission = station.mission
    if mission.resumed_at_s is None:
        return None
    return {"at_formation_t_s": _round(mission.resumed_at_s - mission.formation_start_s, 3),
            "at_run_t_s": _round(mission.resumed_at_s - (mission.started_s or mission.resumed_at_s), 3),
            "supervised_s": _round(station.membership.phase_s, 3)}


def _timing(station, sysid: int) -> dict:
    """The vehicle's clock and link latencies as estimated (`link_timing`), and with delay
    compensation the tracking model its prediction flew (`tracking_model`)."""
    track = station.fleet.vehicles.get(sysid)
    out = {"link_timing": track.clock.as_dict() if track is not None else None}
    models = getattr(station, "vehicle_models", None)
    if models is not None:
        out["tracking_model"] = models.report(sysid)
    return out


def _components(track, t0_s: float) -> list[dict]:
    """A vehicle's other components (camera, gimbal, companion...), as the ground station heard them."""
    if track is None:
        return []
    return [c.as_dict(t0_s) for _, c in sorted(track.components.items())]


def _num(value: float, digits: int = 4):
    """`_fmt` of a Python float: rounded, '' for NaN and inf (value - value is 0.0 for finite only)."""
    return round(value, digits) if value - value == 0.0 else ""


def _cell(value):
    """The text csv.writer writes for `value` (str() of a non-string; no field here holds a
    delimiter or a quote, so none is quoted): the same bytes when given instead."""
    return value if isinstance(value, str) else str(value)


def _round(value, digits: int = 4):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return None
    return round(float(value), digits)
