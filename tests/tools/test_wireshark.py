"""tools/wireshark.py: port sets, capture filters, decode-as arguments, and `formation dissector`."""
from __future__ import annotations

import shlex

import pytest

from protocol import layout
from tools import wireshark
from tools.formation_cli import main as formation


def test_port_ranges_merge_consecutive_ports():
    assert wireshark.port_ranges([14581, 14540, 14580, 14541, 14550, 14540]) == [
        (14540, 14541), (14550, 14550), (14580, 14581)]
    with pytest.raises(ValueError, match="no ports"):
        wireshark.port_ranges([])
    with pytest.raises(ValueError, match="not a UDP port: 70000"):
        wireshark.port_ranges([70000])


def test_capture_filter_and_decode_as_for_the_px4_layout():
    ports = wireshark.fleet_ports(4)
    assert wireshark.capture_filter(ports) == "udp and (portrange 14540-14543 or port 14550 or portrange 14580-14583)"
    assert wireshark.decode_as_args(ports, "/x/m.lua") == [
        "-X", "lua_script:/x/m.lua", "-d", "udp.port==14540-14543,mavlink_proto",
        "-d", "udp.port==14550,mavlink_proto", "-d", "udp.port==14580-14583,mavlink_proto"]
    # past PX4's 40 vehicles the layout's own ranges take over
    big = wireshark.fleet_ports(2, first_index=39, shared=False)
    assert big == [layout.gcs_port(39), layout.vehicle_port(39), 20040, 30040]


def test_parse_ports_and_its_errors():
    assert wireshark.parse_ports("14540-14542, 14550") == [14540, 14541, 14542, 14550]
    for bad, message in (("a-b", "expected PORT or LOW-HIGH"), ("10-5", "empty range"), ("", "expected")):
        with pytest.raises(ValueError, match=message):
            wireshark.parse_ports(bad)


def test_formation_dissector_writes_the_lua_once_and_prints_usable_commands(tmp_path, capsys):
    assert formation(["dissector", "--out", str(tmp_path), "--count", "2"]) == 0
    out = capsys.readouterr().out
    (lua,) = tmp_path.glob("*.lua")
    assert lua.name == f"mavlink2_ardupilotmega_pymavlink-{wireshark.pymavlink_version()}.lua"
    mtime = lua.stat().st_mtime_ns
    assert formation(["dissector", "--out", str(tmp_path)]) == 0 and lua.stat().st_mtime_ns == mtime  # cached
    capsys.readouterr()
    lines = out.splitlines()
    capture = next(line for line in lines if line.startswith("dumpcap "))
    assert shlex.split(capture) == ["dumpcap", "-i", "lo", "-f",
                                    "udp and (portrange 14540-14541 or port 14550 or portrange 14580-14581)",
                                    "-w", "fleet.pcapng"]
    decode = next(line for line in lines if line.startswith("tshark "))
    assert f"lua_script:{lua}" in shlex.split(decode) and "udp.port==14540-14541,mavlink_proto" in decode
    assert formation(["dissector", "--ports", "9-3"]) == 2
    assert "empty range" in capsys.readouterr().err
