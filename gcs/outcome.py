"""How a run ended, its exit status, and the one line that says why: the same rules for `gcs`,
`formation run` and `formation batch`.

A run succeeds only if it flew its formation (gcs/membership.py): a mission that took off, lost
every vehicle out of the formation in its first second and landed on schedule is not a success.

    ended        exit  meaning
    completed      0   the formation phase ran to its end and the formation was held
    not_flown      1   the mission ran, the formation was not held (summary.formation.verdict says why)
    aborted        1   the mission gave up (vehicles missing, takeoff failed, ...)
    refused        2   the pre-flight check refused the run: nothing was armed
    log_error      3   a log could not be written (the fleet was landed)
    error          4   an unexpected error
    sigint/sigterm/sighup  128 + signal number (the fleet was landed)
"""
from __future__ import annotations

import signal

EXIT_OK, EXIT_NOT_FLOWN, EXIT_BAD_INPUT, EXIT_LOG_ERROR, EXIT_ERROR = 0, 1, 2, 3, 4
EXIT_SIGNAL = {"sigint": 128 + signal.SIGINT, "sigterm": 128 + signal.SIGTERM, "sighup": 128 + signal.SIGHUP}


def ended(mission, formation_flown: bool, *, error: bool = False, log_failed: bool = False,
          signals: list[str] | tuple = ()) -> str:
    """The summary's "ended"."""
    if error:
        return "error"
    if log_failed:
        return "log_error"
    if signals:
        return signals[0]
    if mission.refused:
        return "refused"
    if mission.phase == "aborted":
        return "aborted"
    return "completed" if formation_flown else "not_flown"


def exit_status(summary: dict) -> int:
    how = summary.get("ended")
    if how == "log_error" or "log_errors" in summary:
        return EXIT_LOG_ERROR
    if how == "error":
        return EXIT_ERROR
    if how in EXIT_SIGNAL:
        return EXIT_SIGNAL[how]
    if how == "refused":
        return EXIT_BAD_INPUT
    return EXIT_OK if how == "completed" else EXIT_NOT_FLOWN


def outcome_line(summary: dict) -> str | None:
    """One line for a run that did not succeed (None when it did)."""
    how = summary.get("ended")
    mission = summary.get("mission", {})
    if how == "completed":
        return None
    if how == "refused":
        return f"refused before arming: {mission.get('refused')}"
    if how == "aborted":
        return f"aborted: {mission.get('abort_reason')}"
    if how == "not_flown":
        return summary.get("formation", {}).get("verdict", "the formation was not flown")
    if how in EXIT_SIGNAL:
        return f"interrupted ({how}); the fleet was landed: {summary.get('formation', {}).get('verdict', '')}"
    if how == "log_error":
        return "a log could not be written; the fleet was landed"
    if how == "error":
        return f"unexpected error: {summary.get('error')}"
    return None
