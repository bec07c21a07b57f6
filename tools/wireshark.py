"""Wireshark/tshark support: the MAVLink dissector and the command lines for a fleet's ports.

The dissector is the Lua plug-in that pymavlink's generator writes (`mavgen --lang=WLua`) from the
message definitions shipped inside the installed pymavlink, so it always matches the codec we fly
with. It is generated once per pymavlink version and kept in a cache directory.

Its protocol is `mavlink_proto`; its fields are `mavlink_proto.<name>`: the header (`magic`, `length`,
`sequence`, `sysid`, `compid`, `msgid`, `crc`) and one field per message field, `<MESSAGE>_<field>`
(e.g. `mavlink_proto.SET_POSITION_TARGET_LOCAL_NED_type_mask`); COMMAND_LONG parameters of a known
command are `cmd_<MAV_CMD>_param<N>` (e.g. `mavlink_proto.cmd_MAV_CMD_SET_MESSAGE_INTERVAL_param2`).
It binds itself to UDP 14550, 14580 and 18570 only; every other port needs "decode as" (`-d`).
It does not verify the MAVLink CRC.

    formation dissector                      # write the .lua, print the commands for 4 vehicles
    formation dissector --count 10 --out /tmp/ws
    formation dissector --ports 36000-36006  # any ports (e.g. a test's)
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import shlex
import sys
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

from protocol import layout
from protocol.atomicfile import atomic_path

PROTOCOL = "mavlink_proto"  # the name the generated Lua registers (Proto("mavlink_proto", ...))
DIALECT = "ardupilotmega"   # what protocol.codec decodes (it includes common.xml)
WIRE_PROTOCOL = "2.0"


class DissectorError(RuntimeError):
    pass


def pymavlink_version() -> str:
    return metadata.version("pymavlink")


def dialect_xml(dialect: str = DIALECT) -> Path:
    """The message definitions that ship inside the installed pymavlink (MAVLink 2 dialects)."""
    import pymavlink

    path = Path(pymavlink.__file__).resolve().parent / "dialects" / "v20" / f"{dialect}.xml"
    if not path.is_file():
        raise DissectorError(f"{path} not found: this pymavlink ({pymavlink_version()}) ships no {dialect}.xml")
    return path


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mavformation" / "wireshark"


def dissector(cache_dir: Path | None = None, dialect: str = DIALECT) -> Path:
    """Path of the generated dissector for the installed pymavlink; generated on first use."""
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache_dir / f"mavlink2_{dialect}_pymavlink-{pymavlink_version()}.lua"
    if path.is_file():
        return path
    from pymavlink.generator import mavgen

    cache_dir.mkdir(parents=True, exist_ok=True)
    xml = dialect_xml(dialect)
    chatter = io.StringIO()  # mavgen prints its progress; keep it for the error message only
    # Generated beside the target and renamed: concurrent callers never see a half-written file.
    with atomic_path(path, suffix=".lua") as tmp:  # mavgen adds .lua to a name without it
        opts = mavgen.Opts(str(tmp), wire_protocol=WIRE_PROTOCOL, language="WLua", validate=False)
        try:
            with contextlib.redirect_stdout(chatter):
                ok = mavgen.mavgen(opts, [str(xml)])
        except SystemExit:  # mavgen exits on bad XML
            ok = False
        if ok is False or os.path.getsize(tmp) == 0:
            raise DissectorError(f"mavgen --lang=WLua failed on {xml}:\n{chatter.getvalue()}")
    return path


# --- ports ----------------------------------------------------------------------------------

def port_ranges(ports: Iterable[int]) -> list[tuple[int, int]]:
    """Sorted, merged runs of consecutive ports: [14540, 14541, 14580] -> [(14540, 14541), (14580, 14580)]."""
    runs: list[tuple[int, int]] = []
    for port in sorted(set(ports)):
        if not 0 < port < 65536:
            raise ValueError(f"not a UDP port: {port}")
        if runs and port == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], port)
        else:
            runs.append((port, port))
    if not runs:
        raise ValueError("no ports given")
    return runs


def _range_text(lo: int, hi: int) -> str:
    return str(lo) if lo == hi else f"{lo}-{hi}"


def capture_filter(ports: Iterable[int]) -> str:
    """BPF capture filter for UDP to or from any of `ports`, e.g. "udp and (portrange 14540-14543 or port 14550)"."""
    terms = [f"port {lo}" if lo == hi else f"portrange {lo}-{hi}" for lo, hi in port_ranges(ports)]
    return f"udp and ({' or '.join(terms)})"


def decode_as_args(ports: Iterable[int], lua: Path | str) -> list[str]:
    """tshark/wireshark arguments: load the dissector and decode UDP on `ports` as MAVLink."""
    args = ["-X", f"lua_script:{lua}"]
    for lo, hi in port_ranges(ports):
        args += ["-d", f"udp.port=={_range_text(lo, hi)},{PROTOCOL}"]
    return args


def fleet_ports(count: int, first_index: int = 0, shared: bool = True) -> list[int]:
    """The ports of vehicles first_index..first_index+count-1 on protocol.layout (both sides), plus
    the shared QGroundControl-style link's port."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    ports = []
    for i in range(first_index, first_index + count):
        ports += [layout.gcs_port(i), layout.vehicle_port(i)]
    if shared:
        ports.append(layout.SHARED_LINK_PORT)
    return ports


def parse_ports(text: str) -> list[int]:
    """"14540-14543,14550" -> [14540, 14541, 14542, 14543, 14550]."""
    ports: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f"--ports: expected PORT or LOW-HIGH separated by commas, got {part!r}") from None
        if b < a:
            raise ValueError(f"--ports: empty range {part!r}")
        ports += range(a, b + 1)
    port_ranges(ports)  # validates
    return ports


def command_lines(ports: Iterable[int], lua: Path | str, capture_file: str = "fleet.pcapng",
                  interface: str = "lo") -> dict[str, str]:
    """The shell commands to capture a fleet and to look at the capture with the dissector."""
    ports = list(ports)
    decode = decode_as_args(ports, lua)
    return {
        "capture": shlex.join(["dumpcap", "-i", interface, "-f", capture_filter(ports), "-w", capture_file]),
        "wireshark": shlex.join(["wireshark", *decode, "-r", capture_file]),
        "wireshark_live": shlex.join(["wireshark", *decode, "-i", interface, "-f", capture_filter(ports), "-k"]),
        "tshark": shlex.join(["tshark", "-r", capture_file, *decode, "-Y", f"{PROTOCOL}.msgid == 84"]),
    }


# --- `formation dissector` ------------------------------------------------------------------

HELP = "write the Wireshark MAVLink dissector and print capture/decode commands for the fleet's ports"


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `dissector` on the `formation` command's subparsers."""
    p = subparsers.add_parser("dissector", help=HELP, description=HELP + " (docs/wireshark.md)")
    p.add_argument("--out", help="directory to write the .lua to (default: the cache, "
                                 f"{default_cache_dir()})")
    p.add_argument("--count", type=int, default=4, help="vehicles on the PX4 layout (protocol/layout.py), default 4")
    p.add_argument("--first-index", type=int, default=0, help="index of the first vehicle (sysid = index + 1)")
    p.add_argument("--ports", help="explicit UDP ports instead of the layout, e.g. 14540-14543,14580-14583")
    p.add_argument("--capture-file", default="fleet.pcapng", help="file name used in the printed commands")
    p.set_defaults(fn=cmd_dissector)
    return p


def cmd_dissector(args: argparse.Namespace) -> int:
    try:
        ports = (parse_ports(args.ports) if args.ports
                 else fleet_ports(args.count, args.first_index))
    except ValueError as exc:
        print(f"formation dissector: {exc}", file=sys.stderr)
        return 2
    lua = dissector(Path(args.out) if args.out else None)
    cmds = command_lines(ports, lua, args.capture_file)
    print(f"dissector: {lua}  (pymavlink {pymavlink_version()}, {DIALECT}.xml, MAVLink {WIRE_PROTOCOL})")
    print(f"ports: {', '.join(_range_text(lo, hi) for lo, hi in port_ranges(ports))}")
    print()
    print("# capture the fleet on loopback (Ctrl-C stops; root or `dumpcap` capabilities needed)")
    print(cmds["capture"])
    print("# open the capture (or a ground station's flight.pcap) in Wireshark")
    print(cmds["wireshark"])
    print("# capture and watch live")
    print(cmds["wireshark_live"])
    print("# decode on the command line: every SET_POSITION_TARGET_LOCAL_NED")
    print(cmds["tshark"])
    return 0
