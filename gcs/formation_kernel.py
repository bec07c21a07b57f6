"""The formation law's compiled kernels (numba), for `gcs.formation`: eq. 3 by all pairs (`eq3`), eq. 4
over given pairs (`eq4`), and one whole cycle for a small fleet (`fused_cycle`: eq. 3, eq. 4 and the
per-vehicle metrics in one call).

For a few vehicles numpy costs its call overhead on tiny arrays many times over (about 150 numpy
calls per cycle); these kernels do the arithmetic in one loop nest, in a fixed order, so that they
give the bits of the plain reference (gcs/formation_reference.py) and of gcs.graph_metrics:

  neighbour distance  sqrt(dx * dx + dy * dy), dx = x_i - x_j      (formation._pair_distance, k-d tree path)
  eq. 4 sums          per vehicle, neighbours in increasing index, from 0.0
                      contribution (x_j + d_i) - d_j; leader ((Σ + r) + d_i) / (|N_i| + 1)
  feed-forward        Σ ((v_j + ḋ_i) - ḋ_j); leader (Σ + (ṙ + ḋ_i)) / (|N_i| + 1)
  errors              hypot((x_i - r) - d_i) (numba calls the C library's hypot, as numpy does)
  RMS                 numpy's pairwise summation of the squares (`block_sum`), then / count
  min separation      hypot over the pairs i < j in row-major order, first strict minimum (np.argmin)

tests/gcs/test_formation.py holds them to the reference and to graph_metrics bit for bit on random fleets.

The kernels are compiled with explicit signatures when this module is imported (or loaded from
numba's on-disk cache, `__pycache__` beside this file), so no compilation lands in a flight's cycle.
"""
from __future__ import annotations

import math

import numba
import numpy as np
from numba import types

FUSED_MAX_N = 64
"""Largest fleet the compiled all-pairs path serves (formation_step's fused cycle, neighbor_sets' eq3);
above it the k-d tree path runs. Measured (tools/bench/formation.py fleets, d = 4 m, default law,
CPU µs per call on the shared 2-core machine), compiled / k-d tree:
    N        16        64        128       200       256       320
    cycle    25 / 260  53 / 373  144 / 436 350 / 587 557 / 596 822 / 773
    eq. 3    19 / 97   29 / 114  59 / 145  107 / 183 168 / 212 238 / 254
so the k-d tree only pays from about 260 vehicles (cycle) or 320 (eq. 3 alone). The limit stays at 64,
where graph_metrics.min_separation switches to cKDTree (whose distances can differ from hypot in the
last bit) and well inside block_sum's 128 terms: raising it to 128 would make 65-128-vehicle cycles
about 3x faster but change their minimum separation in the last bits."""

MODE_SENSING, MODE_HYSTERESIS, MODE_FIXED = 0, 1, 2

_PAIRWISE_BLOCK = 128
"""numpy's PW_BLOCKSIZE: up to this many terms its pairwise sum is one 8-way unrolled loop (a recursive
split above it, which FUSED_MAX_N never needs)."""


def _jit(signature):
    def wrap(fn):
        # numba looks for a cache location when the decorator is applied, not when it is made.
        try:
            return numba.njit(signature, cache=True, error_model="numpy")(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available": compile uncached
            return numba.njit(signature, error_model="numpy")(fn)
    return wrap


@_jit(types.float64(types.float64[:], types.intp))
def block_sum(a, n):
    """Sum of a[:n], n <= _PAIRWISE_BLOCK, in numpy's order for such a block (np.sum of a contiguous
    float64 array: a plain loop below 8 terms, else 8 interleaved partial sums combined pairwise)."""
    if n < 8:
        res = 0.0
        for k in range(n):
            res += a[k]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    k = 8
    while k < n - (n % 8):
        r0 += a[k]
        r1 += a[k + 1]
        r2 += a[k + 2]
        r3 += a[k + 3]
        r4 += a[k + 4]
        r5 += a[k + 5]
        r6 += a[k + 6]
        r7 += a[k + 7]
        k += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while k < n:
        res += a[k]
        k += 1
    return res


# Inputs are typed read-only (any layout): writable arrays convert to that, read-only ones (shared
# masks, frozen biases) would match no mutable signature.
def _ro(dtype, ndim):
    return types.Array(dtype, ndim, "A", readonly=True)


_F1, _F2, _B1, _I1 = _ro(types.float64, 1), _ro(types.float64, 2), _ro(types.boolean, 1), _ro(types.intp, 1)

_SIGNATURE = types.Tuple((
    types.intp[:], types.intp[:], types.boolean, types.boolean[:], types.intp[:], types.float64[:, :],
    types.float64[:, :], types.boolean[:], types.float64[:],
    types.float64, types.float64, types.float64, types.intp, types.intp, types.boolean,
))(
    _F2, _F2, _F2, _B1, _F1, _F1,         # p, v, biases, leaders, r, r_dot
    _F1, types.boolean, _B1,               # ages, use_ages, valid
    _I1, _I1, types.boolean,               # previous dst, src, has_previous
    _F2, types.boolean,                    # bias rates, use_rates
    types.intp, types.float64, types.float64, types.float64,  # mode, d, margin, stale_after_s
    types.boolean, types.boolean, types.boolean,               # extrapolate, feedforward, metrics
)


_EQ4_SIGNATURE = types.Tuple((types.intp[:], types.float64[:, :], types.float64[:, :], types.boolean[:]))(
    _F2, _F2, _F2, _B1, _F1, _F1,         # p, v, biases, leaders, r, r_dot
    _F1, types.boolean, _I1, _I1,          # ages, use_ages, dst, src
    _F2, types.boolean,                    # bias rates, use_rates
    types.float64, types.boolean, types.boolean,  # stale_after_s, extrapolate, feedforward
)


@_jit(_EQ4_SIGNATURE)
def eq4(p, v, biases, leaders, r, r_dot, ages, use_ages, dst, src, rates, use_rates, stale_after_s, extrapolate,
        feedforward):
    """gcs.formation.generate over the directed pairs (dst[k] <- src[k]): (count, p_target, v_target,
    has_target). Sums run over the pairs in their order, per vehicle, from 0.0, as gcs/formation_reference.eq4 does."""
    n = p.shape[0]
    count = np.zeros(n, np.intp)
    sums = np.zeros((n, 4))  # Σx, Σy, Σvx, Σvy
    for k in range(dst.shape[0]):
        i = dst[k]
        j = src[k]
        if use_ages and not ages[j] <= stale_after_s:  # NaN: stale
            continue
        xj = p[j, 0]
        yj = p[j, 1]
        if use_ages and extrapolate:
            xj = xj + v[j, 0] * ages[j]
            yj = yj + v[j, 1] * ages[j]
        sums[i, 0] += (xj + biases[i, 0]) - biases[j, 0]
        sums[i, 1] += (yj + biases[i, 1]) - biases[j, 1]
        if feedforward:
            if use_rates:
                sums[i, 2] += (v[j, 0] + rates[i, 0]) - rates[j, 0]
                sums[i, 3] += (v[j, 1] + rates[i, 1]) - rates[j, 1]
            else:
                sums[i, 2] += v[j, 0]
                sums[i, 3] += v[j, 1]
        count[i] += 1
    p_target = np.empty((n, 2))
    v_target = np.zeros((n, 2))
    has_target = np.empty(n, np.bool_)
    for i in range(n):
        c = count[i]
        lead = leaders[i]
        has_target[i] = lead or c > 0
        if lead:
            p_target[i, 0] = ((sums[i, 0] + r[0]) + biases[i, 0]) / (c + 1)
            p_target[i, 1] = ((sums[i, 1] + r[1]) + biases[i, 1]) / (c + 1)
        elif c > 0:
            p_target[i, 0] = sums[i, 0] / c
            p_target[i, 1] = sums[i, 1] / c
        else:
            p_target[i, 0] = p[i, 0]
            p_target[i, 1] = p[i, 1]
        if feedforward and has_target[i]:
            if lead:
                own_x = r_dot[0] + rates[i, 0] if use_rates else r_dot[0]
                own_y = r_dot[1] + rates[i, 1] if use_rates else r_dot[1]
                v_target[i, 0] = (sums[i, 2] + own_x) / (c + 1)
                v_target[i, 1] = (sums[i, 3] + own_y) / (c + 1)
            else:
                v_target[i, 0] = sums[i, 2] / c
                v_target[i, 1] = sums[i, 3] / c
    return count, p_target, v_target, has_target


_EQ3_SIGNATURE = types.Tuple((types.intp[:], types.intp[:]))(
    _F2, _B1, _I1, _I1, types.boolean,     # points, usable, previous dst, src, hysteresis
    types.float64, types.float64,          # d, margin
)


@_jit(_EQ3_SIGNATURE)
def eq3(pts, usable, prev_dst, prev_src, hysteresis, d, margin):
    """Neighbour sets as directed pairs (dst, src), sorted by (dst, src): i and j (both usable, both
    with finite points) are linked when their distance is <= d, or, with `hysteresis`, <= d + margin
    if they were linked in the previous pairs (either direction). All pairs: O(N^2), for small fleets."""
    n = pts.shape[0]
    linkable = np.empty(n, np.bool_)
    n_linkable = 0
    for i in range(n):
        linkable[i] = usable[i] and math.isfinite(pts[i, 0]) and math.isfinite(pts[i, 1])
        if linkable[i]:
            n_linkable += 1
    before = np.zeros((n, n), np.bool_)
    for k in range(prev_dst.shape[0]):
        before[prev_dst[k], prev_src[k]] = True
    radius = d + margin if hysteresis else d
    linked = np.zeros((n, n), np.bool_)
    n_pairs = 0
    if n_linkable >= 2:
        for i in range(n):
            if not linkable[i]:
                continue
            for j in range(i + 1, n):
                if not linkable[j]:
                    continue
                dx = pts[i, 0] - pts[j, 0]
                dy = pts[i, 1] - pts[j, 1]
                dist = np.sqrt(dx * dx + dy * dy)
                keep = dist <= d
                if not keep and hysteresis:
                    keep = dist <= radius and (before[i, j] or before[j, i])
                if keep:
                    linked[i, j] = True
                    linked[j, i] = True
                    n_pairs += 2
    dst = np.empty(n_pairs, np.intp)
    src = np.empty(n_pairs, np.intp)
    k = 0
    for i in range(n):
        for j in range(n):
            if linked[i, j]:
                dst[k] = i
                src[k] = j
                k += 1
    return dst, src


@_jit(_SIGNATURE)
def fused_cycle(p, v, biases, leaders, r, r_dot, ages, use_ages, valid, prev_dst, prev_src, has_prev,
                rates, use_rates, mode, d, margin, stale_after_s, extrapolate, feedforward, metrics):
    """Returns (dst, src, same_as_previous, usable, count, p_target, v_target, has_target, errors,
    rms, max_error, min_separation, pair_i, pair_j, negative_age). `valid` must be all True when
    not given; `metrics` False leaves the metric outputs at NaN/inf/-1."""
    n = p.shape[0]
    nan = math.nan
    negative_age = False
    usable = np.empty(n, np.bool_)
    for i in range(n):
        ok = math.isfinite(p[i, 0]) and math.isfinite(p[i, 1]) and valid[i]
        if use_ages:
            if ages[i] < 0.0:
                negative_age = True
            ok = ok and ages[i] <= stale_after_s  # NaN: not fresh
        usable[i] = ok

    # ---- eq. 3
    hysteresis = mode == MODE_HYSTERESIS and has_prev
    dst, src = eq3(biases if mode == MODE_FIXED else p, usable, prev_dst, prev_src, hysteresis, d, margin)
    n_pairs = dst.shape[0]
    same = has_prev and prev_dst.shape[0] == n_pairs
    if same:
        for k in range(n_pairs):
            if prev_dst[k] != dst[k] or prev_src[k] != src[k]:
                same = False
                break

    count, p_target, v_target, has_target = eq4(p, v, biases, leaders, r, r_dot, ages, use_ages, dst, src, rates,
                                                use_rates, stale_after_s, extrapolate, feedforward)

    # ---- metrics: formation errors, their RMS and maximum, minimum separation
    errors = np.full(n, nan)
    rms = nan
    max_error = nan
    best = math.inf
    pair_i = -1
    pair_j = -1
    if metrics:
        squares = np.empty(n)
        n_finite = 0
        for i in range(n):
            if usable[i]:
                e = np.hypot((p[i, 0] - r[0]) - biases[i, 0], (p[i, 1] - r[1]) - biases[i, 1])
                errors[i] = e
                if math.isfinite(e):
                    squares[n_finite] = e * e
                    if n_finite == 0 or e > max_error:
                        max_error = e
                    n_finite += 1
        if n_finite > 0:
            rms = np.sqrt(block_sum(squares, n_finite) / n_finite)
        first = -1
        n_usable = 0
        for i in range(n):
            if usable[i]:
                n_usable += 1
                if first < 0:
                    first = i
        if n_usable >= 2:
            pair_i = first  # np.argmin's answer when every distance is inf
            pair_j = first
            for i in range(n):
                if not usable[i]:
                    continue
                for j in range(i + 1, n):
                    if not usable[j]:
                        continue
                    dist = np.hypot(p[i, 0] - p[j, 0], p[i, 1] - p[j, 1])
                    if dist < best:
                        best = dist
                        pair_i = i
                        pair_j = j
    return (dst, src, same, usable, count, p_target, v_target, has_target, errors,
            rms, max_error, best, pair_i, pair_j, negative_age)


@_jit(types.intp(_ro(types.int32, 1), _B1, types.intp))
def leaderless_count(labels, leaders, n_components):
    """Components with no leader in them: the body of graph_metrics.leaderless_components (it runs every
    cycle; compiled, it costs no numpy call overhead)."""
    anchored = np.zeros(n_components, np.bool_)
    for i in range(labels.shape[0]):
        if leaders[i]:
            anchored[labels[i]] = True
    free = n_components
    for c in range(n_components):
        if anchored[c]:
            free -= 1
    return free


@_jit(types.UniTuple(types.float64, 2)(types.float64, types.float64, types.float64, types.float64, types.float64,
                                       types.float64, types.float64, types.float64, types.float64, types.float64))
def _tracking_accel(x, y, vx, vy, px, py, fx, fy, kp, kv):
    """a = kv (v_ff + kp (p_sp - p) - v), before its limit."""
    return kv * (fx + kp * (px - x) - vx), kv * (fy + kp * (py - y) - vy)


@_jit(types.UniTuple(types.float64, 2)(types.float64, types.float64, types.float64))
def _limited(ax, ay, a_max):
    norm = math.hypot(ax, ay)
    if norm > a_max:
        return ax * a_max / norm, ay * a_max / norm
    return ax, ay


@_jit(types.UniTuple(types.float64[:, :], 2)(
    types.float64[:, :], types.float64[:, :], types.float64[:], types.float64, types.float64[:],
    types.float64[:], types.float64[:, :, :], types.float64[:, :, :], types.float64[:], types.float64[:],
    types.float64[:], types.float64, types.float64))
def fly_tracking_model(p, v, sample_s, until_s, uplink_s, sent_t, sent_p, sent_v, kp, kv, a_max, max_horizon_s,
                       step_s):
    """gcs.delay.fly_model's integration: each vehicle from sample_s[j] to until_s (capped at
    max_horizon_s) in equal steps of at most step_s, classic Runge-Kutta (4th order) of
    p' = v, v' = a = kv (v_sp + kp (p_sp - p) - v) with |a| <= a_max (gains per vehicle), under the
    newest setpoint sent to j at or before (step midpoint - uplink_s[j]), held over the step; without
    one (none that old) a = 0."""
    n, m = p.shape[0], sent_t.shape[0]
    out_p = p.copy()
    out_v = v.copy()
    for j in range(n):
        t0 = sample_s[j]
        if not math.isfinite(t0):
            continue
        h = min(max(until_s - t0, 0.0), max_horizon_s)
        steps = max(1, int(math.ceil(h / step_s)))
        dt = h / steps
        up = uplink_s[j] if math.isfinite(uplink_s[j]) else 0.0
        kpj, kvj, amax = kp[j], kv[j], a_max[j]
        x, y, vx, vy = p[j, 0], p[j, 1], v[j, 0], v[j, 1]
        for k in range(steps):
            tau = t0 + (k + 0.5) * dt - up
            best, best_t = -1, -math.inf
            for q in range(m):  # the newest sent to vehicle j by then (a cycle that skipped it does not count)
                tq = sent_t[q]
                if best_t < tq <= tau and math.isfinite(sent_p[q, j, 0]) and math.isfinite(sent_p[q, j, 1]):
                    best, best_t = q, tq
            if best < 0:
                x += vx * dt  # nothing acts on it: it coasts
                y += vy * dt
                continue
            px, py, fx, fy = sent_p[best, j, 0], sent_p[best, j, 1], sent_v[best, j, 0], sent_v[best, j, 1]
            a1x, a1y = _limited(*_tracking_accel(x, y, vx, vy, px, py, fx, fy, kpj, kvj), amax)
            h2 = 0.5 * dt
            x2, y2, vx2, vy2 = x + h2 * vx, y + h2 * vy, vx + h2 * a1x, vy + h2 * a1y
            a2x, a2y = _limited(*_tracking_accel(x2, y2, vx2, vy2, px, py, fx, fy, kpj, kvj), amax)
            x3, y3, vx3, vy3 = x + h2 * vx2, y + h2 * vy2, vx + h2 * a2x, vy + h2 * a2y
            a3x, a3y = _limited(*_tracking_accel(x3, y3, vx3, vy3, px, py, fx, fy, kpj, kvj), amax)
            x4, y4, vx4, vy4 = x + dt * vx3, y + dt * vy3, vx + dt * a3x, vy + dt * a3y
            a4x, a4y = _limited(*_tracking_accel(x4, y4, vx4, vy4, px, py, fx, fy, kpj, kvj), amax)
            x += dt / 6.0 * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4)
            y += dt / 6.0 * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4)
            vx += dt / 6.0 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x)
            vy += dt / 6.0 * (a1y + 2.0 * a2y + 2.0 * a3y + a4y)
        out_p[j, 0], out_p[j, 1], out_v[j, 0], out_v[j, 1] = x, y, vx, vy
    return out_p, out_v
