"""Regenerate the README's results: every paper scenario (and the literal law on the 4-UAV and
6-UAV cases) as a batch run, their figures copied to docs/figures/, their numbers to
docs/results.json.

    python -m tools.studies.make_figures      (about a minute)
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from gcs.formation import LawParams
from gcs.scenario import load
from tools.batch import run_batch
from tools.plots import plot_run

ROOT = Path(__file__).resolve().parents[2]
FIGURES = {  # run -> figures to publish
    "paper_4_circle": ["fig6_generated_xy", "fig7_paths_2d", "fig8_paths_3d", "fig11_roll_pitch", "formation_error"],
    "paper_4_wide": ["fig7_paths_2d"],
    "paper_4_bias_change": ["fig12_bias_change"],
    "paper_6_triangle": ["fig13_formation_2d", "formation_error"],
    "paper_4_circle_literal": ["fig7_paths_2d", "formation_error", "neighbor_graph"],
}
KEYS = ("formation_rms_error_m", "convergence_time_s", "min_separation_m", "edge_breaks", "max_components",
        "realtime_factor", "wall_time_s")


def main() -> int:
    out_dir = ROOT / "docs" / "figures"
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {}
    for run in FIGURES:
        name = run.removesuffix("_literal")
        scenario = load(ROOT / "scenarios" / f"{name}.toml")
        if run.endswith("_literal"):
            scenario = scenario.with_overrides(law=LawParams.paper(scenario.law.sensing_range_m), name=run)
        run_dir = ROOT / "runs" / "readme" / run
        if run_dir.exists():
            shutil.rmtree(run_dir)
        summary = run_batch(scenario, run_dir).summary
        plot_run(run_dir)
        for fig in FIGURES[run]:
            shutil.copy(run_dir / "plots" / f"{fig}.png", out_dir / f"{run}_{fig}.png")
        results[run] = {k: summary[k] for k in KEYS}
        results[run]["max_tilt_deg"] = max(v["max_tilt_deg"] for v in summary["vehicles"])
        results[run]["law"] = summary["law"]["preset"]
        print(run, json.dumps(results[run]), flush=True)
    (ROOT / "docs" / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
