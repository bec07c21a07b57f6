"""A sweep's grid: --param parsing, dotted scenario paths, variants and their stable keys, each variant
re-validated as a scenario before anything flies (what `formation sweep` runs; see tools/sweep/run.py)."""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from gcs.scenario import ScenarioError, from_dict


KEY_FORMAT = 1
RECORD_FORMAT = 1


class SweepError(ScenarioError):
    """Bad sweep input (a --param, the grid, the executor); the message names what is wrong.
    A ScenarioError, so `formation` reports it and exits 2."""


# ------------------------------------------------------------------------------------ parsing
_PATH_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+$")


def parse_value(text: str) -> Any:
    """One --param value: true/false -> bool, int, float, [..]/{..} -> JSON, "quoted" -> str, else str."""
    t = text.strip()
    if not t:
        raise SweepError("empty value")
    if t[0] in "[{":
        try:
            return json.loads(t)
        except json.JSONDecodeError as exc:
            raise SweepError(f"{t!r}: not valid JSON ({exc.msg})") from None
    if len(t) >= 2 and t[0] in "\"'" and t[-1] == t[0]:
        return t[1:-1]
    low = t.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(t)
    except ValueError:
        pass
    try:
        value = float(t)
    except ValueError:
        return t
    if math.isnan(value):
        raise SweepError(f"{t!r}: NaN is not a value")
    return value


def split_values(text: str) -> list[str]:
    """Split on commas outside brackets and quotes."""
    out, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return out


def normalise_path(path: str) -> str:
    """`vehicles[1].bias_ne_m` -> `vehicles.1.bias_ne_m`; checks the segments."""
    p = re.sub(r"\[(\d+)\]", r".\1", path.strip())
    segments = p.split(".")
    if not p or not all(_PATH_SEGMENT.match(s) for s in segments):
        raise SweepError(f"{path!r}: expected a dotted path into the scenario, e.g. links.default.loss")
    return p


@dataclass(frozen=True)
class Param:
    path: str
    values: tuple

    @property
    def spec(self) -> str:
        return f"{self.path}=" + ",".join(show_value(v) for v in self.values)


def parse_param(text: str) -> Param:
    """`PATH=V1,V2,...` -> Param (values typed by `parse_value`). Errors name the --param."""
    if "=" not in text:
        raise SweepError(f"--param {text}: expected PATH=V1,V2,... (e.g. links.default.loss=0,0.1)")
    path, _, rest = text.partition("=")
    try:
        path = normalise_path(path)
        values = tuple(parse_value(v) for v in split_values(rest))
    except SweepError as exc:
        raise SweepError(f"--param {text}: {exc}") from None
    seen = []
    for v in values:
        if any(canonical(v) == canonical(s) for s in seen):
            raise SweepError(f"--param {text}: value {show_value(v)} is given twice")
        seen.append(v)
    return Param(path, values)


def show_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, dict)):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def set_path(data: dict, path: str, value: Any) -> None:
    """Set `path` (dotted; numbers index lists) in the raw scenario dict, creating missing tables."""
    segments = path.split(".")
    node: Any = data
    for depth, seg in enumerate(segments):
        here = ".".join(segments[:depth + 1])
        last = depth == len(segments) - 1
        if isinstance(node, list):
            if not seg.isdigit():
                raise SweepError(f"{here}: {'.'.join(segments[:depth])} is a list, index it by number (0..{len(node) - 1})")
            idx = int(seg)
            if idx >= len(node):
                raise SweepError(f"{here}: index out of range ({'.'.join(segments[:depth])} has {len(node)} entries)")
            if last:
                node[idx] = copy.deepcopy(value)
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[seg] = copy.deepcopy(value)
            else:
                node = node.setdefault(seg, {})
        else:
            parent = ".".join(segments[:depth])
            raise SweepError(f"{here}: {parent} is a value ({node!r}), not a table")


# ------------------------------------------------------------------------------------ variants
def canonical(value: Any) -> Any:
    """JSON-ready, with integral floats as ints, so 60 and 60.0 hash alike."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return int(value) if value.is_integer() else value
    if isinstance(value, Mapping):
        return {str(k): canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    if hasattr(value, "isoformat"):  # TOML dates and times
        return value.isoformat()
    if hasattr(value, "item"):  # numpy scalars
        return canonical(value.item())
    raise SweepError(f"cannot hash a {type(value).__name__} value ({value!r})")


def variant_key(data: Mapping) -> str:
    """Stable key of one flight: sha256 of the canonical JSON of its full raw scenario (seed included)."""
    blob = json.dumps({"key_format": KEY_FORMAT, "scenario": canonical(data)}, sort_keys=True,
                      separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Variant:
    params: dict          # swept path -> value, in --param order
    seed: int
    data: dict            # the complete raw scenario dict of this run
    key: str

    @property
    def label(self) -> str:
        return " ".join(f"{p}={show_value(v)}" for p, v in self.params.items()) + f" seed={self.seed}"


@dataclass
class Sweep:
    """A validated grid: the base scenario, the swept parameters, the seeds, one Variant per run."""
    name: str
    base_data: dict
    params: list[Param]
    seeds: list[int]
    variants: list[Variant]
    base_dir: str | None = None
    scenario_file: str | None = None
    duration_s: float | None = None
    default_name: str = "scenario"   # the scenario's name when its file sets none (the file's stem)

    @classmethod
    def from_file(cls, path: str | Path, params: Sequence[str | Param] = (), seeds: int = 1, *,
                  duration_s: float | None = None, base_seed: int | None = None,
                  architecture: str | None = None) -> "Sweep":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise SweepError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise SweepError(f"{path}: not valid TOML ({exc})") from None
        sweep = cls.from_dict(data, params, seeds, duration_s=duration_s, base_seed=base_seed, name=path.stem,
                              base_dir=str(path.resolve().parent), architecture=architecture)
        sweep.scenario_file = str(path)
        return sweep

    @classmethod
    def from_dict(cls, data: Mapping, params: Sequence[str | Param] = (), seeds: int = 1, *,
                  duration_s: float | None = None, base_seed: int | None = None, name: str = "scenario",
                  base_dir: str | None = None, architecture: str | None = None) -> "Sweep":
        params = [p if isinstance(p, Param) else parse_param(p) for p in params]
        base = copy.deepcopy(dict(data))
        paths = [p.path for p in params]
        for p in params:
            if paths.count(p.path) > 1:
                raise SweepError(f"--param {p.path}: swept twice (give all its values in one --param)")
            if p.path == "seed":
                raise SweepError("--param seed: sweep seeds with --seeds K (seed .. seed+K-1) and --seed S")
            if not p.values:
                raise SweepError(f"--param {p.path}: no values")
        if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
            raise SweepError(f"--seeds: expected a whole number >= 1, got {seeds!r}")
        if duration_s is not None:
            if "duration_s" in paths:
                raise SweepError("--duration: duration_s is also swept with --param; give one or the other")
            if isinstance(duration_s, bool) or not isinstance(duration_s, (int, float)) or not duration_s > 0:
                raise SweepError(f"--duration: must be > 0, got {duration_s!r}")
            base["duration_s"] = duration_s
        if base_seed is not None:
            base["seed"] = base_seed
        if architecture is not None:
            if "architecture.mode" in paths:
                raise SweepError("--architecture: architecture.mode is also swept with --param; give one or the other")
            base["architecture"] = {**dict(base.get("architecture", {})), "mode": architecture}
        resolved_name = _validate(base, name, base_dir, f"scenario {name}").name
        start = base.get("seed", 1)
        if isinstance(start, bool) or not isinstance(start, int):
            raise SweepError(f"seed: expected an integer, got {start!r}")
        seed_list = [start + k for k in range(seeds)]
        # each value alone on the base, so that an error names exactly one --param
        for p in params:
            for value in p.values:
                one = copy.deepcopy(base)
                where = f"--param {p.path}={show_value(value)}"
                try:
                    set_path(one, p.path, value)
                except SweepError as exc:
                    raise SweepError(f"{where}: {exc}") from None
                _validate(one, name, base_dir, where)
        variants, keys = [], set()
        for combo in itertools.product(*(p.values for p in params)):
            point = copy.deepcopy(base)
            for p, value in zip(params, combo):
                set_path(point, p.path, value)
            if len(params) > 1:
                _validate(point, name, base_dir, "--param " + " ".join(f"{p.path}={show_value(v)}"
                                                                        for p, v in zip(params, combo)))
            for seed in seed_list:
                run = copy.deepcopy(point)
                run["seed"] = seed
                key = variant_key(run)
                if key in keys:
                    raise SweepError("two grid points give the same scenario (a value equal to another "
                                     f"after normalising, e.g. 1 and 1.0): {dict(zip(paths, combo))}")
                keys.add(key)
                variants.append(Variant(dict(zip(paths, combo)), seed, run, key))
        return cls(name=resolved_name, base_data=base, params=params, seeds=seed_list, variants=variants,
                   base_dir=base_dir, duration_s=duration_s, default_name=name)

    @property
    def param_paths(self) -> list[str]:
        return [p.path for p in self.params]

    @property
    def grid_points(self) -> int:
        return math.prod(len(p.values) for p in self.params)

    def default_out(self, base: str | Path = "runs") -> Path:
        digest = hashlib.sha256(",".join(v.key for v in self.variants).encode()).hexdigest()[:8]
        return Path(base) / f"sweep-{self.name}-{digest}"

    def describe(self) -> str:
        shape = " x ".join(str(len(p.values)) for p in self.params) or "1"
        what = f"{len(self.params)} parameter{'s' if len(self.params) != 1 else ''} ({shape} = {self.grid_points} " \
               f"grid point{'s' if self.grid_points != 1 else ''})"
        return (f"{what} x {len(self.seeds)} seed{'s' if len(self.seeds) != 1 else ''} = {len(self.variants)} "
                f"run{'s' if len(self.variants) != 1 else ''}")

    def manifest(self) -> dict:
        return {"format": RECORD_FORMAT, "scenario": self.name, "scenario_file": self.scenario_file,
                "params": [{"path": p.path, "values": list(p.values)} for p in self.params],
                "seeds": self.seeds, "duration_s": self.duration_s, "n_runs": len(self.variants),
                "keys": [v.key for v in self.variants], "base_scenario": canonical(self.base_data)}


def _validate(data: dict, name: str, base_dir: str | None, where: str):
    try:
        return from_dict(data, default_name=name, base_dir=base_dir)
    except ScenarioError as exc:
        raise SweepError(f"{where}: {exc}") from None
    except (ValueError, TypeError) as exc:
        raise SweepError(f"{where}: {exc}") from None


