"""Plain progress lines for runs whose output is not a terminal (logs, CI): phase changes and one
status line every few seconds."""
from __future__ import annotations

import math
import sys

from .signing_report import summary_line


class ProgressPrinter:
    def __init__(self, every_s: float = 5.0, stream=None, prefix: str = "gcs") -> None:
        self.every_s = every_s
        self.stream = stream or sys.stdout
        self.prefix = prefix
        self._last_s = -math.inf
        self._events_seen = 0
        self._silenced = False

    def __call__(self, station, now: float) -> None:
        mission = station.mission
        if len(mission.events) > self._events_seen:  # most cycles: nothing new, no copy of the list
            for t, text in mission.events[self._events_seen:]:
                self._print(f"{self.prefix}: t={t - (mission.started_s or 0):7.1f} s  {text}")
            self._events_seen = len(mission.events)
        if now - self._last_s < self.every_s:
            return
        self._last_s = now
        states = {}
        for vm in mission.vehicles.values():
            states[vm.state] = states.get(vm.state, 0) + 1
        text = ", ".join(f"{n} {s}" for s, n in sorted(states.items()))
        extra = ""
        cyc = station.last_cycle
        if mission.phase == "formation" and cyc is not None and cyc.metrics is not None:
            m = cyc.metrics
            extra = (f"  t_f={station.formation_time_s:6.1f} s  rms {m.rms_error_m:.2f} m  "
                     f"components {m.n_components}  min sep {m.min_separation_m:.2f} m")
        self._print(f"{self.prefix}: [{mission.phase}] {text}{extra}")

    def _print(self, line: str) -> None:
        if self._silenced:
            return
        try:
            print(line, file=self.stream, flush=True)
        except OSError:  # the terminal hung up (EIO) or our reader went away: stop printing, not flying
            self._silenced = True


def print_summary(summary: dict, run_dir, stream=None) -> None:
    stream = stream or sys.stdout
    law = summary.get("law", {})
    print(f"\n{summary.get('scenario')}: {summary.get('mission', {}).get('phase')}"
          f"{' (' + summary['mission']['abort_reason'] + ')' if summary.get('mission', {}).get('abort_reason') else ''}",
          file=stream)
    predict = ", delay compensation predict" if law.get("delay_compensation") == "predict" else ""
    print(f"  law: {law.get('preset')} ({law.get('neighbor_mode')}, feed-forward {law.get('feedforward')}{predict})",
          file=stream)
    print(f"  formation RMS error {summary.get('formation_rms_error_m')} m over the last "
          f"{summary.get('steady_window_s')} s; converged after {summary.get('convergence_time_s')} s; "
          f"min separation {summary.get('min_separation_m')} m; edge breaks {summary.get('edge_breaks')}",
          file=stream)
    formation = summary.get("formation")
    if formation:
        print(f"  formation: {formation.get('verdict')}", file=stream)
    for v in summary.get("vehicles", []):
        comps = ",".join(f"{c['type'].lower()}" for c in v.get("components", []))
        print(f"  sysid {v['sysid']:3} {v['role']:8} rms {v['rms_error_m']} m  final {v['final_error_m']} m  "
              f"max tilt {v['max_tilt_deg']} deg  in formation {v.get('in_formation_s')} s"
              + (f"  (left {len(v['left_formation'])}x: {v['left_formation'][-1]['why']})"
                 if v.get("left_formation") else "") + (f"  components: {comps}" if comps else ""), file=stream)
    print(f"  {summary.get('duration_s')} s of formation flight, wall {summary.get('wall_time_s')} s, "
          f"real-time factor {summary.get('realtime_factor')}", file=stream)
    signing = summary_line(summary.get("signing", {}))
    if signing:
        print(signing, file=stream)
    if run_dir:
        print(f"  run directory: {run_dir}", file=stream)
