"""Figures of one run directory, after the paper's section 4 (Ibrahim & Noura, Fig. 6-13).

    python -m tools.plots RUN_DIR [--out DIR]        # PNGs into RUN_DIR/plots/ by default

`plot_run(run_dir, out_dir=None) -> list[Path]` writes:

    fig6_generated_xy.png    generated trajectory X_i^d, Y_i^d (eq. 4) per UAV with r_x, r_y, against formation time
    fig7_paths_2d.png        2-D paths in the formation phase, reference path, start/end, final formation shape
    fig8_paths_3d.png        3-D paths (x, y, altitude = -z); the formation phase bold, the rest of the flight thin
    fig11_roll_pitch.png     roll and pitch per UAV against formation time
    fig12_bias_change.png    only with bias_changes: paths before/after the change, the shape before and after it
    fig13_formation_2d.png   only with more than 4 vehicles: paths plus the formation shape every 30 s
    formation_error.png      per-UAV error and formation RMS, log scale, steady-state window shaded
    neighbor_graph.png       number of edges and connected components, edge breaks/additions as markers

Axes follow the paper: x horizontal = NED x (north), y vertical = NED y (east); 2-D maps have equal
aspect. Times are formation time (t = 0 when the formation phase starts), the time of r(t) and of
`bias_changes`. Only rows of the formation phase are plotted, except the thin take-off/landing lines
of fig8. Needs metrics.csv, formation.csv and scenario.json; summary.json is optional (the steady
window then comes from scenario.json). Rendering uses the Agg canvas; no display, no pyplot state.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib import colormaps
import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)

REQUIRED_FILES = ("metrics.csv", "formation.csv", "scenario.json")
VEHICLE_TEXT = {"phase", "role", "neighbors", "mode"}
CYCLE_TEXT = {"phase"}
SNAPSHOT_EVERY_S = 30.0      # fig13: formation shape every 30 s...
MAX_SNAPSHOTS = 7            # ...or less often, so that at most this many shapes are drawn
DPI = 120


class PlotError(Exception):
    """The run directory cannot be plotted (missing files, no formation phase)."""


# ---------------------------------------------------------------------------------------- loading
@dataclass
class Track:
    """One vehicle's formation-phase rows as arrays (t = formation time) and the whole flight's path."""
    sysid: int
    leader: bool
    label: str
    color: tuple
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    alt: np.ndarray
    target_x: np.ndarray
    target_y: np.ndarray
    error: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    neighbors: list[tuple[int, ...]]
    flight_xyz: np.ndarray   # (K, 3) x, y, altitude over every row of the run

    def __post_init__(self) -> None:
        self._known = np.nonzero(np.isfinite(self.x) & np.isfinite(self.y))[0]   # rows with a position

    @property
    def first(self) -> int:
        return int(self._known[0])

    @property
    def last(self) -> int:
        return int(self._known[-1])

    def index_at(self, t: float) -> int:
        """The row with a position nearest formation time t."""
        times = self.t[self._known]
        k = int(np.searchsorted(times, t))
        if k >= len(times):
            k = len(times) - 1
        elif k > 0 and t - times[k - 1] < times[k] - t:
            k -= 1
        return int(self._known[k])


@dataclass
class Run:
    path: Path
    name: str
    law_preset: str
    sensing_range_m: float | None
    scenario: dict
    summary: dict
    tracks: dict[int, Track]      # by sysid, in scenario order
    cycles: dict[str, np.ndarray]  # formation.csv columns, formation-phase rows
    bias_change_times: list[tuple[float, float]] = field(default_factory=list)  # (t_s, transition_s)

    @property
    def title(self) -> str:
        rng = f", d = {self.sensing_range_m:g} m" if self.sensing_range_m is not None else ""
        return f"{self.name} — law preset '{self.law_preset}'{rng}"

    @property
    def t_end(self) -> float:
        return float(self.cycles["formation_t_s"][-1])

    def steady_window(self) -> tuple[float, float] | None:
        """The window summary.json's steady-state figures cover: the last steady_window_s of formation."""
        window = self.summary.get("steady_window_s", self.scenario.get("metrics", {}).get("steady_window_s"))
        if window is None:
            return None
        return max(0.0, self.t_end - float(window)), self.t_end


def _read_csv(path: Path, text_columns: set[str]) -> dict[str, np.ndarray]:
    """Columns of a run CSV; numeric columns as float arrays with NaN for empty cells."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise PlotError(f"{path}: empty file (no header)") from None
        rows = [r for r in reader if len(r) == len(header)]
    columns = list(zip(*rows)) if rows else [()] * len(header)
    out = {}
    for name, values in zip(header, columns):
        if name in text_columns:
            out[name] = np.array(values, dtype=object)
        else:
            try:
                out[name] = np.array([float(v) if v != "" else math.nan for v in values], dtype=float)
            except ValueError as exc:
                raise PlotError(f"{path}: column {name}: {exc}") from None
    return out


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise PlotError(f"{path}: not valid JSON ({exc})") from None


def _neighbor_tuple(cell: str) -> tuple[int, ...]:
    return tuple(int(s) for s in cell.split(";") if s) if cell else ()


def load_run(run_dir: str | Path) -> Run:
    """Read a run directory into numpy arrays by sysid (formation phase only, formation time)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise PlotError(f"{run_dir}: not a directory")
    missing = [name for name in REQUIRED_FILES if not (run_dir / name).is_file()]
    if missing:
        raise PlotError(f"{run_dir}: not a run directory, missing {', '.join(missing)}")
    scenario = _read_json(run_dir / "scenario.json")
    summary = _read_json(run_dir / "summary.json") if (run_dir / "summary.json").is_file() else {}
    rows = _read_csv(run_dir / "metrics.csv", VEHICLE_TEXT)
    cyc = _read_csv(run_dir / "formation.csv", CYCLE_TEXT)
    in_formation = cyc["phase"] == "formation"
    cycles = {k: v[in_formation] for k, v in cyc.items()}
    if not len(cycles["formation_t_s"]):
        raise PlotError(f"{run_dir}: the run has no formation phase (formation.csv has no formation rows)")

    specs = scenario.get("vehicles") or [{"sysid": int(s)} for s in dict.fromkeys(rows["sysid"])]
    palette = colormaps["tab10"].colors
    tracks = {}
    for k, spec in enumerate(specs):
        sysid = int(spec["sysid"])
        mine = rows["sysid"] == sysid
        sel = mine & (rows["phase"] == "formation")
        if not np.isfinite(rows["x_m"][sel]).any():
            continue
        leader = bool(spec.get("leader", rows["role"][sel][0] == "leader"))
        tracks[sysid] = Track(
            sysid=sysid, leader=leader, label=f"UAV{sysid}" + (" (leader)" if leader else ""),
            color=palette[k % len(palette)], t=rows["formation_t_s"][sel], x=rows["x_m"][sel], y=rows["y_m"][sel],
            alt=-rows["z_m"][sel], target_x=rows["target_x_m"][sel], target_y=rows["target_y_m"][sel],
            error=rows["error_m"][sel], roll=rows["roll_deg"][sel], pitch=rows["pitch_deg"][sel],
            neighbors=[_neighbor_tuple(c) for c in rows["neighbors"][sel]],
            flight_xyz=np.column_stack([rows["x_m"][mine], rows["y_m"][mine], -rows["z_m"][mine]]))
    if not tracks:
        raise PlotError(f"{run_dir}: metrics.csv has no formation-phase rows")
    law = scenario.get("law") or summary.get("law") or {}
    changes = [(float(c["t_s"]), float(c.get("transition_s", 0.0))) for c in scenario.get("bias_changes") or []]
    return Run(path=run_dir, name=str(scenario.get("name") or summary.get("scenario") or run_dir.name),
               law_preset=str(law.get("preset", "?")), sensing_range_m=law.get("sensing_range_m"),
               scenario=scenario, summary=summary, tracks=tracks, cycles=cycles, bias_change_times=changes)


# ------------------------------------------------------------------------------ shared drawing
def _figure(run: Run, what: str, nrows: int = 1, *, size=(8.0, 6.0), sharex: bool = True,
            projection: str | None = None):
    """A figure with its title (what it shows + scenario + law preset) and its axes."""
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(f"{what}\n{run.title}", fontsize=11)
    if projection:
        return fig, fig.add_subplot(projection=projection)
    axes = fig.subplots(nrows, 1, sharex=sharex, squeeze=False)[:, 0]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig, (axes if nrows > 1 else axes[0])


def _map_axes(ax) -> None:
    ax.set_xlabel("x (north) [m]")
    ax.set_ylabel("y (east) [m]")
    ax.set_aspect("equal", adjustable="datalim")


def _legend_outside(ax, **kw) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8, **kw)


def _mark_bias_changes(run: Run, ax) -> None:
    for k, (t, transition) in enumerate(run.bias_change_times):
        label = "bias change" if k == 0 else None
        if transition > 0:
            ax.axvspan(t, t + transition, color="tab:purple", alpha=0.12, lw=0, label=label)
        else:
            ax.axvline(t, color="tab:purple", ls=":", lw=1.2, label=label)


def _snapshot(run: Run, t: float):
    """Positions (sysid -> (x, y)) and undirected neighbour edges at the cycle nearest formation time t."""
    pos, edges = {}, set()
    for sysid, tr in run.tracks.items():
        k = tr.index_at(t)
        pos[sysid] = (tr.x[k], tr.y[k])
        edges.update(tuple(sorted((sysid, j))) for j in tr.neighbors[k])
    return pos, sorted(e for e in edges if e[0] in pos and e[1] in pos)


def _draw_shape(run: Run, ax, t: float, color="k", label=None, marker="o", lw=1.4, ls="-") -> None:
    """The formation shape at time t: lines between neighbours, a marker on each vehicle."""
    pos, edges = _snapshot(run, t)
    for n, (a, b) in enumerate(edges):
        ax.plot([pos[a][0], pos[b][0]], [pos[a][1], pos[b][1]], color=color, lw=lw, ls=ls,
                label=label if n == 0 else None, zorder=4)
    xy = np.array(list(pos.values()))
    ax.scatter(xy[:, 0], xy[:, 1], s=28, marker=marker, facecolor="white", edgecolor=color, zorder=5,
               label=None if edges else label)


def _reference_path(run: Run, ax, **kw) -> None:
    ax.plot(run.cycles["r_x_m"], run.cycles["r_y_m"], color="k", ls="--", lw=1.0, label="reference r(t)", **kw)


def _series(run: Run, ax, values: Callable[[Track], np.ndarray]) -> None:
    """One line per UAV against formation time. Lines drawn first are wider, so that UAVs whose
    curves coincide (symmetric formations) still show as coloured edges around the later ones."""
    n = len(run.tracks)
    for k, tr in enumerate(run.tracks.values()):
        ax.plot(tr.t, values(tr), color=tr.color, lw=0.9 + 0.9 * (n - 1 - k) / max(1, n - 1), label=tr.label)


def _paths(run: Run, ax, mask: Callable[[Track], np.ndarray] | None = None, **kw) -> None:
    for tr in run.tracks.values():
        sel = mask(tr) if mask else slice(None)
        ax.plot(tr.x[sel], tr.y[sel], color=tr.color, label=tr.label, **kw)


def _start_end_markers(run: Run, ax) -> None:
    for tr in run.tracks.values():
        for k, marker in ((tr.first, "o"), (tr.last, "s")):
            ax.plot(tr.x[k], tr.y[k], marker, color=tr.color, ms=6, mec="k", mew=0.6, zorder=6)
    for marker, label in (("o", "start"), ("s", "end")):
        ax.plot([], [], marker, color="lightgrey", mec="k", mew=0.6, label=label)


def _save(fig: Figure, out_dir: Path, name: str) -> Path:
    path = out_dir / name
    fig.savefig(path, dpi=DPI)
    return path


# ---------------------------------------------------------------------------------- figures
def fig6_generated_xy(run: Run):
    """Paper Fig. 6: the generated trajectory (eq. 4) X and Y per UAV, with r_x and r_y."""
    fig, (ax_x, ax_y) = _figure(run, "Generated desired trajectories (eq. 4)", 2, size=(9.0, 6.5))
    t_ref = run.cycles["formation_t_s"]
    for ax, attr, ref, axis in ((ax_x, "target_x", "r_x_m", "X"), (ax_y, "target_y", "r_y_m", "Y")):
        _series(run, ax, lambda tr: getattr(tr, attr))
        ax.plot(t_ref, run.cycles[ref], color="k", ls="--", lw=1.0, label="reference $r_x(t)$, $r_y(t)$")
        _mark_bias_changes(run, ax)
        ax.set_ylabel(f"${axis}_i^d$ [m]")
    ax_y.set_xlabel("formation time t [s]")
    _legend_outside(ax_x)
    return fig


def fig7_paths_2d(run: Run):
    """Paper Fig. 7 (9 for the wide biases): 2-D paths in the formation phase and the final shape."""
    fig, ax = _figure(run, "Formation flight in 2-D (formation phase)", size=(8.5, 6.5))
    _reference_path(run, ax)
    _paths(run, ax, lw=1.1, alpha=0.85)
    _start_end_markers(run, ax)
    _draw_shape(run, ax, run.t_end, label=f"formation at t = {run.t_end:.0f} s")
    r = run.cycles["r_x_m"][-1], run.cycles["r_y_m"][-1]
    ax.plot(*r, "k+", ms=10, mew=1.5, zorder=6, label="r(t) at end")
    _map_axes(ax)
    _legend_outside(ax)
    return fig


def fig8_paths_3d(run: Run):
    """Paper Fig. 8 (10): 3-D paths, altitude up; formation phase bold, take-off/landing thin."""
    fig, ax = _figure(run, "Formation flight in 3-D", size=(8.5, 6.5), projection="3d")
    for tr in run.tracks.values():
        xyz = tr.flight_xyz
        ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color=tr.color, lw=0.6, alpha=0.45)
        ax.plot(tr.x, tr.y, tr.alt, color=tr.color, lw=1.4, label=tr.label)
        k = tr.last
        ax.scatter([tr.x[k]], [tr.y[k]], [tr.alt[k]], color=tr.color, marker="s", edgecolor="k", s=24)
    ax.plot([], [], color="grey", lw=0.6, alpha=0.6, label="take-off / landing")
    alt = np.nanmean([np.nanmean(tr.alt) for tr in run.tracks.values()])
    ax.plot(run.cycles["r_x_m"], run.cycles["r_y_m"], np.full(len(run.cycles["r_x_m"]), alt),
            color="k", ls="--", lw=0.9, label="reference r(t)\n(at formation altitude)")
    ax.set_xlabel("x (north) [m]")
    ax.set_ylabel("y (east) [m]")
    ax.set_zlabel("altitude [m]")
    xy = np.concatenate([tr.flight_xyz[:, :2] for tr in run.tracks.values()])
    span_x, span_y = (max(float(np.nanmax(v) - np.nanmin(v)), 1.0) for v in xy.T)
    ax.set_box_aspect((span_x, span_y, 0.5 * max(span_x, span_y)), zoom=0.95)   # equal x/y scale
    fig.legend(loc="outside right upper", fontsize=8)
    return fig


def fig11_roll_pitch(run: Run):
    """Paper Fig. 11: roll and pitch angles per UAV."""
    fig, (ax_r, ax_p) = _figure(run, "Roll and pitch angles (formation phase)", 2, size=(9.0, 6.5))
    for ax, attr, name in ((ax_r, "roll", "roll φ"), (ax_p, "pitch", "pitch θ")):
        _series(run, ax, lambda tr: getattr(tr, attr))
        _mark_bias_changes(run, ax)
        ax.set_ylabel(f"{name} [deg]")
    ax_p.set_xlabel("formation time t [s]")
    _legend_outside(ax_r)
    return fig


def fig12_bias_change(run: Run):
    """Paper Fig. 12: paths before (thin, dashed) and after (solid) the first bias change, with the
    formation shape just before the change and at the end; each UAV's position at the change marked."""
    t_change, transition = run.bias_change_times[0]
    fig, ax = _figure(run, f"Formation flight in 2-D with a bias change at t = {t_change:g} s "
                           f"(blended over {transition:g} s)", size=(8.5, 6.5))
    _reference_path(run, ax)
    for tr in run.tracks.values():
        before = tr.t <= t_change
        ax.plot(tr.x[before], tr.y[before], color=tr.color, lw=0.8, ls="--", alpha=0.6)
    _paths(run, ax, lambda tr: tr.t >= t_change, lw=1.4)
    ax.plot([], [], color="grey", lw=0.8, ls="--", label=f"before t = {t_change:g} s")
    ax.plot([], [], color="grey", lw=1.4, label=f"after t = {t_change:g} s")
    _draw_shape(run, ax, t_change, color="0.4", ls="--", label=f"formation at t = {t_change:g} s")
    _draw_shape(run, ax, run.t_end, color="k", marker="s", label=f"formation at t = {run.t_end:.0f} s")
    _map_axes(ax)
    _legend_outside(ax)
    return fig


def fig13_formation_2d(run: Run):
    """Paper Fig. 13: 2-D paths of a larger fleet with the formation shape at a few instants."""
    fig, ax = _figure(run, f"Formation flight of {len(run.tracks)} UAVs in 2-D", size=(9.0, 6.5))
    _reference_path(run, ax)
    _paths(run, ax, lw=0.9, alpha=0.7)
    step = SNAPSHOT_EVERY_S * max(1, math.ceil(run.t_end / SNAPSHOT_EVERY_S / (MAX_SNAPSHOTS - 1)))
    instants = list(np.arange(0.0, run.t_end + 1e-9, step))
    if run.t_end - instants[-1] > 0.1 * step:   # always show the final shape
        instants.append(run.t_end)
    cmap = colormaps["viridis"]
    for n, t in enumerate(instants):
        _draw_shape(run, ax, t, color=cmap(n / max(1, len(instants) - 1)), label=f"formation at t = {t:.0f} s")
    _map_axes(ax)
    _legend_outside(ax)
    return fig


def formation_error(run: Run):
    """Per-UAV distance to r(t) + d_i0 and the formation RMS, with the steady-state window shaded."""
    fig, ax = _figure(run, "Formation error", size=(9.0, 5.5))
    floor = 1e-3   # log scale: an exact zero would vanish
    _series(run, ax, lambda tr: np.maximum(tr.error, floor))
    ax.plot(run.cycles["formation_t_s"], np.maximum(run.cycles["rms_error_m"], floor), color="k", lw=1.8,
            label="formation RMS")
    window = run.steady_window()
    if window:
        rms = run.summary.get("formation_rms_error_m")
        extra = f", RMS {rms:.3g} m" if isinstance(rms, (int, float)) else ""
        ax.axvspan(*window, color="tab:green", alpha=0.1, lw=0, label=f"steady-state window{extra}")
    converged = run.summary.get("converged_below_m")
    if converged:
        ax.axhline(converged, color="grey", ls=":", lw=1.0, label=f"converged below {converged:g} m")
    t_conv = run.summary.get("convergence_time_s")
    if t_conv is not None:
        ax.axvline(t_conv, color="grey", ls="--", lw=1.0, label=f"convergence t = {t_conv:g} s")
    _mark_bias_changes(run, ax)
    ax.set_yscale("log")
    ax.set_xlabel("formation time t [s]")
    ax.set_ylabel(r"$\|p_i - (r + d_{i0})\|$ [m]")
    _legend_outside(ax)
    return fig


def neighbor_graph(run: Run):
    """The neighbour graph over time: edges and connected components, edge breaks and additions."""
    fig, (ax_e, ax_c) = _figure(run, "Neighbour graph", 2, size=(9.0, 5.5))
    c = run.cycles
    t = c["formation_t_s"]
    ax_e.step(t, c["n_edges"], where="post", color="tab:blue", lw=1.3, label="edges")
    for column, marker, color, what in (("edges_broken", "v", "tab:red", "broken"),
                                        ("edges_added", "^", "tab:green", "added")):
        hit = np.nan_to_num(c[column]) > 0
        total = int(np.nansum(c[column]))
        ax_e.plot(t[hit], c["n_edges"][hit], marker, color=color, ms=6, ls="none",
                  label=f"edges {what} ({total} in all)")
    ax_c.step(t, c["n_components"], where="post", color="tab:orange", lw=1.3, label="connected components")
    for ax, column, name in ((ax_e, "n_edges", "number of edges"), (ax_c, "n_components", "components")):
        _mark_bias_changes(run, ax)
        ax.set_ylabel(name)
        ax.yaxis.get_major_locator().set_params(integer=True)
        ax.set_ylim(min(0.0, np.nanmin(c[column])) - 0.5, np.nanmax(c[column]) + 0.8)
        _legend_outside(ax)
    ax_c.set_xlabel("formation time t [s]")
    return fig


# name, figure function, predicate: which figures a run gets
FIGURES: list[tuple[str, Callable[[Run], Figure], Callable[[Run], bool]]] = [
    ("fig6_generated_xy.png", fig6_generated_xy, lambda run: True),
    ("fig7_paths_2d.png", fig7_paths_2d, lambda run: True),
    ("fig8_paths_3d.png", fig8_paths_3d, lambda run: True),
    ("fig11_roll_pitch.png", fig11_roll_pitch, lambda run: True),
    ("fig12_bias_change.png", fig12_bias_change, lambda run: bool(run.bias_change_times)),
    ("fig13_formation_2d.png", fig13_formation_2d, lambda run: len(run.tracks) > 4),
    ("formation_error.png", formation_error, lambda run: True),
    ("neighbor_graph.png", neighbor_graph, lambda run: True),
]


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write the run's figures as PNGs (default RUN_DIR/plots/); returns their paths. Raises PlotError."""
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else run.path / "plots"
    out.mkdir(parents=True, exist_ok=True)
    return [_save(make(run), out, name) for name, make, wanted in FIGURES if wanted(run)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.plots", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (metrics.csv, formation.csv, scenario.json)")
    ap.add_argument("--out", metavar="DIR", help="where to write the PNGs (default RUN_DIR/plots)")
    args = ap.parse_args(argv)
    try:
        paths = plot_run(args.run_dir, args.out)
    except PlotError as exc:
        ap.error(str(exc))   # exit status 2
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
