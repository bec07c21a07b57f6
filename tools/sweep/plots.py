"""Figures of a parameter sweep (tools/sweep/run.py), PNG, Agg canvas (no display, no pyplot state).

    python -m tools.sweep.plots SWEEP_DIR [--out DIR] [--x PARAM] [--y PARAM] [--vline PARAM=VALUE[:LABEL]]

`plot_sweep(source, out_dir=None, *, x=None, y=None, extra_lines=None) -> list[Path]`; source is a sweep
directory, its results.json, the dict in it, or a `tools.sweep.run.SweepResult`. Default out: SWEEP_DIR/plots.

Two or more swept parameters: heat maps over (x, y) of
    heatmap_rms.png          mean steady-state formation RMS error over the seeds
    heatmap_worst.png        worst error: the largest per-vehicle steady-state RMS error of any seed
    heatmap_edge_breaks.png  edge breaks, mean over the seeds
    heatmap_lost.png         share of runs with the formation lost (tools/sweep/run.py defines it)
    heatmaps.png             the four side by side
and lines.png (the same four against x, one line per y value). Parameters beyond x and y are held at
each of their values in turn: one set of files per combination, named ...__PATH=VALUE.png.
Default axes: x = the first swept parameter whose path contains "delay", else the second; y = the
first other one. Cells (and points) without a value (e.g. no run flew a formation phase) are grey / absent.
One swept parameter: lines.png and line_<metric>.png, mean over the seeds with +-1 sample standard
deviation error bars and the min-max range shaded (the lost share: no error bars).

extra_lines: draw reference lines, e.g. a theoretical delay margin, on every axes that has that parameter:
    extra_lines={"links.default.delay_ms": [(250, "delay margin")]}     # values, or (value, label)
A line is vertical where the parameter is the x axis, horizontal where it is a heat map's y axis; on a
heat map's category axis the position is interpolated linearly between the swept values. Or a function
`extra_lines(ax, info)` called for every axes drawn, with `info` an AxesInfo (kind, metric, x_param,
y_param, x_values, y_values, facet, x_pos(value), y_pos(value), line(param, value, label=None, **style)).
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import numbers
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure

from .grid import show_value  # one formatting of swept values for tables and plots

DPI = 120
LINE_STYLE = {"color": "tab:red", "ls": "--", "lw": 1.6}


class SweepPlotError(Exception):
    """The sweep cannot be plotted (no results file, nothing swept)."""


@dataclass(frozen=True)
class Panel:
    name: str        # file name part
    column: str      # aggregate column drawn on heat maps
    metric: str      # the per-run metric (lines: mean/std/min/max of it)
    title: str
    log: bool        # log colour / y scale when the values span >= 20x
    share: bool = False


PANELS = [
    Panel("rms", "formation_rms_error_m_mean", "formation_rms_error_m", "mean steady-state formation RMS error [m]",
          True),
    Panel("worst", "max_vehicle_rms_error_m_max", "max_vehicle_rms_error_m",
          "worst vehicle steady-state RMS error, max over seeds [m]", True),
    Panel("edge_breaks", "edge_breaks_mean", "edge_breaks", "edge breaks (mean over seeds)", False),
    Panel("lost", "lost_share", "formation_lost", "share of runs with the formation lost", False, share=True),
]


@dataclass
class SweepData:
    name: str
    params: list[str]
    param_values: dict[str, list]
    aggregate: list[dict]
    n_seeds: int
    lost_definition: str = ""


def _key(value: Any) -> str:
    return json.dumps(value, sort_keys=True)


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def load_sweep(source: Any) -> SweepData:
    if hasattr(source, "aggregate") and hasattr(source, "out") and not isinstance(source, (str, Path)):
        source = source.out
    if isinstance(source, (str, Path)):
        path = Path(source)
        if path.is_dir():
            path = path / "results.json"
        try:
            data = json.loads(path.read_text())
        except OSError:
            raise SweepPlotError(f"{path}: missing (run the sweep first)") from None
        except json.JSONDecodeError as exc:
            raise SweepPlotError(f"{path}: not valid JSON ({exc})") from None
    elif isinstance(source, Mapping):
        data = source
    else:
        raise SweepPlotError(f"cannot plot a {type(source).__name__}")
    params = list(data.get("params", []))
    values = {p: list(v) for p, v in (data.get("param_values") or {}).items()}
    agg = list(data.get("aggregate", []))
    for p in params:  # value order: as swept, else first seen
        if p not in values:
            values[p] = list({_key(a[p]): a[p] for a in agg}.values())
    sweep = data.get("sweep") or {}
    return SweepData(name=str(sweep.get("scenario") or "sweep"), params=params, param_values=values, aggregate=agg,
                     n_seeds=len(sweep.get("seeds") or []) or max((a.get("n_runs", 1) for a in agg), default=1),
                     lost_definition=str(data.get("lost_definition", "")))


# ------------------------------------------------------------------------------------ reference lines
def category_position(values: Sequence, value: Any) -> float | None:
    """Where `value` falls on an axis whose categories 0..n-1 are `values`: the index when it is one of
    them, else linear interpolation between neighbouring numeric values (extrapolated up to half a cell)."""
    for k, v in enumerate(values):
        if _key(v) == _key(value) or (_is_number(v) and _is_number(value) and float(v) == float(value)):
            return float(k)
    if not _is_number(value) or len(values) < 2 or not all(_is_number(v) for v in values):
        return None
    arr = np.asarray(values, float)
    d = np.diff(arr)
    if not (np.all(d > 0) or np.all(d < 0)):
        return None
    if d[0] < 0:
        arr, idx = arr[::-1], np.arange(len(arr))[::-1].astype(float)
    else:
        idx = np.arange(len(arr), dtype=float)
    v = float(value)
    if v < arr[0]:
        pos = idx[0] + (v - arr[0]) * (idx[1] - idx[0]) / (arr[1] - arr[0])
    elif v > arr[-1]:
        pos = idx[-1] + (v - arr[-1]) * (idx[-1] - idx[-2]) / (arr[-1] - arr[-2])
    else:
        pos = float(np.interp(v, arr, idx))
    return pos if -0.5 <= pos <= len(arr) - 0.5 else None


@dataclass
class AxesInfo:
    """What an `extra_lines` function is told about the axes it may draw on."""
    ax: Any
    kind: str                      # "heatmap" | "line"
    metric: str                    # the Panel's per-run metric, e.g. "formation_rms_error_m"
    x_param: str
    x_values: list
    y_param: str | None = None     # heat maps only
    y_values: list | None = None
    facet: dict = field(default_factory=dict)   # the other parameters' values held for this figure
    x_numeric: bool = False        # line plots over a numeric parameter use its values as x

    def x_pos(self, value: Any) -> float | None:
        if self.x_numeric:
            return float(value) if _is_number(value) else None
        return category_position(self.x_values, value)

    def y_pos(self, value: Any) -> float | None:
        return category_position(self.y_values, value) if self.y_values is not None else None

    def line(self, param: str, value: Any, label: str | None = None, **style) -> bool:
        """A vertical line at `value` if `param` is the x axis, horizontal if it is the y axis."""
        style = {**LINE_STYLE, **style}
        if param == self.x_param and (pos := self.x_pos(value)) is not None:
            self.ax.axvline(pos, label=label, **style)
            return True
        if param == self.y_param and (pos := self.y_pos(value)) is not None:
            self.ax.axhline(pos, label=label, **style)
            return True
        return False


ExtraLines = Mapping[str, Any] | Callable[[Any, AxesInfo], None] | None


def _draw_extra(info: AxesInfo, extra_lines: ExtraLines) -> None:
    if extra_lines is None:
        return
    if callable(extra_lines):
        extra_lines(info.ax, info)
        return
    labelled = False
    for param, entries in extra_lines.items():
        if not isinstance(entries, (list, tuple)) or (len(entries) == 2 and isinstance(entries[1], str)):
            entries = [entries]
        for entry in entries:
            value, label = (entry if isinstance(entry, tuple) else (entry, None))
            if label and not isinstance(label, str):
                label = str(label)
            if label is None:
                label = f"{param} = {show_value(value)}"
            labelled |= info.line(param, value, label=label)
    if labelled:
        info.ax.legend(fontsize=7, loc="best", framealpha=0.8)


# ------------------------------------------------------------------------------------ drawing
def _figure(ncols: int = 1, nrows: int = 1, size=(7.0, 5.0)):
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes.ravel()


def _matching(agg: list[dict], fixed: Mapping[str, Any]) -> list[dict]:
    return [a for a in agg if all(_key(a.get(p)) == _key(v) for p, v in fixed.items())]


def _norm(values: np.ndarray, panel: Panel):
    finite = values[np.isfinite(values)]
    if panel.share:
        return Normalize(0.0, 1.0)
    if not finite.size:
        return Normalize(0.0, 1.0)
    lo, hi = float(finite.min()), float(finite.max())
    if panel.log and lo > 0 and hi / lo >= 20:
        return LogNorm(lo, hi)
    if hi == lo:
        hi = lo + (abs(lo) * 0.1 or 1.0)
    return Normalize(min(lo, 0.0) if not panel.log else lo, hi)


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "–"
    if v == 0:
        return "0"
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def draw_heatmap(ax, data: SweepData, panel: Panel, x: str, y: str, fixed: Mapping[str, Any] | None = None,
                 extra_lines: ExtraLines = None, colorbar: bool = True):
    xv, yv = data.param_values[x], data.param_values[y]
    grid = np.full((len(yv), len(xv)), np.nan)
    xi = {_key(v): k for k, v in enumerate(xv)}
    yi = {_key(v): k for k, v in enumerate(yv)}
    for a in _matching(data.aggregate, fixed or {}):
        j, i = xi.get(_key(a.get(x))), yi.get(_key(a.get(y)))
        value = a.get(panel.column)
        if i is not None and j is not None and value is not None:
            grid[i, j] = float(value)
    cmap = colormaps["Reds" if panel.share else "viridis"].with_extremes(bad="lightgrey")
    norm = _norm(grid, panel)
    im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap=cmap, norm=norm,
                   interpolation="nearest")
    for i in range(len(yv)):
        for j in range(len(xv)):
            v = grid[i, j]
            shade = norm(v) if math.isfinite(v) else 0.5
            dark = panel.share and shade > 0.55 or (not panel.share and shade < 0.55)
            ax.text(j, i, _fmt(v) if not panel.share or not math.isfinite(v) else f"{v:.0%}", ha="center",
                    va="center", fontsize=8, color="white" if dark and math.isfinite(v) else "black")
    ax.set_xticks(range(len(xv)), [show_value(v) for v in xv])
    ax.set_yticks(range(len(yv)), [show_value(v) for v in yv])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(panel.title, fontsize=9)
    if colorbar:
        ax.figure.colorbar(im, ax=ax, shrink=0.9)
    _draw_extra(AxesInfo(ax, "heatmap", panel.metric, x, list(xv), y, list(yv), dict(fixed or {})), extra_lines)
    return im


def draw_lines(ax, data: SweepData, panel: Panel, x: str, series: str | None = None,
               fixed: Mapping[str, Any] | None = None, extra_lines: ExtraLines = None) -> None:
    xv = data.param_values[x]
    numeric = all(_is_number(v) for v in xv)
    pos = [float(v) for v in xv] if numeric else list(range(len(xv)))
    groups = [(None, dict(fixed or {}))] if series is None else \
        [(s, {**(fixed or {}), series: s}) for s in data.param_values[series]]
    palette = colormaps["tab10"].colors
    positive_span = []
    for n, (s, sel) in enumerate(groups):
        rows = {_key(a.get(x)): a for a in _matching(data.aggregate, sel)}
        xs, mean, err, lo, hi = [], [], [], [], []
        for p, v in zip(pos, xv):
            a = rows.get(_key(v))
            if a is None:
                continue
            m = a.get(panel.column if panel.share else f"{panel.metric}_mean")
            if m is None:
                continue
            xs.append(p)
            mean.append(float(m))
            if panel.share:
                err.append(0.0), lo.append(float(m)), hi.append(float(m))
            else:
                err.append(float(a.get(f"{panel.metric}_std") or 0.0))
                lo.append(float(a.get(f"{panel.metric}_min", m)))
                hi.append(float(a.get(f"{panel.metric}_max", m)))
        if not xs:
            continue
        color = palette[n % len(palette)]
        label = None if series is None else f"{series} = {show_value(s)}"
        if panel.share:
            ax.plot(xs, mean, "o-", color=color, label=label, lw=1.4, ms=4)
        else:
            ax.errorbar(xs, mean, yerr=err, fmt="o-", color=color, label=label, lw=1.4, ms=4, capsize=3)
            ax.fill_between(xs, lo, hi, color=color, alpha=0.12, lw=0)
        positive_span += [v for v in lo + hi + mean if v > 0]
    if panel.share:
        ax.set_ylim(-0.05, 1.05)
    elif panel.log and positive_span and min(positive_span) > 0 and max(positive_span) / min(positive_span) >= 20:
        ax.set_yscale("log")
    if not numeric:
        ax.set_xticks(pos, [show_value(v) for v in xv])
        ax.set_xlim(-0.5, len(xv) - 0.5)
    ax.set_xlabel(x)
    ax.set_title(panel.title, fontsize=9)
    ax.grid(True, alpha=0.3)
    _draw_extra(AxesInfo(ax, "line", panel.metric, x, list(xv), facet=dict(fixed or {}), x_numeric=numeric),
                extra_lines)
    if series is not None and ax.get_legend_handles_labels()[0] and not ax.get_legend():
        ax.legend(fontsize=7, loc="best", framealpha=0.8)


# ------------------------------------------------------------------------------------ files
def _suffix(fixed: Mapping[str, Any]) -> str:
    if not fixed:
        return ""
    text = "__".join(f"{p}={show_value(v)}" for p, v in fixed.items())
    return "__" + re.sub(r"[^A-Za-z0-9_.=,\-]+", "_", text)


def _title(data: SweepData, fixed: Mapping[str, Any]) -> str:
    held = ", ".join(f"{p} = {show_value(v)}" for p, v in fixed.items())
    return f"{data.name}: sweep over {data.n_seeds} seed{'s' if data.n_seeds != 1 else ''}" + \
        (f" ({held})" if held else "")


def _save(fig: Figure, out: Path, name: str) -> Path:
    path = out / name
    fig.savefig(path, dpi=DPI)
    return path


def default_axes(params: Sequence[str]) -> tuple[str, str]:
    delay = [p for p in params[:2] if "delay" in p] or [p for p in params if "delay" in p]
    x = delay[0] if delay else params[1]
    y = next(p for p in params if p != x)
    return x, y


def plot_sweep(source: Any, out_dir: str | Path | None = None, *, x: str | None = None, y: str | None = None,
               extra_lines: ExtraLines = None) -> list[Path]:
    """Write the sweep's figures (see the module docstring); returns their paths."""
    data = load_sweep(source)
    if out_dir is None:
        if isinstance(source, (str, Path)):
            base = Path(source) if Path(source).is_dir() else Path(source).parent
        elif hasattr(source, "out"):
            base = Path(source.out)
        else:
            raise SweepPlotError("out_dir is needed when plotting a results dict")
        out_dir = base / "plots"
    out = Path(out_dir)
    params = data.params
    for name, p in (("x", x), ("y", y)):
        if p is not None and p not in params:
            raise SweepPlotError(f"{name} = {p!r}: not a swept parameter (swept: {', '.join(params) or 'none'})")
    if not params or not data.aggregate:
        return []
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if len(params) == 1:
        x = params[0]
        fig, axes = _figure(2, 2, size=(10.0, 7.5))
        fig.suptitle(_title(data, {}), fontsize=11)
        for ax, panel in zip(axes, PANELS):
            draw_lines(ax, data, panel, x, extra_lines=extra_lines)
        written.append(_save(fig, out, "lines.png"))
        for panel in PANELS:
            fig, (ax,) = _figure(size=(7.0, 4.5))
            fig.suptitle(_title(data, {}), fontsize=10)
            draw_lines(ax, data, panel, x, extra_lines=extra_lines)
            written.append(_save(fig, out, f"line_{panel.name}.png"))
        return written
    if x is None and y is None:
        x, y = default_axes(params)
    elif x is None:
        x = next(p for p in params if p != y)
    elif y is None:
        y = next(p for p in params if p != x)
    if x == y:
        raise SweepPlotError(f"x and y are the same parameter ({x})")
    others = [p for p in params if p not in (x, y)]
    for combo in itertools.product(*(data.param_values[p] for p in others)):
        fixed = dict(zip(others, combo))
        if not _matching(data.aggregate, fixed):
            continue
        sfx = _suffix(fixed)
        fig, axes = _figure(2, 2, size=(12.0, 9.0))
        fig.suptitle(_title(data, fixed), fontsize=11)
        for ax, panel in zip(axes, PANELS):
            draw_heatmap(ax, data, panel, x, y, fixed, extra_lines)
        written.append(_save(fig, out, f"heatmaps{sfx}.png"))
        for panel in PANELS:
            fig, (ax,) = _figure(size=(7.0, 5.5))
            fig.suptitle(_title(data, fixed), fontsize=10)
            draw_heatmap(ax, data, panel, x, y, fixed, extra_lines)
            written.append(_save(fig, out, f"heatmap_{panel.name}{sfx}.png"))
        fig, axes = _figure(2, 2, size=(12.0, 9.0))
        fig.suptitle(_title(data, fixed), fontsize=11)
        for ax, panel in zip(axes, PANELS):
            draw_lines(ax, data, panel, x, series=y, fixed=fixed, extra_lines=extra_lines)
        written.append(_save(fig, out, f"lines{sfx}.png"))
    return written


def parse_vline(text: str) -> tuple[str, float | str, str | None]:
    """`PARAM=VALUE[:LABEL]` -> (param, value, label)."""
    param, sep, rest = text.partition("=")
    if not sep or not param.strip() or not rest.strip():
        raise ValueError(f"--vline {text}: expected PARAM=VALUE[:LABEL], e.g. links.default.delay_ms=250:margin")
    value_text, _, label = rest.partition(":")
    try:
        value: float | str = float(value_text)
    except ValueError:
        value = value_text.strip()
    return param.strip(), value, (label.strip() or None)


def vlines_to_extra(specs: Sequence[str]) -> dict | None:
    if not specs:
        return None
    out: dict[str, list] = {}
    for spec in specs:
        param, value, label = parse_vline(spec)
        out.setdefault(param, []).append((value, label))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.sweep.plots", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep_dir", metavar="SWEEP_DIR", help="a sweep directory (results.json)")
    ap.add_argument("--out", metavar="DIR", help="where to write the PNGs (default SWEEP_DIR/plots)")
    ap.add_argument("--x", help="parameter on the x axis")
    ap.add_argument("--y", help="parameter on the heat maps' y axis")
    ap.add_argument("--vline", action="append", default=[], metavar="PARAM=VALUE[:LABEL]",
                    help="a reference line at VALUE of PARAM, e.g. links.default.delay_ms=250:delay margin")
    args = ap.parse_args(argv)
    try:
        paths = plot_sweep(args.sweep_dir, args.out, x=args.x, y=args.y, extra_lines=vlines_to_extra(args.vline))
    except (SweepPlotError, ValueError) as exc:
        ap.error(str(exc))   # exit status 2
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
