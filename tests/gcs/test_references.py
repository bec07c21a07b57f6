"""Reference trajectories (gcs.references) and bias schedules (gcs.biases): values, exact derivatives
against finite differences, holds, CSV parsing and its errors, config errors, smooth bias changes."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.biases import BiasSchedule
from gcs.references import Circle, CsvPath, FigureEight, Line, Waypoints, from_config


def central_difference(ref, t: np.ndarray, h: float = 1e-5) -> np.ndarray:
    return (ref.at(t + h)[0] - ref.at(t - h)[0]) / (2 * h)


# --------------------------------------------------------------------------- circle, line, figure eight


class TestCircle:
    def test_paper_reference(self):
        ref = Circle()
        t = np.array([0.0, 5 * math.pi, 10 * math.pi, 7.0])
        r, r_dot = ref.at(t)
        np.testing.assert_allclose(r[:3], [[0.0, 3.0], [3.0, 0.0], [0.0, -3.0]], atol=1e-12)
        np.testing.assert_allclose(r[3], [3 * math.sin(0.7), 3 * math.cos(0.7)], rtol=1e-15)
        np.testing.assert_allclose(r_dot[3], [0.3 * math.cos(0.7), -0.3 * math.sin(0.7)], rtol=1e-15)
        np.testing.assert_allclose(np.hypot(*r_dot.T), 0.3)  # R ω

    def test_scalar_and_array_agree(self):
        ref = Circle(radius_m=5.0, rate_rad_s=-0.2, center_ne_m=(1.0, -2.0), phase_rad=0.3)
        t = np.linspace(-10, 40, 7)
        r, r_dot = ref.at(t)
        assert r.shape == r_dot.shape == (7, 2)
        for k, tk in enumerate(t):
            rk, vk = ref.at(float(tk))
            assert rk.shape == (2,)
            np.testing.assert_array_equal(rk, r[k])
            np.testing.assert_array_equal(vk, r_dot[k])
        np.testing.assert_allclose(r[:, 0], 5 * np.sin(-0.2 * t + 0.3) + 1.0)
        np.testing.assert_allclose(r[:, 1], 5 * np.cos(-0.2 * t + 0.3) - 2.0)

    @settings(max_examples=50, deadline=None)
    @given(st.floats(0.1, 20), st.floats(-1, 1), st.floats(-math.pi, math.pi), st.floats(0, 200))
    def test_derivative(self, radius, rate, phase, t):
        ref = Circle(radius_m=radius, rate_rad_s=rate, phase_rad=phase)
        np.testing.assert_allclose(ref.at(t)[1], central_difference(ref, np.array(t)), atol=1e-6)


def test_line():
    ref = Line(start_ne_m=(1.0, 2.0), velocity_ne_m_s=(0.5, -1.0))
    r, r_dot = ref.at(np.array([0.0, 4.0]))
    np.testing.assert_allclose(r, [[1.0, 2.0], [3.0, -2.0]])
    np.testing.assert_allclose(r_dot, [[0.5, -1.0], [0.5, -1.0]])
    np.testing.assert_allclose(ref.at(4.0)[0], [3.0, -2.0])


class TestFigureEight:
    ref = FigureEight(size_m=20.0, period_s=40.0, center_ne_m=(5.0, 1.0))

    def test_shape(self):
        t = np.linspace(0, 40, 4001)
        r, _ = self.ref.at(t)
        np.testing.assert_allclose(r[0], [5.0, 1.0], atol=1e-12)          # through the centre ...
        np.testing.assert_allclose(r[2000], [5.0, 1.0], atol=1e-12)       # ... twice per period
        assert np.abs(r[:, 0] - 5.0).max() == pytest.approx(10.0, rel=1e-6)  # size_m along x
        assert np.abs(r[:, 1] - 1.0).max() == pytest.approx(5.0, rel=1e-6)   # size_m / 2 along y
        np.testing.assert_allclose(self.ref.at(t + 40.0)[0], r, atol=1e-9)  # periodic
        # Gerono: (x/a)^4 = (x/a)^2 - (y/a)^2 with a = size/2
        x, y = (r[:, 0] - 5.0) / 10.0, (r[:, 1] - 1.0) / 10.0
        np.testing.assert_allclose(x ** 4, x ** 2 - y ** 2, atol=1e-12)

    def test_derivative(self):
        t = np.linspace(-3, 83, 37)
        np.testing.assert_allclose(self.ref.at(t)[1], central_difference(self.ref, t), atol=1e-6)


# --------------------------------------------------------------------------- waypoints


@pytest.mark.parametrize("ref", [
    Circle(radius_m=5.0, rate_rad_s=-0.2, center_ne_m=(1.0, -2.0), phase_rad=0.3),
    Line(start_ne_m=(1.5, -3.0), velocity_ne_m_s=(0.3, -0.7)),
    FigureEight(size_m=12.0, period_s=45.0, center_ne_m=(-1.0, 2.5)),
], ids=["circle", "line", "figure_eight"])
def test_a_plain_time_gives_the_bits_of_the_array_path(ref):
    # The ground station asks with a float every cycle (a shortcut without (1, 2) arrays).
    t = np.random.default_rng(3).uniform(-50.0, 500.0, 200)
    r_all, r_dot_all = ref.at(t)
    for k, tk in enumerate(t.tolist()):
        for plain in (tk, np.float64(tk), int(tk)):
            r, r_dot = ref.at(plain)
            expected_r, expected_v = ref.at(np.array([float(plain)]))
            assert r.shape == r_dot.shape == (2,)
            assert r.tobytes() == expected_r[0].tobytes() and r_dot.tobytes() == expected_v[0].tobytes()
        assert ref.at(tk)[0].tobytes() == r_all[k].tobytes()


class TestWaypoints:
    points = ((0.0, 0.0), (3.0, 4.0), (3.0, 4.0), (3.0, 10.0))  # 5 m, a repeated point, 6 m

    def test_constant_speed_and_end_hold(self):
        ref = Waypoints(self.points, speed_m_s=2.0)
        assert ref.duration_s == pytest.approx(5.5)
        r, r_dot = ref.at(np.array([0.0, 1.25, 2.5, 4.0, 5.5, 6.0, 100.0]))
        np.testing.assert_allclose(r, [[0, 0], [1.5, 2.0], [3, 4], [3, 7], [3, 10], [3, 10], [3, 10]], atol=1e-12)
        np.testing.assert_allclose(r_dot[:4], [[1.2, 1.6], [1.2, 1.6], [0, 2], [0, 2]], atol=1e-12)
        np.testing.assert_array_equal(r_dot[4:], 0.0)  # holds at the end
        t = np.linspace(0.01, 5.49, 300)
        t = t[np.abs(t - 2.5) > 1e-3]
        np.testing.assert_allclose(np.hypot(*ref.at(t)[1].T), 2.0)
        np.testing.assert_allclose(ref.at(t)[1], central_difference(ref, t), atol=1e-6)

    def test_before_start_holds_at_the_first_point(self):
        r, r_dot = Waypoints(self.points, speed_m_s=2.0).at(-3.0)
        np.testing.assert_array_equal(r, [0.0, 0.0])
        np.testing.assert_array_equal(r_dot, [0.0, 0.0])

    def test_loop(self):
        ref = Waypoints(((0.0, 0.0), (4.0, 0.0), (4.0, 3.0)), speed_m_s=1.0, loop=True)
        assert ref.duration_s == pytest.approx(12.0)  # 4 + 3 + 5 back home
        t = np.linspace(0, 12, 25)
        np.testing.assert_allclose(ref.at(t + 36.0)[0], ref.at(t)[0], atol=1e-9)
        np.testing.assert_allclose(ref.at(9.5)[0], [2.0, 1.5], atol=1e-12)   # halfway back
        np.testing.assert_allclose(ref.at(9.5)[1], [-0.8, -0.6], atol=1e-12)

    def test_single_point_holds(self):
        r, r_dot = Waypoints(((1.0, 2.0),), speed_m_s=1.0).at(np.array([0.0, 5.0]))
        np.testing.assert_array_equal(r, [[1.0, 2.0], [1.0, 2.0]])
        np.testing.assert_array_equal(r_dot, 0.0)

    @pytest.mark.parametrize("kwargs, message", [
        ({"points": (), "speed_m_s": 1.0}, "Waypoints.points must be a list of"),
        ({"points": ((0, 0), (1, 1)), "speed_m_s": 0.0}, "Waypoints.speed_m_s must be a positive"),
        ({"points": ((0, 0), (1, math.nan)), "speed_m_s": 1.0}, "Waypoints.points must be finite"),
    ])
    def test_validation(self, kwargs, message):
        with pytest.raises(ValueError, match=message):
            Waypoints(**kwargs)


# --------------------------------------------------------------------------- CSV paths


class TestCsvPath:
    def write(self, tmp_path, text: str):
        path = tmp_path / "path.csv"
        path.write_text(text)
        return path

    def test_interpolation_and_holds(self, tmp_path):
        path = self.write(tmp_path, "# a test path\nt_s,x_m,y_m\n0,0,0\n\n2,4,-2\n5, 4, 4\n")
        ref = CsvPath(path)
        r, r_dot = ref.at(np.array([-1.0, 0.0, 1.0, 2.0, 3.5, 5.0, 9.0]))
        np.testing.assert_allclose(r, [[0, 0], [0, 0], [2, -1], [4, -2], [4, 1], [4, 4], [4, 4]])
        np.testing.assert_allclose(r_dot, [[0, 0], [2, -1], [2, -1], [0, 2], [0, 2], [0, 0], [0, 0]])
        np.testing.assert_array_equal(ref.times_s, [0, 2, 5])

    def test_columns_in_any_order_and_rows(self, tmp_path):
        path = self.write(tmp_path, "y_m,note,t_s,x_m\n1,a,0,2\n3,b,1,2\n")
        np.testing.assert_allclose(CsvPath(path).at(0.5)[0], [2.0, 2.0])
        ref = CsvPath([(0.0, 0.0, 0.0), (10.0, 5.0, 0.0)])
        np.testing.assert_allclose(ref.at(4.0)[0], [2.0, 0.0])
        np.testing.assert_allclose(ref.at(4.0)[1], [0.5, 0.0])

    @pytest.mark.parametrize("text, message", [
        ("t_s,x_m,y_m\n0,0,0\n1,abc,0\n", r"path.csv line 3: x_m 'abc' is not a number"),
        ("t_s,x_m,y_m\n0,0,0\n1,1,1\n1,2,2\n",
         r"path.csv line 4: t_s 1 is not after the previous time 1 \(.*path.csv line 3\)"),
        ("t_s,x_m,y_m\n0,0,0\n2,1,1\n1,2,2\n", r"line 4: t_s 1 is not after the previous time 2"),
        ("t_s,x_m\n0,0\n", r"path.csv line 1: header \['t_s', 'x_m'\] lacks column\(s\) \['y_m'\]"),
        ("t_s,x_m,y_m\n0,0\n", r"path.csv line 2: 2 fields, the header has 3"),
        ("t_s,x_m,y_m\n0,0,inf\n", r"line 2: y_m 'inf' is not finite"),
        ("# nothing\n", r"path.csv: empty file"),
        ("t_s,x_m,y_m\n", r"path.csv: no data rows"),
    ])
    def test_errors_name_the_line(self, tmp_path, text, message):
        path = self.write(tmp_path, text)
        with pytest.raises(ValueError, match=message):
            CsvPath(path)

    def test_row_errors(self, tmp_path):
        with pytest.raises(ValueError, match=r"rows\[1\]: expected \(t_s, x_m, y_m\)"):
            CsvPath([(0, 0, 0), (1, 2)])
        with pytest.raises(ValueError, match=r"rows\[1\]: t_s 0 is not after the previous time 0 \(rows\[0\]\)"):
            CsvPath([(0, 0, 0), (0, 1, 1)])
        with pytest.raises(ValueError, match=r"rows\[0\]: y_m None is not a number"):
            CsvPath([(0, 0, None)])
        with pytest.raises(ValueError, match="cannot read"):
            CsvPath(tmp_path / "missing.csv")


# --------------------------------------------------------------------------- from_config


class TestFromConfig:
    def test_builds_each_type(self, tmp_path):
        assert from_config({"type": "circle"}) == Circle()
        assert from_config({"type": "circle", "radius_m": 5, "center_ne_m": [1, 2]}) == \
            Circle(radius_m=5.0, center_ne_m=(1.0, 2.0))
        assert from_config({"type": "line", "velocity_ne_m_s": [1, 0]}) == Line(velocity_ne_m_s=(1.0, 0.0))
        wp = from_config({"type": "waypoints", "points": [[0, 0], [0, 10]], "speed_m_s": 2, "loop": True})
        assert wp == Waypoints(((0.0, 0.0), (0.0, 10.0)), 2.0, loop=True)
        assert from_config({"type": "figure_eight", "size_m": 10, "period_s": 30}) == FigureEight(10.0, 30.0)
        (tmp_path / "p.csv").write_text("t_s,x_m,y_m\n0,0,0\n4,4,0\n")
        csv_ref = from_config({"type": "csv", "path": "p.csv"}, base_dir=tmp_path)
        np.testing.assert_allclose(csv_ref.at(1.0)[0], [1.0, 0.0])
        rows_ref = from_config({"type": "csv", "rows": [[0, 0, 0], [4, 4, 0]]})
        np.testing.assert_allclose(rows_ref.at(1.0)[1], [1.0, 0.0])

    @pytest.mark.parametrize("config, message", [
        ({"type": "circle", "radius": 3}, r"^reference.radius: unknown key for type 'circle' \(known: radius_m,"),
        ({"type": "circle", "radius_m": "three"}, r"^reference.radius_m: expected a number, got str 'three'$"),
        ({"type": "circle", "radius_m": True}, r"^reference.radius_m: expected a number, got bool True$"),
        ({"type": "circle", "center_ne_m": [1]}, r"^reference.center_ne_m: expected \[x, y\] \(two numbers\)"),
        ({"type": "waypoints", "points": [[0, 0]]}, r"^reference.speed_m_s: missing \(required for type 'waypoints'\)$"),
        ({"type": "waypoints", "points": [[0, 0], [1]], "speed_m_s": 1}, r"^reference.points\[1\]: expected 2 numbers"),
        ({"type": "waypoints", "points": [[0, 0]], "speed_m_s": 1, "loop": 1},
         r"^reference.loop: expected true or false, got int 1$"),
        ({"type": "waypoints", "points": [[0, 0]], "speed_m_s": -1}, r"^reference: Waypoints.speed_m_s must be a positive"),
        ({"type": "line"}, r"^reference.velocity_ne_m_s: missing \(required for type 'line'\)$"),
        ({"type": "spiral"}, r"^reference.type: unknown reference type 'spiral' \(one of circle, line,"),
        ({"radius_m": 3}, r"^reference.type: missing"),
        ({"type": "csv"}, r"^reference: give exactly one of path or rows for type 'csv'$"),
        ({"type": "csv", "rows": [[0, 0, 0], [0, 1, 1]]}, r"^reference: rows\[1\]: t_s 0 is not after"),
        ({"type": "figure_eight", "size_m": 10, "period_s": 0}, r"^reference: FigureEight.period_s must be a positive"),
    ])
    def test_errors_name_the_field(self, config, message):
        with pytest.raises(ValueError, match=message):
            from_config(config)

    def test_where_prefix(self):
        with pytest.raises(ValueError, match=r"^scenario.reference.rate: unknown key"):
            from_config({"type": "circle", "rate": 1}, where="scenario.reference")


# --------------------------------------------------------------------------- bias schedules

D_SMALL = np.array([[0.0, 2.0], [-2.0, 0.0], [0.0, -2.0], [2.0, 0.0]])
# Chosen so that D_SMALL + 1.0 * (D_LARGE - D_SMALL) != D_LARGE in floating point: "exactly" below is exact.
D_LARGE = np.array([[-6.57, 3.99], [0.46, -3.42], [-0.25, 7.01], [7.81, -2.56]])


class TestBiasSchedule:
    schedule = BiasSchedule(D_SMALL, [(60.0, D_LARGE, 10.0), (100.0, D_SMALL, 0.0), (120.0, 3 * D_SMALL, 5.0)])

    def test_holds_and_reaches_the_new_biases_exactly(self):
        d, d_dot = self.schedule.at(np.array([0.0, 59.999, 70.0, 85.0, 99.999]))
        assert d.shape == (5, 4, 2)
        np.testing.assert_array_equal(d[0], D_SMALL)
        np.testing.assert_array_equal(d[1], D_SMALL)   # not started yet
        np.testing.assert_array_equal(d[2], D_LARGE)   # exactly, at the end of the transition
        np.testing.assert_array_equal(d[3], D_LARGE)
        np.testing.assert_array_equal(d_dot[[0, 1, 2, 3]], 0.0)
        d, d_dot = self.schedule.at(65.0)               # half way: s(1/2) = 1/2, ds/dt = 30/16 / T
        np.testing.assert_allclose(d, (D_SMALL + D_LARGE) / 2)
        np.testing.assert_allclose(d_dot, (D_LARGE - D_SMALL) * (30.0 / 16.0) / 10.0)

    def test_smooth_transition(self):
        t = np.linspace(58.0, 72.0, 14001)  # 1 ms steps across the whole blend
        d, d_dot = self.schedule.at(t)
        assert np.abs(np.diff(d, axis=0)).max() < 1e-3 * 1.8          # continuous d (max rate 1.69 m/s)
        assert np.abs(np.diff(d_dot, axis=0)).max() < 1e-3 * 0.6      # continuous d_dot (max 0.5 m/s^2)
        h = 1e-5
        inner = t[(t > 58.1) & (t < 71.9)][::50]
        numeric = (self.schedule.at(inner + h)[0] - self.schedule.at(inner - h)[0]) / (2 * h)
        np.testing.assert_allclose(self.schedule.at(inner)[1], numeric, atol=1e-6)
        for edge in (60.0, 70.0):  # d_dot is zero at both ends of the blend
            np.testing.assert_allclose(self.schedule.at(edge - 1e-9)[1], 0.0, atol=1e-12)
            np.testing.assert_allclose(self.schedule.at(edge + 1e-9)[1], 0.0, atol=1e-12)

    def test_step_change_and_chaining(self):
        np.testing.assert_array_equal(self.schedule.at(100.0)[0], D_SMALL)  # transition_s = 0: a step
        np.testing.assert_array_equal(self.schedule.at(100.0)[1], 0.0)
        np.testing.assert_allclose(self.schedule.at(122.5)[0], 2.0 * D_SMALL)  # half way from D_SMALL to 3 D_SMALL
        np.testing.assert_array_equal(self.schedule.at(1e6)[0], 3 * D_SMALL)
        assert self.schedule.n == 4

    def test_a_plain_time_gives_the_bits_of_the_array_path(self):
        # A number outside the blends takes the steady shortcut; inside one, the array code.
        t = np.array([-1.0, 0.0, 59.999, 60.0, 65.0, 70.0, 99.0, 100.0, 110.0, 120.0, 124.0, 125.0, 1e6, math.nan])
        d_all, d_dot_all = self.schedule.at(t)
        for k, tk in enumerate(t.tolist()):
            d, d_dot = self.schedule.at(tk)
            assert d.shape == d_dot.shape == (4, 2) and d.flags.writeable and d_dot.flags.writeable
            assert d.tobytes() == d_all[k].tobytes() and d_dot.tobytes() == d_dot_all[k].tobytes(), tk
        d, _ = self.schedule.at(0.0)
        d += 1.0  # a fresh array each call: the schedule's own biases stay as they were
        np.testing.assert_array_equal(self.schedule.at(0.0)[0], D_SMALL)

    @pytest.mark.parametrize("initial, changes, message", [
        (np.zeros((4, 3)), [], r"initial biases must have shape \(N, 2\), got \(4, 3\)"),
        (D_SMALL, [(10.0, D_LARGE[:3], 1.0)], r"changes\[0\]: biases must have the initial shape \(4, 2\), got \(3, 2\)"),
        (D_SMALL, [(10.0, D_LARGE, -1.0)], r"changes\[0\]: transition_s must be a finite time >= 0"),
        (D_SMALL, [(10.0, D_LARGE, 5.0), (12.0, D_SMALL, 1.0)],
         r"changes\[1\]: starts at 12 s, before changes\[0\] \(starting 10 s\) has finished at 15 s"),
        (D_SMALL, [(10.0, D_LARGE, 0.0), (10.0, D_SMALL, 0.0)], r"changes\[1\]: starts at 10 s"),
        (D_SMALL, [(10.0, D_LARGE)], r"changes\[0\]: expected \(t_start_s, biases, transition_s\)"),
        (D_SMALL, [(math.nan, D_LARGE, 1.0)], r"changes\[0\]: t_start_s must be finite"),
    ])
    def test_validation(self, initial, changes, message):
        with pytest.raises(ValueError, match=message):
            BiasSchedule(initial, changes)
