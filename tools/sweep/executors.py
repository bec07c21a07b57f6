"""Where a sweep's runs execute: this process (serial), local worker processes, or a Dask cluster."""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import re
from dataclasses import dataclass
from typing import Callable

from .grid import SweepError


# ------------------------------------------------------------------------------------ executors
class InlineExecutor(cf.Executor):
    """Runs each task when it is submitted, in this process ("serial")."""

    def submit(self, fn, /, *args, **kwargs):
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - a KeyboardInterrupt must stop the sweep
            if isinstance(exc, KeyboardInterrupt):
                raise
            future.set_exception(exc)
        return future


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass
class _ExecutorHandle:
    executor: cf.Executor
    description: str
    close: Callable[[bool], None]   # close(cancel)
    window: int = 1_000_000         # tasks in flight at once
    parallel: int = 1               # tasks that run at the same time (for the ETA)


def check_executor(spec: str | cf.Executor | None) -> None:
    """Reject a malformed executor spec (and a Dask one without Dask) before anything is written."""
    if spec is None or isinstance(spec, cf.Executor) or spec in ("local", "serial"):
        return
    if isinstance(spec, str) and spec.startswith("dask://"):
        if not re.match(r"^[^:/\s]+:\d+$", spec[len("dask://"):]):
            raise SweepError(f"--executor {spec}: expected dask://HOST:PORT")
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise SweepError(f"--executor {spec}: needs Dask's distributed scheduler, which is not installed "
                             "(pip install \"dask[distributed]\")") from None
        return
    raise SweepError(f"--executor {spec!r}: expected local, serial or dask://HOST:PORT")


def open_executor(spec: str | cf.Executor, workers: int | None, n_tasks: int) -> _ExecutorHandle:
    """"local" | "serial" | "dask://HOST:PORT" | an Executor (not closed here)."""
    check_executor(spec)
    if isinstance(spec, cf.Executor):
        return _ExecutorHandle(spec, type(spec).__name__, lambda cancel: None,
                               window=1 if isinstance(spec, InlineExecutor) else 1_000_000)
    if spec == "serial":
        return _ExecutorHandle(InlineExecutor(), "this process (serial)", lambda cancel: None, window=1)
    if spec in ("local", None):
        n = max(1, min(workers or default_workers(), n_tasks))
        pool = cf.ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))

        def close(cancel: bool) -> None:
            pool.shutdown(wait=not cancel, cancel_futures=cancel)
        return _ExecutorHandle(pool, f"{n} local worker process{'es' if n != 1 else ''}", close, window=2 * n,
                               parallel=n)
    if isinstance(spec, str) and spec.startswith("dask://"):
        address = spec[len("dask://"):]
        from dask.distributed import Client  # check_executor made sure it is there
        try:
            client = Client(f"tcp://{address}", timeout="10s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"--executor {spec}: cannot reach the Dask scheduler at tcp://{address} ({exc})") from None
        n = len(client.scheduler_info().get("workers", {}))
        ex = client.get_executor(pure=False)

        def close(cancel: bool) -> None:
            try:
                ex.shutdown(wait=not cancel)
            finally:
                client.close()
        return _ExecutorHandle(ex, f"Dask scheduler tcp://{address} ({n} worker{'s' if n != 1 else ''})", close,
                               parallel=max(1, n))
    raise AssertionError(f"unreachable: check_executor rejects {spec!r}")


