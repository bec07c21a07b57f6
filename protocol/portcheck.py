"""Is a UDP port free, and if not, which process holds it.

A command that starts vehicles and a ground station checks their ports before it starts anything:
vehicles left over from another run still answer on them, and a ground station that found them
would fly them. Binding is the test (our links bind without SO_REUSEADDR, so a port someone holds
refuses us exactly as it would refuse the run); /proc names the holder where Linux lets us see it
(another user's processes hide their file descriptors).
"""
from __future__ import annotations

import errno
import os
import socket
from dataclasses import dataclass
from pathlib import Path

COMMAND_MAX_CHARS = 80  # a holder's command line is cut to this in messages


@dataclass(frozen=True)
class PortHolder:
    pid: int
    command: str  # its command line, arguments joined by spaces, program name without its directory


def udp_port_free(host: str, port: int) -> bool:
    """True when a UDP socket can bind (host, port) now; raises OSError for other failures (bad address)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return False
            raise
    return True


def udp_port_holders(port: int, proc: Path = Path("/proc")) -> list[PortHolder]:
    """The processes with a UDP socket bound to `port` (any address) that /proc shows us; [] when
    it shows none (not Linux, another user's process, or the holder has just gone)."""
    inodes = set()
    for table in ("net/udp", "net/udp6"):
        try:
            rows = (proc / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            fields = row.split()  # sl local_address rem_address st tx:rx tr:when retrnsmt uid timeout inode
            if len(fields) > 9 and int(fields[1].rpartition(":")[2], 16) == port:
                inodes.add(f"socket:[{fields[9]}]")
    holders = []
    if not inodes:
        return holders
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if any(os.readlink(fd) in inodes for fd in (entry / "fd").iterdir()):
                holders.append(PortHolder(int(entry.name), _command(entry)))
        except OSError:  # not ours to look into, or gone meanwhile
            continue
    return holders


def _command(entry: Path) -> str:
    argv = [a for a in (entry / "cmdline").read_bytes().decode(errors="replace").split("\0") if a]
    if not argv:
        return "?"
    text = " ".join([os.path.basename(argv[0])] + argv[1:])
    return text if len(text) <= COMMAND_MAX_CHARS else text[:COMMAND_MAX_CHARS - 1] + "…"


def describe_holder(port: int) -> str:
    """' by pid 1234 (python -m vehicle_sim ...)' for a message, or '' when /proc does not say."""
    holders = udp_port_holders(port)
    if not holders:
        return ""
    first = holders[0]
    more = f" and {len(holders) - 1} more" if len(holders) > 1 else ""
    return f" by pid {first.pid} ({first.command}){more}"
