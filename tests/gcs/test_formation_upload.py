"""The formation upload (TUNNEL chunks) and the companion's answers to its ground station, on the
virtual clock: what it refuses, and why."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gcs import formation_upload as upload
from gcs.companion import COMPID, FormationCompanion
from gcs.scenario import from_dict, load, locate
from protocol.clock import VirtualScheduler
from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.netsim import VirtualNetwork

FORMATION = json.loads(json.dumps(load(locate("paper_4_circle")).as_dict()))  # as JSON carries it


def test_an_upload_reassembles_in_any_order_and_only_when_complete():
    crc, chunks = upload.encode(FORMATION)
    assert len(chunks) > 3 and all(len(c) <= 128 for c in chunks)
    msgs = upload.tunnel_messages(chunks, 2, COMPID)
    order = np.random.default_rng(3).permutation(len(msgs))
    r = upload.Reassembler()
    results = [r.feed(msgs[k]) for k in order]
    assert results[:-1] == [None] * (len(msgs) - 1)
    assert results[-1] == (crc, FORMATION)
    assert json.loads(json.dumps(from_dict(results[-1][1]).as_dict())) == FORMATION  # what the companion flies


def test_a_corrupted_chunk_fails_the_crc_and_a_new_upload_supersedes_a_partial_one():
    crc, chunks = upload.encode(FORMATION)
    bad = bytearray(chunks[1])
    bad[-1] ^= 0xFF
    r = upload.Reassembler()
    for msg in upload.tunnel_messages([chunks[0], bytes(bad), *chunks[2:]], 2, COMPID):
        assert r.feed(msg) is None
    assert r.refused == {"crc": 1}
    other = dict(FORMATION, duration_s=99.0)
    crc2, chunks2 = upload.encode(other)
    r.feed(upload.tunnel_messages(chunks[:1], 2, COMPID)[0])  # part of the first again, then the second whole
    out = [r.feed(m) for m in upload.tunnel_messages(chunks2, 2, COMPID)]
    assert out[-1] == (crc2, other)


@pytest.mark.parametrize("payload_type, length, why", [(0, 20, "payload_type"), (upload.TUNNEL_PAYLOAD_TYPE, 3, "length"),
                                                       (upload.TUNNEL_PAYLOAD_TYPE, 8, "header")])
def test_garbage_is_counted_and_dropped(payload_type, length, why):
    r = upload.Reassembler()
    payload = [0] * 128 if why != "header" else list(bytes(4) + (5).to_bytes(2, "little") + (2).to_bytes(2, "little")) + [0] * 120
    assert r.feed(mavlink.MAVLink_tunnel_message(2, COMPID, payload_type, length, payload)) is None
    assert r.refused == {why: 1}


class _Ground:
    """A ground station's mesh radio and one companion, on a two-node in-memory network (no vehicle)."""

    def __init__(self, sysid: int = 2) -> None:
        self.sched = VirtualScheduler()
        self.net = VirtualNetwork(self.sched)
        self.companion = FormationCompanion(sysid, self.sched, 1_000.0)
        self.companion.mesh_endpoint.add_remote("gcs")
        self.ep = Endpoint(EndpointConfig(255, 190))
        self.ep.add_remote("companion-mesh")
        self.heard = []
        self.runner = self.net.attach(self.ep, "gcs", lambda msgs, src: self.heard.extend(msgs))
        self.companion.bind(self.net.attach(self.companion.autopilot_endpoint, "companion-ap"),
                            self.net.attach(self.companion.mesh_endpoint, "companion-mesh"))

    def send_formation(self, formation) -> int:
        crc, chunks = upload.encode(formation)
        for msg in upload.tunnel_messages(chunks, self.companion.sysid, COMPID):
            self.runner.send(msg)
        self.sched.run_for(0.5)
        return crc

    def command_int(self, command, x=0, y=0):
        pending = self.runner.command_int(self.companion.sysid, COMPID, command, mavlink.MAV_FRAME_MISSION, [0] * 4, x, y)
        self.sched.run_for(0.5)
        return pending.result


def test_the_companion_shows_the_uploaded_crc_and_refuses_to_start_before_it_knows_where_it_is():
    g = _Ground()
    result = g.command_int(mavlink.MAV_CMD_MISSION_START, 1000, 0)
    assert result.mav_result == mavlink.MAV_RESULT_DENIED  # no formation yet
    crc = g.send_formation(FORMATION)
    g.sched.run_for(1.5)
    beats = [m for m in g.heard if m.get_type() == "HEARTBEAT"]
    assert beats[-1].custom_mode == crc and beats[0].custom_mode == 0
    assert beats[-1].system_status == mavlink.MAV_STATE_STANDBY
    # Its autopilot never spoke: it cannot place itself in the common frame, so not yet.
    assert g.command_int(mavlink.MAV_CMD_MISSION_START, 1000, 0).mav_result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert not g.companion.running


def test_a_formation_that_is_not_for_this_vehicle_or_not_valid_is_refused():
    g = _Ground(sysid=9)
    g.send_formation(FORMATION)
    assert g.companion.crc == 0 and g.companion.rejected == {"not_in_formation": 1}
    g.send_formation(dict(FORMATION, duration_s=-5))
    assert g.companion.rejected["invalid_formation"] == 1
    assert "duration_s" in g.companion.events[-1][1]
