"""`edge calibrate boom`: measure world -> boom base and write it into the calibration file.

    edge calibrate boom [--config FILE] [--pairs FILE] [--out FILE]

With `--pairs FILE` the point pairs come from a CSV file (calibration.boom);
without, live: the command lists the grate points to touch and reads each
tool position from the controller's BOOM_TOOL (calibration.boom_touch). With
`[boom_sim] enabled` the simulated controller is started on the bus in tool
calibration mode and a simulated operator touches each listed point. The fit
(residual per point printed) goes into the `[boom]` table of the calibration
file, which must already hold the sensors' calibration: the world points are
in the world frame that calibration defines. A refused fit writes nothing.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from calibration.boom import COLUMNS, BoomFit, PointPairs, fit_boom, read_pairs
from calibration.boom_touch import (
    TouchPoint,
    collect_pairs,
    min_span_m,
    open_bus,
    touch_points,
)
from calibration.calfile import (
    BoomCalibration,
    Calibration,
    CalibrationError,
    read_calibration,
    write_calibration,
)
from edge.config import Config

DEFAULT_OUT = "calibration.toml"


def add_boom_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=argparse.SUPPRESS,
                        help="site config merged over service.toml")
    parser.add_argument("--pairs", type=Path, metavar="FILE",
                        help=f"CSV of touched points, header {','.join(COLUMNS)} (metres); "
                             f"default: live over CAN (BOOM_TOOL)")
    parser.add_argument("--out", dest="boom_out", metavar="FILE",
                        help=f"calibration file to add [boom] to (default [calibration] file, "
                             f"else {DEFAULT_OUT}); it must hold the sensors' calibration")


def run_boom(args: argparse.Namespace, config: Config) -> int:
    """The `edge calibrate boom` subcommand; CalibrationError (exit 1) when refused."""
    out = Path(args.boom_out or config.calibration.file or DEFAULT_OUT)
    if not out.exists():
        raise CalibrationError(f"{out}: no calibration file; run `edge calibrate` first (the "
                               f"touched points are in its world frame)")
    current = read_calibration(out)
    if args.pairs is not None:
        pairs, source = read_pairs(args.pairs), str(args.pairs)
    else:
        pairs, source = _live_pairs(config, current), "live"
    fit = fit_boom(pairs, max_residual_m=config.calibration.boom_max_residual_m,
                   min_span_m=min_span_m(config, current))
    _report(pairs, fit)
    boom = BoomCalibration(
        transform=fit.transform, rmse_m=fit.rmse_m, pairs=len(fit.residuals_m),
        residuals_m=tuple(float(v) for v in fit.residuals_m), source=source,
        date=datetime.now(UTC).isoformat(timespec="seconds"))
    write_calibration(out, replace(current, boom=boom))
    print(f"wrote [boom] to {out}; the service uses it with [can] target_frame = \"boom\"")
    return 0


def _report(pairs: PointPairs, fit: BoomFit) -> None:
    for name, world, boom, residual in zip(pairs.names, pairs.world_m, pairs.boom_m,
                                           fit.residuals_m, strict=True):
        print(f"{name}: world {_xyz(world)} m, boom {_xyz(boom)} m, residual "
              f"{residual * 1000:.1f} mm")
    origin = fit.transform[:3, 3]
    print(f"boom: {len(fit.residuals_m)} pairs, RMSE {fit.rmse_m * 1000:.1f} mm, spread "
          f"{fit.spans_m[0]:.2f} m x {fit.spans_m[1]:.2f} m; world origin at {_xyz(origin)} m "
          f"in the boom frame")


def _xyz(values: object) -> str:
    x, y, z = (float(v) for v in values)  # type: ignore[attr-defined]
    return f"({x:.3f}, {y:.3f}, {z:.3f})"


def _live_pairs(config: Config, current: Calibration) -> PointPairs:
    points = touch_points(config, current)
    print(f"touch {len(points)} points on the bar tops with the tool tip and record each at "
          f"the controller (tool calibration mode):")
    for index, point in enumerate(points):
        print(f"  {index + 1}. {point.name}: world {_xyz(point.world_m)} m")
    bus = open_bus(config)
    controller = None
    try:
        if config.boom_sim.enabled:
            from edge.boomlink import SimBoomController

            controller = SimBoomController(config, lambda point: None,
                                           bus_factory=lambda: open_bus(config),
                                           tool_calibration=True)
            controller.start()

        def prompt(index: int, point: TouchPoint) -> None:
            print(f"point {index + 1}/{len(points)}: touch the {point.name} at "
                  f"{_xyz(point.world_m)} m and record it", flush=True)
            if controller is not None:  # the simulated operator
                controller.touch(point.world_m)

        return collect_pairs(config, points, bus, prompt=prompt)
    finally:
        if controller is not None:
            controller.stop()
        bus.shutdown()
