"""The live boom procedure: which grate points to touch, and the tool tip at each over CAN.

The points are a 3 x 3 grid over the grate on the bar tops (corners, edge
middles, centre), from
the zero adjustment's figures in the calibration file (`[zero_adjust]`
x_range, y_range, top_z: the grate the sensors found) or, without them, the
configured `[site.grate]`. For each, the operator touches the point with the
tool tip and records it at the controller; the controller's BOOM_TOOL then
carries a new SampleId with the latched position (docs/boom-link.md). A
sample counts once ToolReceiver trusts it (several consecutive valid frames).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
import numpy as np

from calibration.boom import PointPairs
from calibration.model import Calibration, CalibrationError
from edge.boomlink.clock import SYSTEM_CLOCK, Clock
from edge.boomlink.codec import ToolSample
from edge.boomlink.tool_receiver import ToolReceiver
from edge.config import Config

_POLL_S = 0.05


@dataclass(frozen=True)
class TouchPoint:
    name: str
    world_m: np.ndarray  # 3, metres, world frame


def grate_extent(config: Config, calibration: Calibration | None
                 ) -> tuple[tuple[float, float], tuple[float, float], float]:
    """(x_range, y_range, top_z) of the grate: the zero adjustment's, else the config's."""
    figures = calibration.meta.get("zero_adjust") if calibration is not None else None
    if isinstance(figures, dict) and {"x_range", "y_range", "top_z"} <= set(figures):
        try:
            x_range = (float(figures["x_range"][0]), float(figures["x_range"][1]))
            y_range = (float(figures["y_range"][0]), float(figures["y_range"][1]))
            return x_range, y_range, float(figures["top_z"])
        except (TypeError, ValueError, IndexError):
            pass
    grate = config.site.grate
    return grate.x_range, grate.y_range, grate.top_z


def touch_points(config: Config, calibration: Calibration | None) -> list[TouchPoint]:
    """A 3 x 3 grid over the grate on the bar tops (corners, edge middles, centre), row by
    row from the front (-y) left (-x): nine points, not the minimum four, because the
    rotation's error shrinks with the points' number and spread (benchmarks/
    bench_boom_calibration.py: 5 mm RMS touches on a 2..4 m grate give 0.07 deg median,
    0.26 deg worst with five points, 0.06 / 0.21 deg with nine)."""
    (x0, x1), (y0, y1), z = grate_extent(config, calibration)
    rows = (("front", y0), ("middle", (y0 + y1) / 2), ("back", y1))
    columns = (("left", x0), ("middle", (x0 + x1) / 2), ("right", x1))
    points = []
    for row, y in rows:
        for column, x in columns:
            if row == column == "middle":
                name = "centre"
            elif "middle" in (row, column):
                name = f"{row if column == 'middle' else column} edge middle"
            else:
                name = f"{row} {column} corner"
            points.append(TouchPoint(name, np.array([x, y, z])))
    return points


def min_span_m(config: Config, calibration: Calibration | None) -> float:
    """Touched points must spread over half the grate's smaller side in both directions."""
    (x0, x1), (y0, y1), _ = grate_extent(config, calibration)
    return 0.5 * min(x1 - x0, y1 - y0)


def collect_pairs(config: Config, points: Sequence[TouchPoint], bus: can.BusABC, *,
                  prompt: Callable[[int, TouchPoint], None],
                  clock: Clock = SYSTEM_CLOCK) -> PointPairs:
    """The tool tip at each point: `prompt(k, point)` asks for the touch, then the next
    new trusted BOOM_TOOL sample is its position. CalibrationError when the controller
    stays silent or no new sample comes within [calibration] boom_touch_timeout_s."""
    receiver = ToolReceiver(config.can, clock.monotonic())
    timeout_s = config.calibration.boom_touch_timeout_s
    address = f"{config.can.controller_address:#04x}"

    def next_sample(after: int | None, what: str) -> ToolSample:
        deadline = clock.monotonic() + timeout_s
        while clock.monotonic() < deadline:
            try:
                msg = bus.recv(timeout=_POLL_S)
            except (can.CanError, OSError) as exc:
                raise CalibrationError(f"CAN receive failed: {exc}") from None
            now = clock.monotonic()
            sample = receiver.handle(msg, now, clock.time()) if msg is not None else None
            receiver.check_timeout(now)
            if sample is not None and sample.sample_id != after:
                return sample
        raise CalibrationError(f"no {what} from the boom controller at {address} within "
                               f"{timeout_s:g} s: is it in tool calibration mode?")

    baseline = next_sample(None, "BOOM_TOOL").sample_id
    world, boom = [], []
    for index, point in enumerate(points):
        prompt(index, point)
        sample = next_sample(baseline, f"new sample for the {point.name}")
        skipped = (sample.sample_id - baseline) % 16 - 1
        if skipped:
            print(f"  note: {skipped} more sample(s) were recorded; the latest is used")
        baseline = sample.sample_id
        world.append(point.world_m)
        boom.append(sample.position_m)
    return PointPairs(np.array(world), np.array(boom), tuple(p.name for p in points))


def open_bus(config: Config) -> can.BusABC:
    """The boom link's bus for the procedure; CalibrationError when it cannot be opened."""
    cfg = config.can
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise CalibrationError(f"cannot open CAN bus {cfg.interface}:{cfg.channel}: "
                               f"{exc}") from None
