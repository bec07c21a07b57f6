"""A sweep's tables: per-run rows, formation_lost, the aggregate over seeds, CSV/JSON output and the
console table (pure functions of the stored run records)."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from protocol.atomicfile import atomic_path

from .grid import canonical, show_value


DEFAULT_LOST_RMS_M = 1.0

METRIC_COLUMNS = ["formation_rms_error_m", "max_vehicle_rms_error_m", "steady_max_error_m", "convergence_time_s",
                  "min_separation_m", "edge_breaks", "edge_additions", "max_components", "final_components",
                  "mission_phase", "abort_reason", "formation_lost", "lost_reason", "flown_s", "link_loss_ratio",
                  "link_mean_latency_ms", "wall_time_s"]
"""Per-run columns after the swept parameters and the seed (then `key`). max_vehicle_rms_error_m is the
largest per-vehicle steady-state RMS error; steady_max_error_m the largest instantaneous per-vehicle error
in the steady-state window; flown_s the formation phase flown; link_* over both directions and all vehicles;
edge_breaks/edge_additions are empty (None) for a run that flew no formation phase."""

AGG_METRICS = ["formation_rms_error_m", "max_vehicle_rms_error_m", "steady_max_error_m", "convergence_time_s",
               "min_separation_m", "edge_breaks", "max_components", "final_components", "link_loss_ratio",
               "wall_time_s"]

LOST_DEFINITION = ("formation_lost = mission phase != 'done' (aborted) OR no steady-state formation RMS error "
                   "OR more than one connected component at the last formation cycle OR steady-state formation "
                   "RMS error > {lost_rms_m:g} m")


# ------------------------------------------------------------------------------------ tables
def formation_lost(summary: Mapping, final_components: int | None, lost_rms_m: float = DEFAULT_LOST_RMS_M
                   ) -> tuple[bool, str]:
    """(lost, reason): the rules of LOST_DEFINITION; the reason is the first that matches."""
    mission = summary.get("mission") or {}
    phase = mission.get("phase")
    if phase != "done":
        reason = mission.get("abort_reason")
        return True, f"mission {phase}" + (f": {reason}" if reason else "")
    rms = summary.get("formation_rms_error_m")
    if rms is None:
        return True, "no formation phase"
    if final_components is not None and final_components > 1:
        return True, f"{final_components} components at the end"
    if rms > lost_rms_m:
        return True, f"formation RMS {rms:g} m > {lost_rms_m:g} m"
    return False, ""


def row_of(record: Mapping, params: Sequence[str], lost_rms_m: float = DEFAULT_LOST_RMS_M) -> dict:
    """One results row from a stored run record."""
    s = record["summary"]
    extra = record.get("extra") or {}
    per_vehicle = [v.get("rms_error_m") for v in s.get("vehicles", []) if v.get("rms_error_m") is not None]
    links = s.get("links") or {}
    sent = sum((links.get(d) or {}).get("sent", 0) for d in ("uplink", "downlink"))
    lost_pkts = sum((links.get(d) or {}).get("lost", 0) for d in ("uplink", "downlink"))
    recv = [(links.get(d) or {}).get("received", 0) for d in ("uplink", "downlink")]
    lat = [(links.get(d) or {}).get("mean_latency_ms", 0.0) for d in ("uplink", "downlink")]
    latency = sum(r * m for r, m in zip(recv, lat)) / sum(recv) if sum(recv) else None
    lost, reason = formation_lost(s, extra.get("final_components"), lost_rms_m)
    mission = s.get("mission") or {}
    flew = s.get("max_components") is not None   # some formation cycle was recorded
    row = {p: record["params"].get(p) for p in params}
    row.update({
        "seed": record["seed"],
        "formation_rms_error_m": s.get("formation_rms_error_m"),
        "max_vehicle_rms_error_m": max(per_vehicle) if per_vehicle else None,
        "steady_max_error_m": extra.get("steady_max_error_m"),
        "convergence_time_s": s.get("convergence_time_s"),
        "min_separation_m": s.get("min_separation_m"),
        "edge_breaks": s.get("edge_breaks") if flew else None,     # no formation phase: no graph
        "edge_additions": s.get("edge_additions") if flew else None,
        "max_components": s.get("max_components"),
        "final_components": extra.get("final_components"),
        "mission_phase": mission.get("phase"),
        "abort_reason": mission.get("abort_reason"),
        "formation_lost": lost,
        "lost_reason": reason,
        "flown_s": s.get("duration_s"),
        "link_loss_ratio": round(lost_pkts / sent, 4) if sent else None,
        "link_mean_latency_ms": round(latency, 3) if latency is not None else None,
        "wall_time_s": s.get("wall_time_s"),
        "key": record["key"],
    })
    return row


def _stats(values: list[float]) -> dict:
    if not values:
        return {"mean": None, "std": None, "min": None, "max": None}
    n = len(values)
    mean = math.fsum(values) / n
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return {"mean": round(mean, 6), "std": round(std, 6) if std is not None else None,
            "min": min(values), "max": max(values)}


def aggregate(rows: Sequence[Mapping], params: Sequence[str]) -> list[dict]:
    """One row per grid point (in first-seen order): n_runs, n_lost, lost_share and per AGG_METRICS
    column mean/std/min/max over the runs that have a value (std: sample, ddof = 1)."""
    groups: dict[str, list[Mapping]] = {}
    for row in rows:
        gk = json.dumps([canonical(row[p]) for p in params])
        groups.setdefault(gk, []).append(row)
    out = []
    for members in groups.values():
        agg = {p: members[0][p] for p in params}
        n_lost = sum(bool(r["formation_lost"]) for r in members)
        agg.update({"n_runs": len(members), "seeds": [r["seed"] for r in members], "n_lost": n_lost,
                    "lost_share": round(n_lost / len(members), 6)})
        for m in AGG_METRICS:
            values = [float(r[m]) for r in members if r.get(m) is not None]
            for stat, value in _stats(values).items():
                agg[f"{m}_{stat}"] = value
        out.append(agg)
    return out


def aggregate_columns(params: Sequence[str]) -> list[str]:
    return [*params, "n_runs", "n_lost", "lost_share", *(f"{m}_{s}" for m in AGG_METRICS
                                                          for s in ("mean", "std", "min", "max"))]


def row_columns(params: Sequence[str]) -> list[str]:
    return [*params, "seed", *METRIC_COLUMNS, "key"]


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, (list, dict)):
        return json.dumps(value, separators=(",", ":"))
    return value


def write_csv(path: Path, columns: list[str], rows: Iterable[Mapping]) -> None:
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in columns])


def load_record(path: Path, key: str | None = None) -> dict | None:
    """A stored run record, or None if missing, unreadable or not the expected key (it is then re-run)."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(rec, dict) or "summary" not in rec or (key is not None and rec.get("key") != key):
        return None
    return rec


# ------------------------------------------------------------------------------------ reporting
def format_table(agg: Sequence[Mapping], params: Sequence[str], metric: str = "formation_rms_error_m_mean",
                 digits: int = 3) -> str:
    """Plain-text table of one aggregate column: a matrix for two parameters (rows = the first),
    a list otherwise. A cell shows [lost/runs] when some runs lost the formation; '-' has no value."""
    def cell(a: Mapping) -> str:
        v = a.get(metric)
        text = "-" if v is None else f"{v:.{digits}f}"
        return text + (f" [{a['n_lost']}/{a['n_runs']} lost]" if a.get("n_lost") else "")

    if len(params) == 2:
        ys = list(dict.fromkeys(json.dumps(canonical(a[params[0]])) for a in agg))
        xs = list(dict.fromkeys(json.dumps(canonical(a[params[1]])) for a in agg))
        by = {(json.dumps(canonical(a[params[0]])), json.dumps(canonical(a[params[1]]))): a for a in agg}
        head = [f"{params[0]} \\ {params[1]}"] + [show_value(json.loads(x)) for x in xs]
        body = [[show_value(json.loads(y))] + [cell(by[(y, x)]) if (y, x) in by else "" for x in xs] for y in ys]
    else:
        head = [*params, metric, "n"]
        body = [[show_value(a[p]) for p in params] + [cell(a), str(a["n_runs"])] for a in agg]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in [head, *body]]
    return "\n".join([lines[0], "  ".join("-" * w for w in widths), *lines[1:]])


