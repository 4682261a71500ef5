"""keep_freed_memory, checked with glibc's own accounting of the heap (mallinfo2), no timings."""

import os
import subprocess
import sys

import pytest

from multipoint.runtime import keep_freed_memory

# In a fresh process with Dask's worker setting (MALLOC_TRIM_THRESHOLD_=65536): allocate, fill and free a
# 16 MiB tensor; print whether the call applied, the mmapped bytes it added (MiB) and the heap's free bytes
# after the free (MiB).
_PROBE = """
import ctypes, sys, torch
from multipoint.runtime import keep_freed_memory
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
