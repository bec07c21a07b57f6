"""Run directories: `runs/<scenario>-<UTC time>/` with the tlog, metrics, summary and plots.

Created and checked for writing before any flight, so a full disk or a read-only place is a clear
error up front, not a crash mid-flight."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path


class RunDirError(OSError):
    pass


def make_run_dir(out: str | Path | None, scenario_name: str, base: str | Path = "runs",
                 now_unix_s: float | None = None) -> Path:
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(now_unix_s if now_unix_s is not None else time.time()))
        out = Path(base) / f"{scenario_name}-{stamp}"
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        with open(probe, "wb") as f:
            f.write(b"\0" * 65536)  # a little space, so "disk full" shows now
            f.flush()
            os.fsync(f.fileno())
        probe.unlink()
    except OSError as exc:
        raise RunDirError(f"run directory {path}: cannot write there ({exc.strerror or exc})") from None
    return path


def write_resolved_scenario(run_dir: Path, resolved: dict) -> None:
    (run_dir / "scenario.json").write_text(json.dumps(resolved, indent=2) + "\n")
