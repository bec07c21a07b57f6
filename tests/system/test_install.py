"""The product as a user installs it: a wheel of the project, imported from outside any checkout,
flies the shipped default scenario with no scenario argument and knows its shipped scenarios by name."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.install
ROOT = Path(__file__).resolve().parents[2]
# What a build must not see or write into: the source is copied without these (pip wheel of the
# checkout itself would leave build/ and *.egg-info behind in it).
NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", "runs", "build", "*.egg-info", "__pycache__", ".pytest_cache",
                                    ".hypothesis", "fuzz-crashes")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site directory holding the installed wheel, environment that imports from it only)."""
    tmp = tmp_path_factory.mktemp("install")
    shutil.copytree(ROOT, tmp / "src", ignore=NOT_SOURCE)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp / "wheel"), str(tmp / "src")],
                   check=True, capture_output=True, timeout=300)
    wheel, = (tmp / "wheel").glob("mavformation-*.whl")
    site = tmp / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    shutil.rmtree(tmp / "src")  # nothing may come from the copied source either
    env = {**os.environ, "PYTHONPATH": str(site)}
    return site, env, tmp / "work"


def formation(installed, *args: str) -> subprocess.CompletedProcess:
    site, env, work = installed
    work.mkdir(exist_ok=True)
    return subprocess.run([str(site / "bin" / "formation"), *args], cwd=work, env=env, capture_output=True, text=True,
                          timeout=300)


def test_the_installed_package_imports_from_its_site_not_the_checkout(installed):
    site, env, work = installed
    work.mkdir(exist_ok=True)
    out = subprocess.run([sys.executable, "-c", "import gcs, scenarios, tools; print(gcs.__file__); "
                          "print(scenarios.__file__); print(tools.__file__)"],
                         cwd=work, env=env, capture_output=True, text=True, timeout=60, check=True)
    files = [Path(line) for line in out.stdout.split()]
    assert len(files) == 3 and all(f.is_relative_to(site) and not f.is_relative_to(ROOT) for f in files), files


def test_batch_without_a_scenario_flies_the_shipped_default(installed):
    _, _, work = installed
    out = formation(installed, "batch", "--duration", "5", "--no-plots", "--out", str(work / "run"))
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads((work / "run" / "summary.json").read_text())
    assert summary["ended"] == "completed" and summary["scenario"] == "paper_4_circle", summary.get("ended")
    resolved = json.loads((work / "run" / "scenario.json").read_text())
    assert resolved["duration_s"] == 5.0


def test_an_unknown_name_lists_every_shipped_scenario(installed):
    out = formation(installed, "batch", "paper_9_hexagon")
    shipped = sorted(p.relative_to(ROOT / "scenarios").with_suffix("").as_posix()
                     for p in (ROOT / "scenarios").rglob("*.toml"))
    assert out.returncode == 2 and f"(shipped: {', '.join(shipped)})" in out.stderr, out.stderr
