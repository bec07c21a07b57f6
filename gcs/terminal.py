"""The run's terminal going away (window closed, SSH session dropped), and the SIGHUPs that say so.

After a hang-up the kernel fails every write to that terminal with EIO. A run that is still landing
its fleet must not die of its own progress lines, so the streams that were terminals when the run
began and are no longer (a hung-up terminal refuses even the "is this a terminal" ioctl) are pointed
at /dev/null: later writes, the interpreter's last flush at exit included, succeed and go nowhere.
The run directory's logs and summary.json are the record of what followed.

One hang-up arrives as several SIGHUPs: an interactive shell passes its own on to its jobs, and when
the shell then exits the kernel sends the terminal's foreground process group another. Only the
first stands for the hang-up; the others are echoes of it, not a second request.
"""
from __future__ import annotations

import os

STDOUT_STDERR = (1, 2)


def _isatty(fd: int) -> bool:
    try:
        return os.isatty(fd)
    except OSError:
        return False


def has_controlling_terminal() -> bool:
    """Whether this process has a controlling terminal that is still there (after a hang-up the
    kernel detaches the whole session from it: opening /dev/tty then fails with ENXIO)."""
    try:
        os.close(os.open("/dev/tty", os.O_RDWR | os.O_NOCTTY))
    except OSError:
        return False
    return True


class Terminal:
    """What the process had of a terminal when this was made: a controlling terminal, and which of
    the given descriptors (stdout, stderr) were terminals."""

    def __init__(self, fds: tuple[int, ...] = STDOUT_STDERR) -> None:
        self.terminal_fds = [fd for fd in fds if _isatty(fd)]
        self.had_controlling_terminal = has_controlling_terminal()
        self.hung_up = False

    def on_sighup(self) -> bool:
        """Call on every SIGHUP. Points the descriptors whose terminal hung up at /dev/null. True when
        this SIGHUP is news (the first of a hang-up, or one sent by hand to a run whose terminal is
        still there); False for the echoes of a hang-up already seen."""
        if self.hung_up:
            return False
        gone = self.release_hung_up()
        if gone or (self.had_controlling_terminal and not has_controlling_terminal()):
            self.hung_up = True
        return True

    def release_hung_up(self) -> list[int]:
        """Point every descriptor whose terminal has hung up at /dev/null; returns those descriptors.
        A terminal that is still there keeps its output."""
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
