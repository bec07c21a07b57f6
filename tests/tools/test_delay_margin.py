import math

import pytest

from gcs.scenario import load
from tools.studies.delay_margin import delay_margin


def test_delay_margin_of_the_paper_ring():
    # The 4-UAV formation's neighbour graph is a ring: D^-1 L has eigenvalues 0, 1, 1, 2; L has 0, 2, 2, 4.
    m = delay_margin(load("scenarios/paper_4_circle.toml"))
    assert m["n_edges"] == 4 and m["gain_k_per_s"] == 1.8
    assert m["lambda_max_normalized"] == pytest.approx(2.0)
    assert m["lambda_max_combinatorial"] == pytest.approx(4.0)
    assert m["tau_star_s"] == pytest.approx(math.pi / (2 * 1.8 * 2.0))


def test_delay_margin_follows_the_gain():
    s = load("scenarios/paper_4_circle.toml")
    slow = delay_margin(s.with_overrides(vehicle_params={"MPC_XY_P": 0.9}))
    assert slow["tau_star_s"] == pytest.approx(2 * delay_margin(s)["tau_star_s"], rel=1e-5)  # figures are rounded
