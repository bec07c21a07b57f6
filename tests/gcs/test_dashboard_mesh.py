"""The dashboard in distributed mode: the header says so, the companion column, the mesh's link
health (a matrix for a few vehicles, the worst pairs for a fleet), on stub supervisors and on the
station of a distributed batch run."""
import io
import math

import pytest
from rich.console import Console

from gcs.dashboard import render
from gcs.supervisor import CompanionTrack

from .test_dashboard import NOW, assert_fits, best_of_3, fake_station, frame_text

CRC = 0x1234ABCD


class FakeSupervisor:
    """What render() reads of gcs.supervisor.Supervisor: crc, companions, flies(), mesh_links()."""

    def __init__(self, sysids, links):
        self.crc = CRC
        self.companions = {s: CompanionTrack(s, crc=CRC, active=True, heard_s=NOW - 0.3, start_acked=True)
                           for s in sysids}
        self.links = links  # (from, to) -> (quality, age_s, reported_s_ago)

    def flies(self, sysid, now):
        t = self.companions[sysid]
        return t.active and now - t.heard_s <= 3.0

    def mesh_links(self, now):
        return [{"from": j, "to": i, "quality": q, "age_s": age, "reported_s_ago": ago}
                for (j, i), (q, age, ago) in sorted(self.links.items(), key=lambda kv: (kv[0][1], kv[0][0]))]


def four_vehicle_station():
    st = fake_station(4)
    links = {(j, i): (1.0, 0.05, 0.4) for i in range(1, 5) for j in range(1, 5) if i != j}
    links[(3, 1)] = (0.41, 0.08, 0.4)  # what 1 hears of 3: poor
    links[(2, 4)] = (0.0, 4.2, 0.4)  # 4 has heard nothing of 2 for 4.6 s: silent
    links[(4, 3)] = (0.95, 0.1, 7.0)  # 3 stopped reporting 4: overdue
    del links[(2, 1)]  # 1 never reported 2
    sup = FakeSupervisor(st.sysids, links)
    sup.companions[2].active = False  # holds the formation, not flying it
    sup.companions[3].heard_s = NOW - 5.2  # silent companion
    sup.companions[4].crc = 0  # holds no formation
    sup.companions[4].active = False
    st.supervisor = sup
    return st


def matrix_rows(text: str) -> dict[int, list[str]]:
    """The mesh matrix's rows: hearer sysid -> its cells (by column sysid order)."""
    lines = text.split("\n")
    top = next(i for i, line in enumerate(lines) if "mesh: link quality" in line)
    edge = lines[top].index("─ mesh")
    assert lines[top + 1][edge:].split()[0] == "rx\\tx"
    rows = {}
    for line in lines[top + 2:]:
        cells = line[edge:].split()
        if not cells or not cells[0].isdigit():
            break
        rows[int(cells[0])] = cells[1:]
    return rows


def test_centralized_frames_say_nothing_of_the_mesh():
    text = frame_text(fake_station(4))
    assert "distributed" not in text and "mesh" not in text and "companion" not in text


def test_four_vehicles_show_the_pair_matrix_and_the_companions():
    st = four_vehicle_station()
    text = frame_text(st)
    lines = assert_fits(text)
    assert "grid_4  distributed  law" in lines[0]
    rows = matrix_rows(text)
    assert sorted(rows) == [1, 2, 3, 4]
    assert rows[1] == ["·", "—", "41", "100"]  # 1 hears: 2 never reported, 3 poorly, 4 fully
    assert rows[4] == ["100", "5s", "100", "·"]  # nothing of 2 for 4.2 + 0.4 s
    assert rows[3][3] == "95"  # an overdue report still shows what it said (dimmed)
    assert "9/12 pairs heard, 1 silent" in text  # 11 reported, 1 silent, 1 overdue
    assert "median 100%, worst 3→1 41%" in text
    cc = {int(line.split()[0]): line for line in lines[3:7]}
    assert "flies ✓" in cc[1] and "holds ✓" in cc[2] and "silent 5s" in cc[3] and "no form" in cc[4]
    assert "companions flying 1/4" in text  # 2 and 4 do not fly, 3 is not heard lately
    assert "phase formation" in text  # the events pane is still there, below the mesh


def test_mesh_styles():
    st = four_vehicle_station()
    console = Console(record=True, width=100, height=30, file=io.StringIO(), color_system="truecolor")
    segments = list(console.render(render(st, NOW, 100, 30), console.options))
    styled = {}
    for seg in segments:
        styled.setdefault(seg.text.strip(), seg.style)
    assert styled["41"].color.name == "red"
    assert styled["5s"].color.name == "yellow"
    assert styled["95"].dim  # overdue
    assert styled["flies ✓"].color.name == "green"
    assert styled["holds ✓"].color.name == "yellow"  # holding, not flying, in the formation phase


def hundred_vehicle_station():
    n = 100
    st = fake_station(n)
    side = 10
    links = {}
    for k in range(n):
        i = k + 1
        for dk in (-1, 1, -side, side):  # grid neighbours hear each other
            kk = k + dk
            if 0 <= kk < n and not (abs(dk) == 1 and kk // side != k // side):
                links[(kk + 1, i)] = (0.98, 0.06, 0.5)
    links[(37, 38)] = (0.40, 0.2, 0.5)
    links[(55, 45)] = (0.70, 0.1, 0.5)
    links[(12, 13)] = (0.0, 2.5, 0.5)  # silent
    st.supervisor = FakeSupervisor(st.sysids, links)
    return st, links


def test_a_hundred_vehicles_show_the_worst_pairs_and_a_summary():
    st, links = hundred_vehicle_station()
    text = frame_text(st)
    lines = assert_fits(text)
    assert "distributed" in lines[0]
    assert "rx\\tx" not in text  # no matrix for 100 vehicles
    top = next(i for i, line in enumerate(lines) if "mesh: link quality" in line)
    edge = lines[top].index("─ mesh")
    pairs = [line[edge:].split()[0] for line in lines[top + 1:top + 4]]
    assert pairs == ["12→13", "37→38", "55→45"]  # silent first, then by quality
    assert "silent, last frame 3.0 s ago" in lines[top + 1]
    assert f"{len(links) - 1}/9900 pairs heard, 1 silent" in text
    assert "median 98%, worst 37→38 40%" in text
    assert "companions flying 100/100" in text


@pytest.mark.parametrize("size", [(60, 15), (40, 10), (100, 12), (160, 50), (20, 6)])
def test_mesh_frames_fit_any_terminal(size):
    w, h = size
    st, _ = hundred_vehicle_station()
    assert_fits(frame_text(st, w, h), w, h)
    assert_fits(frame_text(four_vehicle_station(), w, h), w, h)


def test_distributed_rendering_is_cheap():
    for st, limit_s in ((four_vehicle_station(), 0.02), (hundred_vehicle_station()[0], 0.05)):
        elapsed = best_of_3(lambda: frame_text(st))
        assert elapsed < limit_s, f"{st.scenario.name}: {elapsed * 1e3:.1f} ms"


def test_distributed_batch_station_frames():
    """A distributed batch run's real station, mid-formation and at the end: every attribute read exists,
    the adjacent pairs of the paper's square (2.83 m apart, within the 4 m range) are heard, every
    companion flies and acknowledged the start, then holds the formation after the stop."""
    from gcs.scenario import ArchitectureSpec, load
    from tools.batch import run_batch

    scenario = load("scenarios/paper_4_circle.toml").with_overrides(
        architecture=ArchitectureSpec("distributed"), duration_s=12.0)
    frames = {}

    def observe(result):
        st = result.station
        ft = st.formation_time_s
        if ft is not None and ft >= 8.0 and "mid" not in frames and st.mission.phase == "formation":
            frames["mid"] = frame_text(st, now=st.scheduler.time())

    result = run_batch(scenario, write=False, history=False, observe=observe)
    st = result.station
    assert st.supervisor is not None
    mid = frames["mid"]
    assert_fits(mid)
    assert "paper_4_circle  distributed" in mid and "FORMATION" in mid
    rows = matrix_rows(mid)
    assert sorted(rows) == [1, 2, 3, 4]
    for i, j in ((1, 2), (2, 3), (3, 4), (4, 1)):
        for a, b in ((i, j), (j, i)):
            cell = rows[b][a - 1]  # what b hears of a
            assert cell.isdigit() and int(cell) >= 90, (a, b, cell)
    assert "companions flying 4/4" in mid
    table = [line for line in mid.split("\n")[3:7]]
    assert all("flies ✓" in line for line in table), table
    end = frame_text(st, now=st.scheduler.time())
    assert_fits(end)
    assert "DONE" in end and "distributed" in end
    assert "companions flying 0/4" in end
    # After the stop the companions no longer report their links: the last reports, dimmed.
    assert "no current link reports" in end
    assert all("holds ✓" in line for line in end.split("\n")[3:7])
    assert math.isfinite(st.supervisor.companions[1].heard_s)
