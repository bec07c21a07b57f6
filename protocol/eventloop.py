"""Which asyncio event loop runs a real-time process: the standard one, or uvloop (optional extra).

`--event-loop uvloop` on `vehicle-sim`, `gcs` and `formation run` (which passes it on to the vehicles
it starts); the choice is the caller's argument, never read from the environment. uvloop's datagram
transport costs less per packet; `formation bench --event-loop uvloop` measures what it buys here.
"""
from __future__ import annotations

import asyncio
import gc
import traceback
from typing import Any, Coroutine

CHOICES = ("asyncio", "uvloop")


def run(coro: Coroutine[Any, Any, Any], loop: str = "asyncio") -> Any:
    """asyncio.run on the chosen loop; a clear error if uvloop is asked for but not installed."""
    if loop not in CHOICES:
        coro.close()
        raise ValueError(f"event loop must be one of {', '.join(CHOICES)}, got {loop!r}")
    if loop == "uvloop":
        try:
            import uvloop
        except ImportError:
            coro.close()
            raise ValueError("uvloop is not installed: pip install 'mavformation[uvloop]'") from None
        return uvloop.run(coro)
    return asyncio.run(coro)


def stop_on_callback_error(loop: asyncio.AbstractEventLoop, stop: asyncio.Event, failures: list[str]):
    """Make an exception in any loop callback stop the process (its traceback appended to `failures`,
    `stop` set) instead of being logged while the rest runs on without that part. Returns the handler
    it replaced, for loop.set_exception_handler when done."""
    previous = loop.get_exception_handler()

    def on_exception(loop, context) -> None:
        exc = context.get("exception")
        if exc is None:
            loop.default_exception_handler(context)
            return
        failures.append("".join(traceback.format_exception(exc)))
        stop.set()
    loop.set_exception_handler(on_exception)
    return previous


def add_argument(parser) -> None:
    parser.add_argument("--event-loop", choices=CHOICES, default="asyncio",
                        help="asyncio event loop (default asyncio; uvloop is an optional extra)")


def freeze_heap() -> None:
    """Call once a real-time process is set up, before its loop starts ticking.

    The interpreter's full garbage collections walk every live object; with numpy, scipy and
    numba loaded that took 12-30 ms and stalled host ticks (10 ms) every second or so. Objects
    made during start-up live for the whole run, so they are collected once and frozen out of
    later collections; what the run allocates is still collected as usual."""
    gc.collect()
    gc.freeze()


def stop_signals(wanted) -> list:
    """The signals of `wanted` to handle: all but those this process was started ignoring (`nohup`
    starts it with SIGHUP ignored, and a handler would undo what the operator asked for)."""
    import signal
    return [sig for sig in wanted if signal.getsignal(sig) is not signal.SIG_IGN]
