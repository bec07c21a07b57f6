"""The scenarios that ship with mavformation: this directory is the package `scenarios`, its .toml
files package data (pyproject.toml), so a checkout, an editable install and a wheel read the same
files. In a checkout users type `scenarios/paper_6_triangle.toml`; anywhere, the name alone
(`paper_6_triangle`, `faults/outage_6s`: the path below this directory without .toml) finds the
shipped file (gcs.scenario.locate).
"""
from __future__ import annotations

from pathlib import Path

DIR = Path(__file__).resolve().parent
DEFAULT = "paper_4_circle"
"""What `formation run`, `formation batch` and `gcs` fly without a scenario argument."""


def names() -> list[str]:
    """Every shipped scenario's name, sorted."""
    return sorted(p.relative_to(DIR).with_suffix("").as_posix() for p in DIR.rglob("*.toml"))


def path(name: str) -> Path | None:
    """The shipped file called `name` (.toml optional); None when nothing ships under that name."""
    stem = name.removesuffix(".toml")
    return DIR / f"{stem}.toml" if stem in names() else None
