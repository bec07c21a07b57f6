"""The formation law (eq. 3 and eq. 4, DESIGN 5) written as plainly as possible: Python loops over
the vehicles, Python floats, no numpy. The yardstick gcs.formation is held to (tests) and the
baseline of tools/bench/formation.py; no product module imports it.

Same meaning of every argument as gcs.formation.formation_step (array-likes are read element by
element; `params` is anything with LawParams' fields), with neighbour sets as lists: N_i = lists[i],
increasing. Per cycle:

  usable_i   finite position, valid (if given), data not older than stale_after_s (if ages given;
             a NaN age is stale)
  eq. 3      j in N_i: i != j, both usable (and, in "fixed" mode, finite biases), and
             dist(i, j) <= d; in "hysteresis" mode also dist(i, j) <= d + margin if i and j were
             neighbours in the previous cycle (either list). dist = sqrt(dx * dx + dy * dy) on the
             positions ("fixed": on the biases).
  eq. 4      over the fresh neighbours j (age <= stale_after_s), in increasing j, from 0.0:
             Σx += (x_j + d_i) - d_j, with x_j + v_j * age_j when extrapolating;
             follower x̄_i = Σx / |N_i|, leader x̄_i = ((Σx + r) + d_i) / (|N_i| + 1);
             a follower without (fresh) neighbours has no target: x̄_i = x_i, v̄_i = 0.
  feed-fwd   Σv += (v_j + ḋ_i) - ḋ_j (v_j without bias rates); follower Σv / |N_i|,
             leader (Σv + (ṙ + ḋ_i)) / (|N_i| + 1); zero with feedforward "none".

The operations are written in the production kernels' order, so the results are equal to the bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ReferenceCycle:
    """What one cycle of the reference law gives, as plain lists."""

    neighbor_lists: list[list[int]]
    """N_i for each vehicle, increasing."""
    p_target_ne_m: list[tuple[float, float]]
    v_target_ne_m_s: list[tuple[float, float]]
    has_target: list[bool]
    n_neighbors: list[int]
    """|N_i| used by eq. 4 (fresh neighbours only)."""
    usable: list[bool]
    """Whose data the cycle used (formation_step's `valid`)."""


def _pairs(points, n: int) -> list[tuple[float, float]]:
    return [(float(points[i][0]), float(points[i][1])) for i in range(n)]


def _distance(a: tuple[float, float], b: tuple[float, float]) -> float:
    dx = a[0] - b[0]
    dy = a[1] - b[1]
    return math.sqrt(dx * dx + dy * dy)


def usable_vehicles(p_ne_m, params, valid=None, ages_s=None) -> list[bool]:
    """Whose data the cycle uses: a finite position, valid, and fresh."""
    out = []
    for i in range(len(p_ne_m)):
        ok = math.isfinite(float(p_ne_m[i][0])) and math.isfinite(float(p_ne_m[i][1]))
        if valid is not None:
            ok = ok and bool(valid[i])
        if ages_s is not None:
            age = float(ages_s[i])
            if age < 0:
                raise ValueError(f"ages_s must be >= 0, got {age} for vehicle {i}")
            ok = ok and age <= params.stale_after_s  # NaN compares False: stale
        out.append(ok)
    return out


def neighbor_lists(p_ne_m, biases, params, previous_lists=None, usable=None) -> list[list[int]]:
    """Eq. 3 and its variants: N_i for every vehicle. previous_lists: last cycle's N_i (hysteresis)."""
    n = len(p_ne_m)
    positions, offsets = _pairs(p_ne_m, n), _pairs(biases, n)
    usable = usable_vehicles(p_ne_m, params) if usable is None else list(usable)
    fixed = params.neighbor_mode == "fixed"
    points = offsets if fixed else positions
    d = float(params.sensing_range_m)
    hysteresis = params.neighbor_mode == "hysteresis" and previous_lists is not None
    radius = d + float(params.hysteresis_margin_m)
    was_linked = set()
    if previous_lists is not None:
        for i, members in enumerate(previous_lists):
            for j in members:
                was_linked.add((min(i, j), max(i, j)))

    def linkable(i: int) -> bool:
        return usable[i] and math.isfinite(points[i][0]) and math.isfinite(points[i][1])

    lists = []
    for i in range(n):
        members = []
        for j in range(n):
            if j == i or not linkable(i) or not linkable(j):
                continue
            dist = _distance(points[i], points[j])
            linked = dist <= d
            if not linked and hysteresis and (min(i, j), max(i, j)) in was_linked:
                linked = dist <= radius
            if linked:
                members.append(j)
        lists.append(members)
    return lists


def formation_step(p_ne_m, v_ne_m_s, biases, leaders, r_ne_m, r_dot_ne_m_s, params, *, previous_lists=None,
                   ages_s=None, valid=None, bias_rates_ne_m_s=None) -> ReferenceCycle:
    """Eq. 3 + eq. 4 for one cycle, as gcs.formation.formation_step (a stale vehicle leaves the graph)."""
    usable = usable_vehicles(p_ne_m, params, valid, ages_s)
    lists = neighbor_lists(p_ne_m, biases, params, previous_lists, usable)
    return eq4(p_ne_m, v_ne_m_s, biases, leaders, r_ne_m, r_dot_ne_m_s, lists, params, ages_s=ages_s,
               bias_rates_ne_m_s=bias_rates_ne_m_s, usable=usable)


def eq4(p_ne_m, v_ne_m_s, biases, leaders, r_ne_m, r_dot_ne_m_s, lists, params, *, ages_s=None,
        bias_rates_ne_m_s=None, usable=None) -> ReferenceCycle:
    """Eq. 4 (and the velocity feed-forward) over the given neighbour lists, as gcs.formation.generate."""
    n = len(p_ne_m)
    positions, offsets = _pairs(p_ne_m, n), _pairs(biases, n)
    feedforward = params.feedforward == "neighbors"
    velocities = _pairs(v_ne_m_s, n) if v_ne_m_s is not None else None
    rates = _pairs(bias_rates_ne_m_s, n) if bias_rates_ne_m_s is not None and feedforward else None
    r = (float(r_ne_m[0]), float(r_ne_m[1]))
    r_dot = (float(r_dot_ne_m_s[0]), float(r_dot_ne_m_s[1])) if feedforward else (0.0, 0.0)

    p_target, v_target, has_target, n_used = [], [], [], []
    for i in range(n):
        sx = sy = svx = svy = 0.0
        count = 0
        for j in lists[i]:
            xj, yj = positions[j]
            if ages_s is not None:
                age = float(ages_s[j])
                if not age <= params.stale_after_s:
                    continue  # stale (or NaN): left out
                if params.extrapolate:
                    xj = xj + velocities[j][0] * age
                    yj = yj + velocities[j][1] * age
            sx += (xj + offsets[i][0]) - offsets[j][0]
            sy += (yj + offsets[i][1]) - offsets[j][1]
            if feedforward:
                if rates is not None:
                    svx += (velocities[j][0] + rates[i][0]) - rates[j][0]
                    svy += (velocities[j][1] + rates[i][1]) - rates[j][1]
                else:
                    svx += velocities[j][0]
                    svy += velocities[j][1]
            count += 1
        vx = vy = 0.0
        if leaders[i]:
            tx = ((sx + r[0]) + offsets[i][0]) / (count + 1)
            ty = ((sy + r[1]) + offsets[i][1]) / (count + 1)
            if feedforward:
                own_x = r_dot[0] + rates[i][0] if rates is not None else r_dot[0]
                own_y = r_dot[1] + rates[i][1] if rates is not None else r_dot[1]
                vx, vy = (svx + own_x) / (count + 1), (svy + own_y) / (count + 1)
            ok = True
        elif count > 0:
            tx, ty = sx / count, sy / count
            if feedforward:
                vx, vy = svx / count, svy / count
            ok = True
        else:
            tx, ty = positions[i]
            ok = False
        p_target.append((tx, ty))
        v_target.append((vx, vy))
        has_target.append(ok)
        n_used.append(count)
    if usable is None:
        usable = usable_vehicles(p_ne_m, params)  # positions known
    return ReferenceCycle(neighbor_lists=[list(m) for m in lists], p_target_ne_m=p_target, v_target_ne_m_s=v_target,
                          has_target=has_target, n_neighbors=n_used, usable=usable)
