"""Heap steps: what the service's resident set does when a heavier pile than any before
comes, in minutes instead of a 30-minute run.

The service runs as bench_service runs it (`App` in this process, the simulated station
in its own processes, the config given or the default), but the station's loads are
scripted: `[sim] rocks` = `--light` for the first `--light-s` seconds after its first
load, `--heavy` after. Every `--sample` seconds it records the resident set, glibc's
C heap (`mallinfo2`: its size over all arenas, the part in use) and each arena's size and
free bytes (`malloc_info`), the station's ground truth (rocks, oversize rocks), and with
`--trace` the live and peak Python/numpy memory (tracemalloc, its peak reset per sample:
a heap grown with a new peak is more memory live at once, one grown without is room the
heap could not hand out in the pieces asked for). At the end: each step of the heap
with the oversize rocks then and the most so far, and the resident set's growth after
`--steady-s`. Run it with the malloc settings under test (`MALLOC_ARENA_MAX`,
`[service] heap_reserve_mb`); results: benchmarks/results/service-20261221-heap-steps.md.

    MALLOC_ARENA_MAX=1 .venv/bin/python benchmarks/heap_steps.py --out FILE.jsonl
        [--config FILE] [--duration 300] [--light-s 90] [--light 1 3] [--heavy 10 12]
        [--trace]

The loads are scripted in the station's processes by this module itself: they are
spawned, and a spawned child runs its parent's main module first (as `__mp_main__`),
where `_script_loads` wraps the world's load before the station serves.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: the environment that carries the load script to the station's processes
SCRIPT_ENV = "HEAP_STEPS_LOADS"


def _script_loads() -> None:
    """In a process of the station (or this one): `SimWorld._load` drawing its rock count
    from the light range until `light_s` after its first load, from the heavy one after."""
    light_s, light, heavy = json.loads(os.environ[SCRIPT_ENV])
    from drivers.sim.world import SimWorld

    original = SimWorld._load
    first_s: list[float] = []

    def scripted(world: SimWorld, present: tuple) -> tuple:
        if not first_s:
            first_s.append(time.monotonic())
        rocks = light if time.monotonic() - first_s[0] < light_s else heavy
        config = world._config
        world._config = config.model_copy(update={"sim": config.sim.model_copy(
            update={"rocks": list(rocks)})})
        try:
            return original(world, present)
        finally:
            world._config = config

    SimWorld._load = scripted  # type: ignore[method-assign]


if SCRIPT_ENV in os.environ:
    _script_loads()


def arenas() -> list[dict[str, float]]:
    """Each malloc arena's size and free bytes in MiB, from glibc's `malloc_info`."""
    libc = ctypes.CDLL(None)
    libc.open_memstream.restype = ctypes.c_void_p
    libc.open_memstream.argtypes = (ctypes.POINTER(ctypes.c_char_p),
                                    ctypes.POINTER(ctypes.c_size_t))
    libc.fclose.argtypes = (ctypes.c_void_p,)
    libc.malloc_info.argtypes = (ctypes.c_int, ctypes.c_void_p)
    libc.free.argtypes = (ctypes.c_void_p,)
    buffer, size = ctypes.c_char_p(), ctypes.c_size_t()
    stream = libc.open_memstream(ctypes.byref(buffer), ctypes.byref(size))
    libc.malloc_info(0, stream)
    libc.fclose(stream)
    xml = ctypes.string_at(buffer, size.value).decode()
    libc.free(buffer)
    rows = []
    for number, body in re.findall(r'<heap nr="(\d+)">(.*?)</heap>', xml, re.S):
        free = sum(int(value) for value in re.findall(
            r'<total type="(?:fast|rest)" count="\d+" size="(\d+)"/>', body))
        current = int(re.search(r'<system type="current" size="(\d+)"/>', body).group(1))
        rows.append({"arena": int(number), "size_mib": round(current / 2**20, 1),
                     "free_mib": round(free / 2**20, 1)})
    return rows


def steps(rows: list[dict], steady_s: float) -> dict:
    """The heap's steps (over 1 MiB between samples) with the pile then, and the resident
    set's growth from `steady_s` on."""
    found, most = [], 0
    for before, after in zip(rows, rows[1:], strict=False):
        oversize = after["oversize"] if after["oversize"] is not None else 0
        most = max(most, oversize)
        grown = after["heap_mib"] - before["heap_mib"]
        if grown > 1.0:
            found.append({"at_s": after["at_s"], "grown_mib": round(grown, 1),
                          "oversize": oversize, "most_oversize_so_far": most})
    steady = [row["rss_mib"] for row in rows if row["at_s"] >= steady_s]
    return {"heap_steps": found,
            "rss_growth_after_steady_mib": round(steady[-1] - steady[0], 1) if steady else None,
            "rss_range_after_steady_mib": [min(steady), max(steady)] if steady else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="one JSON line a sample")
    parser.add_argument("--config", type=Path)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--sample", type=float, default=1.0)
    parser.add_argument("--light-s", type=float, default=90.0)
    parser.add_argument("--light", type=int, nargs=2, default=[1, 3])
    parser.add_argument("--heavy", type=int, nargs=2, default=[10, 12])
    parser.add_argument("--steady-s", type=float, default=75.0,
                        help="the resident set's growth is reported from here on")
    parser.add_argument("--trace", action="store_true", help="tracemalloc (slows the loop)")
    args = parser.parse_args()
    os.environ[SCRIPT_ENV] = json.dumps([args.light_s, args.light, args.heavy])
    _script_loads()  # the world in this process too, where `[sim] process = false`

    import tracemalloc

    from bench_service import MALLINFO2, on_free_ports, station_rocks, status_mib

    from edge.config import load_config
    from edge.service.app import App

    if MALLINFO2 is None:
        sys.exit("heap_steps: needs glibc's mallinfo2")
    app = App(on_free_ports(load_config(args.config)), environ={})
    if args.trace:
        tracemalloc.start()
    app.start()
    start_s = time.monotonic()
    rows = []
    with args.out.open("w") as out:
        while (at_s := time.monotonic() - start_s) < args.duration:
            info, pile = MALLINFO2(), station_rocks(app)
            row = {"at_s": round(at_s, 1), "rss_mib": round(status_mib("VmRSS"), 1),
                   "heap_mib": round(info.arena / 2**20, 1),
                   "in_use_mib": round(info.uordblks / 2**20, 1),
                   "rocks": pile[0] if pile else None,
                   "oversize": pile[1] if pile else None, "arenas": arenas()}
            if args.trace:
                live, peak = tracemalloc.get_traced_memory()
                row["traced_mib"] = [round(live / 2**20, 1), round(peak / 2**20, 1)]
                tracemalloc.reset_peak()
            rows.append(row)
            out.write(json.dumps(row) + "\n")
            out.flush()
            time.sleep(args.sample)
    app.stop()
    print(json.dumps(steps(rows, args.steady_s), indent=2))


if __name__ == "__main__":
    main()
