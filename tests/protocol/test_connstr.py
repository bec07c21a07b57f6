"""Connection strings (protocol/connstr.py): every accepted spelling and every refusal, with its message."""
from __future__ import annotations

import re

import pytest

from protocol.connstr import ConnectionSpec, ConnectionStringError, parse_connection


@pytest.mark.parametrize("text, kind, host, port, bind", [
    # listen (the GCS side of PX4's API link); "udp" means the same, as in pymavlink
    ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540, None),
    ("udpin:127.0.0.1:14550", "udpin", "127.0.0.1", 14550, None),
    ("udp:0.0.0.0:14540", "udpin", "0.0.0.0", 14540, None),
    ("udpin:127.0.0.1:0", "udpin", "127.0.0.1", 0, None),  # ephemeral port: fine for a listener
    ("udpin::14540", "udpin", "0.0.0.0", 14540, None),  # empty host = all interfaces
    # send to a fixed peer
    ("udpout:127.0.0.1:14580", "udpout", "127.0.0.1", 14580, None),
    ("udpout:127.0.0.1:14540?bind=127.0.0.1:14580", "udpout", "127.0.0.1", 14540, ("127.0.0.1", 14580)),
    ("udpout:127.0.0.1:14540?bind=127.0.0.1:0", "udpout", "127.0.0.1", 14540, ("127.0.0.1", 0)),
    ("udpout:127.0.0.1:14540?bind=:14581", "udpout", "127.0.0.1", 14540, ("0.0.0.0", 14581)),
    ("udpout:localhost:14540", "udpout", "localhost", 14540, None),
    # TCP client (ArduPilot SITL)
    ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760, None),
    ("tcp:localhost:5762", "tcp", "localhost", 5762, None),
    # scheme://host:port
    ("udp://:14540", "udpin", "0.0.0.0", 14540, None),  # listen on all interfaces
    ("udp://127.0.0.1:14550", "udpin", "127.0.0.1", 14550, None),
    ("udpin://0.0.0.0:14541", "udpin", "0.0.0.0", 14541, None),
    ("udpout://127.0.0.1:14580", "udpout", "127.0.0.1", 14580, None),
    ("udpout://127.0.0.1:14540?bind=127.0.0.1:14580", "udpout", "127.0.0.1", 14540, ("127.0.0.1", 14580)),
    ("tcp://127.0.0.1:5760", "tcp", "127.0.0.1", 5760, None),
    # case of the scheme, port limits, bracketed IPv6
    ("UDPIN:0.0.0.0:14540", "udpin", "0.0.0.0", 14540, None),
    ("TCP://127.0.0.1:5760", "tcp", "127.0.0.1", 5760, None),
    ("udpout:127.0.0.1:65535", "udpout", "127.0.0.1", 65535, None),
    ("udpout:127.0.0.1:1", "udpout", "127.0.0.1", 1, None),
    ("udpin:[::1]:14540", "udpin", "::1", 14540, None),
    ("tcp:[::1]:5760", "tcp", "::1", 5760, None),
])
def test_accepted_forms(text, kind, host, port, bind):
    spec = parse_connection(text)
    assert spec == ConnectionSpec(kind, host, port, bind)
    assert (spec.kind, spec.host, spec.port, spec.bind) == (kind, host, port, bind)
    assert spec.address == (host, port)
    # str() is the canonical spelling and parses back to the same spec
    assert parse_connection(str(spec)) == spec


@pytest.mark.parametrize("text, canonical", [
    ("udp://:14540", "udpin:0.0.0.0:14540"),
    ("udp:0.0.0.0:14540", "udpin:0.0.0.0:14540"),
    ("udpout://127.0.0.1:14540?bind=127.0.0.1:14580", "udpout:127.0.0.1:14540?bind=127.0.0.1:14580"),
    ("tcp://127.0.0.1:5760", "tcp:127.0.0.1:5760"),
])
def test_canonical_spelling(text, canonical):
    assert str(parse_connection(text)) == canonical


def test_spec_is_immutable_and_hashable():
    spec = parse_connection("udpout:127.0.0.1:14540?bind=127.0.0.1:14580")
    with pytest.raises(AttributeError):
        spec.port = 1  # type: ignore[misc]
    assert {spec: 1}[parse_connection("udpout://127.0.0.1:14540?bind=127.0.0.1:14580")] == 1


UNKNOWN = ("unknown connection type; use udpin:HOST:PORT, udpout:HOST:PORT[?bind=HOST:PORT], "
           "tcp:HOST:PORT or tcpin:HOST:PORT")


@pytest.mark.parametrize("text, message", [
    # unknown scheme / no scheme
    ("serial:/dev/ttyUSB0:57600", f"'serial:/dev/ttyUSB0:57600': {UNKNOWN}"),
    ("udpbcast:0.0.0.0:14550", f"'udpbcast:0.0.0.0:14550': {UNKNOWN}"),
    ("http://127.0.0.1:80", f"'http://127.0.0.1:80': {UNKNOWN}"),
    ("127.0.0.1:14550", f"'127.0.0.1:14550': {UNKNOWN}"),
    ("udpin", f"'udpin': {UNKNOWN}"),
    ("", f"'': {UNKNOWN}"),
    # missing port
    ("udpin:127.0.0.1", "'udpin:127.0.0.1': expected HOST:PORT after the scheme, got '127.0.0.1'"),
    ("tcp://localhost", "'tcp://localhost': expected HOST:PORT after the scheme, got 'localhost'"),
    ("udpout:", "'udpout:': expected HOST:PORT after the scheme, got ''"),
    ("udpin:127.0.0.1:", "'udpin:127.0.0.1:': port '' is not a number"),
    # non-numeric port
    ("udpin:0.0.0.0:abc", "'udpin:0.0.0.0:abc': port 'abc' is not a number"),
    ("udpout:127.0.0.1:14540x", "'udpout:127.0.0.1:14540x': port '14540x' is not a number"),
    ("udpout:127.0.0.1:14.5", "'udpout:127.0.0.1:14.5': port '14.5' is not a number"),
    ("udpout:127.0.0.1:14540?bind=127.0.0.1:any",
     "'udpout:127.0.0.1:14540?bind=127.0.0.1:any': port 'any' is not a number"),
    # port out of range
    ("udpin:0.0.0.0:65536", "'udpin:0.0.0.0:65536': port 65536 is outside 0..65535"),
    ("udpout:127.0.0.1:14540?bind=127.0.0.1:70000",
     "'udpout:127.0.0.1:14540?bind=127.0.0.1:70000': port 70000 is outside 0..65535"),
    # ?bind= (or any option) on something other than udpout
    ("udpin:0.0.0.0:14540?bind=127.0.0.1:14580",
     "'udpin:0.0.0.0:14540?bind=127.0.0.1:14580': only udpout takes an option, ?bind=HOST:PORT"),
    ("udp://:14540?bind=127.0.0.1:14580",
     "'udp://:14540?bind=127.0.0.1:14580': only udpout takes an option, ?bind=HOST:PORT"),
    ("tcp:127.0.0.1:5760?bind=127.0.0.1:5761",
     "'tcp:127.0.0.1:5760?bind=127.0.0.1:5761': only udpout takes an option, ?bind=HOST:PORT"),
    ("udpout:127.0.0.1:14540?port=14580",
     "'udpout:127.0.0.1:14540?port=14580': only udpout takes an option, ?bind=HOST:PORT"),
    ("udpout:127.0.0.1:14540?bind", "'udpout:127.0.0.1:14540?bind': expected HOST:PORT after the scheme, got ''"),
    # udpout / tcp need a concrete destination
    ("udpout:0.0.0.0:14540", "'udpout:0.0.0.0:14540': udpout needs a concrete destination host and port"),
    ("udpout::14540", "'udpout::14540': udpout needs a concrete destination host and port"),
    ("udpout://:14540", "'udpout://:14540': udpout needs a concrete destination host and port"),
    ("udpout:127.0.0.1:0", "'udpout:127.0.0.1:0': udpout needs a concrete destination host and port"),
    ("tcp:0.0.0.0:5760", "'tcp:0.0.0.0:5760': tcp needs a concrete destination host and port"),
    ("tcp:127.0.0.1:0", "'tcp:127.0.0.1:0': tcp needs a concrete destination host and port"),
])
def test_errors_name_the_string_and_the_problem(text, message):
    with pytest.raises(ConnectionStringError, match=f"^{re.escape(message)}$"):
        parse_connection(text)


def test_errors_are_value_errors():
    with pytest.raises(ValueError):
        parse_connection("udpout:0.0.0.0:14540")
    assert issubclass(ConnectionStringError, ValueError)


def test_negative_port_is_refused():
    with pytest.raises(ConnectionStringError, match=re.escape("'tcp:127.0.0.1:-1': port ") + ".*-1"):
        parse_connection("tcp:127.0.0.1:-1")


@pytest.mark.parametrize("port_text", ["1_4540", "+14540", "\uff11\uff14\uff15\uff14\uff10"])
def test_port_must_be_plain_decimal_digits(port_text):
    """A port is ASCII decimal digits; int() also takes '1_4540' (= 14540), '+14540' and full-width digits."""
    text = f"udpin:0.0.0.0:{port_text}"
    with pytest.raises(ConnectionStringError, match=re.escape(f"{text!r}: port {port_text!r} is not a number")):
        parse_connection(text)
