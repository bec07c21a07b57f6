"""The companion keeps the law's input rows up to date as it hears the mesh (gcs/companion.py
inputs()): what it hands the law must be what its neighbours, as last heard, say."""
import math

import numpy as np

from gcs.scenario import ArchitectureSpec, load
from tools.batch import run_batch


def reference_inputs(companion, now):
    """inputs() as a plain loop over the neighbours heard."""
    s = companion.scenario
    p, v = np.full((s.n, 2), np.nan), np.zeros((s.n, 2))
    ages, valid = np.full(s.n, np.inf), np.zeros(s.n, bool)
    for k, sysid in enumerate(s.sysids):
        nb = companion.neighbours.get(sysid)
        if sysid != companion.sysid and nb is not None and nb.heard_s > -math.inf:
            p[k], v[k], ages[k], valid[k] = nb.p_ne_m, nb.v_ne_m_s, now - nb.heard_s, nb.flying
    track = companion.own_track()
    k = s.sysids.index(companion.sysid)
    if track is not None and track.offset_ned_m is not None:
        p[k], v[k] = track.p_common_ned_m[:2], track.v_ned_m_s[:2]
        ages[k], valid[k] = now - track.last_position_s, True
    return p, v, ages, valid


def test_inputs_are_the_neighbours_as_last_heard():
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(
        architecture=ArchitectureSpec("distributed"), duration_s=6.0)
    checked = {"rows": 0, "valid": 0, "flying": 0}

    def observe(result):
        now = result.station.scheduler.time()
        for companion in result.onboard.companions:
            if companion.scenario is None:
                continue
            got = companion.inputs(now)
            want = reference_inputs(companion, now)
            for g, w in zip(got, want):
                np.testing.assert_array_equal(g, w)
            checked["rows"] += 1
            checked["valid"] += int(got[3].sum())
            checked["flying"] += int(companion.flying())

    run_batch(scenario, write=False, history=False, observe=observe)
    assert checked["rows"] >= 4 * 10
    assert checked["flying"] >= 4 * 4  # checked while the companions flew, neighbours valid
    assert checked["valid"] > checked["rows"]
