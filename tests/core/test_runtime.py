"""keep_freed_memory, checked with glibc's own accounting of the heap (mallinfo2), no timings; stop_on_signals
with real signals sent to this process."""

import os
import subprocess
import sys

import pytest

from multipoint.common.runtime import keep_freed_memory

# In a fresh process with Dask's worker setting (MALLOC_TRIM_THRESHOLD_=65536): allocate, fill and free a
# 16 MiB tensor; print whether the call applied, the mmapped bytes it added (MiB) and the heap's free bytes
# after the free (MiB).
_PROBE = """
import ctypes, sys, torch
from multipoint.common.runtime import keep_freed_memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost".split()]
libc = ctypes.CDLL("libc.so.6")
if not hasattr(libc, "mallinfo2"):
    print("no-mallinfo2"); sys.exit()
libc.mallinfo2.restype = Info
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
before = libc.mallinfo2().hblkhd
x = torch.ones(2 * 2**20, dtype=torch.float64)
mapped = libc.mallinfo2().hblkhd - before
del x
print(applied, mapped >> 20, libc.mallinfo2().fordblks >> 20)
"""


def _probe(mode: str) -> list[str]:
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True, env=env)
    return out.stdout.split()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_freed_blocks_stay_in_the_heap_for_reuse():
    default = _probe("default")
    if default == ["no-mallinfo2"]:
        pytest.skip("glibc older than 2.33 has no mallinfo2")
    _, mapped, free_after = default
    assert int(mapped) >= 16 and int(free_after) < 16  # the block came from mmap and went back to the kernel
    applied, mapped, free_after = _probe("keep")
    assert applied == "True"
    assert int(mapped) == 0 and int(free_after) >= 16  # from the heap, and kept there for the next one


def test_negative_top_pad_is_refused():
    with pytest.raises(ValueError, match="top_pad_bytes=-1"):
        keep_freed_memory(-1)


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_stop_signals_raise_terminated_inside_the_block_and_the_old_handler_comes_back(signame):
    import os
    import signal

    from multipoint.common.runtime import Terminated, stop_on_signals, stop_reason

    signum = getattr(signal, signame)
    before = signal.getsignal(signum)
    with pytest.raises(Terminated) as stopped:
        with stop_on_signals():
            os.kill(os.getpid(), signum)  # Python runs the handler right after this call returns
    assert isinstance(stopped.value, KeyboardInterrupt) and stopped.value.signame == signame
    assert stop_reason(stopped.value) == f"terminated ({signame})"
    assert signal.getsignal(signum) is before


def test_stop_on_signals_outside_the_main_thread_changes_nothing():
    import signal
    import threading

    from multipoint.common.runtime import stop_on_signals

    before, errors = signal.getsignal(signal.SIGTERM), []

    def body():
        try:
            with stop_on_signals():
                errors.append(signal.getsignal(signal.SIGTERM) is before)
        except Exception as e:  # noqa: BLE001 - a ValueError here would be the failure
            errors.append(e)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert errors == [True]
