"""Where each sensor sits in the world frame: from the calibration file, or for
simulated sensors from their configured mounting pose; and where the boom base
sits: the calibration file's measured `[boom]` transform."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibration.calfile import read_calibration
from calibration.model import Calibration, CalibrationError
from drivers.sim_config import SimSensorConfig
from edge.config import Config, ConfigError
from edge.geometry import look_at_transform


def configured_calibration(config: Config) -> Calibration | None:
    """The `[calibration] file`, read; None when the key is unset. A file that cannot be
    used is a ConfigError naming the file and key (the service's and commands' error)."""
    if not config.calibration.file:
        return None
    try:
        return read_calibration(Path(config.calibration.file))
    except CalibrationError as exc:
        raise ConfigError(str(exc)) from None


def sensor_transforms(config: Config, connected_serials: dict[str, str] | None = None
                      ) -> dict[str, np.ndarray]:
    """Sensor -> world transform of every configured sensor.

    With `[calibration] file` set, the file is authoritative and its serials
    must match `connected_serials` (name -> serial of the live device) where
    those are known; otherwise only simulated sensors have a pose.
    """
    calibration = configured_calibration(config)
    if calibration is not None:
        path = Path(config.calibration.file)
        transforms = {}
        for name in config.sensors:
            if name not in calibration.sensors:
                raise ConfigError(f"{path}: no calibration for sensor {name!r}")
            stored = calibration.sensors[name]
            live = (connected_serials or {}).get(name)
            if live and stored.serial and live != stored.serial:
                raise ConfigError(
                    f"{path}: sensor {name!r} was calibrated as serial {stored.serial!r} "
                    f"but serial {live!r} is connected; recalibrate with `edge calibrate`"
                )
            transforms[name] = stored.transform
        return transforms
    transforms = {}
    for name, sensor in config.sensors.items():
        if not isinstance(sensor, SimSensorConfig):
            raise ConfigError(
                f"config key sensors.{name}: no pose; set [calibration] file "
                f"(run `edge calibrate`)"
            )
        transforms[name] = look_at_transform(np.array(sensor.position_m),
                                             np.array(sensor.look_at_m), sensor.roll_deg)
    return transforms


#: a configured and a measured boom transform closer than this (entries, metres for the
#: translation) are the same transform
_SAME_TRANSFORM = 1e-3


def with_boom_frame(config: Config) -> Config:
    """`config` with `[can] boom_transform` set to the measured world -> boom transform
    when targets leave in the boom frame; ConfigError when there is none.

    The calibration file's `[boom]` table (`edge calibrate boom`) is the measured
    transform; `[can] boom_transform` is accepted instead (a transform surveyed
    otherwise) or beside it when both agree. Targets labelled boom-frame must
    never be world coordinates under an unmeasured identity.
    """
    can = config.can
    if can.target_frame != "boom":
        return config
    calibration = configured_calibration(config)
    path = Path(config.calibration.file) if calibration is not None else None
    stored = None if calibration is None else calibration.boom
    measured = None if stored is None else stored.transform
    configured = None if can.boom_transform is None else np.array(can.boom_transform)
    if measured is None and configured is None:
        where = f"no [boom] table in {path}" if path else "no [calibration] file"
        raise ConfigError(
            f'config key can.target_frame: "boom" but the boom transform was never measured '
            f'({where}): run `edge calibrate boom`, or set target_frame = "world"')
    if measured is not None and configured is not None and \
            not np.allclose(measured, configured, atol=_SAME_TRANSFORM):
        raise ConfigError(
            f"config key can.boom_transform: differs from the measured [boom] transform in "
            f"{path}; remove the key to use the measured one")
    transform = measured if measured is not None else configured
    rows = tuple(tuple(float(v) for v in row) for row in transform)
    return config.model_copy(update={"can": can.model_copy(update={"boom_transform": rows})})
