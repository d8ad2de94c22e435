"""Freed CPU memory kept in the process for the next training step (glibc's malloc).

A training step frees and allocates again the same tensors every step. By default glibc hands
freed memory back to the system once the free top of its heap outgrows a threshold, and maps
large blocks afresh; both thresholds follow the sizes it has seen. Memory handed back is
faulted in again, page by page, in the next step: an MSTS step at mini-cpu sizes took 1.4-3
thousand page faults (about 2.5 us each on this project's 2-core AMD EPYC), 3-5 ms of its
60-65 ms; a T0 step took almost none (docs/results.md "MSTS step cost"). `keep_freed_memory`
fixes both thresholds. Numbers do not change: only where the memory comes from.
"""

from __future__ import annotations

import ctypes
import functools
import platform
import sys

__all__ = ["MMAP_THRESHOLD_BYTES", "TRIM_THRESHOLD_BYTES", "keep_freed_memory"]

#: Blocks up to this size come from the heap, not from a fresh mapping (glibc's upper limit
#: for this setting on 64-bit systems).
MMAP_THRESHOLD_BYTES = 32 * 2**20
#: Free memory at the top of the heap kept up to this size.
TRIM_THRESHOLD_BYTES = 128 * 2**20

# mallopt's parameter numbers (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@functools.lru_cache(maxsize=1)
def keep_freed_memory() -> bool:
    """Fix glibc's mmap and trim thresholds (`MMAP_THRESHOLD_BYTES`, `TRIM_THRESHOLD_BYTES`).

    Process-wide, for the rest of the process (glibc offers no way to read the thresholds
    back); set once, later calls return the first call's answer.

    Returns:
        True when both were set; False where the C library is not glibc (nothing changed).
    """
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    mallopt = ctypes.CDLL(None).mallopt  # the C library this interpreter runs on
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
                and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
