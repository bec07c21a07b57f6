"""tshark and dumpcap for the tests: decode capture files to rows of fields, capture live on loopback.

tshark and dumpcap are required, not optional: CI installs them (`make system-deps`), so a missing
binary fails the test instead of skipping it. What may legitimately be missing is the right to
capture (not root, no capabilities on dumpcap): live captures skip with the reason then.
"""
from __future__ import annotations

import os
import re
import select
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import pytest

from tools.wireshark import capture_filter, decode_as_args

# Wireshark does not validate IP/UDP checksums unless asked.
CHECKSUM_PREFS = ["-o", "ip.check_checksum:TRUE", "-o", "udp.check_checksum:TRUE"]
CHECKSUM_GOOD = "1"   # ip.checksum.status / udp.checksum.status: 0 bad, 1 good, 2 unverified
AGGREGATOR = "|"      # joins the values of a field that occurs more than once in a frame


def _exe(name: str) -> str:
    exe = shutil.which(name)
    if exe is None:
        pytest.fail(f"{name} is not installed: run `make system-deps` (apt-get install tshark)")
    return exe


def tshark(*args: str) -> str:
    """Run tshark and return stdout; fail (not skip) if it is missing, CI installs it."""
    proc = subprocess.run([_exe("tshark"), *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, f"tshark {' '.join(args)} failed ({proc.returncode}): {proc.stderr}"
    return proc.stdout


def fields(path: Path, names: Sequence[str], *, display_filter: str | None = None, checksums: bool = False,
           extra: Sequence[str] = ()) -> list[dict[str, str]]:
    """One dict per frame of `path`: field name -> tshark's text ("" if absent; repeated values joined by "|")."""
    args = ["-r", str(path), *(CHECKSUM_PREFS if checksums else []), *extra,
            "-T", "fields", "-E", "separator=/t", "-E", "occurrence=a", "-E", f"aggregator={AGGREGATOR}"]
    if display_filter is not None:
        args += ["-Y", display_filter]
    for name in names:
        args += ["-e", name]
    rows = [line.split("\t") for line in tshark(*args).splitlines()]
    assert all(len(row) == len(names) for row in rows), rows[:5]
    return [dict(zip(names, row)) for row in rows]


def frame_numbers(path: Path, display_filter: str, *, checksums: bool = True, extra: Sequence[str] = ()) -> list[int]:
    out = tshark("-r", str(path), *(CHECKSUM_PREFS if checksums else []), *extra, "-Y", display_filter,
                 "-T", "fields", "-e", "frame.number")
    return [int(line) for line in out.split()]


def mavlink_fields(path: Path, lua: Path, ports: Iterable[int], names: Sequence[str], **kw) -> list[dict[str, str]]:
    """`fields` with the generated MAVLink dissector loaded and UDP on `ports` decoded as MAVLink."""
    return fields(path, names, extra=decode_as_args(ports, lua), **kw)


def epoch_to_us(text: str) -> int:
    """tshark's frame.time_epoch ("1700000000.123456000") as integer µs, without going through float."""
    seconds, _, fraction = text.partition(".")
    nanoseconds = int(fraction.ljust(9, "0"))
    assert nanoseconds % 1000 == 0, text
    return int(seconds) * 1_000_000 + nanoseconds // 1000


# --- live capture ---------------------------------------------------------------------------

@dataclass(frozen=True)
class CaptureStats:
    captured: int   # packets dumpcap wrote
    received: int   # packets the kernel handed to the capture
    dropped: int    # packets the kernel dropped before dumpcap could read them


_NO_PERMISSION = re.compile(r"permission|not permitted|privileges|capabilit", re.IGNORECASE)


class LiveCapture:
    """dumpcap on `interface` with a BPF filter for `ports`, writing pcapng to `path`.

    dumpcap says "Capturing on ..." a few tens of ms before its filter really sees packets (measured:
    the first two of a burst of datagrams 10 ms apart were missed), so `start(probe)` also sends
    probe datagrams (`probe()` sends one to a filtered port) until dumpcap counts one ("Packets: N"
    on stderr). Machines that do not let us capture skip the test. `stop()` sends SIGINT, as Ctrl-C
    would, so dumpcap flushes and closes the file, and returns its packet counts."""

    PROBE_EVERY_S = 0.02

    def __init__(self, path: Path, ports: Iterable[int], interface: str = "lo") -> None:
        self.path = Path(path)
        self.filter = capture_filter(ports)
        self.interface = interface
        self.proc: subprocess.Popen | None = None
        self.stats: CaptureStats | None = None
        self.probes_sent = 0
        self._stderr = b""

    def _read_stderr_until(self, needle: bytes, timeout_s: float) -> bool:
        """Read dumpcap's stderr until `needle` shows up (True) or `timeout_s` passes (False); EOFError if it exits."""
        deadline = time.monotonic() + timeout_s
        fd = self.proc.stderr.fileno()
        while needle not in self._stderr:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    raise EOFError(self._stderr.decode(errors="replace"))
                self._stderr += chunk
        return True

    def start(self, probe: Callable[[], None] | None = None, timeout_s: float = 15.0) -> "LiveCapture":
        exe = _exe("dumpcap")
        self.proc = subprocess.Popen([exe, "-i", self.interface, "-f", self.filter, "-w", str(self.path)],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            if not self._read_stderr_until(b"Capturing on", timeout_s):
                raise TimeoutError(f"dumpcap did not start capturing within {timeout_s} s: {self._stderr!r}")
            if probe is not None:
                deadline = time.monotonic() + timeout_s
                while True:
                    probe()
                    self.probes_sent += 1
                    if self._read_stderr_until(b"Packets: ", self.PROBE_EVERY_S):
                        break
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"dumpcap captured none of {self.probes_sent} probes "
                                           f"(filter {self.filter!r}) within {timeout_s} s")
        except EOFError as exc:
            self.proc.wait(timeout=5)
            message = str(exc).strip() or f"exit status {self.proc.returncode}"
            if _NO_PERMISSION.search(message):
                pytest.skip(f"dumpcap cannot capture on {self.interface} here (needs root or "
                            f"CAP_NET_RAW+CAP_NET_ADMIN on dumpcap): {message}")
            pytest.fail(f"dumpcap -i {self.interface} -f {self.filter!r} did not start: {message}")
        except BaseException:
            self.proc.kill()
            self.proc.wait()
            raise
        return self

    def _packets_reported(self) -> int:
        found = re.findall(rb"Packets: (\d+)", self._stderr)
        return int(found[-1]) if found else 0

    def drain(self, probe: Callable[[], None], timeout_s: float = 15.0) -> None:
        """Wait until dumpcap has taken in everything sent so far: send one probe at a time and
        wait for dumpcap's packet count (reported about once a second) to move; once a probe moves
        it by exactly one, nothing else was queued (loopback delivers in order), so every packet
        sent before that probe is in the capture."""
        deadline = time.monotonic() + timeout_s
        before = self._packets_reported()
        while True:
            probe()
            self.probes_sent += 1
            fd = self.proc.stderr.fileno()
            while self._packets_reported() == before:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"dumpcap did not count the closing probe within {timeout_s} s")
                if select.select([fd], [], [], left)[0]:
                    chunk = os.read(fd, 4096)
                    if not chunk:
                        raise EOFError(self._stderr.decode(errors="replace"))
                    self._stderr += chunk
            after = self._packets_reported()
            if after == before + 1:
                return
            before = after

    def stop(self, probe: Callable[[], None] | None = None) -> CaptureStats:
        """End the capture; with `probe` (sending to a filtered port nothing else uses), first make
        sure dumpcap has caught up with everything already sent (see `drain`)."""
        if self.stats is not None:
            return self.stats
        assert self.proc is not None, "capture not started"
        if probe is not None:
            self.drain(probe)
        self.proc.send_signal(signal.SIGINT)
        _, err = self.proc.communicate(timeout=15)
        text = (self._stderr + err).decode(errors="replace")
        assert self.proc.returncode == 0, f"dumpcap exited with {self.proc.returncode}: {text}"
        captured = re.search(r"Packets captured: (\d+)", text)
        counts = re.search(r"received/dropped on interface '[^']*': (\d+)/(\d+)", text)
        assert captured and counts, f"unexpected dumpcap report: {text}"
        self.stats = CaptureStats(int(captured.group(1)), int(counts.group(1)), int(counts.group(2)))
        return self.stats

    def close(self) -> None:
        """Stop if still running (on the way out of a failed test)."""
        if self.proc is not None and self.proc.poll() is None:
            self.stop()
