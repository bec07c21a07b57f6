"""What vehicle-sim does once the process that started it is gone (its lifeline closed).

Nothing is commanded: that is what a PX4 vehicle gets when its ground station goes. With no
setpoints and no ground-station heartbeat each vehicle's own failsafes run (offboard loss: hold,
then land; datalink loss). The host keeps simulating them for a short grace, or until every vehicle
is disarmed on the ground, and then stops, so that no vehicle-sim outlives the run that started it.
"""
from __future__ import annotations

from typing import Callable, Sequence

from protocol.clock import Scheduler

DEFAULT_GRACE_S = 5.0
CHECK_EVERY_S = 0.1


def wind_down(scheduler: Scheduler, autopilots: Sequence, grace_s: float, stop: Callable[[str], None]) -> None:
    """Call stop(why) once: as soon as every vehicle is disarmed on the ground, at the latest after
    grace_s."""
    n = len(autopilots)
    done = False

    def finish(why: str) -> None:
        nonlocal done
        if not done:
            done = True
            stop(why)

    def check() -> None:
        if done:
            return
        if all(not ap.armed and ap.on_ground for ap in autopilots):
            finish(f"all {n} vehicles disarmed on the ground")
        else:
            scheduler.call_later(CHECK_EVERY_S, check)

    def grace_over() -> None:
        armed = sum(1 for ap in autopilots if ap.armed)
        finish(f"stopped after the {grace_s:g} s grace with {armed} of {n} vehicles still armed")

    scheduler.call_later(grace_s, grace_over)
    check()
