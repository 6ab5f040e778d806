"""Service benchmark: the whole loop, driven by a preloaded replay and by the simulator.

Two modes, in one command (`--mode both`, the default: each in a process of its own,
one after the other, with MALLOC_ARENA_MAX=1 as the unit sets it unless set already,
their figures side by side in one results file):

- `replay`, the production-like case: a recording is made from the simulator first
  (`--scenes` piles of `--frames-per-scene` frames, both sensors; `--recording DIR`
  makes it there once and reuses it), then the service runs with both sensors on the
  replay driver, preloaded, at rate_hz on the shared trigger grid (sync_offset_s),
  each frame delivered `--replay-latency` after its trigger plus a half-normal
  `--replay-jitter`: the service alone on the cores, as on the breaker PC, where the
  cameras image on their own hardware. The docs' targets are stated for this mode.
- `sim`: the built-in default, the simulated station rendering on the same cores.

Per mode: the fraction of frame sets dropped for lack of time (formed but never
processed: overtaken by a newer one while a perception stage was busy), those
processed although past service.deadline_s (late), the mean time per stage and the
mean age of frames at hand-over and at pairing, frame-to-plan latency percentiles
(frame set timestamp = oldest frame's trigger time, to the plan decision; over the
run, per --window, and over the plans made with break points: `Plan.aimed`), the
plans over the 100 ms target and the seconds with most of them, resident memory over
time (the service's and its helper processes': the simulated station's render and
physics processes and the registration residual's worker) with its growth and slope
after `--warmup`, beside the C heap's size and the part of it in use (glibc's mallinfo2:
a step with the heap grown is more memory live at once than before, one without is free
room inside the heap touched the first time), and CPU: the service process's and each
of its threads' (percent of one core), the helper processes' (the simulator's beside
the service's), and the share of the machine's processors busy over the run (what
other jobs took).
Where the time went: each plan's latency cut into the hand-overs of the loop
(`loop_trace`: the median plan's segments, and the slowest 1 %'s with each segment's
share of their excess over the median; for a replay, the recorded frames the slowest
began with), each thread's time runnable but waiting for a processor (the kernel's
schedstat), the service's page faults, and the processors' time stolen by a virtual
machine's host. `--profile S` samples the interpreter lock with py-spy for S seconds in
the middle of the run (`pip install .[bench]`): samples by thread and the functions
holding it.
`--priority N` runs it at nice N in a scheduler group of its own (see `take_priority`);
the nice levels it ran at are in the figures either way. `--realtime P` runs the
service with `service.realtime_priority = P` (the frame path's threads at SCHED_FIFO,
as the production config has them; the figures record the value). The metrics endpoint and the
operator page listen on ports the system picks.

    .venv/bin/python benchmarks/bench_service.py --duration 300 [--mode both|replay|sim]
        [--config FILE] [--profile 20] [--priority -10] [--json OUT]
        [--results DIR | --no-results]
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# The service measured is this checkout's, not whichever one the environment installed
# in editable mode (a worktree's run measured the main tree's code before).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from loop_trace import LoopTrace, install, summarize  # noqa: E402
from machine import describe_machine, machine_identity  # noqa: E402

from edge.config import Config, load_config  # noqa: E402
from edge.metrics import DROP_REASONS, STAGES  # noqa: E402
from edge.service.allocator import glibc_mallinfo2  # noqa: E402
from edge.service.app import App  # noqa: E402

#: the frame-to-plan p99 target of the simulator-driven mode (docs/operations.md)
TARGET_LATENCY_S = 0.1
#: the replay-driven mode's targets: p50, p99 (docs/operations.md)
REPLAY_TARGETS_S = (0.03, 0.05)
MODES = ("replay", "sim")
RESULTS_DIR = Path(__file__).resolve().parent / "results"
CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
MIB = 1024 * 1024


def status_mib(field: str, pid: int | str = "self") -> float:
    """A memory `field` of /proc/PID/status (e.g. "VmRSS", "RssAnon"; kB there) in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/{pid}/status")


def rss_mib(pid: int | str = "self") -> float:
    """Resident set size of a process (this one by default)."""
    return status_mib("VmRSS", pid)


MALLINFO2 = glibc_mallinfo2()


def heap_mib() -> tuple[float, float, float] | None:
    """(the C heap's size over all malloc arenas, the part of it in use, anonymous
    resident memory) of this process in MiB; None without glibc's mallinfo2. Tells a
    step of the resident set apart: the heap growing is more memory live at once than
    ever before (a new high-water mark, or a leak if in use keeps rising); the resident
    set rising with the heap unchanged is free room inside it touched the first time."""
    if MALLINFO2 is None:
        return None
    info = MALLINFO2()
    return (round(info.arena / MIB, 1), round(info.uordblks / MIB, 1),
            round(status_mib("RssAnon"), 1))


def cpu_s(pid: int | str = "self", tid: int | None = None) -> float:
    """User + system CPU seconds of a process, or of one of its threads."""
    path = f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat"
    fields = Path(path).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK_S


def page_faults(pid: int | str = "self") -> tuple[int, int]:
    """(minor, major) page faults of a process so far: a minor one maps a fresh page
    (zeroed: the cost of memory handed back and taken again), a major one reads it from
    disk (a page the kernel reclaimed)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[7]), int(fields[9])


def machine_jiffies() -> tuple[int, int, int]:
    """(busy, total, stolen) jiffies of all processors since boot, from /proc/stat;
    stolen: a virtual machine's processors held back by its host (counted as busy)."""
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + values[4]  # idle + iowait
    return sum(values) - idle, sum(values), values[7]


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds of each thread of this process, by thread name."""
    seconds: dict[str, float] = {}
    for thread in threading.enumerate():
        if thread.native_id is None:
            continue
        name = thread.name if thread.name not in seconds else f"{thread.name}#{thread.native_id}"
        try:
            seconds[name] = cpu_s("self", thread.native_id)
        except OSError:
            continue  # ended meanwhile
    return seconds


#: the fixed work `reference_work_ms` times: an image-sized array's sort and sums, and a
#: loop of interpreted arithmetic, as the loop's work mixes both
REFERENCE_ARRAY = np.random.default_rng(0).random((240, 320), dtype=np.float32)


def reference_work_ms(repeats: int = 3) -> float:
    """Processor time (this thread's, ms) of one fixed piece of work, the least of
    `repeats`: how fast the processors are just now. Waiting for a processor does not
    count, so a rise is the machine's (its clock, its host's other guests sharing the
    core and its caches), not the scheduler's."""
    best = float("inf")
    for _ in range(repeats):
        begin = time.thread_time_ns()
        np.sort(REFERENCE_ARRAY, axis=None).sum()
        total = 0
        for value in range(20_000):
            total += value * value % 7
        best = min(best, (time.thread_time_ns() - begin) / 1e6)
    return best


def thread_schedstat_s() -> dict[str, tuple[float, float]]:
    """(seconds on a processor, seconds runnable but waiting for one) of each thread of
    this process, by thread name, from the kernel's schedstat: latency that is neither
    work nor a wait for data shows as the second."""
    seconds: dict[str, tuple[float, float]] = {}
    for thread in threading.enumerate():
        if thread.native_id is None:
            continue
        name = thread.name if thread.name not in seconds else f"{thread.name}#{thread.native_id}"
        try:
            fields = Path(f"/proc/self/task/{thread.native_id}/schedstat").read_text().split()
        except OSError:
            continue  # ended meanwhile, or a kernel without schedstat
        seconds[name] = (int(fields[0]) * 1e-9, int(fields[1]) * 1e-9)
    return seconds


#: the service's helper processes, by their multiprocessing names
HELPERS = ("sim-station", "sim-physics", "registration-residual")


def helper_pids() -> dict[str, int]:
    return {child.name: child.pid for child in multiprocessing.active_children()
            if child.name in HELPERS and child.pid is not None}


def helper_rss_mib() -> dict[str, float]:
    """Resident set size of each of the service's helper processes that is running."""
    sizes = {}
    for name, pid in helper_pids().items():
        try:
            sizes[name] = rss_mib(pid)
        except (OSError, RuntimeError):
            continue  # ended meanwhile
    return sizes


def helper_cpu_s() -> dict[str, float]:
    seconds = {}
    for name, pid in helper_pids().items():
        try:
            seconds[name] = cpu_s(pid)
        except OSError:
            continue
    return seconds


# --- the recording of the replay-driven mode -------------------------------------------


def write_recording(directory: str, config_path: str | None, scenes: int, frames: int,
                    seed: int) -> None:
    """`scenes` simulated piles, `frames` frames of each by every simulated sensor, as one
    recording (seq increasing, timestamps a period apart). Run in a child process, so the
    simulator's memory and compiled code are not the service's."""
    from drivers.recording import RecordingWriter
    from drivers.sim.world import SimWorld, sim_pose, sim_serial

    config = load_config(config_path)
    names = [name for name, sensor in config.sensors.items() if sensor.driver == "sim"]
    if not names:
        raise SystemExit("bench_service: the config has no simulated sensor to record")
    poses = {name: sim_pose(config, name) for name in names}
    rate_hz = min(config.sensors[name].rate_hz for name in names)
    writer = RecordingWriter(Path(directory), {name: sim_serial(config, name) for name in names},
                             existing="overwrite")
    for scene in range(scenes):
        world = SimWorld(config, seed=[seed, scene])
        for index in range(frames):
            seq = scene * frames + index
            for name in names:
                writer.write(world.render(name, poses[name], seq=seq, timestamp_s=seq / rate_hz))


#: what a recording made here was made from, beside its meta.json
RECORDING_NOTE = "bench-recording.json"
#: the simulator's sensor poses as a calibration file, beside the recording
POSES_FILE = "sim-poses.toml"


def ensure_recording(args: argparse.Namespace) -> Path:
    """The recording the replay mode plays: `--recording` if it holds one, else made there
    (or in a temporary directory) by a child process."""
    target = Path(args.recording) if args.recording else Path(
        tempfile.mkdtemp(prefix="bench-service-"))
    if (target / "meta.json").is_file():
        return target
    building = Path(tempfile.mkdtemp(prefix="recording-", dir=target.parent))
    child = multiprocessing.get_context("spawn").Process(
        target=write_recording, name="bench-recording",
        args=(str(building), args.config, args.scenes, args.frames_per_scene, args.seed))
    child.start()
    child.join()
    if child.exitcode != 0:
        raise SystemExit(f"bench_service: making the recording failed (exit {child.exitcode})")
    (building / RECORDING_NOTE).write_text(json.dumps(
        {"scenes": args.scenes, "frames_per_scene": args.frames_per_scene, "seed": args.seed,
         "config": args.config}) + "\n")
    if target.exists():
        target.rmdir()
    building.rename(target)
    return target


def recording_note(recording: Path) -> dict | None:
    try:
        return json.loads((recording / RECORDING_NOTE).read_text())
    except (OSError, ValueError):
        return None


def replay_config(config: Config, recording: Path, args: argparse.Namespace) -> Config:
    """`config` with its simulated sensors replaying `recording`, preloaded, at their
    rate_hz and sync_offset_s, placed by a calibration file of the simulator's poses
    (written beside the recording: a replay sensor has no pose of its own)."""
    from calibration.calfile import Calibration, SensorCalibration, format_calibration
    from drivers.recording import read_meta
    from drivers.sim.world import sim_pose, sim_serial

    recorded = read_meta(recording).sensors
    names = [name for name, sensor in config.sensors.items()
             if sensor.driver == "sim" and name in recorded]
    poses = recording / POSES_FILE
    poses.write_text(format_calibration(Calibration({
        name: SensorCalibration(sim_serial(config, name), sim_pose(config, name))
        for name in names})))
    data = config.model_dump()
    for name in names:
        sensor = config.sensors[name]
        data["sensors"][name] = {
            "driver": "replay", "path": str(recording), "rate_hz": sensor.rate_hz,
            "sync_offset_s": sensor.sync_offset_s, "preload": True, "loop": True,
            "replay_pace": "rate_hz", "replay_latency_s": args.replay_latency,
            "replay_jitter_s": args.replay_jitter}
    data["calibration"]["file"] = str(poses)
    return Config.model_validate(data)


# --- the interpreter-lock profile ------------------------------------------------------


def start_profile(seconds: float, out: Path) -> subprocess.Popen:
    """py-spy sampling which thread holds the interpreter lock, without stopping them."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).is_file():
        raise SystemExit("bench_service: --profile needs py-spy (pip install .[bench])")
    return subprocess.Popen(
        [spy, "record", "--gil", "--threads", "--nonblocking", "-r", "100",
         "-d", str(max(1, round(seconds))), "-f", "raw", "-o", str(out),
         "--pid", str(os.getpid())],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def summarize_profile(path: Path, seconds: float, top: int = 15) -> dict:
    """Samples with the lock held by thread, and the functions holding it (self samples)."""
    by_thread: collections.Counter[str] = collections.Counter()
    by_function: collections.Counter[str] = collections.Counter()
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = stack.split(";")
        thread = frames[0].split(":", 1)[-1].strip()
        by_thread[thread.split("#")[0]] += int(count)
        if len(frames) > 1:
            by_function[frames[-1].split(" (")[0] + f" [{thread}]"] += int(count)
    total = sum(by_thread.values())
    possible = 100 * seconds
    return {"seconds": seconds, "rate_hz": 100,
            "lock_held_share": round(total / possible, 3) if possible else None,
            "samples_by_thread": dict(by_thread.most_common()),
            "top_functions": dict(by_function.most_common(top))}


# --- one mode --------------------------------------------------------------------------


def on_free_ports(config: Config) -> Config:
    """`config` with its metrics endpoint and operator page on ports the system picks: a
    benchmark must not fail, or measure another service, because a port is taken."""
    return config.model_copy(update={
        "metrics": config.metrics.model_copy(update={"port": 0}),
        "ui": config.ui.model_copy(update={"port": 0})})


def run_mode(mode: str, args: argparse.Namespace) -> dict:
    config = on_free_ports(load_config(args.config))
    recording = None
    if mode == "replay":
        recording = ensure_recording(args)
        config = replay_config(config, recording, args)
    if args.realtime is not None:
        config = config.model_copy(update={"service": config.service.model_copy(
            update={"realtime_priority": args.realtime})})
    fastest_hz = max((sensor.rate_hz for sensor in config.sensors.values()), default=30.0)
    capacity = int(args.duration * fastest_hz * 1.1) + 1000
    record = PlanRecord(capacity)
    trace = LoopTrace(list(config.sensors), capacity)
    install(trace)

    def on_plan(frame_set, plan, latency_s: float) -> None:
        now_s = time.monotonic()
        record.add(now_s - start, latency_s, plan.aimed, len(plan.rocks))
        trace.add(frame_set, now_s)

    app = App(config, environ={}, on_plan=on_plan)
    start = time.monotonic()
    app.start()
    started = time.monotonic()
    trace.begin()
    service_cpu0, threads_cpu0, helpers_cpu0 = cpu_s(), thread_cpu_s(), helper_cpu_s()
    sched0, faults0 = thread_schedstat_s(), page_faults()
    busy0, total0, stolen0 = machine_jiffies()
    rss: list[tuple[float, float]] = []
    heap: list[tuple[float, float, float, float]] = []
    helpers_rss: dict[str, list[tuple[float, float]]] = {name: [] for name in HELPERS}
    profile_at_s = max(0.0, args.duration / 2 - args.profile / 2) if args.profile else None
    profiler: subprocess.Popen | None = None
    profile_file = Path(tempfile.mkstemp(prefix="bench-gil-", suffix=".txt")[1])

    readings: list[Reading] = []
    pile: list[tuple[float, int, int, float]] = []

    def sample(elapsed_s: float) -> None:
        rocks = station_rocks(app)
        if rocks is not None:
            pile.append((round(elapsed_s, 1), *rocks))
        rss.append((round(elapsed_s, 1), round(rss_mib(), 1)))
        if (sizes := heap_mib()) is not None:
            heap.append((round(elapsed_s, 1), *sizes))
        for name, mib in helper_rss_mib().items():
            helpers_rss[name].append((round(elapsed_s, 1), round(mib, 1)))
        readings.append(Reading(elapsed_s, cpu_s(), thread_cpu_s(), helper_cpu_s(),
                                machine_jiffies(), reference_work_ms()))

    while (elapsed := time.monotonic() - start) < args.duration:
        sample(elapsed)
        if profile_at_s is not None and profiler is None and elapsed >= profile_at_s:
            profiler = start_profile(args.profile, profile_file)
        next_s = min(args.sample, max(0.0, args.duration - elapsed))
        if profile_at_s is not None and profiler is None:
            next_s = min(next_s, max(0.0, profile_at_s - elapsed))
        time.sleep(next_s)
    sample(time.monotonic() - start)
    wall_s = time.monotonic() - started
    service_cpu, threads_cpu, helpers_cpu = cpu_s(), thread_cpu_s(), helper_cpu_s()
    sched, faults1 = thread_schedstat_s(), page_faults()
    busy1, total1, stolen1 = machine_jiffies()
    app.stop()
    profile = None
    if profiler is not None:
        profiler.wait()
        profile = summarize_profile(profile_file, args.profile)
    profile_file.unlink(missing_ok=True)
    if recording is not None and not args.recording:
        shutil.rmtree(recording, ignore_errors=True)
    result = figures(app, config, record, args)
    for row in result["latency_ms_by_window"]:
        row.update(window_breakdown(readings, pile, record, trace, start, row["from_s"],
                                    row["from_s"] + args.window))
    frames_per_sensor = None if recording is None else (
        len(list(recording.glob("*.npz"))) // max(len(app.names), 1))
    rows, first_seq = trace.filled()
    result.update({
        "mode": mode,
        "recording": None if recording is None else {
            "path": str(recording), "made_from": recording_note(recording),
            "frames_per_sensor": frames_per_sensor,
            "replay_latency_s": args.replay_latency, "replay_jitter_s": args.replay_jitter},
        "cpu_percent_of_one_core": {
            "service": round(100 * (service_cpu - service_cpu0) / wall_s, 1),
            "service_threads": {name: round(100 * (seconds - threads_cpu0.get(name, 0.0))
                                            / wall_s, 1)
                                for name, seconds in sorted(threads_cpu.items())},
            "helpers": {name: round(100 * (seconds - helpers_cpu0.get(name, 0.0)) / wall_s, 1)
                        for name, seconds in helpers_cpu.items()},
        },
        "run_queue_wait_percent": {
            name: round(100 * (waited - sched0.get(name, (0.0, 0.0))[1]) / wall_s, 1)
            for name, (_, waited) in sorted(sched.items())
            if waited - sched0.get(name, (0.0, 0.0))[1] >= 0.0005 * wall_s},
        "page_faults_per_s": {"minor": round((faults1[0] - faults0[0]) / wall_s, 1),
                              "major": round((faults1[1] - faults0[1]) / wall_s, 2)},
        "loop_trace": summarize(rows, first_seq, frames_per_sensor, trace.missed),
        "gc_pauses": trace.gc_figures(start),
        "machine_busy_percent": round(100 * (busy1 - busy0) / max(total1 - total0, 1), 1),
        "machine_stolen_percent": round(100 * (stolen1 - stolen0) / max(total1 - total0, 1), 1),
        "gil_profile": profile,
        "station_rocks": pile,
        "rss_mib": rss,
        # (s, C heap MiB, in use MiB, anonymous resident MiB): `heap_mib`
        "heap_mib": heap,
        "station_rss_mib": helpers_rss["sim-station"],
        "physics_rss_mib": helpers_rss["sim-physics"],
        "residual_worker_rss_mib": helpers_rss["registration-residual"],
    })
    result.update(rss_after_warmup(rss, args.warmup))
    warm_heap = [size for at_s, size, _, _ in heap if at_s >= args.warmup]
    result["heap_growth_after_warmup_mib"] = (round(max(warm_heap) - min(warm_heap), 1)
                                              if len(warm_heap) >= 2 else None)
    return result


def station_rocks(app: App) -> tuple[int, int, float] | None:
    """(rocks, oversize rocks, the oversize rocks' footprints' sum in m²) on the
    simulated grate now, from the station's ground truth (None without a simulated
    sensor): whether the pile the service sees grows, or changes, over a run."""
    for sensor in list(app._sensors.values()):
        world = getattr(sensor, "world", None)
        if world is not None and hasattr(world, "truth_rocks"):
            try:
                truth = world.truth_rocks()
            except Exception:  # the station closing: no sample
                return None
            return (len(truth), sum(rock.oversize for rock in truth),
                    round(sum(float(rock.extent_m[0] * rock.extent_m[1]) for rock in truth
                              if rock.oversize), 2))
    return None


@dataclass(frozen=True)
class Reading:
    """One sample of the run's processor use, for the figures per window."""

    at_s: float  # since the service's start
    service_cpu_s: float
    threads_cpu_s: dict[str, float]
    helpers_cpu_s: dict[str, float]
    jiffies: tuple[int, int, int]  # machine busy, total, stolen
    reference_ms: float  # `reference_work_ms`


def window_breakdown(readings: list[Reading], pile: list[tuple[float, int, int, float]],
                     record: PlanRecord, trace: LoopTrace, start_s: float, from_s: float,
                     to_s: float) -> dict:
    """What one window of the run was made of, to tell a slow window's causes apart: the
    rocks per plan, their fused clouds' points and the median segments, the rocks and
    oversize rocks on the simulated grate (a heavier pile),
    CPU per frame set of the frame path and the station's (more work, or slower
    processors), the fixed work's time (slower processors), the machine's busy and
    stolen shares (other work)."""
    inside = [reading for reading in readings if from_s <= reading.at_s <= to_s]
    on_grate = np.array([values for at_s, *values in pile if from_s <= at_s <= to_s]
                        ).reshape(-1, 3)
    planned_at_s, _, _, rocks = record.filled(with_rocks=True)
    in_window = (planned_at_s >= from_s) & (planned_at_s < to_s)
    result: dict = {
        "rocks_per_plan": round(float(rocks[in_window].mean()), 1) if in_window.any()
        else None,
        **(trace.between(start_s + from_s, start_s + to_s) or {})}
    if len(on_grate):
        rocks_mean, oversize_mean, footprint_mean = on_grate.mean(axis=0).tolist()
        result.update({"station_rocks_mean": round(rocks_mean, 1),
                       "station_oversize_mean": round(oversize_mean, 1),
                       "station_oversize_footprint_m2": round(footprint_mean, 2)})
    if len(inside) < 2:
        return result
    first, last = inside[0], inside[-1]
    seconds = last.at_s - first.at_s
    sets = int(((planned_at_s >= first.at_s) & (planned_at_s < last.at_s)).sum())

    def per_set_ms(before: dict[str, float], after: dict[str, float],
                   names: tuple[str, ...]) -> float | None:
        used = sum(after.get(name, 0.0) - before.get(name, 0.0) for name in names)
        return round(1000 * used / sets, 1) if sets else None

    busy = last.jiffies[0] - first.jiffies[0]
    total = max(last.jiffies[1] - first.jiffies[1], 1)
    result.update({
        "service_cpu_percent": round(100 * (last.service_cpu_s - first.service_cpu_s)
                                     / seconds, 1),
        "cpu_ms_per_frame_set": {
            "acquisition": per_set_ms(first.threads_cpu_s, last.threads_cpu_s,
                                      tuple(n for n in last.threads_cpu_s
                                            if n.startswith("acquire-"))),
            "perception": per_set_ms(first.threads_cpu_s, last.threads_cpu_s,
                                     ("perception",)),
            # the perception stage's helpers (edge.perception.node_ranges)
            "perception_helpers": per_set_ms(first.threads_cpu_s, last.threads_cpu_s,
                                             tuple(n for n in last.threads_cpu_s
                                                   if n.startswith("node-ranges-"))),
            "planning": per_set_ms(first.threads_cpu_s, last.threads_cpu_s, ("planning",)),
            "station": per_set_ms(first.helpers_cpu_s, last.helpers_cpu_s,
                                  ("sim-station",))},
        "reference_work_ms": round(float(np.median([r.reference_ms for r in inside])), 2),
        "machine_busy_percent": round(100 * busy / total, 1),
        "machine_stolen_percent": round(100 * (last.jiffies[2] - first.jiffies[2]) / total,
                                        1)})
    return result


def figures(app: App, config: Config, record: PlanRecord, args: argparse.Namespace) -> dict:
    """The service's own counters and the plans' latency."""
    registry = app.metrics.registry
    formed = registry.get_sample_value("rockbreaker_frame_sets_total") or 0.0
    processed = registry.get_sample_value("rockbreaker_frame_sets_processed_total") or 0.0
    frames = {name: registry.get_sample_value("rockbreaker_frames_total", {"sensor": name})
              for name in app.names}
    drops = {}
    for name in app.names:
        for reason in DROP_REASONS:
            value = registry.get_sample_value("rockbreaker_frames_dropped_total",
                                              {"sensor": name, "reason": reason})
            if value:
                drops[f"{name}/{reason}"] = value
    stage_ms = {}
    for stage in STAGES:
        count = registry.get_sample_value("rockbreaker_pipeline_latency_seconds_count",
                                          {"stage": stage}) or 0
        total = registry.get_sample_value("rockbreaker_pipeline_latency_seconds_sum",
                                          {"stage": stage}) or 0
        stage_ms[stage] = round(1000 * total / count, 1) if count else None
    planned_at_s, lat, aimed, _ = record.filled(with_rocks=True)
    planned_lat = lat  # one per plan made: none on a machine too busy to make any
    if not lat.size:
        lat, aimed = np.array([np.nan]), np.array([True])
    return {
        "machine": describe_machine(),
        "machine_identity": machine_identity(),
        "priority": priority(),
        "duration_s": args.duration,
        "sensors": {name: s.rate_hz for name, s in config.sensors.items()},
        "realtime_priority": config.service.realtime_priority,
        "frames": frames,
        "frame_rate_hz": {name: round((count or 0) / args.duration, 1)
                          for name, count in frames.items()},
        "frame_sets_formed": formed,
        "frame_sets_processed": processed,
        "dropped_for_lack_of_time": round(1 - processed / formed, 4) if formed else None,
        "processed_late": registry.get_sample_value("rockbreaker_frame_sets_late_total"),
        "latency_ms": _percentiles(lat),
        "latency_ms_aimed": _percentiles(lat[aimed]),
        "plans_aimed": int(aimed.sum()),
        "latency_ms_by_window": _by_window(planned_at_s, planned_lat, args.window),
        "plans_over_target": int((lat > TARGET_LATENCY_S).sum()),
        "max_latency_at_s": round(float(planned_at_s[np.argmax(lat)]), 1) if planned_at_s.size
        else None,
        "seconds_with_most_plans_over_target": _slowest_seconds(planned_at_s, planned_lat),
        "stage_mean_ms": stage_ms,
        "drops": drops,
        "plans_sent": registry.get_sample_value("rockbreaker_plans_sent_total"),
        "targets_sent": registry.get_sample_value("rockbreaker_targets_sent_total"),
        # rocks measured passing that stayed on the bars and became targets
        "rocks_stayed": registry.get_sample_value("rockbreaker_rocks_stayed_total"),
        "plan_record_grew": record.grown,
        # frames the perception stage cropped itself: their crop not made on arrival or
        # forgotten within [service] crop_budget_mb (FrameCrops)
        "crops_made_again": None if app.worker is None else app.worker.crops.cropped_again,
        "blackbox_check": None if app.blackbox is None else app.blackbox.check().message,
        "faults": faults(registry, app, config, frames, args.duration),
    }


#: drop reasons that are faults of a sensor or of the loop, not lack of time
FAULT_DROPS = ("timeout", "incomplete", "sequence_gap", "queue_overflow")


def faults(registry, app: App, config: Config, frames: dict, duration_s: float) -> list[str]:
    """What went wrong besides lack of time, one line each: a mode whose figures look good
    must still say that a sensor ran slow, reconnected, or a stage failed or stalled."""
    found = []
    errors = registry.get_sample_value("rockbreaker_perception_errors_total") or 0
    if errors:
        found.append(f"{errors:.0f} frame sets lost to perception errors")
    for name in app.names:
        rate_hz = (frames.get(name) or 0) / duration_s
        if rate_hz < 0.95 * config.sensors[name].rate_hz:
            found.append(f"sensor {name}: {rate_hz:.1f} Hz, below its "
                         f"{config.sensors[name].rate_hz:g} Hz")
        reconnects = registry.get_sample_value("rockbreaker_sensor_reconnects_total",
                                               {"sensor": name}) or 0
        if reconnects:
            found.append(f"sensor {name}: {reconnects:.0f} reconnects")
        for reason in FAULT_DROPS:
            count = registry.get_sample_value("rockbreaker_frames_dropped_total",
                                              {"sensor": name, "reason": reason}) or 0
            if count:
                found.append(f"sensor {name}: {count:.0f} frames dropped ({reason})")
    for metric in registry.collect():
        for sample in metric.samples:
            if sample.name == "rockbreaker_stage_stalls_total" and sample.value:
                found.append(f"stage {sample.labels['stage']}: {sample.value:.0f} stalls")
    return found


def rss_after_warmup(rss: list[tuple[float, float]], warmup_s: float) -> dict:
    """Growth (max - min) and least-squares slope of the service's RSS after the warm-up."""
    warm = np.array([(t, m) for t, m in rss if t >= warmup_s])
    if len(warm) < 2:
        return {"rss_warmup_s": warmup_s, "rss_growth_after_warmup_mib": None,
                "rss_slope_after_warmup_mib_per_min": None}
    slope = np.polyfit(warm[:, 0], warm[:, 1], 1)[0] * 60
    return {"rss_warmup_s": warmup_s,
            "rss_growth_after_warmup_mib": round(float(np.ptp(warm[:, 1])), 1),
            "rss_slope_after_warmup_mib_per_min": round(float(slope), 3)}


# --- the command -----------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=("both", *MODES), default="both")
    parser.add_argument("--config", default=None, help="site config (default: built-in)")
    parser.add_argument("--duration", type=float, default=180.0, help="seconds per mode")
    parser.add_argument("--sample", type=float, default=10.0, help="RSS sample period, s")
    parser.add_argument("--warmup", type=float, default=60.0,
                        help="seconds after which the resident set must be flat")
    parser.add_argument("--window", type=float, default=300.0,
                        help="latency percentiles also per window of this many seconds")
    parser.add_argument("--recording", default=None,
                        help="replay mode: this recording, made here first if absent")
    parser.add_argument("--scenes", type=int, default=4, help="replay mode: piles recorded")
    parser.add_argument("--frames-per-scene", type=int, default=15,
                        help="replay mode: frames recorded of each pile per sensor")
    parser.add_argument("--seed", type=int, default=11, help="replay mode: piles' seed")
    parser.add_argument("--replay-latency", type=float, default=0.005,
                        help="replay mode: seconds from trigger to delivery")
    parser.add_argument("--replay-jitter", type=float, default=0.002,
                        help="replay mode: scale of the half-normal extra delay, s")
    parser.add_argument("--profile", type=float, default=0.0,
                        help="seconds of py-spy interpreter-lock samples mid-run (0: none)")
    parser.add_argument("--priority", type=int, default=None,
                        help="run at this nice level in a scheduler group of its own "
                             "(a new session whose autogroup gets the same nice; "
                             "negative needs root)")
    parser.add_argument("--realtime", type=int, choices=range(100), default=None,
                        metavar="0-99", help="service.realtime_priority for the run "
                        "(default: the config's): the frame path's threads at SCHED_FIFO")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--results", type=Path, default=RESULTS_DIR,
                        help="write the run's figures as one new file in this directory")
    parser.add_argument("--no-results", action="store_true", help="no results file")
    return parser.parse_args(argv)


def commit() -> str:
    """The checked-out commit, `-dirty` with uncommitted changes to tracked files."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


AUTOGROUP = Path("/proc/self/autogroup")


def take_priority(nice: int, argv: list[str]) -> None:
    """Run this benchmark at `nice` against the machine's other work. With the kernel's
    autogroups (sched_autogroup_enabled) a nice level orders threads only within their
    session's group, and each session's group gets an equal share whatever the nice of
    its processes: `nice -n -10` alone left the service a third of a core beside seven
    sessions' jobs at nice 15. So the benchmark runs in a session of its own (re-executed
    under `setsid --wait` when it leads its process group) whose group gets `nice` too."""
    if os.getsid(0) != os.getpid():
        try:
            os.setsid()
        except PermissionError:  # a process group leader: setsid(1) forks first
            code = subprocess.run(["setsid", "--wait", sys.executable, __file__, *argv]
                                  ).returncode
            raise SystemExit(code) from None
    try:
        if AUTOGROUP.exists():
            AUTOGROUP.write_text(f"{nice}\n")
        os.setpriority(os.PRIO_PROCESS, 0, nice)  # before any thread: threads inherit it
    except OSError as exc:
        raise SystemExit(f"bench_service: --priority {nice}: {exc.strerror or exc}") from None


def priority() -> dict:
    """This process's nice level and its scheduler autogroup's (None without autogroups)."""
    try:
        group = AUTOGROUP.read_text().split()
        group_nice = int(group[-1]) if group else None
    except (OSError, ValueError):
        group_nice = None
    return {"nice": os.getpriority(os.PRIO_PROCESS, 0), "autogroup_nice": group_nice}


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.priority is not None:
        take_priority(args.priority, list(argv if argv is not None else sys.argv[1:]))
    begun = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    checked_out = commit()  # before the run: the tree may move while it runs
    if args.mode == "both":
        modes = {}
        forwarded = [arg for arg in (argv if argv is not None else sys.argv[1:])]
        # as the unit runs the service (deploy/rockbreaker-edge.service): one malloc arena
        environment = {"MALLOC_ARENA_MAX": "1", **os.environ}
        for mode in MODES:
            with tempfile.NamedTemporaryFile(suffix=".json") as out:
                subprocess.run([sys.executable, __file__, *forwarded, "--mode", mode,
                                "--json", out.name, "--no-results"], check=True,
                               stdout=subprocess.DEVNULL, env=environment)
                modes[mode] = json.loads(Path(out.name).read_text())
    else:
        modes = {args.mode: run_mode(args.mode, args)}
    document = {"command": " ".join(["benchmarks/bench_service.py",
                                     *(argv if argv is not None else sys.argv[1:])]),
                "commit": checked_out, "started": begun,
                "machine": describe_machine(), "machine_identity": machine_identity(),
                "priority": priority(), "modes": modes,
                "summary": {mode: summary(result) for mode, result in modes.items()}}
    text = json.dumps(document if args.mode == "both" else modes[args.mode], indent=2)
    print(json.dumps(document["summary"], indent=2))
    if args.json:
        args.json.write_text(text + "\n")
    if not args.no_results:
        args.results.mkdir(parents=True, exist_ok=True)
        stamp = begun.replace(":", "").replace("-", "")
        path = args.results / f"service-{stamp}-{args.mode}.json"
        path.write_text(json.dumps(document, indent=2) + "\n")
        print(f"results: {path}", file=sys.stderr)


def summary(result: dict) -> dict:
    """The figures the targets are stated in, one line per mode."""
    cpu = result["cpu_percent_of_one_core"]
    return {"dropped": result["dropped_for_lack_of_time"],
            "latency_ms": result["latency_ms"],
            "frame_rate_hz": result["frame_rate_hz"],
            "stage_mean_ms": result["stage_mean_ms"],
            "rss_growth_after_warmup_mib": result["rss_growth_after_warmup_mib"],
            "rss_slope_after_warmup_mib_per_min": result["rss_slope_after_warmup_mib_per_min"],
            "heap_growth_after_warmup_mib": result.get("heap_growth_after_warmup_mib"),
            "cpu_service_percent": cpu["service"], "cpu_helpers_percent": cpu["helpers"],
            "machine_busy_percent": result["machine_busy_percent"],
            "machine_stolen_percent": result["machine_stolen_percent"],
            "slowest_1_percent_ms": (result["loop_trace"].get("slowest_1_percent")
                                     or {}).get("mean_ms"),
            "gil_lock_held_share": (result["gil_profile"] or {}).get("lock_held_share"),
            "faults": result["faults"]}


class PlanRecord:
    """Each plan's (seconds since start, frame-to-plan latency, whether it was aimed), in
    arrays filled in place: written before the run, so the record's own memory is
    resident from the start and does not show as growth of the service's (a list of
    floats grew by 3.4 MB in 30 minutes). Past its capacity it grows, and says so in
    the figures."""

    def __init__(self, capacity: int) -> None:
        self.at_s = np.full(capacity, np.nan)
        self.latency_s = np.full(capacity, np.nan)
        self.aimed = np.zeros(capacity, dtype=bool)
        self.rocks = np.zeros(capacity, dtype=np.int32)
        self.grown = False
        self._count = 0
        self._lock = threading.Lock()

    def add(self, at_s: float, latency_s: float, aimed: bool, rocks: int = 0) -> None:
        with self._lock:
            if self._count == len(self.at_s):
                self.at_s = np.concatenate([self.at_s, np.full(len(self.at_s), np.nan)])
                self.latency_s = np.concatenate([self.latency_s,
                                                 np.full(len(self.latency_s), np.nan)])
                self.aimed = np.concatenate([self.aimed, np.zeros(len(self.aimed), bool)])
                self.rocks = np.concatenate([self.rocks, np.zeros(len(self.rocks), np.int32)])
                self.grown = True
            self.at_s[self._count] = at_s
            self.latency_s[self._count] = latency_s
            self.aimed[self._count] = aimed
            self.rocks[self._count] = rocks
            self._count += 1

    def filled(self, with_rocks: bool = False) -> tuple[np.ndarray, ...]:
        """(seconds since start, latency s, aimed) of every plan so far; with_rocks:
        and the rocks each plan found."""
        with self._lock:
            count = self._count
            columns = (self.at_s[:count].copy(), self.latency_s[:count].copy(),
                       self.aimed[:count].copy())
            return (*columns, self.rocks[:count].copy()) if with_rocks else columns


def _percentiles(latency_s: np.ndarray) -> dict[str, float | None]:
    """p50 / p99 / max in milliseconds (None without plans)."""
    if not latency_s.size:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": round(float(np.percentile(latency_s, 50)) * 1000, 1),
            "p99": round(float(np.percentile(latency_s, 99)) * 1000, 1),
            "max": round(float(latency_s.max()) * 1000, 1)}


def _by_window(at_s: np.ndarray, latency_s: np.ndarray, window_s: float) -> list[dict]:
    """p50 / p99 of the frame sets planned in each window: a tail that comes in episodes
    (heavy piles, a busy boom) shows in some windows, not in all."""
    rows = []
    for start_s in np.arange(0.0, float(at_s.max()) if at_s.size else 0.0, window_s):
        inside = latency_s[(at_s >= start_s) & (at_s < start_s + window_s)]
        if inside.size:
            rows.append({"from_s": round(float(start_s)), "frame_sets": int(inside.size),
                         "p50": round(float(np.percentile(inside, 50)) * 1000, 1),
                         "p99": round(float(np.percentile(inside, 99)) * 1000, 1)})
    return rows


def _slowest_seconds(at_s: np.ndarray, latency_s: np.ndarray, count: int = 5) -> list[dict]:
    """The seconds of the run with the most plans over the target, and their worst
    latency: whether the 1 % the p99 allows goes to stalls of seconds or is spread."""
    slow = latency_s > TARGET_LATENCY_S
    seconds = np.floor(at_s[slow]).astype(np.int64)
    if not seconds.size:
        return []
    present, counts = np.unique(seconds, return_counts=True)
    rows = []
    for index in np.argsort(-counts, kind="stable")[:count]:
        inside = latency_s[slow][seconds == present[index]]
        rows.append({"second": int(present[index]), "plans_over_target": int(counts[index]),
                     "max_ms": round(float(inside.max()) * 1000, 1)})
    return rows


if __name__ == "__main__":
    main()
