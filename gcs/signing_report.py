"""What the ground station tells its user about MAVLink signing: a mission event the first time a
kind of frame is refused (so a wrong key shows up in the progress lines and the dashboard while
the GCS is still waiting for vehicles it cannot hear), and the summary's `signing` section."""
from __future__ import annotations

from protocol.signing import Signing

_HINTS = {
    "bad_signature": "forged, corrupted, or signed with another key: do both sides use the same key file?",
    "unsigned": "the sender does not sign: give it the key too (vehicle-sim --signing-key FILE)",
    "replayed": "frames not newer than their stream's last one: a replay, or a duplicating link",
    "stale_timestamp": "a new stream more than a minute behind our timestamp: is its clock right?",
}


class SigningMonitor:
    """A station on_cycle hook: one mission event per drop reason, when it first occurs."""

    def __init__(self, signing: Signing) -> None:
        self.signing = signing
        self._reported: set[str] = set()

    def __call__(self, station, now: float) -> None:
        verifier = self.signing.verifier
        for reason, count in verifier.drops.items():
            if count and reason not in self._reported:
                self._reported.add(reason)
                station.mission.events.append((round(now, 3), f"signing: refusing frames ({reason}): "
                                                              f"{_HINTS.get(reason, '')}"))


def signing_summary(signing: Signing | None, vehicles: Signing | None = None) -> dict:
    """The summary's `signing` section: the ground station's counters (and the simulated vehicles'
    when they ran in this process)."""
    if signing is None:
        out: dict = {"enabled": False}
    else:
        out = signing.report()
        if out["drops"].get("bad_signature"):
            sysids = ", ".join(map(str, out["bad_signature_sysids"]))
            out["hint"] = f"frames claiming sysids {sysids} failed verification: {_HINTS['bad_signature']}"
    if vehicles is not None:
        out["vehicles"] = vehicles.report()
    return out


def summary_line(section: dict) -> str | None:
    """One line for print_summary, or None when signing was off."""
    if not section or not section.get("enabled"):
        return None
    drops = section.get("drops", {})
    refused = ", ".join(f"{k} {v}" for k, v in drops.items()) or "none"
    line = f"  signing: on; {section.get('accepted_signed', 0)} signed frames accepted, refused: {refused}"
    if section.get("hint"):
        line += f"\n  signing: {section['hint']}"
    return line
