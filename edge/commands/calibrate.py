"""Register the sensors (ToF, stereo), put the world frame on the grate, write the file.

    edge calibrate [--config FILE] [--ply NAME=FILE ...] [--units mm|m] [--init FILE]
                   [--coarse auto|features] [--origin X,Y,Z] [--out FILE] [--check]
    edge calibrate stereo (--pairs DIR | --left IMG... --right IMG...) --board COLSxROWS
                   --square-m S [--sensor NAME] --out FILE
    edge calibrate boom [--config FILE] [--pairs FILE] [--out FILE]

Without --ply the configured sensors are opened and a few frames of each are
averaged. --check compares the stored file against the clouds instead of
writing one (exit 1 when the residual is above [calibration] check_max_rmse_m).
A calibration below the quality thresholds is refused (exit 1), nothing written.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from calibration.calfile import (
    Calibration,
    CalibrationError,
    SensorCalibration,
    provenance,
    read_calibration,
    write_calibration,
)
from calibration.check import combined_rmse_m, pair_residuals, world_points
from calibration.registration import (
    RegistrationError,
    grate_top_agreement,
    prepare_clouds,
    register_sensors,
)
from calibration.sources import SensorCloud, capture_live, read_cloud_file
from calibration.zero_adjust import ZeroAdjustment, zero_adjust
from drivers.sim_config import SimSensorConfig
from edge.arguments import Numbers
from edge.config import CalibrationConfig, Config, ConfigError, load_config
from edge.geometry import look_at_transform

DEFAULT_OUT = "calibration.toml"


def _ply(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"--ply wants NAME=FILE, got {text!r}")
    return name, path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--config", help="site config merged over service.toml")
    parser.add_argument("--ply", action="append", type=_ply, default=[], metavar="NAME=FILE",
                        help="one sensor's cloud in its own frame (PLY/PCD), once per sensor")
    parser.add_argument("--units", choices=("mm", "m"), default="m",
                        help="units of the --ply files (default m)")
    parser.add_argument("--init", metavar="FILE",
                        help="calibration TOML whose transforms are the rough poses")
    parser.add_argument("--coarse", choices=("auto", "features"), default="auto",
                        help="auto: --init, else the config's position_m/look_at_m, else "
                             "the grate each sensor sees (FPFH features where a sensor finds "
                             "none); features: as with neither, the config's poses ignored")
    parser.add_argument("--origin", type=Numbers(3, "X,Y,Z in metres"), metavar="X,Y,Z",
                        help="world origin in the grate-centred frame (default: grate centre)")
    parser.add_argument("--out", metavar="FILE",
                        help=f"calibration file to write (--check: to read); default "
                             f"[calibration] file, else {DEFAULT_OUT}")
    parser.add_argument("--check", action="store_true",
                        help="measure the stored calibration's residual; write nothing")
    sub = parser.add_subparsers(dest="mode", metavar="stereo|boom")
    from calibration.boom_command import __doc__ as boom_doc
    from calibration.boom_command import add_boom_arguments
    from calibration.stereo import add_stereo_arguments

    add_stereo_arguments(sub.add_parser(
        "stereo", help="calibrate a stereo pair from chessboard image pairs"))
    add_boom_arguments(sub.add_parser(
        "boom", help="measure the world -> boom base transform from touched points",
        description=boom_doc, formatter_class=argparse.RawDescriptionHelpFormatter))


def _clouds(args: argparse.Namespace, config: Config, bar: tqdm) -> dict[str, SensorCloud]:
    if args.ply:
        clouds = {}
        for name, path in args.ply:
            if name in clouds:
                raise CalibrationError(f"--ply {name}= given twice")
            bar.set_description(f"reading {name}")
            serial = config.sensors[name].named_serial if name in config.sensors else ""
            clouds[name] = read_cloud_file(name, path, args.units, serial)
        return clouds
    # every sensor, stereo pairs included: theirs deliver the depth cloud of their
    # rectified pair (edge/stereo/sensor.py; the pair's own calibration must exist)
    names = list(config.sensors)
    if not names:
        raise ConfigError("no [sensors.NAME] configured and no --ply given")
    frames = config.calibration.frames
    # registration wants the most accurate depth, not the fastest: a stereo pair is swept
    # at full resolution here (about 1.4 times less depth error than the service's default)
    config = config.model_copy(update={"stereo": config.stereo.model_copy(
        update={"downsample": 1})})

    def tick(what: str) -> None:
        bar.set_description(what)
        bar.refresh()

    return capture_live(config, names, frames, tick)


def _rough_poses(args: argparse.Namespace, config: Config,
                 names: list[str]) -> dict[str, np.ndarray] | None:
    if args.init:
        stored = read_calibration(args.init)
        return {name: s.transform for name, s in stored.sensors.items() if name in names}
    if args.coarse == "features":
        return None
    poses = {}
    for name in names:
        sensor = config.sensors.get(name)
        if isinstance(sensor, SimSensorConfig):
            poses[name] = look_at_transform(np.array(sensor.position_m),
                                            np.array(sensor.look_at_m), sensor.roll_deg)
    return poses or None


def _registration_limits(config: Config, names: list[str]) -> CalibrationConfig:
    """[calibration] as registration applies it: with a stereo sensor among `names`, its
    depth (about 1 cm of noise at 4 m, three times a blaze's) is accepted up to
    `stereo_max_rmse_m` of ICP residual instead of `max_rmse_m`."""
    from edge.stereo.sensor import is_stereo

    limits = config.calibration
    if any(name in config.sensors and is_stereo(config, name) for name in names):
        limits = limits.model_copy(update={"max_rmse_m": max(limits.max_rmse_m,
                                                             limits.stereo_max_rmse_m)})
    return limits


def solve(clouds: dict[str, SensorCloud], config: Config,
          rough: dict[str, np.ndarray] | None = None, origin_m: np.ndarray | None = None,
          bar: tqdm | None = None, record: list | None = None
          ) -> tuple[Calibration, ZeroAdjustment]:
    """Registration then zero adjustment, then the grate-top agreement of the sensors:
    the calibration of these clouds (not written). `record` receives the scored
    registration hypotheses (see `register_sensors`)."""
    names = list(clouds)
    reference = config.calibration.reference or names[0]
    if reference not in clouds:
        raise ConfigError(f"config key calibration.reference: no cloud for {reference!r}")

    def progress(what: str) -> None:
        if bar is not None:
            bar.set_description(f"registering {what}")
            bar.refresh()

    limits = _registration_limits(config, names)
    prepared = prepare_clouds({name: cloud.points_m for name, cloud in clouds.items()}, limits)
    registered = register_sensors(prepared, limits, reference, rough, progress, record,
                                  config.site.grate)
    if bar is not None:
        bar.update(1)
        bar.set_description("zero adjustment")
    # the raw clouds, not the registration's cleaned ones: the outlier removal drops
    # sparse points seen through the openings far below, and the bar tops are the plane
    # seen through (tuning seeds 100-103, ten stations: 5-10 % less of the grate's
    # footprint read as looked through; two held-out flush-floor stations fell below
    # the 8 % that a grate needs)
    views = [(world_points(clouds[name].points_m, transform), transform[:3, 3])
             for name, (transform, _, _) in registered.items()]
    hints: dict[str, np.ndarray] = {}
    own = prepared[reference].grate(limits, config.site.grate)
    if own is not None:
        # the reference sensor's own view of the grate (the registration's grate starts
        # came from it) says which of two see-through planes is the bar tops: a deck
        # beside the grate whose inliers take in rock tops at its height can read as
        # seen through once both sensors' points fill it
        hints = {"top_hint_m": own.origin_in_reference_m}
    if rough and reference in rough:
        rotation, position = rough[reference][:3, :3], rough[reference][:3, 3]
        top = np.array([np.mean(config.site.grate.x_range), np.mean(config.site.grate.y_range),
                        config.site.grate.top_z])
        hints = {"up_hint": rotation.T @ [0.0, 0.0, 1.0], "x_hint": rotation.T @ [1.0, 0.0, 0.0],
                 "top_hint_m": rotation.T @ (top - position)}
    adjustment = zero_adjust(views, config.calibration, grate=config.site.grate,
                             origin_m=origin_m, **hints)
    world = {name: world_points(clouds[name].points_m,
                                adjustment.world_from_reference @ transform)
             for name, (transform, _, _) in registered.items()}
    agreement = grate_top_agreement(world, adjustment.x_range, adjustment.y_range)
    if agreement is not None and agreement.problem():
        raise RegistrationError(agreement.problem())
    if bar is not None:
        bar.update(1)
    sensors = {}
    for name, (transform, alignment, partner) in registered.items():
        sensors[name] = SensorCalibration(
            serial=clouds[name].serial,
            transform=adjustment.world_from_reference @ transform,
            fitness=alignment.fitness if alignment else 1.0,
            rmse_m=alignment.rmse_m if alignment else 0.0,
            registered_to=partner,
        )
    meta: dict[str, object] = {
        **provenance(),
        "reference": reference,
        "source": "files" if any(c.origin != "live" for c in clouds.values()) else "live",
        "zero_adjust": adjustment.figures(),
    }
    return Calibration(sensors, meta), adjustment


def _out_path(args: argparse.Namespace, config: Config) -> Path:
    return Path(args.out or config.calibration.file or DEFAULT_OUT)


def _calibrate(args: argparse.Namespace, config: Config) -> int:
    out = _out_path(args, config)
    try:  # only to keep its [stereo] and [boom]; an unreadable old file stays in the history
        previous = read_calibration(out) if out.exists() else None
    except CalibrationError:
        previous = None
    with tqdm(total=3, desc="reading clouds", file=sys.stderr, leave=False, disable=None) as bar:
        clouds = _clouds(args, config, bar)
        bar.update(1)
        if len(clouds) < 2:
            raise CalibrationError(f"need at least two sensors, got {sorted(clouds)}")
        rough = _rough_poses(args, config, list(clouds))
        origin = None if args.origin is None else np.array(args.origin)
        calibration, adjustment = solve(clouds, config, rough, origin, bar)
    if previous is not None:
        calibration = replace(calibration, stereo=previous.stereo, boom=previous.boom)
    write_calibration(out, calibration)
    for name, sensor in calibration.sensors.items():
        to = f" onto {sensor.registered_to}" if sensor.registered_to else " (reference)"
        print(f"{name}: serial {sensor.serial or '?'}{to}, fitness {sensor.fitness:.3f}, "
              f"RMSE {sensor.rmse_m * 1000:.1f} mm")
    print(f"grate plane RMSE {adjustment.plane_rmse_m * 1000:.1f} mm, bars "
          f"{'found' if adjustment.bars_found else 'not found (x from the camera)'}")
    print(f"wrote {out}; paste into the site config:")
    print(adjustment.grate_toml())
    return 0


def _check(args: argparse.Namespace, config: Config) -> int:
    path = _out_path(args, config)
    stored = read_calibration(path)
    with tqdm(total=2, desc="reading clouds", file=sys.stderr, leave=False, disable=None) as bar:
        clouds = _clouds(args, config, bar)
        bar.update(1)
        bar.set_description("residuals")
        world = {}
        for name, cloud in clouds.items():
            if name not in stored.sensors:
                raise CalibrationError(f"{path}: no calibration for sensor {name!r}")
            known = stored.sensors[name].serial
            if cloud.origin == "live" and known and cloud.serial and known != cloud.serial:
                raise CalibrationError(
                    f"{path}: sensor {name!r} was calibrated as serial {known!r} but serial "
                    f"{cloud.serial!r} is connected; recalibrate with `edge calibrate`")
            world[name] = world_points(cloud.points_m, stored.sensors[name].transform)
        residuals = pair_residuals(world)
        bar.update(1)
    for (a, b), residual in residuals.items():
        if residual is None:
            print(f"{a} / {b}: no overlap")
        else:
            print(f"{a} / {b}: residual {residual.rmse_m * 1000:.2f} mm over "
                  f"{residual.overlap_points} points ({residual.overlap_fraction:.0%} overlap)")
    total = combined_rmse_m(residuals)
    limit = config.calibration.check_max_rmse_m
    if total is None:
        print(f"edge calibrate --check: the sensors do not overlap under {path}: a sensor "
              f"was moved or looks elsewhere; recalibrate", file=sys.stderr)
        return 1
    print(f"registration residual {total * 1000:.2f} mm (limit {limit * 1000:.1f} mm)")
    if total > limit:
        print(f"edge calibrate --check: residual {total * 1000:.2f} mm is above the "
              f"{limit * 1000:.1f} mm limit: a sensor has moved; recalibrate", file=sys.stderr)
        return 1
    return 0


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    try:
        if args.mode == "stereo":
            from calibration.stereo import run_stereo

            return run_stereo(args, config)
        if args.mode == "boom":
            from calibration.boom_command import run_boom

            return run_boom(args, config)
        return _check(args, config) if args.check else _calibrate(args, config)
    except CalibrationError as exc:
        action = "" if args.check or args.mode == "stereo" else "; nothing written"
        print(f"edge calibrate: {exc}{action}", file=sys.stderr)
        return 1
