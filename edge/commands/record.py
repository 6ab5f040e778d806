"""Record raw frames of every configured sensor into a recording directory.

Works with any 3D driver (blaze, sim, replay): N frames per sensor, read in
turn, written as `meta.json` plus one `SEQ_NAME.npz` per frame and sensor
(metres, sensor frame, NaN invalid), which the replay driver and `edge detect`
read back. SEQ numbers the frame set (one frame of each sensor, read in the same
turn), not a sensor's own counter: two cameras count from their own open and a
dropped buffer moves one on, so their own numbers part, and `edge detect` pairs
a recording's frames by SEQ. Timeouts and incomplete buffers are retried and counted; a lost
sensor ends the recording with exit 1 (what was written stays valid).

Each file is written whole or not at all (temporary name, fsync, rename): a
full disk ends the recording with one line naming the file, exit 1, and
leaves only whole frames. An --out that already holds files is refused
(exit 2) unless --append (a recording of the same sensors and serials: its
sequence numbers go on) or --overwrite.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from edge.arguments import COUNT, SECONDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="site config merged over service.toml")
    parser.add_argument("--frames", type=COUNT, required=True, help="frames to record per sensor")
    parser.add_argument("--out", required=True, type=Path, help="recording directory")
    parser.add_argument("--preload", action="store_true",
                        help="replay sensors decode their recording once at start "
                             "(config key sensors.NAME.preload)")
    parser.add_argument(
        "--timeout", type=SECONDS, default=2.0, help="seconds to wait for one frame (default 2)"
    )
    existing = parser.add_mutually_exclusive_group()
    existing.add_argument("--append", action="store_true",
                          help="add to the recording in --out (same sensors and serials)")
    existing.add_argument("--overwrite", action="store_true",
                          help="replace the recording in --out")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from drivers import create_sensor
    from drivers.base import FrameIncomplete, FrameTimeout, SensorError
    from drivers.context import SensorContext
    from drivers.recording import RecordingError, RecordingWriter
    from edge.config import load_config
    from edge.stereo.sensor import is_stereo

    config = load_config(args.config)
    if args.preload:
        from drivers.replay import preloaded

        config = preloaded(config)
    if not config.sensors:
        print("edge record: the config names no sensors", file=sys.stderr)
        return 2
    stereo = {name: _known_stereo_calibration(config, name) for name in config.sensors
              if is_stereo(config, name)}
    context = SensorContext()
    sensors = {name: create_sensor(name, config, context) for name in config.sensors}
    opened = []
    dropped = {"timeout": 0, "incomplete": 0}
    try:
        for sensor in sensors.values():
            sensor.open()
            opened.append(sensor)
        writer = RecordingWriter(args.out, {name: s.serial for name, s in sensors.items()},
                                 stereo, existing="append" if args.append else
                                 "overwrite" if args.overwrite else "refuse")
        with tqdm(total=args.frames * len(sensors), unit="frame", desc="record") as progress:
            for frame_set in range(args.frames):
                for name, sensor in sensors.items():
                    while True:
                        try:
                            frame = sensor.read(args.timeout)
                        except FrameTimeout:
                            dropped["timeout"] += 1
                        except FrameIncomplete:
                            dropped["incomplete"] += 1
                        else:
                            break
                        if sum(dropped.values()) > 10 * args.frames * len(sensors):
                            raise FrameTimeout(f"{name}: too many dropped frames")
                    writer.write(dataclasses.replace(frame, seq=frame_set))
                    progress.update()
    except (SensorError, RecordingError, OSError) as exc:
        print(f"edge record: {exc}", file=sys.stderr)
        return 1
    finally:
        for sensor in opened:
            sensor.close()
        context.close()
    print(
        f"recorded {args.frames} frame(s) of {len(sensors)} sensor(s) to {args.out} "
        f"(dropped: {dropped['timeout']} timeout, {dropped['incomplete']} incomplete)"
    )
    return 0


def _known_stereo_calibration(config: Any, name: str) -> Any:
    """A stereo sensor's calibration for the recording's meta.json, None when there is
    none yet (a pair recorded to be calibrated from): its pictures are recorded raw."""
    from edge.config import ConfigError
    from edge.stereo.sensor import stereo_calibration

    try:
        return stereo_calibration(config, name)
    except ConfigError:
        return None
