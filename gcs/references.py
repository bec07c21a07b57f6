"""Reference formation trajectories r(t) with exact derivatives, planar NED (x north, y east), metres.

Every reference has `at(t_s) -> (r_ne_m, r_dot_ne_m_s)`: for a scalar time two (2,) arrays, for an
array of times of shape (K,) two (K, 2) arrays. Build one from a scenario's TOML table with
`from_config`, e.g. `{type = "circle", radius_m = 3, rate_rad_s = 0.1}`.

    circle        x = R sin(ωt + φ) + cx, y = R cos(ωt + φ) + cy   (defaults: the paper's 3 m, 0.1 rad/s)
    line          start + velocity * t
    waypoints     constant speed along a polyline from t = 0, holding at the last point (or looping)
    figure_eight  lemniscate of Gerono, long axis along x (north)
    csv           time-stamped points (t_s, x_m, y_m), linear interpolation
"""
from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence

import numpy as np


class Reference(Protocol):
    def at(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r_ne_m, r_dot_ne_m_s) at t_s (scalar: (2,) each; (K,) times: (K, 2) each)."""
        ...


def _times(t_s: float | np.ndarray) -> tuple[np.ndarray, bool]:
    t = np.asarray(t_s, dtype=float)
    if t.ndim > 1:
        raise ValueError(f"t_s must be a scalar or a 1-D array of times, got shape {t.shape}")
    return np.atleast_1d(t), t.ndim == 0


def _out(xy: np.ndarray, vxy: np.ndarray, scalar: bool) -> tuple[np.ndarray, np.ndarray]:
    return (xy[0], vxy[0]) if scalar else (xy, vxy)


def _scalar_time(t_s: Any) -> float | None:
    """t_s as a float when it is a plain number (the ground station's per-cycle call), else None.

    The analytic references answer a plain number without building (1, 2) arrays: the same IEEE
    operations on Python floats, and np.sin/np.cos (not math.sin: numpy may use its own SIMD
    implementation) on the one angle, so the figures are the bits of the array path."""
    if isinstance(t_s, (float, int)) and not isinstance(t_s, bool):
        return float(t_s)
    return None


def _vec2(name: str, value: Any) -> tuple[float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be two finite numbers (x north, y east), got {value!r}")
    return float(arr[0]), float(arr[1])


def _finite(name: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or (positive and value <= 0):
        raise ValueError(f"{name} must be a {'positive ' if positive else ''}finite number, got {value!r}")
    return value


# --------------------------------------------------------------------------- analytic references


@dataclass(frozen=True)
class Circle:
    """x = R sin(ωt + φ) + cx, y = R cos(ωt + φ) + cy. The defaults are the paper's
    r(t) = [3 sin 0.1t, 3 cos 0.1t]: it starts at center + (0, R) moving towards +x, clockwise in the
    paper's plots (x horizontal, y vertical) for a positive rate."""

    radius_m: float = 3.0
    rate_rad_s: float = 0.1
    center_ne_m: tuple[float, float] = (0.0, 0.0)
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius_m", _finite("Circle.radius_m", self.radius_m))
        object.__setattr__(self, "rate_rad_s", _finite("Circle.rate_rad_s", self.rate_rad_s))
        object.__setattr__(self, "center_ne_m", _vec2("Circle.center_ne_m", self.center_ne_m))
        object.__setattr__(self, "phase_rad", _finite("Circle.phase_rad", self.phase_rad))

    def at(self, t_s):
        t1 = _scalar_time(t_s)
        if t1 is not None:
            angle = self.rate_rad_s * t1 + self.phase_rad
            s1, c1 = float(np.sin(angle)), float(np.cos(angle))
            rw = self.radius_m * self.rate_rad_s
            return (np.array([self.radius_m * s1 + self.center_ne_m[0], self.radius_m * c1 + self.center_ne_m[1]]),
                    np.array([rw * c1, -rw * s1]))
        t, scalar = _times(t_s)
        angle = self.rate_rad_s * t + self.phase_rad
        s, c = np.sin(angle), np.cos(angle)
        r = np.column_stack([self.radius_m * s + self.center_ne_m[0], self.radius_m * c + self.center_ne_m[1]])
        rw = self.radius_m * self.rate_rad_s
        r_dot = np.column_stack([rw * c, -rw * s])
        return _out(r, r_dot, scalar)


@dataclass(frozen=True)
class Line:
    """r(t) = start + velocity * t."""

    start_ne_m: tuple[float, float] = (0.0, 0.0)
    velocity_ne_m_s: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_ne_m", _vec2("Line.start_ne_m", self.start_ne_m))
        object.__setattr__(self, "velocity_ne_m_s", _vec2("Line.velocity_ne_m_s", self.velocity_ne_m_s))

    def at(self, t_s):
        t1 = _scalar_time(t_s)
        if t1 is not None:
            (x0, y0), (vx, vy) = self.start_ne_m, self.velocity_ne_m_s
            return np.array([x0 + t1 * vx, y0 + t1 * vy]), np.array([vx, vy])
        t, scalar = _times(t_s)
        v = np.asarray(self.velocity_ne_m_s)
        r = np.asarray(self.start_ne_m) + t[:, None] * v
        return _out(r, np.broadcast_to(v, r.shape).copy(), scalar)


@dataclass(frozen=True)
class FigureEight:
    """Lemniscate of Gerono with its long axis along x (north), through `center_ne_m` at t = 0:

        θ = 2π t / period_s,  x = cx + (size_m / 2) sin θ,  y = cy + (size_m / 4) sin 2θ

    size_m is the full extent along x (the extent along y is size_m / 2); one figure per period."""

    size_m: float = 10.0
    period_s: float = 60.0
    center_ne_m: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "size_m", _finite("FigureEight.size_m", self.size_m, positive=True))
        object.__setattr__(self, "period_s", _finite("FigureEight.period_s", self.period_s, positive=True))
        object.__setattr__(self, "center_ne_m", _vec2("FigureEight.center_ne_m", self.center_ne_m))

    def at(self, t_s):
        w = 2.0 * math.pi / self.period_s
        a = self.size_m / 2.0
        t1 = _scalar_time(t_s)
        if t1 is not None:
            theta = w * t1
            s1, s2 = float(np.sin(theta)), float(np.sin(2.0 * theta))
            c1, c2 = float(np.cos(theta)), float(np.cos(2.0 * theta))
            return (np.array([self.center_ne_m[0] + a * s1, self.center_ne_m[1] + (a / 2.0) * s2]),
                    np.array([a * w * c1, a * w * c2]))
        t, scalar = _times(t_s)
        theta = w * t
        r = np.column_stack([self.center_ne_m[0] + a * np.sin(theta),
                             self.center_ne_m[1] + (a / 2.0) * np.sin(2.0 * theta)])
        r_dot = np.column_stack([a * w * np.cos(theta), a * w * np.cos(2.0 * theta)])
        return _out(r, r_dot, scalar)


# --------------------------------------------------------------------------- piecewise-linear references


def _piecewise(t: np.ndarray, knots_s: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation through (knots_s[k], points[k]); holds (zero velocity) outside the knots.
    At a knot the velocity is that of the segment starting there (right-continuous)."""
    if len(knots_s) == 1:
        return np.broadcast_to(points[0], (len(t), 2)).copy(), np.zeros((len(t), 2))
    seg = np.clip(np.searchsorted(knots_s, t, side="right") - 1, 0, len(knots_s) - 2)
    dt = knots_s[seg + 1] - knots_s[seg]
    slope = (points[seg + 1] - points[seg]) / dt[:, None]
    u = np.clip(t - knots_s[seg], 0.0, dt)
    r = points[seg] + slope * u[:, None]
    inside = (t >= knots_s[0]) & (t < knots_s[-1])
    r_dot = np.where(inside[:, None], slope, 0.0)
    return r, r_dot


@dataclass(frozen=True)
class Waypoints:
    """Constant speed along the polyline through `points`, starting at points[0] at t = 0 and holding
    at the last point (zero velocity) once reached; before t = 0 it holds at points[0]. With
    loop=True it flies back to points[0] and repeats forever. Repeated consecutive points are
    skipped (a segment of zero length takes no time)."""

    points: tuple[tuple[float, float], ...]
    speed_m_s: float
    loop: bool = False
    _knots_s: np.ndarray = field(init=False, repr=False, compare=False)
    _points: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 1:
            raise ValueError(f"Waypoints.points must be a list of [x, y] pairs, got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError("Waypoints.points must be finite")
        speed = _finite("Waypoints.speed_m_s", self.speed_m_s, positive=True)
        if not isinstance(self.loop, (bool, np.bool_)):
            raise ValueError(f"Waypoints.loop must be a bool, got {self.loop!r}")
        object.__setattr__(self, "points", tuple(map(tuple, pts.tolist())))
        object.__setattr__(self, "speed_m_s", speed)
        if self.loop and len(pts) > 1:
            pts = np.vstack([pts, pts[:1]])
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 0])
        pts = pts[keep]
        lengths = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.empty(0)
        object.__setattr__(self, "_points", pts)
        object.__setattr__(self, "_knots_s", np.concatenate([[0.0], np.cumsum(lengths) / speed]))

    @property
    def duration_s(self) -> float:
        """Time to fly the polyline once (the loop period with loop=True)."""
        return float(self._knots_s[-1])

    def at(self, t_s):
        t, scalar = _times(t_s)
        if self.loop and self.duration_s > 0:
            t = np.where(t >= 0, np.mod(t, self.duration_s), t)
        r, r_dot = _piecewise(t, self._knots_s, self._points)
        return _out(r, r_dot, scalar)


class CsvPath:
    """A path given as time-stamped points (t_s, x_m, y_m), linearly interpolated; the velocity is the
    segment's slope (right-continuous at the knots). It holds at the first point before the first time
    and at the last point from the last time on.

    source: a CSV file path (a header row naming the columns t_s, x_m, y_m, in any order, extra
    columns ignored; blank lines and lines starting with '#' skipped), or rows: a sequence of
    (t_s, x_m, y_m). Times must be strictly increasing."""

    COLUMNS = ("t_s", "x_m", "y_m")

    def __init__(self, source: str | os.PathLike | Sequence[Sequence[float]]):
        if isinstance(source, (str, os.PathLike)):
            path = Path(source)
            try:
                text = path.read_text(encoding="utf-8")
            except OSError as exc:
                raise ValueError(f"CSV path {str(path)!r}: cannot read ({exc.strerror})") from None
            rows, labels = self._parse_text(text, str(path))
            self.source = str(path)
        else:
            rows = []
            labels = []
            for k, row in enumerate(source):
                label = f"rows[{k}]"
                if isinstance(row, (str, bytes)) or len(row) != 3:
                    raise ValueError(f"{label}: expected (t_s, x_m, y_m), got {row!r}")
                rows.append(tuple(self._number(label, name, v) for name, v in zip(self.COLUMNS, row)))
                labels.append(label)
            self.source = "rows"
        if not rows:
            raise ValueError(f"{self.source}: no data rows (need at least one t_s, x_m, y_m)")
        data = np.array(rows, dtype=float)
        for k in range(1, len(data)):
            if not data[k, 0] > data[k - 1, 0]:
                raise ValueError(f"{labels[k]}: t_s {data[k, 0]:g} is not after the previous time "
                                 f"{data[k - 1, 0]:g} ({labels[k - 1]}); times must increase strictly")
        self._knots_s = data[:, 0].copy()
        self._points = data[:, 1:].copy()

    @staticmethod
    def _number(label: str, column: str, value: Any) -> float:
        try:
            if isinstance(value, bool):
                raise ValueError
            x = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{label}: {column} {value!r} is not a number") from None
        if not math.isfinite(x):
            raise ValueError(f"{label}: {column} {value!r} is not finite")
        return x

    @classmethod
    def _parse_text(cls, text: str, name: str) -> tuple[list[tuple[float, float, float]], list[str]]:
        header: list[str] | None = None
        cols: list[int] = []
        rows, labels = [], []
        for lineno, fields_ in enumerate(csv.reader(io.StringIO(text)), start=1):
            if not fields_ or not "".join(fields_).strip() or fields_[0].lstrip().startswith("#"):
                continue
            fields_ = [f.strip() for f in fields_]
            label = f"{name} line {lineno}"
            if header is None:
                header = fields_
                missing = [c for c in cls.COLUMNS if c not in header]
                if missing:
                    raise ValueError(f"{label}: header {header} lacks column(s) {missing} "
                                     f"(need t_s, x_m, y_m)")
                cols = [header.index(c) for c in cls.COLUMNS]
                continue
            if len(fields_) != len(header):
                raise ValueError(f"{label}: {len(fields_)} fields, the header has {len(header)}")
            rows.append(tuple(cls._number(label, c, fields_[k]) for c, k in zip(cls.COLUMNS, cols)))
            labels.append(label)
        if header is None:
            raise ValueError(f"{name}: empty file (need a header t_s,x_m,y_m and data rows)")
        return rows, labels

    @property
    def times_s(self) -> np.ndarray:
        return self._knots_s.copy()

    def at(self, t_s):
        t, scalar = _times(t_s)
        r, r_dot = _piecewise(t, self._knots_s, self._points)
        return _out(r, r_dot, scalar)

    def __repr__(self) -> str:
        return f"CsvPath({self.source!r}, {len(self._knots_s)} points, t {self._knots_s[0]:g}..{self._knots_s[-1]:g} s)"


# --------------------------------------------------------------------------- configuration


_NUMBER = "number"
_VEC2 = "[x, y]"
_BOOL = "bool"
_POINTS = "list of [x, y]"
_ROWS = "list of [t_s, x_m, y_m]"
_STRING = "string"

# type -> {key: (kind, required)}
_SCHEMA: dict[str, dict[str, tuple[str, bool]]] = {
    "circle": {"radius_m": (_NUMBER, False), "rate_rad_s": (_NUMBER, False),
               "center_ne_m": (_VEC2, False), "phase_rad": (_NUMBER, False)},
    "line": {"start_ne_m": (_VEC2, False), "velocity_ne_m_s": (_VEC2, True)},
    "waypoints": {"points": (_POINTS, True), "speed_m_s": (_NUMBER, True), "loop": (_BOOL, False)},
    "figure_eight": {"size_m": (_NUMBER, True), "period_s": (_NUMBER, True), "center_ne_m": (_VEC2, False)},
    "csv": {"path": (_STRING, False), "rows": (_ROWS, False)},
}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_kind(where: str, key: str, kind: str, value: Any) -> Any:
    name = f"{where}.{key}"
    got = f"{type(value).__name__} {value!r}"
    if kind == _NUMBER:
        if not _is_number(value):
            raise ValueError(f"{name}: expected a number, got {got}")
    elif kind == _BOOL:
        if not isinstance(value, bool):
            raise ValueError(f"{name}: expected true or false, got {got}")
    elif kind == _STRING:
        if not isinstance(value, str):
            raise ValueError(f"{name}: expected a string, got {got}")
    elif kind == _VEC2:
        if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(map(_is_number, value))):
            raise ValueError(f"{name}: expected {_VEC2} (two numbers), got {got}")
    elif kind in (_POINTS, _ROWS):
        width = 2 if kind == _POINTS else 3
        if not isinstance(value, (list, tuple)) or not value:
            raise ValueError(f"{name}: expected a non-empty {kind}, got {got}")
        for k, item in enumerate(value):
            if not (isinstance(item, (list, tuple)) and len(item) == width and all(map(_is_number, item))):
                raise ValueError(f"{name}[{k}]: expected {width} numbers, got {item!r}")
    return value


def from_config(config: Mapping[str, Any], where: str = "reference", base_dir: str | os.PathLike | None = None) -> Reference:
    """A reference from its TOML table, e.g. `{type = "circle", radius_m = 3}`.

    Errors name the field (`reference.radius_m: expected a number, got str 'three'`); unknown keys are
    errors. A relative csv `path` is resolved against base_dir (e.g. the scenario file's directory)."""
    if not isinstance(config, Mapping):
        raise ValueError(f"{where}: expected a table, got {type(config).__name__}")
    if "type" not in config:
        raise ValueError(f"{where}.type: missing (one of {', '.join(_SCHEMA)})")
    kind = config["type"]
    if kind not in _SCHEMA:
        raise ValueError(f"{where}.type: unknown reference type {kind!r} (one of {', '.join(_SCHEMA)})")
    schema = _SCHEMA[kind]
    unknown = [k for k in config if k != "type" and k not in schema]
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key for type {kind!r} (known: {', '.join(schema)})")
    for key, (key_kind, required) in schema.items():
        if key in config:
            _check_kind(where, key, key_kind, config[key])
        elif required:
            raise ValueError(f"{where}.{key}: missing (required for type {kind!r})")
    args = {k: v for k, v in config.items() if k != "type"}
    try:
        if kind == "circle":
            return Circle(**args)
        if kind == "line":
            return Line(**args)
        if kind == "waypoints":
            return Waypoints(points=tuple(map(tuple, args["points"])), speed_m_s=args["speed_m_s"],
                             loop=args.get("loop", False))
        if kind == "figure_eight":
            return FigureEight(**args)
        # csv
        if ("path" in args) == ("rows" in args):
            raise ValueError(f"{where}: give exactly one of path or rows for type 'csv'")
        if "rows" in args:
            return CsvPath(args["rows"])
        path = Path(args["path"])
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        return CsvPath(path)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None
