"""Real-time scheduling for the threads a frame passes through.

A frame set's latency is a chain of wake-ups: the sensor's thread when the frame
arrives, the synchroniser, the perception and planning stages, and every hand-over
of the interpreter lock between them. Under the normal scheduler each wake-up that
finds a processor busy with another process waits for that process's slice, whatever
the nice levels: on the shared 2-core machine, beside other jobs at nice 15, the
service at nice -10 had its acquisition threads runnable but waiting 8.5-9.3 % of the
wall time (their run time: 13 %), and the slowest 1 % of plans took 51.9 ms. With
those threads at SCHED_FIFO a wake-up preempts any normal process at once: waits 0.1
%, the slowest 1 % 29.4 ms, in the same conditions (docs/operations.md).

`service.realtime_priority` (1-99) puts the threads on the frame's path (acquisition,
sync, perception, planning) there; 0 leaves every thread to the normal scheduler. The
others (supervision, boom link, metrics, the page) stay normal: nothing on them is
waited for by a frame set. Each of those threads blocks on every hand-over, so none
can hold a processor for long; the kernel's real-time throttling keeps 5 % of each
for the rest even then. Refused (no CAP_SYS_NICE and no RLIMIT_RTPRIO that high; the
unit grants LimitRTPRIO), the thread runs on as before and the service says so once.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

_refusal_told = threading.Event()


def enter_realtime(priority: int, setter: Callable[..., None] | None = None) -> bool:
    """Put the calling thread in SCHED_FIFO at `priority`; whether it is there. 0: it
    stays where it is. A refusal is logged once per process."""
    if priority <= 0:
        return False
    setter = os.sched_setscheduler if setter is None else setter
    try:
        setter(0, os.SCHED_FIFO, os.sched_param(priority))  # 0: the calling thread
    except OSError as exc:
        if not _refusal_told.is_set():
            _refusal_told.set()
            log.warning("service.realtime_priority %d refused (%s): the frame path's "
                        "threads run at normal priority", priority, exc.strerror or exc)
        return False
    return True
