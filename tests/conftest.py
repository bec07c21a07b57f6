import os
import signal
import sys

import pytest
from pathlib import Path

# Tests import the repository's packages and tests.helpers without installation tricks.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# A shell starts a background job (`make test &`, a CI runner without job control) with SIGINT ignored,
# and every child inherits that: the vehicle-sim and gcs processes these tests stop with SIGINT, as an
# operator's Ctrl-C, would then rightly ignore it (protocol/eventloop.stop_signals respects an ignored
# signal, as nohup asks). A handler is reset at exec, so the children start with the default again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
# Likewise `nohup make test` ignores SIGHUP for everything it starts, and the tests of a closed terminal
# would see their processes rightly stay up. The suite itself keeps ignoring hang-ups (a handler that
# does nothing: nohup's intent), its children start with the default.
if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN:
    signal.signal(signal.SIGHUP, lambda signum, frame: None)


@pytest.fixture
def read_with_mavutil():
    """Read a tlog with pymavlink.mavutil, undoing the process-wide state that reading changes.

    On a MAVLink 2 tlog mavutil sets os.environ["MAVLINK20"] and swaps its module-global
    dialect; left behind, that would change how later tests in this process decode.
    """
    from pymavlink import mavutil

    saved_env = os.environ.get("MAVLINK20")
    saved_dialect = (mavutil.mavlink, mavutil.current_dialect)

    def read(path: Path) -> list:
        conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        try:
            msgs = []
            while (msg := conn.recv_match(blocking=False)) is not None:
                msgs.append(msg)
            return msgs
        finally:
            conn.close()

    yield read
    mavutil.mavlink, mavutil.current_dialect = saved_dialect
    if saved_env is None:
        os.environ.pop("MAVLINK20", None)
    else:
        os.environ["MAVLINK20"] = saved_env


# Markers by folder (tests/<layer>/): `pytest -m "not system"` leaves out the real-time, tshark, MAVProxy,
# MAVSDK and install tests; `pytest -m gcs` runs one layer.
LAYERS = ("protocol", "vehicle_sim", "gcs", "tools", "system")


def pytest_collection_modifyitems(config, items):
    tests_dir = Path(__file__).resolve().parent
    for item in items:
        parts = Path(item.fspath).resolve().relative_to(tests_dir).parts
        if len(parts) > 1 and parts[0] in LAYERS:
            item.add_marker(parts[0])
