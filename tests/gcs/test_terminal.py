"""gcs.terminal on a real pseudo-terminal: once it hangs up, its streams go to /dev/null."""
import errno
import os

import pytest

from gcs.terminal import Terminal


def test_a_hung_up_terminal_is_replaced_by_dev_null_and_a_live_one_is_kept():
    master, slave = os.openpty()
    other_master, other_slave = os.openpty()
    try:
        streams = Terminal((slave, other_slave))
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


def test_one_hang_up_is_one_sighup_and_by_hand_each_counts():
    master, slave = os.openpty()
    try:
        term = Terminal((slave,))
        assert term.on_sighup() and term.on_sighup()  # kill -HUP by hand, terminal still there: each is news
        os.close(master)
        master = None
        assert term.on_sighup() and term.hung_up  # the hang-up itself
        assert not term.on_sighup() and not term.on_sighup()  # its echoes (the shell's, the kernel's)
    finally:
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)
