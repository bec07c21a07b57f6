"""A lifeline from a parent process to a child it starts: the child learns that the parent is gone,
however it went (kill -9 included), without polling.

The parent makes a pipe, hands the read end to the child (Popen `pass_fds` and an option naming the
descriptor) and keeps the only write end, never writing to it. When the parent dies the kernel
closes that end and the child's read end reports end of file. (PR_SET_PDEATHSIG would need ctypes
and fires when the parent *thread* ends; a pipe names no thread.) Both ends are created
non-inheritable, so no other child of the parent holds the write end open; a child forked without
exec (multiprocessing's "fork") would, and would keep the line alive while it lives.

    parent:  line = Lifeline()
             proc = subprocess.Popen([..., "--lifeline-fd", str(line.child_fd)], pass_fds=[line.child_fd])
             line.started()          # the child has its copy
             ...
             line.cut()              # after the child has been reaped (or to tell it to go now)
    child:   watch(loop, fd, on_gone)
"""
from __future__ import annotations

import asyncio
import os
import stat
from typing import Callable


class Lifeline:
    """The parent's side."""

    def __init__(self) -> None:
        self.child_fd, self._write_fd = os.pipe()
        self._child_fd_open = True

    def started(self) -> None:
        """The child has been started with child_fd: close our copy of the read end."""
        if self._child_fd_open:
            os.close(self.child_fd)
            self._child_fd_open = False

    def cut(self) -> None:
        """Close the write end: the child sees end of file now, as if we had died. Idempotent."""
        self.started()
        if self._write_fd is not None:
            os.close(self._write_fd)
            self._write_fd = None


def check_fd(fd: int) -> None:
    """Raise ValueError, with what to do, unless `fd` is an open pipe (the read end handed to us)."""
    try:
        mode = os.fstat(fd).st_mode
    except OSError as exc:
        raise ValueError(f"--lifeline-fd {fd}: not an open file descriptor ({exc.strerror}); the parent must "
                         f"pass the read end of a pipe (subprocess.Popen pass_fds)") from None
    if not stat.S_ISFIFO(mode):
        raise ValueError(f"--lifeline-fd {fd}: not a pipe; the parent must pass the read end of a pipe whose "
                         f"write end only it holds")


def watch(loop: asyncio.AbstractEventLoop, fd: int, on_gone: Callable[[], None]) -> Callable[[], None]:
    """Call on_gone() once, on the loop, when the write end of pipe `fd` is closed everywhere (the
    parent is gone; at once if it already is). Returns a function that stops watching."""
    check_fd(fd)
    os.set_blocking(fd, False)

    def readable() -> None:
        try:
            if os.read(fd, 512):
                return  # nobody should write; bytes are not a goodbye
        except BlockingIOError:
            return
        except OSError:
            pass  # an error on our end: no parent to hear from either
        stop()
        on_gone()

    def stop() -> None:
        loop.remove_reader(fd)

    loop.add_reader(fd, readable)
    return stop
