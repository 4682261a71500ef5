"""Process-level settings for long optimisation runs.

:func:`stop_on_signals`: a ``kill`` (SIGTERM) or a closed terminal (SIGHUP) stops a run as Ctrl-C does, so that
its clean-up (the record, a machine restoring its magnets) runs instead of the process ending at once: it
raises :class:`Terminated`, and :func:`stop_reason` says in words why a run stopped;
:class:`hold_stop_signals`: the clean-up itself is not interrupted.

:func:`keep_freed_memory`: faster, with every result unchanged. A Multipoint-BAX step allocates and frees
tensors of tens of MB hundreds of times (the virtual objective's sample x candidate x setting grids, their
gradients). glibc serves every block above its mmap threshold (at most 32 MiB) with fresh pages from the
kernel and unmaps it on free, and trims the heap top back to the kernel as soon as more than
``M_TRIM_THRESHOLD`` is free; each fresh 4 KiB page then costs a page fault and its zeroing. Dask's worker
processes make it worse (their nanny sets ``MALLOC_TRIM_THRESHOLD_=65536``). Measured (three emittance steps
and estimates at 150 observations, one thread, on this project's 2-core VMs): with Dask's setting 4.7 million
minor faults, 20 s of system time and 15.7 s per step; with glibc's defaults 0.7 million, 3.6 s and 8.4 s;
with freed memory kept 0.1 million, 1.0 s and 8.1-8.5 s.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import signal
import sys
import threading
from typing import Iterator

# mallopt parameters (glibc <malloc.h>)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_MAX = -4


def keep_freed_memory(top_pad_bytes: int = 1 << 30) -> bool:
    """Ask glibc's allocator to keep freed memory for reuse instead of returning it to the kernel.

    Every allocation then comes from the heap (no mmap), the heap is trimmed only once more than 2 GiB of
    it is free, and it grows by at least ``top_pad_bytes`` at a time, so the same pages serve the same tensors again
    and again. The price
    is that the process keeps its peak memory (about 0.6 GB for an emittance run) until it exits.

    Process-wide and idempotent. Returns whether it applied: ``False`` on a C library without ``mallopt``
    (macOS, musl), where nothing changes.
    """
    if top_pad_bytes < 0:
        raise ValueError(f"top_pad_bytes={top_pad_bytes!r}: expected a non-negative number of bytes")
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    top_pad = min(top_pad_bytes, 2**31 - 1)  # an int in mallopt's signature
    ok = mallopt(_M_MMAP_MAX, 0) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1
    ok &= mallopt(_M_TOP_PAD, top_pad) == 1
    return bool(ok)


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by a signal other than Ctrl-C (``signame``: ``"SIGTERM"``, ``"SIGHUP"``).

    A KeyboardInterrupt, so that every clean-up that Ctrl-C runs (a machine restoring its magnets) runs too.
    """

    def __init__(self, signame: str):
        super().__init__(signame)
        self.signame = signame


def stop_reason(exc: BaseException) -> str:
    """How a run that ended with ``exc`` says why: ``"interrupted (Ctrl-C)"``, ``"terminated (SIGTERM)"`` or
    ``"Type: message"``."""
    if isinstance(exc, Terminated):
        return f"terminated ({exc.signame})"
    return "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else f"{type(exc).__name__}: {exc}"


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Inside the block, SIGTERM and SIGHUP raise :class:`Terminated` (a KeyboardInterrupt).

    By default either signal ends the process at once, and no ``finally`` or ``with`` exit runs: a machine
    run would leave its magnets where the last measurement put them. With this, the run stops as after
    Ctrl-C. The previous handlers come back at the end. Outside the main thread (where Python cannot set
    handlers) it does nothing.
    """

    def stop(signum, frame):
        raise Terminated(signal.Signals(signum).name)

    main = threading.current_thread() is threading.main_thread()
    numbers = [getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n)] if main else []
    old = {s: signal.signal(s, stop) for s in numbers}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))
"""The signals that ask a run to stop: Ctrl-C, ``kill``, a closed terminal."""


class hold_stop_signals:
    """Hold off :data:`STOP_SIGNALS` inside the block (e.g. while a machine restores its magnets); ``held`` lists
    those received. At the end the first one held is delivered again, to whatever handler was installed
    before (Ctrl-C: KeyboardInterrupt), unless ``redeliver`` is false (the caller reads ``held`` instead).
    Nested blocks pass a held signal outwards. Main thread only (elsewhere it holds nothing).
    """

    def __init__(self, redeliver: bool = True):
        self.redeliver = redeliver
        self.held: list[int] = []

    def __enter__(self) -> "hold_stop_signals":
        self.held = []
        self._old: dict = {}
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._hold) for s in STOP_SIGNALS}
        return self

    def _hold(self, signum, frame) -> None:
        self.held.append(signum)

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        if self.held and self.redeliver and exc[0] is None:
            signal.raise_signal(self.held[0])
