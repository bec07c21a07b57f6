"""One error policy for a run's log writers: a log that cannot be written (disk full, I/O error)
stops that log, not the flight.

The first OSError of a log is recorded and reported once through `on_failure(name, exc)` (the
run then lands the fleet and ends with a clear message); later writes to that log are dropped.
Closing a failed log swallows the error it raises again (its buffer can never be flushed)."""
from __future__ import annotations

from collections import Counter
from typing import Any, Callable


class LogGuard:
    def __init__(self, on_failure: Callable[[str, OSError], None] | None = None) -> None:
        self.on_failure = on_failure
        self.failures: list[tuple[str, OSError]] = []
        self.dropped: Counter[str] = Counter()  # writes not attempted after a log failed
        self._failed: set[str] = set()  # names in failures: asked on every write

    def failed(self, name: str) -> bool:
        return name in self._failed

    def call(self, name: str, fn: Callable, *args: Any) -> Any:
        if name in self._failed:
            self.dropped[name] += 1
            return None
        try:
            return fn(*args)
        except OSError as exc:
            self.fail(name, exc)
            return None

    def fail(self, name: str, exc: OSError) -> None:
        if self.failed(name):
            return
        self.failures.append((name, exc))
        self._failed.add(name)
        if self.on_failure is not None:
            self.on_failure(name, exc)

    def close(self, name: str, closer: Callable[[], None]) -> None:
        try:
            closer()
        except OSError as exc:
            self.fail(name, exc)  # a no-op if writing had already failed

    def wrap(self, name: str, writer, repair: Callable[[Any], Any] | None = None):
        """`writer` with write/flush behind this guard (e.g. a TlogWriter handed to the links).
        repair(writer.path) runs after closing a log that failed (e.g. trim a partial last record)."""
        return _Guarded(self, name, writer, repair)

    def report(self) -> list[dict]:
        return [{"log": name, "errno": exc.errno, "error": exc.strerror or str(exc),
                 "dropped_writes": self.dropped[name]} for name, exc in self.failures]


class _Guarded:
    def __init__(self, guard: LogGuard, name: str, target, repair=None) -> None:
        self._guard, self._name, self._target, self._repair = guard, name, target, repair

    def write(self, *args: Any) -> None:
        self._guard.call(self._name, self._target.write, *args)

    def write_frame(self, t_unix_s: float, frame: bytes) -> None:
        # LogGuard.call, unrolled: this runs once per packet of the run.
        guard, name = self._guard, self._name
        if name in guard._failed:
            guard.dropped[name] += 1
            return
        try:
            self._target.write_frame(t_unix_s, frame)
        except OSError as exc:
            guard.fail(name, exc)

    def flush(self, *args: Any) -> None:
        self._guard.call(self._name, self._target.flush, *args)

    def close(self) -> None:
        self._guard.close(self._name, self._target.close)
        if self._repair is not None and self._guard.failed(self._name):
            repair, self._repair = self._repair, None
            try:
                repair(self._target.path)
            except OSError:
                pass  # the log stays as the disk left it

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._target, attr)


def flush_all(*logs) -> None:
    """Flush every log given (None skipped): run-record tables, tlog, pcap. Called before a run's
    summary says how it ended, so that a failing last write is in it."""
    for log in logs:
        if log is not None:
            log.flush()
