"""Progress bars for the stages of one run, and the clock that accounts for its wall time.

Bars are off unless a caller turns them on for a block of code (``with progress.enabled():``): the library,
the tests and ``eval`` (which has its own bar per pair) stay silent; ``run`` and ``demo`` turn them on unless
``--quiet`` is given. A bar writes to stderr, appears only once its stage has lasted :data:`DELAY_S` seconds
(small inputs print nothing) and is removed when the stage ends. Stages and plugins ask for one with
:func:`bar`, whatever code runs them: the switch is a context variable, not an argument handed down.

:func:`process_seconds` is the age of this process, so that ``report.json`` can account for the seconds spent
before ``main`` ran (starting Python, importing torch).
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import sys
import time
from typing import Iterable, Iterator, Optional

__all__ = ["DELAY_S", "enabled", "is_enabled", "bar", "process_seconds", "finish_timings"]

DELAY_S = 2.0
"""A bar is drawn only for a stage that lasts longer than this (seconds)."""

_ENABLED: contextvars.ContextVar[bool] = contextvars.ContextVar("nonrigid_progress", default=False)


@contextlib.contextmanager
def enabled(on: bool = True) -> Iterator[None]:
    """Progress bars on (or off, ``on=False``) for the code run inside the block."""
    token = _ENABLED.set(bool(on))
    try:
        yield
    finally:
        _ENABLED.reset(token)


def is_enabled() -> bool:
    return _ENABLED.get()


def bar(iterable: Optional[Iterable] = None, *, desc: str, total: Optional[float] = None, unit: str = "it",
        **kwargs):
    """A tqdm bar on stderr when bars are enabled, else a disabled one (same interface, prints nothing).

    Transient (``leave=False``) and shown only after :data:`DELAY_S` seconds; ``kwargs`` go to tqdm.
    """
    from tqdm import tqdm

    options = dict(desc=desc, total=total, unit=unit, leave=False, file=sys.stderr, delay=DELAY_S,
                   disable=not is_enabled(), dynamic_ncols=True)
    options.update(kwargs)
    return tqdm(iterable, **options)


def process_seconds() -> Optional[float]:
    """Seconds since this process started (Linux: ``/proc/self/stat`` against the boot-time clock), else None."""
    try:
        with open("/proc/self/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22 of proc(5), counted after "pid (comm)"
        return max(0.0, time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, IndexError, ValueError, AttributeError):
        return None


def finish_timings(timings: dict, started: Optional[float]) -> dict:
    """``timings`` plus ``total`` (seconds since ``started``, a :func:`time.perf_counter` value) and
    ``unaccounted`` (``total`` minus the sum of the stages); unchanged when ``started`` is None."""
    out = {k: v for k, v in timings.items() if k not in ("total", "unaccounted")}
    if started is None:
        return out
    stages = sum(float(v) for v in out.values())
    out["total"] = time.perf_counter() - started
    out["unaccounted"] = out["total"] - stages
    return out
