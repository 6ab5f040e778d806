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

The high-water mark itself follows the memory live at once, and that grows with the
pile: a heavy pile's fused clouds in the stages' hand-overs, its crops, the planner's
and the segmenter's temporaries (tracemalloc: +27 to +47 MiB live at piles of 17-18
oversize rocks against one of 2), with a fifth more the heap cannot hand out in the
pieces asked for. So the first pile heavier than any before takes fresh pages and the resident
set steps up, long after the start (benchmarks/results/service-20261221-heap-steps.md).
`reserve_heap` pays that at a time the service chooses: free room faulted in at the top
of the heap once the live set has built up, which the next heavier pile's blocks are
cut from without a page the process does not already hold. Its cost is its size in
resident memory from then on; a growth past it steps as before. It reaches every thread
only with one malloc arena (`MALLOC_ARENA_MAX=1`, as the unit runs the service): with
more, it lands in the arena of the thread that makes it.
"""

from __future__ import annotations

import ctypes
import logging
import os
from collections.abc import Callable, Mapping
from typing import Protocol

log = logging.getLogger(__name__)

MIB = 1024 * 1024
#: glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: the service's thresholds: blocks up to glibc's mmap ceiling (64-bit) come from the
#: heap, and its free top is kept up to the trim threshold
MMAP_THRESHOLD = 32 * MIB
TRIM_THRESHOLD = 256 * MIB
#: the settings, each with the environment variable that overrides it
SETTINGS = (
    (M_MMAP_THRESHOLD, MMAP_THRESHOLD, "MALLOC_MMAP_THRESHOLD_"),
    (M_TRIM_THRESHOLD, TRIM_THRESHOLD, "MALLOC_TRIM_THRESHOLD_"),
)
#: the reserve is made of blocks this large: under the mmap threshold, so each comes from
#: the heap, and few enough calls to fault in hundreds of MiB in milliseconds
RESERVE_BLOCK = 8 * MIB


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


class MallInfo2(ctypes.Structure):
    """glibc's `struct mallinfo2` (malloc.h), sizes in bytes."""

    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]


def glibc_mallinfo2() -> Callable[[], MallInfo2] | None:
    """glibc's `mallinfo2` (the heap's size over all arenas, the part in use); None under
    another C library or a glibc older than 2.33. For measuring the heap, not for the
    service's own decisions."""
    try:
        function = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return None
    function.restype = MallInfo2
    return function


class HeapCalls(Protocol):
    """The C calls `reserve_heap` makes (glibc's, or a test's record of them)."""

    def malloc(self, size: int) -> int | None: ...
    def touch(self, address: int, size: int) -> None: ...
    def free(self, address: int) -> None: ...


class _Glibc:
    def __init__(self, libc: ctypes.CDLL) -> None:
        self._malloc, self._memset, self._free = libc.malloc, libc.memset, libc.free
        self._malloc.argtypes, self._malloc.restype = (ctypes.c_size_t,), ctypes.c_void_p
        self._memset.argtypes = (ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t)
        self._memset.restype = ctypes.c_void_p
        self._free.argtypes, self._free.restype = (ctypes.c_void_p,), None

    def malloc(self, size: int) -> int | None:
        return self._malloc(size)

    def touch(self, address: int, size: int) -> None:
        self._memset(address, 0, size)

    def free(self, address: int) -> None:
        self._free(address)


def glibc_heap_calls() -> HeapCalls | None:
    """glibc's malloc, memset and free; None under another C library."""
    if glibc_mallopt() is None:
        return None
    return _Glibc(ctypes.CDLL(None))


def reserve_heap(mib: float, calls: HeapCalls | None = None,
                 environ: Mapping[str, str] | None = None) -> int:
    """Fault in `mib` MiB of free room in the calling thread's malloc heap; the bytes
    reserved. Blocks of `RESERVE_BLOCK` are taken (from free chunks that large, else
    from the heap's top), each written over (the kernel maps a page on its first write),
    then freed newest first, so those cut from the top join its free chunk again, which
    stays resident below `TRIM_THRESHOLD`. Nothing is
    reserved under another allocator, or where the environment's mmap threshold would
    map the blocks outside the heap (freed, they would go back to the kernel)."""
    environ = os.environ if environ is None else environ
    calls = glibc_heap_calls() if calls is None else calls
    if calls is None or mib <= 0:
        return 0
    threshold = environ.get("MALLOC_MMAP_THRESHOLD_")
    if threshold is not None and (not threshold.isdigit() or int(threshold) <= RESERVE_BLOCK):
        log.warning("MALLOC_MMAP_THRESHOLD_=%s maps %d MiB blocks outside the heap: no heap "
                    "reserve", threshold, RESERVE_BLOCK // MIB)
        return 0
    blocks = []
    try:
        for _ in range(max(1, round(mib * MIB / RESERVE_BLOCK))):
            address = calls.malloc(RESERVE_BLOCK)
            if not address:
                break
            blocks.append(address)
            calls.touch(address, RESERVE_BLOCK)
    finally:
        for address in reversed(blocks):
            calls.free(address)
    return len(blocks) * RESERVE_BLOCK
