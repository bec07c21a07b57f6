"""COMMAND_LONG / COMMAND_INT with COMMAND_ACK matching, retries and timeouts (MAVLink command protocol).

A sender may have one command of a given id in flight per target; it is resent (COMMAND_LONG with
`confirmation` incremented) when no ACK arrives within `timeout_s`, and reported timed out after
`retries` resends. MAV_RESULT_IN_PROGRESS extends the wait without resending.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .codec import mavlink

_OUTCOME_OF_RESULT = {
    mavlink.MAV_RESULT_ACCEPTED: "accepted",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily_rejected",
    mavlink.MAV_RESULT_DENIED: "denied",
    mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
    mavlink.MAV_RESULT_FAILED: "failed",
    mavlink.MAV_RESULT_IN_PROGRESS: "in_progress",
    mavlink.MAV_RESULT_COMMAND_LONG_ONLY: "command_long_only",
    mavlink.MAV_RESULT_COMMAND_INT_ONLY: "command_int_only",
}


@dataclass(frozen=True)
class CommandResult:
    command: int
    target_system: int
    target_component: int
    outcome: str  # accepted, denied, ..., timed_out, cancelled
    mav_result: int | None  # the ACK's MAV_RESULT, None if there was no final ACK
    attempts: int
    elapsed_s: float  # first send to final ACK (or to giving up)
    progress: int | None = None
    result_param2: int | None = None

    @property
    def accepted(self) -> bool:
        return self.outcome == "accepted"


# Builds the message for attempt number `attempt` (0 for the first send).
MessageFactory = Callable[[int], mavlink.MAVLink_message]


class PendingCommand:
    """Handle for one command in flight; `result` is set once it is finished."""

    __slots__ = ("command", "target_system", "target_component", "factory", "sent_at_s", "deadline_s",
                 "timeout_s", "attempts", "progress", "result", "_callbacks")

    def __init__(self, command: int, target_system: int, target_component: int, factory: MessageFactory,
                 now: float, timeout_s: float) -> None:
        self.command = command
        self.target_system = target_system
        self.target_component = target_component
        self.factory = factory
        self.sent_at_s = now
        self.timeout_s = timeout_s  # per attempt
        self.deadline_s = now + timeout_s
        self.attempts = 1
        self.progress: int | None = None
        self.result: CommandResult | None = None
        self._callbacks: list[Callable[[CommandResult], None]] = []

    @property
    def done(self) -> bool:
        return self.result is not None

    def add_done_callback(self, fn: Callable[[CommandResult], None]) -> None:
        if self.result is not None:
            fn(self.result)
        else:
            self._callbacks.append(fn)

    def _finish(self, outcome: str, now: float, mav_result: int | None = None, result_param2: int | None = None) -> None:
        self.result = CommandResult(self.command, self.target_system, self.target_component, outcome, mav_result,
                                    self.attempts, now - self.sent_at_s, self.progress, result_param2)
        callbacks, self._callbacks = self._callbacks, []
        for fn in callbacks:
            fn(self.result)


class CommandTracker:
    def __init__(self, timeout_s: float = 1.0, retries: int = 3) -> None:
        if timeout_s <= 0 or retries < 0:
            raise ValueError("command timeout_s must be > 0 and retries >= 0")
        self.timeout_s = timeout_s
        self.retries = retries
        self._pending: dict[tuple[int, int, int], PendingCommand] = {}

    def start(self, command: int, target_system: int, target_component: int, factory: MessageFactory,
              now: float, timeout_s: float | None = None) -> PendingCommand:
        key = (target_system, target_component, command)
        old = self._pending.pop(key, None)
        if old is not None:
            old._finish("cancelled", now)  # superseded by a newer request of the same command
        pending = PendingCommand(command, target_system, target_component, factory, now, timeout_s or self.timeout_s)
        self._pending[key] = pending
        return pending

    def on_ack(self, ack: mavlink.MAVLink_command_ack_message, src_system: int, src_component: int,
               now: float) -> PendingCommand | None:
        pending = self._pending.get((src_system, src_component, ack.command))
        key = (src_system, src_component, ack.command)
        if pending is None:  # sent to component 0 (broadcast within the system): any component may answer
            key = (src_system, 0, ack.command)
            pending = self._pending.get(key)
        if pending is None:
            return None
        if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
            pending.progress = ack.progress
            pending.deadline_s = now + pending.timeout_s
            return pending
        del self._pending[key]
        pending._finish(_OUTCOME_OF_RESULT.get(ack.result, f"mav_result_{ack.result}"), now, ack.result,
                        ack.result_param2)
        return pending

    def next_deadline(self) -> float | None:
        if not self._pending:
            return None  # the usual case, asked after every datagram
        return min(p.deadline_s for p in self._pending.values())

    def due(self, now: float) -> list[tuple[PendingCommand, mavlink.MAVLink_message]]:
        """Resends due at `now`; commands out of retries finish as timed out."""
        resend = []
        for key, p in list(self._pending.items()):
            if p.deadline_s > now:
                continue
            if p.progress is not None or p.attempts > self.retries:
                # Out of retries, or a long-running command that stopped reporting progress.
                del self._pending[key]
                p._finish("timed_out", now)
                continue
            p.deadline_s = now + p.timeout_s
            resend.append((p, p.factory(p.attempts)))
            p.attempts += 1
        return resend

    def cancel_all(self, now: float) -> None:
        for p in self._pending.values():
            p._finish("cancelled", now)
        self._pending.clear()

    def __len__(self) -> int:
        return len(self._pending)
