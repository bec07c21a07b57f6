"""Scenarios for fleets of any size (benchmarks, soaks): biases on a square grid around r(t).

`grid_scenario(n)` returns a scenario table (what a TOML file holds) and `to_toml` writes it, so a
benchmark can hand the same fleet to `gcs` in another process as a file.
"""
from __future__ import annotations

import math
from typing import Any

SPACING_M = 3.0
SENSING_RANGE_M = 4.0
CIRCLE_RADIUS_M = 3.0  # the grid's direct neighbours (3 m) are in range, the diagonals (4.24 m) not


def grid_scenario(n: int, *, duration_s: float = 30.0, spacing_m: float = SPACING_M, name: str | None = None,
                  connect: list[str] | None = None, leaders_every: int = 100) -> dict[str, Any]:
    """n vehicles on a square grid (spacing_m) that is also the formation's bias pattern, spawned
    in formation around r(0) of a slow circle r(t); one leader per `leaders_every` vehicles."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    side = math.ceil(math.sqrt(n))
    half = (side - 1) * spacing_m / 2
    r0 = (0.0, CIRCLE_RADIUS_M)  # the circle's r(0): the fleet starts in formation around it
    vehicles = []
    for k in range(n):
        x, y = (k // side) * spacing_m - half, (k % side) * spacing_m - half
        v = {"spawn_ne_m": [x + r0[0], y + r0[1]], "bias_ne_m": [x, y], "leader": k % leaders_every == 0}
        if connect is not None:
            v["connect"] = connect[k]
        vehicles.append(v)
    return {"name": name or f"grid_{n}", "description": f"{n} vehicles on a {spacing_m:g} m grid",
            "duration_s": duration_s, "altitude_m": 5.0, "seed": 1,
            "law": {"sensing_range_m": SENSING_RANGE_M},
            "reference": {"type": "circle", "radius_m": CIRCLE_RADIUS_M, "rate_rad_s": 0.05},
            "mission": {"wait_timeout_s": 60.0, "takeoff_timeout_s": 60.0},
            "vehicles": vehicles}


def to_toml(table: dict[str, Any]) -> str:
    """TOML for scenario tables: scalars, lists of numbers, sub-tables and lists of tables."""
    lines: list[str] = []
    subtables, arrays = [], []
    for key, value in table.items():
        if isinstance(value, dict):
            subtables.append((key, value))
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            arrays.append((key, value))
        else:
            lines.append(f"{key} = {_value(value)}")
    for key, sub in subtables:
        lines += ["", f"[{key}]"] + [f"{k} = {_value(v)}" for k, v in sub.items()]
    for key, items in arrays:
        for item in items:
            lines += ["", f"[[{key}]]"] + [f"{k} = {_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as a TOML value")
