"""The C allocator told to keep the memory a frame set frees for the next one.

Every frame set allocates and frees blocks of megabytes (each frame's world-frame
image, its normals and masks, the fused cloud). glibc serves a block above its mmap
threshold (dynamic: from 128 KiB up to the largest block freed so far) with a mapping
of its own and unmaps it when freed, and hands the free memory at the top of a heap
beyond its trim threshold (twice the mmap threshold) back to the kernel. Either way the
next frame set's blocks are fresh pages, each faulted in and zeroed by the kernel on
first touch, under the process's memory-map lock that every thread's faults share: in
a replay-driven run about 63,000 page faults a second (2,100 a frame set), the crop of
the frame set's last frame 10.0 ms at the median instead of 4.6.

With the mmap threshold fixed at its ceiling (32 MiB on 64-bit glibc, above every block
of a frame set) and trimming only past 256 MiB of free memory at a heap's top, the
memory one frame set frees serves the next: about 40 faults a second. The resident set
stays at its high-water mark, flat, about 10 MiB above the earlier mean. A value the
environment sets (`MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_`: an operator's
choice) is left as it is; an allocator other than glibc's is left alone.
"""

from __future__ import annotations

import ctypes
import logging
import os
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

MIB = 1024 * 1024
#: glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: the settings, each with the environment variable that overrides it
SETTINGS = (
    (M_MMAP_THRESHOLD, 32 * MIB, "MALLOC_MMAP_THRESHOLD_"),  # glibc's ceiling (64-bit)
    (M_TRIM_THRESHOLD, 256 * MIB, "MALLOC_TRIM_THRESHOLD_"),
)


def glibc_mallopt() -> Callable[[int, int], int] | None:
    """glibc's `mallopt(param, value)` (1: done, 0: refused), None under another C
    library."""
    try:
        function = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return None
    function.argtypes = (ctypes.c_int, ctypes.c_int)
    function.restype = ctypes.c_int
    return function


def keep_freed_memory(mallopt: Callable[[int, int], int] | None = None,
                      environ: Mapping[str, str] | None = None) -> list[str]:
    """Set the thresholds the environment leaves unset; the names of those set. Call
    before the threads that allocate frames start (the settings hold for every arena,
    but blocks mapped before keep their mapping)."""
    mallopt = glibc_mallopt() if mallopt is None else mallopt
    environ = os.environ if environ is None else environ
    if mallopt is None:
        log.info("not glibc's allocator: its thresholds are left as they are")
        return []
    done = []
    for parameter, value, variable in SETTINGS:
        if variable in environ:
            continue
        if mallopt(parameter, value) == 1:
            done.append(variable)
        else:
            log.warning("malloc refused %s = %d: frame sets' memory may be handed back "
                        "to the kernel and faulted in again", variable, value)
    return done
