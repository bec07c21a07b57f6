"""The theoretical delay margin of a scenario's formation (Olfati-Saber & Murray 2004).

For consensus x_i' = k Σ_j a_ij (x_j - x_i) with every state delayed by τ, the system is stable
for τ < τ* = π / (2 k λ_max(L)). Our loop: each vehicle's position controller moves it towards its
generated target at rate k = MPC_XY_P (1/s), and eq. 4 averages over the neighbours, so the
weights are 1/|N_i| and the matrix is the random-walk Laplacian D^-1 L (spectrum of the normalised
one, in [0, 2]). The graph is the desired geometry's (edges where ||d_i0 - d_j0|| <= d). Both the
normalised and the combinatorial figures are reported.

    python -m tools.studies.delay_margin scenarios/paper_4_circle.toml
"""
from __future__ import annotations

import argparse
import json
import sys

from gcs import graph_metrics
from gcs.formation import LawParams, neighbor_sets
from gcs.scenario import load
from vehicle_sim.params import ControlGains


def delay_margin(scenario) -> dict:
    fixed = LawParams(sensing_range_m=scenario.law.sensing_range_m, neighbor_mode="fixed")
    graph = neighbor_sets(scenario.biases, scenario.biases, fixed)
    names = ControlGains.px4_names()
    k = float(scenario.vehicle_params.get("MPC_XY_P", getattr(ControlGains(), names["MPC_XY_P"])))
    lam_norm = graph_metrics.laplacian_lambda_max(graph, kind="normalized")
    lam_comb = graph_metrics.laplacian_lambda_max(graph, kind="combinatorial")
    return {"scenario": scenario.name, "gain_k_per_s": k, "n_edges": graph.n_edges,
            "lambda_max_normalized": round(lam_norm, 6), "lambda_max_combinatorial": round(lam_comb, 6),
            "tau_star_s": round(graph_metrics.delay_margin_s(lam_norm, k), 6),
            "tau_star_combinatorial_s": round(graph_metrics.delay_margin_s(lam_comb, k), 6)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="+")
    args = ap.parse_args(argv)
    for path in args.scenario:
        print(json.dumps(delay_margin(load(path))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
