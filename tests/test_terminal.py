"""gcs.terminal on a real pseudo-terminal: once it hangs up, its streams go to /dev/null."""
import errno
import os

import pytest

from gcs.terminal import TerminalStreams


def test_a_hung_up_terminal_is_replaced_by_dev_null_and_a_live_one_is_kept():
    master, slave = os.openpty()
    other_master, other_slave = os.openpty()
    try:
        streams = TerminalStreams((slave, other_slave))
        assert streams.terminal_fds == [slave, other_slave]
        assert streams.release_hung_up() == []  # SIGHUP by hand: both terminals are still there
        os.close(master)  # the window closes: the kernel hangs the slave side up
        master = None
        with pytest.raises(OSError) as exc:
            os.write(slave, b"x")
        assert exc.value.errno == errno.EIO
        assert streams.release_hung_up() == [slave]
        assert os.write(slave, b"progress line\n") == 14  # /dev/null takes it
        assert os.isatty(other_slave) and streams.terminal_fds == [other_slave]
    finally:
        for fd in (master, slave, other_master, other_slave):
            if fd is not None:
                os.close(fd)
