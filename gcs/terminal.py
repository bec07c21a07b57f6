"""Standard output and error on a terminal that goes away (window closed, SSH session dropped).

After a hang-up the kernel fails every write to that terminal with EIO. A run that is still landing
its fleet must not die of its own progress lines, so on SIGHUP the streams that were terminals when
the run began and are no longer (a hung-up terminal refuses even the "is this a terminal" ioctl)
are pointed at /dev/null: later writes, the interpreter's last flush at exit included, succeed and
go nowhere. The run directory's logs and summary.json are the record of what followed.
"""
from __future__ import annotations

import os

STDOUT_STDERR = (1, 2)


def _isatty(fd: int) -> bool:
    try:
        return os.isatty(fd)
    except OSError:
        return False


class TerminalStreams:
    """Which of the given file descriptors were terminals at construction time."""

    def __init__(self, fds: tuple[int, ...] = STDOUT_STDERR) -> None:
        self.terminal_fds = [fd for fd in fds if _isatty(fd)]

    def release_hung_up(self) -> list[int]:
        """Point every one whose terminal has hung up at /dev/null; returns those descriptors.
        A terminal that is still there (SIGHUP sent by hand) keeps its output."""
        gone = [fd for fd in self.terminal_fds if not _isatty(fd)]
        if gone:
            null = os.open(os.devnull, os.O_WRONLY)
            try:
                for fd in gone:
                    os.dup2(null, fd)
            finally:
                os.close(null)
            self.terminal_fds = [fd for fd in self.terminal_fds if fd not in gone]
        return gone
