"""Connection strings, in the forms users know from pymavlink, MAVProxy and MAVSDK.

    udpin:0.0.0.0:14540        listen; reply to whoever sends (the GCS side of PX4's API link)
    udp:0.0.0.0:14540          same as udpin (pymavlink's meaning)
    udpout:127.0.0.1:14580     send to a fixed peer from an ephemeral port
    udpout:127.0.0.1:14540?bind=127.0.0.1:14580
                               send to a fixed peer from a fixed local port (a PX4-style vehicle)
    tcp:127.0.0.1:5760         TCP client (how ArduPilot SITL is reached)
    tcpin:127.0.0.1:5760       TCP server, any number of clients (what ArduPilot SITL's SERIAL0 is)

The `scheme://host:port` spelling is accepted too (`udp://:14540` listens on all interfaces).
"""
from __future__ import annotations

from dataclasses import dataclass

_SCHEMES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}


class ConnectionStringError(ValueError):
    pass


@dataclass(frozen=True)
class ConnectionSpec:
    kind: str  # "udpin" | "udpout" | "tcp" | "tcpin"
    host: str
    port: int
    bind: tuple[str, int] | None = None  # local address for udpout

    @property
    def address(self) -> tuple[str, int]:
        return (self.host, self.port)

    def __str__(self) -> str:
        text = f"{self.kind}:{self.host}:{self.port}"
        return text + (f"?bind={self.bind[0]}:{self.bind[1]}" if self.bind else "")


def _host_port(text: str, original: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        raise ConnectionStringError(f"{original!r}: expected HOST:PORT after the scheme, got {text!r}")
    host = host.strip("[]") or "0.0.0.0"
    if not (port.isascii() and port.isdigit()):
        raise ConnectionStringError(f"{original!r}: port {port!r} is not a number")
    port_n = int(port)
    if not 0 <= port_n <= 65535:
        raise ConnectionStringError(f"{original!r}: port {port_n} is outside 0..65535")
    return host, port_n


def parse_connection(text: str) -> ConnectionSpec:
    original = text
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, sep, rest = text.partition(":")
    if not sep or scheme.lower() not in _SCHEMES:
        raise ConnectionStringError(
            f"{original!r}: unknown connection type; use udpin:HOST:PORT, udpout:HOST:PORT[?bind=HOST:PORT], "
            "tcp:HOST:PORT or tcpin:HOST:PORT")
    kind = _SCHEMES[scheme.lower()]
    rest, _, query = rest.partition("?")
    host, port = _host_port(rest, original)
    bind = None
    if query:
        key, _, value = query.partition("=")
        if key != "bind" or kind != "udpout":
            raise ConnectionStringError(f"{original!r}: only udpout takes an option, ?bind=HOST:PORT")
        bind = _host_port(value, original)
    if kind in ("udpout", "tcp") and (host in ("0.0.0.0", "::") or port == 0):
        raise ConnectionStringError(f"{original!r}: {kind} needs a concrete destination host and port")
    return ConnectionSpec(kind, host, port, bind)
