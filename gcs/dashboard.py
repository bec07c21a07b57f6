"""Live terminal dashboard of a ground-station run (rich).

    with Dashboard() as dash:          # owns a rich Live on the alternate screen
        run.on_cycle.append(dash)      # a station hook: dash(station, now) after every cycle
        summary = asyncio.run(run.run())

`render(station, now, width, height)` is the pure part: it reads the station (never changes it)
and returns a renderable of at most `height` lines of at most `width` cells, built from plain
`rich.text.Text` lines (no Table/Layout measuring: about 1-2 ms for 4 vehicles, a few ms for 250).
Tests call it without a terminal. `Dashboard` is the plumbing: it redraws from the hook, at most
every `refresh_s` of wall time (so on the asyncio loop's thread, never concurrently with the
station's cycle), catches the hook's own errors (a dashboard must not stop a flight), and sends
stray stdout/stderr writes into its event pane (replayed on stderr when it closes).

Frame, top to bottom:
  header (2 lines)   scenario, law, phase, times, cycle; RMS error, components, λ2, min separation,
                     edges
  vehicle table      one row per vehicle in sysid order; for a fleet that does not fit, the worst
                     rows that fit (absent/failed first, then stale telemetry, then largest error),
                     with a "showing K of N, worst first" footer and a fleet summary
  map | events       a top-down map of the common frame (x to the right, y up: the paper's plots),
                     and the latest mission events, vehicle events and STATUSTEXTs
Distributed mode (station.supervisor set): "distributed" in the header, a companion column in the
table (does the vehicle's companion hold our formation, fly it, acknowledge the start, talk), and
above the events the mesh's link health as the companions report it (supervisor.mesh_links): for a
few vehicles a matrix of link quality per directed pair, for a fleet the worst pairs; a summary line
(pairs heard, median quality, worst) either way.

`use_dashboard(stream)` says whether a stream is a terminal that can show it.
"""
from __future__ import annotations

import io
import math
import os
import sys
import textwrap
import time
import traceback
from collections import deque
from typing import Any, Iterable, Sequence

import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.text import Text

from .supervisor import STATUS_STALE_S

__all__ = ["Dashboard", "render", "use_dashboard", "vehicle_label"]

MIN_BOTTOM_LINES = 8
ERROR_RED_M = 1.0
DEFAULT_STALE_S = 1.0
CELL_ASPECT = 2.0  # a terminal cell is about twice as tall as it is wide
TRAIL_S = 20.0  # how much of r(t)'s past the map draws
TRAIL_POINTS = 60
NICE_STEPS = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0)
MIN_M_PER_COL = 0.1
PER_VEHICLE_EVENTS = 6  # the latest this many events and STATUSTEXTs of each vehicle are considered
MAX_NBRS_EXTRA = 20  # a wide terminal widens the neighbours column by at most this much
GROUP_S = 3.0  # the same event from several vehicles within this long is one line
MESH_MATRIX_MAX_N = 8  # up to this many vehicles the mesh pane is a matrix, above it the worst pairs
MESH_GOOD_Q = 0.9  # link quality (share of frames that arrived) at or above this: green
MESH_POOR_Q = 0.5  # ... below this: red; between: yellow
MESH_LATE_S = 1.0  # a link whose last frame was this old when reported: late (10 broadcasts at 10 Hz)

PHASE_STYLE = {"waiting": "bold yellow", "takeoff": "bold cyan", "formation": "bold green",
               "landing": "bold blue", "done": "bold green", "aborted": "bold white on red"}
STATE_STYLE = {"absent": "yellow", "failed": "bold red", "ready": "green", "landing": "blue", "landed": "dim"}
SEVERITY_TAG = {0: "EMERG", 1: "ALERT", 2: "CRIT", 3: "ERR", 4: "WARN", 5: "NOTE", 6: "INFO", 7: "DBG"}


def use_dashboard(stream) -> bool:
    """True when `stream` is a terminal (and TERM is not "dumb"): show the dashboard, not progress lines."""
    if os.environ.get("TERM", "") == "dumb":
        return False
    return _isatty(stream)


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed file
        return False


def vehicle_label(sysid: int) -> str:
    """One character per vehicle on the map: 1-9, then a-z for 10-35, A-Z for 36-61, 'o' above."""
    if 1 <= sysid <= 9:
        return str(sysid)
    if 10 <= sysid <= 35:
        return chr(ord("a") + sysid - 10)
    if 36 <= sysid <= 61:
        return chr(ord("A") + sysid - 36)
    return "o"


# --------------------------------------------------------------------------- small helpers


def _f(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _fit(text: str, width: int, align: str = "<") -> str:
    """Exactly `width` characters: padded, or cut with an ellipsis."""
    if width <= 0:
        return ""
    if len(text) > width:
        return text[:width - 1] + "…" if width > 1 else text[:1]
    return f"{text:{align}{width}}"


def _line(parts: Iterable[tuple[str, str]], width: int) -> Text:
    """A Text from (string, style) parts, cut to `width` cells."""
    text = Text(no_wrap=True, overflow="crop", end="")
    for s, style in parts:
        text.append(s, style or None)
    if text.cell_len > width:
        text.truncate(width, overflow="ellipsis")
    return text


def _title(title: str, width: int, style: str = "bold") -> Text:
    """`─ title ───────` across `width` cells."""
    head = f" {title} "
    text = Text(no_wrap=True, overflow="crop", end="")
    if len(head) + 1 >= width:
        text.append(_fit(head.strip(), width), style)
        return text
    text.append("─", "dim")
    text.append(head, style)
    text.append("─" * (width - len(head) - 1), "dim")
    return text


def _hcat(left: Text, left_width: int, sep: Text, right: Text) -> Text:
    out = left.copy()
    out.truncate(left_width, overflow="crop", pad=True)
    out.append_text(sep)
    out.append_text(right)
    return out


def _error_style(err: float, converged_m: float) -> str:
    if not math.isfinite(err):
        return "dim"
    if err > ERROR_RED_M:
        return "bold red"
    if err > converged_m:
        return "yellow"
    return "green"


def _nice_ceil(value: float) -> float:
    if not (value > 0) or not math.isfinite(value):
        return 1.0
    exp = math.floor(math.log10(value))
    for base in (10.0 ** exp, 10.0 ** (exp + 1)):
        for step in NICE_STEPS:
            if step * base >= value * (1 - 1e-9):
                return step * base
    return 10.0 ** (exp + 1)


def _fmt_m(value: float) -> str:
    return f"{value:g}" if value >= 0.1 else f"{value:.2g}"


# --------------------------------------------------------------------------- what one frame knows


class _Snapshot:
    """Everything render() needs from the station, gathered once per frame (arrays over the fleet)."""

    def __init__(self, station, now: float) -> None:
        self.station = station
        self.now = now
        scenario = station.scenario
        self.sysids = list(station.sysids)
        n = self.n = len(self.sysids)
        self.leaders = np.asarray(station.leaders, bool).reshape(-1) if n else np.zeros(0, bool)
        if self.leaders.shape != (n,):
            self.leaders = np.zeros(n, bool)
        self.mission = station.mission
        self.phase = str(self.mission.phase)
        self.formation = self.phase == "formation"
        law = getattr(scenario, "law", None)
        self.law = law
        self.stale_s = _f(getattr(law, "stale_after_s", DEFAULT_STALE_S))
        if not self.stale_s > 0:
            self.stale_s = DEFAULT_STALE_S
        metrics_spec = getattr(scenario, "metrics", None)
        self.converged_m = _f(getattr(metrics_spec, "converged_m", 0.5))
        if not math.isfinite(self.converged_m):
            self.converged_m = 0.5
        self.cycle = station.last_cycle
        self.metrics = getattr(self.cycle, "metrics", None) if self.cycle is not None else None
        self.errors = np.full(n, np.nan)
        if self.metrics is not None:
            e = np.asarray(self.metrics.errors_m, float).reshape(-1)
            if e.shape == (n,):
                self.errors = e
        vehicles = station.fleet.vehicles
        self.tracks = [vehicles.get(s) for s in self.sysids]
        self.pos = np.full((n, 3), np.nan)
        self.age = np.full(n, np.inf)
        for k, t in enumerate(self.tracks):
            if t is None:
                continue
            p = np.asarray(t.p_common_ned_m, float).reshape(-1)
            if p.shape == (3,):
                self.pos[k] = p
            self.age[k] = _f(t.telemetry_age_s(now))
        targets = np.asarray(station.targets_common, float)
        self.targets = targets if targets.shape == (n, 2) else np.full((n, 2), np.nan)
        r = np.asarray(station.r_ne_m, float).reshape(-1)
        self.r = r if r.shape == (2,) else np.full(2, np.nan)
        mv = self.mission.vehicles
        self.vm = [mv.get(s) for s in self.sysids]
        self.states = [str(getattr(v, "state", "absent")) if v is not None else "absent" for v in self.vm]
        self.stale = (self.age > self.stale_s) & np.isfinite(self.age)
        self.unheard = ~np.isfinite(self.age)
        self._neighbor_lists = None
        self.supervisor = getattr(station, "supervisor", None)  # distributed mode: the companions' supervisor
        self._mesh_links = None

    def mesh_links(self) -> list[dict]:
        """supervisor.mesh_links(now), once per frame ([] when centralized)."""
        if self._mesh_links is None:
            self._mesh_links = list(self.supervisor.mesh_links(self.now)) if self.supervisor is not None else []
        return self._mesh_links

    def neighbors(self, k: int) -> list[int] | None:
        if self.cycle is None:
            return None
        if self._neighbor_lists is None:
            self._neighbor_lists = self.cycle.adjacency.to_lists()
        lists = self._neighbor_lists
        return lists[k] if k < len(lists) else []

    def badness(self) -> np.ndarray:
        """Sort key for "worst first": failed/absent, then unheard, then stale, then by error."""
        n = self.n
        level = np.zeros(n)
        level[self.stale] = 1.0
        level[self.unheard] = 2.0
        level[np.array([s in ("absent", "failed") for s in self.states], bool)] = 3.0
        err = np.where(np.isfinite(self.errors), self.errors, -1.0)
        return level * 1e9 + err


# --------------------------------------------------------------------------- header


def _header(snap: _Snapshot, width: int) -> list[Text]:
    st = snap.station
    scenario = st.scenario
    mission = snap.mission
    law = snap.law
    name = str(getattr(scenario, "name", "scenario"))
    started = getattr(mission, "started_s", None)
    t_run = snap.now - started if started is not None else math.nan
    ft = st.formation_time_s
    duration = _f(getattr(scenario, "duration_s", math.nan))
    law_variants = ["law ?"]
    if law is not None:
        preset = getattr(law, "preset", "?")
        mode, ff = getattr(law, "neighbor_mode", "?"), getattr(law, "feedforward", "?")
        d = _f(getattr(law, "sensing_range_m", math.nan))
        predict = ", predict" if getattr(law, "delay_compensation", "none") == "predict" else ""
        law_variants = [f"law {preset} ({mode}, ff {ff}{predict}, d {d:g} m)", f"law {preset} ({mode}, ff {ff}{predict})",
                        f"law {preset}"]
    times = f"t {t_run:.1f} s" if math.isfinite(t_run) else "t —"
    if ft is not None:
        ended = _formation_end(mission) if not snap.formation else None
        if ended is not None and getattr(mission, "formation_start_s", None) is not None:
            ft = ended - mission.formation_start_s  # the formation phase is over: how long it flew
        times += f"  t_f {ft:.1f}"
        times += f"/{duration:g} s" if math.isfinite(duration) else " s"
    since = getattr(mission, "phase_since_s", None)
    if not snap.formation and since is not None and math.isfinite(_f(since)) and snap.phase not in ("done", "aborted"):
        times += f"  ({snap.phase} {snap.now - since:.1f} s)"
    badge = f" {snap.phase.upper()} "
    arch = "  distributed" if snap.supervisor is not None else ""
    fixed = len(name) + len(arch) + len(badge) + len(times) + 6
    law_text = next((v for v in law_variants if fixed + len(v) <= width), law_variants[-1])
    line1 = _line([(name, "bold"), (arch, "bold magenta"), ("  ", ""), (law_text, ""), ("  ", ""),
                   (badge, PHASE_STYLE.get(snap.phase, "bold")), ("  ", ""), (times, "")], width)

    m = snap.metrics
    if m is None:
        ready = sum(1 for s in snap.states if s == "ready")
        parts = [("formation metrics: — (no formation cycle yet)", "dim"),
                 (f"   {ready}/{snap.n} ready", "")]
    else:
        live = snap.formation
        dim = "" if live else "dim"
        rms = _f(m.rms_error_m)
        rms_style = _error_style(rms, snap.converged_m) if live else "dim"
        parts = [("RMS " if live else "final RMS ", dim), (f"{rms:.2f} m", rms_style)]
        max_err = _f(getattr(m, "max_error_m", math.nan))
        if math.isfinite(max_err):
            parts.append((f" (max {max_err:.2f})", dim))
        comps = int(m.n_components)
        leaderless = int(getattr(m, "n_leaderless_components", 0) or 0)
        parts += [("  comp ", dim), (str(comps), ("bold red" if comps > 1 else "green") if live else "dim")]
        if leaderless:
            parts.append((f" ({leaderless} leaderless)", "bold red" if live else "dim"))
        lam = _f(m.algebraic_connectivity)
        parts += [("  λ2 ", dim), (f"{lam:.2f}" if math.isfinite(lam) else "—", dim)]
        sep = _f(m.min_separation_m)
        sep_text = f"{sep:.2f} m" if math.isfinite(sep) else "—"
        pair = getattr(m, "min_separation_pair", None)
        if math.isfinite(sep) and pair is not None and len(pair) == 2 and all(0 <= int(i) < snap.n for i in pair):
            sep_text += f" ({snap.sysids[int(pair[0])]}-{snap.sysids[int(pair[1])]})"
        parts += [("  min sep ", dim), (sep_text, ("bold red" if sep < 1.0 else "") if live else "dim")]
        parts += [("  edges ", dim), (str(int(m.n_edges)), dim)]
        holding = int(getattr(m, "n_without_target", 0) or 0)
        if holding:
            parts += [("  holding ", dim), (str(holding), "yellow" if live else "dim")]
    parts.append((f"  cycle {st.cycles}", "dim"))
    if getattr(mission, "abort_reason", None):  # first: it matters more than anything after it
        parts = [(f"ABORT: {mission.abort_reason}", "bold red"), ("  ", "")] + parts
    return [line1, _line(parts, width)]


def _formation_end(mission) -> float | None:
    """When the formation phase ended (the "phase landing" event after it), or None."""
    start = getattr(mission, "formation_start_s", None)
    if start is None:
        return None
    for t, text in reversed(list(mission.events)[-50:]):
        if str(text).startswith("phase landing") or str(text).startswith("phase aborted"):
            if _f(t) >= start:
                return _f(t)
    return None


# --------------------------------------------------------------------------- vehicle table

# name, header, width, priority (lower: dropped last), alignment
_COLUMNS = [
    ("id", "id", 3, 0, ">"), ("role", "R", 1, 0, "<"), ("mode", "mode", 8, 2, "<"), ("arm", "arm", 3, 4, "<"),
    ("x", "x", 6, 1, ">"), ("y", "y", 6, 1, ">"), ("alt", "alt", 5, 5, ">"), ("target", "target x,y", 11, 3, ">"),
    ("err", "err", 5, 0, ">"), ("nbrs", "neighbours", 10, 3, "<"), ("loss", "loss", 5, 4, ">"),
    ("age", "age", 5, 2, ">"), ("lat", "up/dn ms", 8, 6, ">"), ("clock", "clock", 7, 8, ">"),
    ("comps", "comps", 9, 7, "<"), ("cc", "companion", 9, 1, "<"),
    ("state", "state", 11, 1, "<"),
]
# How the components column names a vehicle's other components (by MAV_TYPE name).
COMPONENT_ABBREVIATIONS = {"CAMERA": "cam", "GIMBAL": "gim", "ONBOARD_CONTROLLER": "cc", "ADSB": "adsb"}
COMPONENT_STALE_S = 3.0  # a component not heard for this long is shown dimmed with a "?"


def _table_columns(width: int, with_clock: bool, with_components: bool = False,
                   with_companion: bool = False) -> list[tuple[str, str, int, str]]:
    """The columns that fit `width`; the latency and clock columns once a vehicle's clock is known,
    the companion column in distributed mode."""
    cols = [c for c in _COLUMNS if (with_clock or c[0] not in ("lat", "clock")) and (with_components or c[0] != "comps")
            and (with_companion or c[0] != "cc")]
    while cols and sum(c[2] for c in cols) + len(cols) - 1 > width:
        worst = max(range(len(cols)), key=lambda i: (cols[i][3], i))
        if cols[worst][3] == 0:
            break
        del cols[worst]
    spare = min(MAX_NBRS_EXTRA, max(0, width - (sum(c[2] for c in cols) + len(cols) - 1)))
    return [(name, head, w + (spare if name == "nbrs" else 0), align) for name, head, w, _, align in cols]


def _vehicle_cells(snap: _Snapshot, k: int) -> dict[str, tuple[str, str]]:
    sysid = snap.sysids[k]
    t = snap.tracks[k]
    leader = bool(snap.leaders[k])
    cells: dict[str, tuple[str, str]] = {
        "id": (str(sysid), "bold cyan" if leader else "bold"),
        "role": ("L", "bold cyan") if leader else ("F", "dim"),
    }
    if t is None:
        cells["mode"] = ("unheard", "yellow")
        cells["arm"] = ("", "")
    else:
        mode = str(t.mode)
        if mode.startswith("AUTO."):
            mode = mode[5:]
        cells["mode"] = (mode, "")
        cells["arm"] = ("yes", "bold") if t.armed else ("no", "dim")
    x, y, z = snap.pos[k]
    cells["x"] = (f"{x:.1f}" if math.isfinite(x) else "—", "")
    cells["y"] = (f"{y:.1f}" if math.isfinite(y) else "—", "")
    cells["alt"] = (f"{0.0 - z:.1f}".replace("-0.0", "0.0") if math.isfinite(z) else "—", "")
    tx, ty = snap.targets[k]
    if snap.formation and math.isfinite(tx) and math.isfinite(ty):
        cells["target"] = (f"{tx:.1f},{ty:.1f}", "")
    else:
        cells["target"] = ("—", "dim")
    err = snap.errors[k]
    err_text = "—" if not math.isfinite(err) else (f"{err:.2f}" if err < 100 else f"{err:.0f}")
    cells["err"] = (err_text, _error_style(err, snap.converged_m) if snap.formation else "dim")
    nb = snap.neighbors(k)
    if nb is None:
        cells["nbrs"] = ("—", "dim")
    elif not nb:
        cells["nbrs"] = ("none", "yellow" if snap.formation else "dim")
    else:
        cells["nbrs"] = (",".join(str(snap.sysids[j]) for j in nb if 0 <= j < snap.n), "")
    stats = t.link_stats() if t is not None else None
    if stats is not None:
        loss = _f(stats.loss_ratio) * 100
        loss_style = "bold red" if loss >= 20 else ("yellow" if loss >= 5 else "")
        cells["loss"] = (f"{loss:.1f}%" if loss < 100 else "100%", loss_style)
    else:
        cells["loss"] = ("—", "dim")
    age = snap.age[k]
    if not math.isfinite(age):
        cells["age"] = ("—", "yellow")
    else:
        text = f"{age:.2f}" if age < 10 else (f"{age:.0f}" if age < 1e4 else ">1e4")
        cells["age"] = (text, "bold yellow" if snap.stale[k] else ("yellow" if age > snap.stale_s / 2 else "dim"))
    cells["lat"], cells["clock"] = _clock_cells(getattr(t, "clock", None) if t is not None else None)
    cells["comps"] = _components_cell(t, snap.now)
    if snap.supervisor is not None:
        cells["cc"] = _companion_cell(snap, sysid)
    vm = snap.vm[k]
    state = snap.states[k]
    rejoins = int(getattr(vm, "rejoins", 0) or 0) if vm is not None else 0
    cells["state"] = (state + (f" ↻{rejoins}" if rejoins else ""),
                      STATE_STYLE.get(state, "cyan") if not rejoins else "bold yellow")
    if snap.stale[k] or snap.unheard[k]:
        cells["id"] = (cells["id"][0], "bold yellow")
    return cells


def _clock_cells(clock) -> tuple[tuple[str, str], tuple[str, str]]:
    """Uplink/downlink latency (ms) and the vehicle clock's offset from ours, as TIMESYNC estimates them."""
    offset = getattr(clock, "offset_s", None)
    if offset is None:
        return ("—", "dim"), ("—", "dim")
    up, down = _f(clock.uplink_s) * 1e3, _f(clock.downlink_s) * 1e3
    worst = max(up if math.isfinite(up) else 0.0, down if math.isfinite(down) else 0.0)
    style = "bold red" if worst >= 150 else ("yellow" if worst >= 50 else "dim")
    text = "/".join(f"{v:.0f}" if math.isfinite(v) else "—" for v in (up, down))
    magnitude = abs(offset)
    if magnitude < 1.0:
        shown = f"{offset * 1e3:+.0f}ms"
    elif magnitude < 1e4:
        shown = f"{offset:+.1f}s"
    elif magnitude < 1e6:
        shown = f"{offset / 3600.0:+.1f}h"  # a monotonic clock's or a long-running vehicle's boot offset
    else:
        shown = f"{offset:+.0e}s"
    return (text, style), (shown, "dim")


def _components_cell(t, now: float) -> tuple[str, str]:
    """The vehicle's other components (camera, gimbal, companion...), "?" after a silent one."""
    components = getattr(t, "components", None) if t is not None else None
    if not components:
        return ("", "")
    names, silent = [], False
    for _, c in sorted(components.items()):
        name = COMPONENT_ABBREVIATIONS.get(c.kind, c.kind.lower())
        if now - c.last_heard_s > COMPONENT_STALE_S:
            name, silent = name + "?", True
        names.append(name)
    return (",".join(names), "yellow" if silent else "dim")


def _companion_cell(snap: _Snapshot, sysid: int) -> tuple[str, str]:
    """What the vehicle's companion says of itself: flies our formation / holds it / holds none or
    another; "✓" once it acknowledged the start; "silent" when its HEARTBEAT is overdue."""
    sup = snap.supervisor
    track = sup.companions.get(sysid)
    if track is None or not math.isfinite(_f(track.heard_s)):
        return ("unheard", "yellow")
    ack = " ✓" if track.start_acked else ""
    since = snap.now - track.heard_s
    if since > STATUS_STALE_S:
        return (f"silent {since:.0f}s" if since < 100 else "silent", "bold yellow")
    if track.crc != sup.crc:
        return ("no form" if not track.crc else "other fm", "yellow")
    if track.active:
        return ("flies" + ack, "green")
    # Holding the formation without flying it: expected before the formation phase, not during it.
    return ("holds" + ack, "bold yellow" if snap.formation else "dim")


def _table(snap: _Snapshot, width: int, max_lines: int) -> list[Text]:
    n = snap.n
    with_clock = any(getattr(getattr(t, "clock", None), "offset_s", None) is not None for t in snap.tracks)
    with_components = any(t is not None and getattr(t, "components", None) for t in snap.tracks)
    cols = _table_columns(width, with_clock, with_components, snap.supervisor is not None)
    head = Text(no_wrap=True, overflow="crop", end="")
    for i, (name, label, w, align) in enumerate(cols):
        if i:
            head.append(" ")
        head.append(_fit(label, w, align), "bold underline" if name != "nbrs" else "bold underline")
    rows_budget = max(1, max_lines - 2)  # header and footer lines
    if n <= rows_budget:
        order = list(range(n))
        truncated = False
    else:
        bad = snap.badness()
        # worst first; ties by sysid order (stable)
        order = sorted(np.argsort(-bad, kind="stable")[:rows_budget].tolist(), key=lambda k: (-bad[k], k))
        truncated = True
    lines = [head]
    for k in order:
        cells = _vehicle_cells(snap, k)
        line = Text(no_wrap=True, overflow="crop", end="")
        for i, (name, _, w, align) in enumerate(cols):
            if i:
                line.append(" ")
            s, style = cells[name]
            line.append(_fit(s, w, align), style or None)
        lines.append(line)
    lines.append(_line(_fleet_summary(snap, len(order), truncated), width))
    return lines


def _fleet_summary(snap: _Snapshot, shown: int, truncated: bool) -> list[tuple[str, str]]:
    n = snap.n
    parts: list[tuple[str, str]] = []
    if truncated:
        parts.append((f"showing {shown} of {n}, worst first", "bold"))
    else:
        parts.append((f"{n} vehicle{'s' if n != 1 else ''}", "bold"))
    counts: dict[str, int] = {}
    for s in snap.states:
        counts[s] = counts.get(s, 0) + 1
    order = ["ready", "climbing", "offboard_cmd", "arming", "takeoff_cmd", "configuring", "landing", "landed",
             "absent", "failed"]
    states = sorted(counts.items(), key=lambda kv: (order.index(kv[0]) if kv[0] in order else 99, kv[0]))
    parts.append(("  │ ", "dim"))
    for i, (s, c) in enumerate(states):
        if i:
            parts.append((", ", ""))
        parts.append((f"{c} {s}", STATE_STYLE.get(s, "")))
    membership = getattr(snap.station, "membership", None)
    if snap.formation and membership is not None and len(membership.in_formation_now) == n:
        flying = int(np.count_nonzero(membership.in_formation_now))
        parts += [("  │ in formation ", "dim"), (f"{flying}/{n}", "green" if flying == n else "bold yellow")]
    sup = snap.supervisor
    if sup is not None:
        flying = sum(1 for s in snap.sysids if s in sup.companions and sup.flies(s, snap.now))
        want = snap.formation and flying < n
        parts += [("  │ companions flying ", "dim"), (f"{flying}/{n}", "bold yellow" if want else "green")]
    finite = np.isfinite(snap.errors)
    if snap.metrics is not None and finite.any():
        e = snap.errors[finite]
        red = int((e > ERROR_RED_M).sum())
        yellow = int(((e > snap.converged_m) & (e <= ERROR_RED_M)).sum())
        parts += [("  │ err ", "dim"), (f">{ERROR_RED_M:g} m: {red}", "bold red" if red and snap.formation else ""),
                  (f", >{snap.converged_m:g} m: {yellow}", "yellow" if yellow and snap.formation else "")]
    stale = int(snap.stale.sum())
    unheard = int(snap.unheard.sum())
    if stale or unheard:
        what = ", ".join(x for x in (f"stale {stale}" if stale else "", f"unheard {unheard}" if unheard else "") if x)
        parts += [("  │ ", "dim"), (what, "bold yellow")]
    losses = [_f(s.loss_ratio) for t in snap.tracks if t is not None and (s := t.link_stats()) is not None]
    if losses:
        mean, worst = 100 * float(np.mean(losses)), 100 * max(losses)
        parts += [("  │ loss ", "dim"), (f"mean {mean:.1f}%  max {worst:.1f}%", "")]
    return parts


# --------------------------------------------------------------------------- map


def _reference_trail(station, snap: _Snapshot) -> np.ndarray:
    ref = getattr(station, "reference", None)
    ft = station.formation_time_s
    if ref is None or ft is None or not snap.formation:
        return np.empty((0, 2))
    t = np.linspace(max(0.0, ft - TRAIL_S), ft, TRAIL_POINTS)
    try:
        r, _ = ref.at(t)
        r = np.asarray(r, float)
    except Exception:
        return np.empty((0, 2))
    return r[np.isfinite(r).all(axis=1)] if r.ndim == 2 and r.shape[1] == 2 else np.empty((0, 2))


def _map(snap: _Snapshot, width: int, height: int) -> list[Text]:
    """Title line, canvas, legend line: `height` lines of `width` cells."""
    station = snap.station
    rows = max(1, height - 2)
    cols = max(4, width)
    pos = snap.pos[:, :2]
    have = np.isfinite(pos).all(axis=1)
    show_targets = snap.formation
    tgt_ok = np.isfinite(snap.targets).all(axis=1) & show_targets
    r_ok = bool(np.isfinite(snap.r).all()) and snap.formation
    pts = [pos[have], snap.targets[tgt_ok]]
    if r_ok:
        pts.append(snap.r[None, :])
    allp = np.concatenate(pts) if pts else np.empty((0, 2))
    if len(allp) == 0:
        lines = [_title("map: x → right, y ↑ up", width)]
        lines += [Text("") for _ in range(rows)]
        lines[min(len(lines) - 1, 1 + rows // 2)] = _line([(_fit("no positions yet", cols, "^"), "dim")], width)
        lines.append(Text(""))
        return lines[:height]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span_x, span_y = hi[0] - lo[0], hi[1] - lo[1]
    need = max(span_x / max(1, cols - 2), span_y / (CELL_ASPECT * max(1, rows - 2)), MIN_M_PER_COL)
    mx = _nice_ceil(need)
    my = mx * CELL_ASPECT
    cx = round((lo[0] + hi[0]) / 2 / mx) * mx
    cy = round((lo[1] + hi[1]) / 2 / my) * my
    x0 = cx - cols * mx / 2
    y1 = cy + rows * my / 2

    def cells(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = np.floor((p[:, 0] - x0) / mx).astype(int)
        r = np.floor((y1 - p[:, 1]) / my).astype(int)
        inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        return c, r, inside

    chars = [[" "] * cols for _ in range(rows)]
    styles = [[""] * cols for _ in range(rows)]
    # The common frame's axes, faint.
    c_axis = int(math.floor((0.0 - x0) / mx))
    r_axis = int(math.floor((y1 - 0.0) / my))
    if 0 <= r_axis < rows:
        chars[r_axis] = ["·"] * cols
        styles[r_axis] = ["bright_black"] * cols
    if 0 <= c_axis < cols:
        for r in range(rows):
            chars[r][c_axis] = "·"
            styles[r][c_axis] = "bright_black"
    # r(t)'s recent path.
    trail = _reference_trail(station, snap)
    if len(trail):
        c, r, inside = cells(trail)
        for ci, ri in zip(c[inside].tolist(), r[inside].tolist()):
            chars[ri][ci] = "∙"
            styles[ri][ci] = "magenta"
    # Targets.
    if tgt_ok.any():
        idx = np.nonzero(tgt_ok)[0]
        c, r, inside = cells(snap.targets[idx])
        for k, ci, ri in zip(idx[inside].tolist(), c[inside].tolist(), r[inside].tolist()):
            chars[ri][ci] = "+"
            styles[ri][ci] = "cyan" if snap.leaders[k] else "bright_black"
    # Vehicles, least important first so the leader and the worst win a shared cell.
    idx = np.nonzero(have)[0]
    if len(idx):
        err = np.where(np.isfinite(snap.errors[idx]), snap.errors[idx], 0.0)
        prio = err + np.where(snap.leaders[idx], 1e6, 0.0)
        idx = idx[np.argsort(prio, kind="stable")]
        c, r, inside = cells(pos[idx])
        for k, ci, ri in zip(idx[inside].tolist(), c[inside].tolist(), r[inside].tolist()):
            e = snap.errors[k]
            if snap.stale[k]:
                style = "bold yellow"
            elif snap.formation and math.isfinite(e):
                style = _error_style(e, snap.converged_m)
                style = "bold " + style if not style.startswith("bold") else style
            else:
                style = "bold"
            if snap.leaders[k]:
                style += " reverse"
            chars[ri][ci] = vehicle_label(snap.sysids[k])
            styles[ri][ci] = style
        outside = int((~inside).sum())
    else:
        outside = 0
    # r(t) itself, on top: the one point every frame must show.
    if r_ok:
        c, r, inside = cells(snap.r[None, :])
        if inside[0]:
            chars[r[0]][c[0]] = "@"
            styles[r[0]][c[0]] = "bold magenta"
    key = ""
    if snap.n and max(snap.sysids) > 9:
        key = ", a=10 A=36" + (" o>61" if max(snap.sysids) > 61 else "")
    lines = [_title(f"map: x → right, y ↑ up, {_fmt_m(mx)} m/col{key}", width)]
    for r in range(rows):
        text = Text(no_wrap=True, overflow="crop", end="")
        row_c, row_s = chars[r], styles[r]
        start = 0
        for i in range(1, cols + 1):
            if i == cols or row_s[i] != row_s[start]:
                text.append("".join(row_c[start:i]), row_s[start] or None)
                start = i
        lines.append(text)
    x_lo, x_hi = x0, x0 + cols * mx
    y_lo, y_hi = y1 - rows * my, y1
    dec = 0 if mx >= 0.5 else 1
    legend = [("@", "bold magenta"), (" r(t) ", ""), ("∙", "magenta"), (" path ", ""), ("+", "bright_black"),
              (" target ", ""), (vehicle_label(_first_leader(snap)), "bold reverse"), (" leader", ""),
              (f" x {x_lo:.{dec}f}..{x_hi:.{dec}f} y {y_lo:.{dec}f}..{y_hi:.{dec}f} m", "dim")]
    if outside:
        legend.append((f"  {outside} off-map", "yellow"))
    lines.append(_line(legend, width))
    return lines


def _first_leader(snap: _Snapshot) -> int:
    for k in range(snap.n):
        if snap.leaders[k]:
            return snap.sysids[k]
    return snap.sysids[0] if snap.sysids else 1


# --------------------------------------------------------------------------- events


def _events(snap: _Snapshot, notes: Sequence[tuple[float, str, str]], count: int) -> list[tuple[float, str, str]]:
    """The latest `count` (t, text, style): fleet phase changes, vehicle events, STATUSTEXTs, notes.

    The same vehicle event or STATUSTEXT from several vehicles within GROUP_S is one line
    ("#1,2,4 ready (OFFBOARD)", "60 vehicles: ready (OFFBOARD)")."""
    if count <= 0:
        return []
    mission = snap.mission
    per_vehicle = min(count, PER_VEHICLE_EVENTS)
    items: list[tuple[float, int, str, str]] = []  # (t, sysid, text, style)
    for k, vm in enumerate(snap.vm):
        if vm is None:
            continue
        for t, text in list(getattr(vm, "events", ()))[-per_vehicle:]:
            text = str(text)
            style = ("red" if text.startswith("failed") else "bold red" if text.startswith("failsafe")
                     else "yellow" if text.startswith("left") else "")
            items.append((_f(t), snap.sysids[k], text, style))
    for k, track in enumerate(snap.tracks):
        if track is None:
            continue
        for t, severity, text in list(getattr(track, "statustexts", ()))[-per_vehicle:]:
            sev = int(severity) if isinstance(severity, (int, np.integer)) else 6
            style = "bold red" if sev <= 3 else ("yellow" if sev == 4 else "dim")
            items.append((_f(t), snap.sysids[k], f"{SEVERITY_TAG.get(sev, str(sev))} {text}", style))
    items.sort(key=lambda e: e[0])
    groups: list[list] = []  # [t_first, t_last, text, style, sysids]
    latest: dict[str, list] = {}
    for t, sysid, text, style in items:
        g = latest.get(text)
        if g is not None and t - g[0] <= GROUP_S:
            g[1] = t
            g[4].append(sysid)
        else:
            g = [t, t, text, style, [sysid]]
            groups.append(g)
            latest[text] = g
    found: list[tuple[float, int, str, str]] = []
    seq = 0
    for t, text in list(mission.events)[-count:]:
        found.append((_f(t), seq, str(text), "bold"))
        seq += 1
    for _, t, text, style, sysids in groups[-count:]:
        who = ("#" + ",".join(map(str, sysids)) + " " if len(sysids) <= 3 else f"{len(sysids)} vehicles: ")
        found.append((t, seq, who + text, style))
        seq += 1
    for text in list(getattr(snap.station.fleet, "duplicate_sysid_warnings", ()))[-count:]:
        found.append((math.inf, seq, str(text), "bold red"))
        seq += 1
    for t, text, style in list(notes)[-count:]:
        found.append((_f(t), seq, text, style))
        seq += 1
    found.sort(key=lambda e: (e[0] if not math.isnan(e[0]) else -math.inf, e[1]))
    return [(t, text, style) for t, _, text, style in found[-count:]]


def _events_pane(snap: _Snapshot, notes, width: int, height: int) -> list[Text]:
    """Title and the latest events, newest at the bottom; a long one wraps onto up to 3 lines."""
    rows = max(0, height - 1)
    started = getattr(snap.mission, "started_s", None) or 0.0
    stamp_w = 7
    body_w = max(8, width - stamp_w)
    out: list[Text] = []
    for t, text, style in reversed(_events(snap, notes, rows)):
        chunks = textwrap.wrap(text, body_w, subsequent_indent=" ") or [""]
        if len(chunks) > 3:
            chunks = chunks[:2] + [_fit(" " + " ".join(chunks[2:]).strip(), body_w)]
        chunks = chunks[:max(1, rows - len(out))]
        stamp = f"{t - started:6.1f} " if math.isfinite(t) else "     ! "
        block = [_line([(stamp if i == 0 else " " * stamp_w, "dim"), (chunk, style)], width)
                 for i, chunk in enumerate(chunks)]
        out = block + out
        if len(out) >= rows:
            break
    return [_title("events", width)] + out[-rows:] if rows else [_title("events", width)]


# --------------------------------------------------------------------------- mesh (distributed mode)


def _mesh_state(link: dict) -> tuple[str, float, str]:
    """(kind, quality, style) of one reported link j -> i:
    "heard"   the report is current and j's last frame was recent: the quality is the link now;
    "silent"  the report is current but j's last frame is over MESH_LATE_S old (out of range, or
              lost): nothing is getting through;
    "overdue" no report for STATUS_STALE_S (i stopped reporting j, or i went quiet): what it last
              said, dimmed."""
    q = _f(link.get("quality"))
    if not _f(link.get("reported_s_ago")) <= STATUS_STALE_S:
        return "overdue", q, "dim"
    if not _f(link.get("age_s")) <= MESH_LATE_S:
        return "silent", q, "yellow"
    return "heard", q, "green" if q >= MESH_GOOD_Q else ("yellow" if q >= MESH_POOR_Q else "bold red")


def _last_frame_s_ago(link: dict) -> float:
    """How long ago `to` last heard `from`, now: the age it reported plus the report's own age."""
    return _f(link.get("age_s")) + _f(link.get("reported_s_ago"))


def _mesh_summary(snap: _Snapshot, links: list[dict]) -> list[list[tuple[str, str]]]:
    """Two lines: "10/12 pairs heard, 2 silent" and "median 99%, worst 3→1 61%"."""
    states = [(_mesh_state(link), link) for link in links]
    heard = [(q, link) for (kind, q, _), link in states if kind == "heard"]
    silent = sum(1 for (kind, _, _), _ in states if kind == "silent")
    n = snap.n
    if not heard and not silent:
        return [[("no current link reports", "yellow" if snap.formation else "dim")]]
    first = [(f"{len(heard)}/{n * (n - 1)} pairs heard", "")]
    if silent:
        first.append((f", {silent} silent", "yellow"))
    if not heard:
        return [first]
    q, worst = min(heard, key=lambda e: (e[0], e[1]["from"], e[1]["to"]))
    second = [(f"median {100 * float(np.median([q for q, _ in heard])):.0f}%", ""), (", worst ", "dim"),
              (f"{worst['from']}→{worst['to']} {100 * q:.0f}%", _mesh_state(worst)[2])]
    return [first, second]


def _mesh_matrix_width(n: int) -> int:
    return 6 + 4 * n


def _mesh_lines_wanted(snap: _Snapshot, width: int) -> int:
    """How many lines the mesh pane would like: title, matrix (column labels and a row per vehicle)
    or up to 8 worst pairs, two summary lines."""
    if snap.supervisor is None:
        return 0
    if snap.n <= MESH_MATRIX_MAX_N and _mesh_matrix_width(snap.n) <= width:
        return snap.n + 4
    return 3 + min(8, len(snap.mesh_links()))


def _mesh_cell(link: dict | None) -> tuple[str, str]:
    """A matrix cell, 4 wide: quality in % when heard, the seconds since the last frame when silent."""
    if link is None:
        return ("   —", "dim")
    kind, q, style = _mesh_state(link)
    if kind == "silent":
        ago = _last_frame_s_ago(link)
        return (f"{ago:3.0f}s" if ago < 99.5 else " >99", style)
    return (f"{100 * q:4.0f}" if math.isfinite(q) else "   —", style)


def _mesh_pane(snap: _Snapshot, width: int, height: int) -> list[Text]:
    """The mesh's link health as the companions report it (what `to` hears of `from`): for a few
    vehicles a matrix (rows: who hears, columns: whom) of quality in %, "Ns" where nothing got
    through for N s, dim where the report is overdue; for a fleet the worst pairs; then a summary."""
    links = snap.mesh_links()
    lines = [_title("mesh: link quality %", width)]
    summary = [_line(parts, width) for parts in _mesh_summary(snap, links)]
    body = max(0, height - 1 - len(summary))
    if snap.n <= MESH_MATRIX_MAX_N and _mesh_matrix_width(snap.n) <= width and body >= snap.n + 1:
        by_pair = {(link["from"], link["to"]): link for link in links}
        lines.append(_line([(" rx\\tx", "dim")] + [(f"{s:>4}", "bold") for s in snap.sysids], width))
        for to in snap.sysids:
            parts = [(f"{to:>6}", "bold")]
            for frm in snap.sysids:
                parts.append(("   ·", "dim") if frm == to else _mesh_cell(by_pair.get((frm, to))))
            lines.append(_line(parts, width))
    elif body > 0:
        order = {"silent": 0, "heard": 1, "overdue": 2}
        rated = [(_mesh_state(link), link) for link in links]
        # worst first: nothing getting through (longest first), then the lowest quality; overdue last
        rated.sort(key=lambda e: (order[e[0][0]], -_last_frame_s_ago(e[1]) if e[0][0] == "silent" else 0.0,
                                  e[0][1] if math.isfinite(e[0][1]) else 0.0, e[1]["from"], e[1]["to"]))
        for (kind, q, style), link in rated[:body]:
            ago = _last_frame_s_ago(link)
            what = (f"silent, last frame {ago:.1f} s ago" if kind == "silent"
                    else f"{100 * q:3.0f}%" + (" (report overdue)" if kind == "overdue" else ""))
            lines.append(_line([(f"{link['from']:>4}→{link['to']:<4}", "bold"), (what, style)], width))
    return (lines + summary)[:height]


# --------------------------------------------------------------------------- the frame


def render(station, now: float, width: int = 100, height: int = 30, *,
           notes: Sequence[tuple[float, str, str]] = ()) -> Group:
    """One dashboard frame for `station` at time `now` (the station's clock), at most `height` lines of
    at most `width` cells. Pure: reads the station, changes nothing. `notes` are extra (t, text,
    style) events (the Dashboard's captured stdout/stderr)."""
    width = max(20, int(width))
    height = max(6, int(height))
    snap = _Snapshot(station, now)
    lines = _header(snap, width)
    available = height - len(lines)
    bottom_min = min(available - 3, max(MIN_BOTTOM_LINES, available // 2))
    table_max = max(3, available - bottom_min)
    lines += _table(snap, width, table_max)
    bottom = height - len(lines)
    if bottom >= 4:
        events_w = max(24, min(44, width * 2 // 5))
        map_w = width - events_w - 1
        if map_w < 30:  # narrow: the map alone
            map_w, events_w = width, 0
        mesh_h = 0
        if snap.supervisor is not None:  # distributed: the mesh above the events (or above the map)
            mesh_h = min(_mesh_lines_wanted(snap, events_w or width), max(3, bottom // 2))
        if events_w:
            left = _map(snap, map_w, bottom)
            right = _events_pane(snap, notes, events_w, bottom - mesh_h)
            if mesh_h:
                right = _mesh_pane(snap, events_w, mesh_h) + right
            sep = Text("│", style="dim", end="")
            for i in range(bottom):
                lt = left[i] if i < len(left) else Text("")
                rt = right[i] if i < len(right) else Text("")
                lines.append(_hcat(lt, map_w, sep, rt))
        else:
            if mesh_h:
                lines += _mesh_pane(snap, width, mesh_h)
            lines += _map(snap, map_w, bottom - mesh_h)
    for line in lines:
        line.no_wrap = True
        line.overflow = "crop"
        line.end = "\n"
        if line.cell_len > width:
            line.truncate(width, overflow="crop")
    return Group(*lines[:height])


# --------------------------------------------------------------------------- live plumbing


class _Capture(io.TextIOBase):
    """Stands in for sys.stdout/sys.stderr while the dashboard is up: complete lines become events."""

    def __init__(self, dashboard: "Dashboard", name: str, style: str) -> None:
        super().__init__()
        self.dashboard = dashboard
        self.name = name
        self.style = style
        self._partial = ""

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return "utf-8"

    def writable(self) -> bool:
        return True

    def isatty(self) -> bool:
        return False

    def write(self, s: str) -> int:
        if not isinstance(s, str):
            raise TypeError(f"write() argument must be str, not {type(s).__name__}")
        data = self._partial + s
        *complete, self._partial = data.split("\n")
        for line in complete:
            self.dashboard.note(line.rstrip("\r"), self.style, self.name)
        return len(s)

    def flush(self) -> None:
        pass

    def close_partial(self) -> None:
        if self._partial:
            self.dashboard.note(self._partial, self.style, self.name)
            self._partial = ""


class Dashboard:
    """The live dashboard: a context manager owning a rich Live, and a station `on_cycle` hook.

    refresh_s: least wall time between redraws (the hook runs at the cycle rate, 20 Hz).
    screen: True (default): draw on the terminal's alternate screen (no scrollback spam, no flicker,
        the shell's screen comes back on exit). False: redraw in place below the cursor, one line
        short of the terminal's height so nothing scrolls. Either way the live frame is erased on
        exit and, with keep_last_frame, the final frame is printed once to the normal screen.
    capture_output: while open, sys.stdout/sys.stderr writes become events in the frame; captured
        stderr lines are written to the real stderr on exit so no warning is lost.
    A terminal that goes away (hang-up: writes fail with EIO) ends the drawing, not the flight:
    `terminal_gone` is then True and nothing more is written to it.
    """

    def __init__(self, console: Console | None = None, *, refresh_s: float = 0.2, screen: bool = True,
                 capture_output: bool = True, keep_last_frame: bool = True, max_notes: int = 200) -> None:
        self.console = console
        self.refresh_s = refresh_s
        self.screen = screen
        self.capture_output = capture_output
        self.keep_last_frame = keep_last_frame
        self.notes: deque[tuple[float, str, str]] = deque(maxlen=max_notes)
        self.station = None
        self.now = math.nan
        self.frames = 0
        self.render_s: deque[float] = deque(maxlen=100)  # wall time of the last frames' render()
        self.draw_s: deque[float] = deque(maxlen=100)  # ... and of drawing them (rich + terminal write)
        self.errors = 0
        self._stderr_lines: deque[str] = deque(maxlen=max_notes)
        self._live: Live | None = None
        self._saved: tuple[Any, Any] | None = None
        self._captures: list[_Capture] = []
        self._last_draw = -math.inf
        self._on_terminal = False
        self.terminal_gone = False

    # -- context manager
    def __enter__(self) -> "Dashboard":
        out = sys.stdout
        if self.console is None:
            self.console = Console(file=out)
        elif getattr(self.console, "_file", out) is None:
            self.console.file = out  # pin it to the real stream before sys.stdout is swapped
        self._on_terminal = _isatty(self.console.file)
        self._live = Live(Text("dashboard: waiting for the first ground-station cycle…", style="dim"),
                          console=self.console, screen=self.screen, auto_refresh=False, transient=True,
                          redirect_stdout=False, redirect_stderr=False, vertical_overflow="crop")
        self._live.start()
        if self.capture_output:
            self._saved = (sys.stdout, sys.stderr)
            self._captures = [_Capture(self, "stdout", ""), _Capture(self, "stderr", "yellow")]
            sys.stdout, sys.stderr = self._captures
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        for c in self._captures:
            c.close_partial()
        try:
            if self._live is not None:
                self._live.update(Text(""), refresh=False)  # stop() redraws once before erasing
                try:
                    self._live.stop()
                except OSError:  # the terminal hung up since the last frame
                    self.terminal_gone = True
                self._live = None
        finally:
            if self._saved is not None:
                sys.stdout, sys.stderr = self._saved
                self._saved = None
            self._captures = []
        if self.terminal_gone:
            return  # no last frame, and the captured stderr lines have nowhere to go
        if self.keep_last_frame and self.station is not None:
            w, h = self.console.size
            try:
                self.console.print(render(self.station, self.now, w, h - 1, notes=self.notes))
            except Exception:
                pass
        if self._stderr_lines:
            print("\n".join(self._stderr_lines), file=sys.stderr)
            self._stderr_lines.clear()

    # -- the hook
    def __call__(self, station, now: float) -> None:
        self.station = station
        self.now = now
        wall = time.perf_counter()
        if wall - self._last_draw < self.refresh_s:
            return
        self._last_draw = wall
        self.refresh()

    def refresh(self) -> None:
        """Redraw now (from the hook's thread)."""
        if self._live is None or self.station is None:
            return
        if self._on_terminal and not _isatty(self.console.file):  # a hung-up terminal is no terminal
            self._stop_drawing()
            return
        t0 = time.perf_counter()
        w, h = self.console.size
        if not self.screen:
            h -= 1  # leave the cursor's line: a full-height frame would scroll
        try:
            frame = render(self.station, self.now, w, h, notes=self.notes)
        except Exception as exc:  # never let the display stop the flight
            self.errors += 1
            frame = Group(Text(f"dashboard error #{self.errors}: {exc!r}", style="bold red"),
                          Text("".join(traceback.format_exc(limit=4)), style="red", no_wrap=True, overflow="crop"))
        t1 = time.perf_counter()
        try:
            self._live.update(frame, refresh=True)
        except OSError:  # the terminal hung up after the check above (EIO)
            self._stop_drawing()
            return
        self.frames += 1
        self.render_s.append(t1 - t0)
        self.draw_s.append(time.perf_counter() - t1)

    def _stop_drawing(self) -> None:
        self.terminal_gone = True
        live, self._live = self._live, None
        try:
            live.stop()  # leaves rich's state tidy; its last writes fail or go to /dev/null
        except OSError:
            pass

    def note(self, text: str, style: str = "", source: str = "note") -> None:
        """Add a line to the event pane (what captured stdout/stderr writes become)."""
        if not text.strip():
            return
        self.notes.append((self.now, text, style))
        if source == "stderr":
            self._stderr_lines.append(text)
