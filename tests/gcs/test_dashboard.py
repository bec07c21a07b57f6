"""The terminal dashboard: render() on stub stations (4, 60, 250 vehicles) without a terminal, the
hook's rate limit and output capture, and one frame of a real (virtual-clock) station."""
import errno
import io
import math
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest
from rich.console import Console

from gcs import dashboard
from gcs.dashboard import Dashboard, render, use_dashboard, vehicle_label
from gcs.formation import LawParams
from gcs.references import Circle

NOW = 1000.0
STARTED = 950.0
FORMATION_T = 38.0


@dataclass
class FakeTrack:
    system_id: int
    p_common_ned_m: np.ndarray
    last_position_s: float
    mode: str = "OFFBOARD"
    armed: bool = True
    profile: str = "px4"
    rtt_s: float = math.nan
    loss_ratio: float = 0.0
    attitude_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    statustexts: deque = field(default_factory=lambda: deque(maxlen=20))

    @property
    def p_local_ned_m(self) -> np.ndarray:
        return self.p_common_ned_m

    def telemetry_age_s(self, now: float) -> float:
        return now - self.last_position_s

    def link_stats(self):
        return SimpleNamespace(loss_ratio=self.loss_ratio)


class FakeAdjacency:
    def __init__(self, lists):
        self.lists = lists

    def to_lists(self):
        return [list(x) for x in self.lists]


def fake_station(n: int, phase: str = "formation", seed: int = 0, spacing_m: float = 3.0):
    """A station-shaped stub: a grid formation following the paper's circle, one leader (sysid 1)."""
    rng = np.random.default_rng(seed)
    side = math.ceil(math.sqrt(n))
    biases = np.array([[spacing_m * (k % side), spacing_m * (k // side)] for k in range(n)], float)
    biases -= biases.mean(axis=0)
    circle = Circle()
    r, _ = circle.at(FORMATION_T)
    errors = np.abs(rng.normal(0.0, 0.4, n))
    errors[n // 2] = 2.5  # one vehicle well off its slot: the worst
    angle = rng.uniform(0, 2 * math.pi, n)
    p = r + biases + errors[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    targets = r + biases + rng.normal(0.0, 0.1, (n, 2))
    sysids = list(range(1, n + 1))
    leaders = np.zeros(n, bool)
    leaders[0] = True
    dist = np.linalg.norm(p[:, None] - p[None], axis=2)
    adj = (dist <= 4.0) & ~np.eye(n, dtype=bool)
    lists = [np.nonzero(adj[k])[0].tolist() for k in range(n)]
    tracks = {}
    for k, s in enumerate(sysids):
        age = 0.02 if k != 2 else 3.5  # sysid 3's telemetry is stale
        tracks[s] = FakeTrack(s, np.array([p[k, 0], p[k, 1], -5.0]), NOW - age, loss_ratio=0.01 * (k % 3))
    tracks[2].statustexts.append((NOW - 3.0, 4, "Offboard lost"))
    formation = phase == "formation"
    metrics = SimpleNamespace(errors_m=errors, rms_error_m=float(np.sqrt(np.mean(errors ** 2))),
                              max_error_m=float(errors.max()), n_edges=int(adj.sum() // 2), n_components=1,
                              n_leaderless_components=0, n_without_target=0, algebraic_connectivity=0.58,
                              min_separation_m=2.12, min_separation_pair=(0, 1))
    cycle = SimpleNamespace(adjacency=FakeAdjacency(lists), targets=SimpleNamespace(n_neighbors=adj.sum(axis=1)),
                            metrics=metrics)
    events = [(STARTED, "phase takeoff"), (NOW - FORMATION_T, "phase formation")]
    vehicles = {s: SimpleNamespace(state="ready" if formation else "climbing", rejoins=0,
                                   events=[(STARTED + 1.0, "configuring (px4)"), (STARTED + 9.0, "ready (OFFBOARD)")])
                for s in sysids}
    vehicles[2].rejoins = 1
    vehicles[2].events.append((NOW - 2.0, "left OFFBOARD (now POSCTL): asking back"))
    mission = SimpleNamespace(phase=phase, events=events, vehicles=vehicles, abort_reason=None,
                              formation_start_s=NOW - FORMATION_T if formation else None, started_s=STARTED)
    scenario = SimpleNamespace(name=f"grid_{n}", vehicles=[SimpleNamespace(sysid=s) for s in sysids],
                               law=LawParams.default(3.0), altitude_m=5.0, duration_s=180.0,
                               metrics=SimpleNamespace(converged_m=0.5))
    return SimpleNamespace(
        scenario=scenario, sysids=sysids, leaders=leaders, mission=mission,
        formation_time_s=FORMATION_T if formation else None, fleet=SimpleNamespace(vehicles=tracks),
        last_cycle=cycle if formation else None, targets_common=targets if formation else np.full((n, 2), np.nan),
        r_ne_m=np.asarray(r) if formation else np.full(2, np.nan), cycles=1234, reference=circle)


def frame_text(station, width=100, height=30, now=NOW) -> str:
    console = Console(record=True, width=width, height=height, file=io.StringIO(), color_system="truecolor")
    console.print(render(station, now, width, height))
    return console.export_text()


def assert_fits(text: str, width: int = 100, height: int = 30) -> list[str]:
    lines = text.rstrip("\n").split("\n")
    assert len(lines) <= height, f"{len(lines)} lines"
    assert max(len(line) for line in lines) <= width
    return lines


# --------------------------------------------------------------------------- render


def test_four_vehicles_fit_and_show_everything():
    text = frame_text(fake_station(4))
    lines = assert_fits(text)
    head = "\n".join(lines[:2])
    assert "grid_4" in head and "FORMATION" in head
    assert "law default (hysteresis, ff neighbors, d 3 m)" in head
    st = fake_station(4)
    assert f"RMS {st.last_cycle.metrics.rms_error_m:.2f} m" in head
    assert "λ2 0.58" in head and "min sep 2.12 m (1-2)" in head and "cycle 1234" in head
    assert "t 50.0 s  t_f 38.0/180 s" in head
    table = [line for line in lines[3:8]]
    assert [line.split()[0] for line in table[:4]] == ["1", "2", "3", "4"]  # every sysid, in order
    assert "worst first" not in text and "4 vehicles" in text
    assert "map: x → right, y ↑ up" in text and "@" in text  # the map, with r(t)
    assert "phase formation" in text and "Offboard lost" in text  # events and STATUSTEXTs
    assert "ready ↻1" in text


def test_latency_and_clock_columns_once_a_clock_is_known():
    from protocol.timesync import ClockEstimator
    assert "up/dn ms" not in frame_text(fake_station(4))  # no clock estimated yet: no columns for it
    st = fake_station(4)
    for k, track in enumerate(st.fleet.vehicles.values()):
        clock = ClockEstimator()
        for i in range(5):
            clock.add_exchange(10.0 + i, 10.0 + i + 0.12 + 42.5 * (k + 1), 10.0 + i + 0.24)
            clock.add_stamp(10.0 + i + 42.5 * (k + 1), 10.0 + i + 0.12)
        track.clock = clock
    assert "up/dn ms" in frame_text(st) and " clock " not in frame_text(st)  # 100 columns: no room for the offset
    text = frame_text(st, width=130)
    assert "up/dn ms" in text and " clock " in text
    row = next(line for line in text.split("\n") if line.split()[:1] == ["2"])
    assert "120/120" in row and "+85.0s" in row


def test_map_places_vehicles_x_right_y_up():
    st = fake_station(4, seed=3)
    text = frame_text(st)
    lines = text.split("\n")
    top = next(i for i, line in enumerate(lines) if line.startswith("─ map"))
    edge = lines[top].index("│")  # the map's column block ends at the events pane
    canvas = [line[:edge] for line in lines[top + 1:-2]]  # without the legend line
    where = {}
    for r, line in enumerate(canvas):
        for c, ch in enumerate(line):
            if ch in "1234@":
                where[ch] = (c, r)
    assert set(where) == set("1234@"), where
    p = {str(k + 1): st.fleet.vehicles[k + 1].p_common_ned_m[:2] for k in range(4)}
    for a in "1234":
        for b in "1234":
            if p[a][0] > p[b][0] + 1.0:
                assert where[a][0] > where[b][0], (a, b)  # larger x: further right
            if p[a][1] > p[b][1] + 2.0:
                assert where[a][1] < where[b][1], (a, b)  # larger y: higher up


def test_sixty_vehicles_show_the_worst_first():
    st = fake_station(60)
    text = frame_text(st)
    lines = assert_fits(text)
    footer = next(line for line in lines if "worst first" in line)
    shown = int(footer.split("showing ")[1].split(" of")[0])
    assert 8 <= shown <= 16 and "of 60, worst first" in footer
    rows = lines[3:3 + shown]
    ids = [int(line.split()[0]) for line in rows]
    assert ids[0] == 3  # stale telemetry outranks error
    assert ids[1] == 31  # then the largest error (2.5 m)
    errs = [st.last_cycle.metrics.errors_m[i - 1] for i in ids[1:]]
    assert errs == sorted(errs, reverse=True)
    assert "60 ready" in footer and "stale 1" in footer
    assert "@" in text and "a=10 A=36" in text


def test_styles_flag_large_errors_and_stale_telemetry():
    st = fake_station(4)
    st.last_cycle.metrics.errors_m[3] = 1.7
    console = Console(record=True, width=100, height=30, file=io.StringIO(), color_system="truecolor")
    console.print(render(st, NOW, 100, 30))
    html = console.export_html(inline_styles=True)
    assert "1.70" in html
    segments = list(console.render(render(st, NOW, 100, 30), console.options))
    styled = {seg.text.strip(): seg.style for seg in segments if seg.text.strip()}
    assert styled["1.70"].color.name == "red"
    assert styled["3.50"].color.name == "yellow"  # sysid 3's telemetry age


@pytest.mark.parametrize("phase", ["waiting", "takeoff", "landing", "aborted"])
def test_other_phases_render(phase):
    st = fake_station(4, phase="formation" if phase == "landing" else phase)
    st.mission.phase = phase
    if phase == "aborted":
        st.mission.abort_reason = "vehicles 3 not heard within 30 s"
    if phase == "landing":
        st.mission.events.append((NOW - 2.0, "phase landing: formation phase complete"))
        st.mission.phase_since_s = NOW - 2.0
    if phase == "waiting":
        st.fleet.vehicles.pop(4)
        st.fleet.vehicles[3].p_common_ned_m = np.full(3, np.nan)
    text = frame_text(st)
    assert_fits(text)
    assert phase.upper() in text
    if phase == "landing":
        assert "final RMS" in text and "t_f 36.0/180 s  (landing 2.0 s)" in text
    if phase == "aborted":
        assert "ABORT: vehicles 3 not heard" in text
    if phase == "waiting":
        assert "unheard" in text


def test_no_positions_and_tiny_terminals():
    st = fake_station(4, phase="waiting")
    st.fleet.vehicles.clear()
    assert "no positions yet" in frame_text(st)
    for w, h in [(60, 15), (40, 10), (100, 12), (160, 50)]:
        assert_fits(frame_text(fake_station(60), w, h), w, h)


def test_vehicle_labels():
    assert [vehicle_label(s) for s in (1, 9, 10, 35, 36, 61, 62, 254)] == ["1", "9", "a", "z", "A", "Z", "o", "o"]


def test_render_is_pure():
    st = fake_station(60)
    before = (st.targets_common.copy(), st.last_cycle.metrics.errors_m.copy(), list(st.mission.events),
              {s: t.p_common_ned_m.copy() for s, t in st.fleet.vehicles.items()})
    frame_text(st)
    assert np.array_equal(before[0], st.targets_common)
    assert np.array_equal(before[1], st.last_cycle.metrics.errors_m)
    assert before[2] == st.mission.events
    assert all(np.array_equal(before[3][s], t.p_common_ned_m) for s, t in st.fleet.vehicles.items())


def best_of_3(fn) -> float:
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def test_rendering_is_cheap():
    for n, limit_s in ((4, 0.02), (250, 0.05)):
        st = fake_station(n)
        elapsed = best_of_3(lambda: frame_text(st))  # render + drawing to a console
        assert elapsed < limit_s, f"{n} vehicles: {elapsed * 1e3:.1f} ms"


# --------------------------------------------------------------------------- the Live plumbing


def test_use_dashboard(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            if self.closed:
                raise ValueError("I/O operation on closed file")
            return True

    monkeypatch.setenv("TERM", "xterm-256color")
    assert use_dashboard(Tty()) and not use_dashboard(io.StringIO())
    closed = Tty()
    closed.close()
    assert not use_dashboard(closed) and not use_dashboard(object())
    monkeypatch.setenv("TERM", "dumb")
    assert not use_dashboard(Tty())


def test_dashboard_hook_rate_limits_captures_output_and_survives_errors(capsys):
    out = io.StringIO()
    console = Console(file=out, width=100, height=30, force_terminal=True)
    st = fake_station(4)
    with Dashboard(console, refresh_s=0.2) as dash:
        for k in range(10):  # 10 cycles in well under 0.2 s: one draw
            dash(st, NOW + k * 0.05)
        assert dash.frames == 1
        print("stray print")
        print("a warning", file=sys.stderr)
        dash.refresh()
        assert any(text == "stray print" for _, text, _ in dash.notes)
        st.last_cycle.metrics = None  # the station changes shape under it: the frame shows the error
        st.mission.phase = "formation"
        st.fleet = None
        dash.refresh()
        assert dash.errors == 1
    captured = capsys.readouterr()
    assert "stray print" not in captured.out  # went to the event pane, not around the frame
    assert "a warning" in captured.err  # stderr lines are replayed on exit
    assert sys.stdout is not None and not isinstance(sys.stdout, dashboard._Capture)
    assert "\x1b[?1049h" in out.getvalue() and "\x1b[?1049l" in out.getvalue()  # alternate screen in and out


def test_dashboard_without_the_alternate_screen():
    out = io.StringIO()
    console = Console(file=out, width=100, height=30, force_terminal=True)
    st = fake_station(4)
    with Dashboard(console, screen=False) as dash:
        dash(st, NOW)
    text = out.getvalue()
    assert "\x1b[?1049h" not in text
    assert text.count("map: x → right") == 2  # the live frame (erased on exit) and the final frame, once
    assert dash.frames == 1 and dash.errors == 0


def test_dashboard_stops_drawing_when_its_terminal_hangs_up(capsys):
    class Terminal(io.StringIO):
        """A terminal that hangs up: after that it is no terminal (TCGETS fails) and writes fail with EIO."""
        hung_up = False

        def isatty(self):
            return not self.hung_up

        def write(self, s):
            if self.hung_up:
                raise OSError(errno.EIO, "Input/output error")
            return super().write(s)

    term = Terminal()
    console = Console(file=term, width=100, height=30, force_terminal=True)
    st = fake_station(4)
    with Dashboard(console, refresh_s=0.0) as dash:
        dash(st, NOW)
        term.hung_up = True
        print("a warning after the hang-up", file=sys.stderr)
        for k in range(1, 5):
            dash(st, NOW + k * 0.05)  # nothing raises
        assert dash.terminal_gone and dash.frames == 1
    assert dash.terminal_gone and sys.stdout is not None and not isinstance(sys.stdout, dashboard._Capture)
    # Hung up between the check and the write: the same.
    term = Terminal()
    with Dashboard(Console(file=term, width=100, height=30, force_terminal=True), refresh_s=0.0) as dash:
        term.isatty = lambda: True
        term.hung_up = True
        dash(st, NOW)
        assert dash.terminal_gone and dash.frames == 0


def test_real_station_frame():
    """A real GroundStation after a short virtual-clock flight: every attribute render() reads exists."""
    from gcs.scenario import load
    from tools.batch import run_batch

    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=3.0)
    result = run_batch(scenario, write=False)
    st = result.station
    text = frame_text(st, now=st.scheduler.time())
    assert_fits(text)
    assert "DONE" in text and "paper_4_circle" in text and "final RMS" in text
    assert "t_f 3.0/3 s" in text  # frozen at the end of the formation phase
    for s in st.sysids:
        assert any(line.split()[:1] == [str(s)] for line in text.split("\n"))
    assert "phase done: all landed" in text
