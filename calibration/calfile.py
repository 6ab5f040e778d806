"""The calibration file (TOML, schema in DESIGN.md): sensor -> world transforms and quality.

Written atomically (temp file + rename) with the previous file kept as
`NAME.bak`, so an interrupted `edge calibrate` never leaves a half file.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class CalibrationError(Exception):
    """A calibration file that cannot be used; the message names the file and key."""


@dataclass(frozen=True)
class SensorCalibration:
    serial: str
    transform: np.ndarray  # 4 x 4, sensor -> world, metres
    fitness: float = 1.0
    rmse_m: float = 0.0


@dataclass(frozen=True)
class Calibration:
    sensors: dict[str, SensorCalibration]
    meta: dict[str, object] = field(default_factory=dict)


def _check_transform(value: object, where: str) -> np.ndarray:
    try:
        matrix = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: transform is not a 4 x 4 matrix of numbers") from None
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise CalibrationError(f"{where}: transform must be a finite 4 x 4 matrix")
    rotation = matrix[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or np.linalg.det(rotation) < 0:
        raise CalibrationError(f"{where}: transform rotation is not orthonormal")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{where}: transform last row must be [0, 0, 0, 1]")
    return matrix


def read_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration: {exc}") from None
    tables = data.get("sensors")
    if not isinstance(tables, dict) or not tables:
        raise CalibrationError(f"{path}: no [sensors.NAME] tables")
    sensors = {}
    for name, table in tables.items():
        where = f"{path}: sensors.{name}"
        if not isinstance(table, dict) or "transform" not in table:
            raise CalibrationError(f"{where}: missing transform")
        sensors[name] = SensorCalibration(
            serial=str(table.get("serial", "")),
            transform=_check_transform(table["transform"], where),
            fitness=float(table.get("fitness", 1.0)),
            rmse_m=float(table.get("rmse_m", 0.0)),
        )
    meta = {key: value for key, value in data.items() if key != "sensors"}
    return Calibration(sensors, meta)


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def format_calibration(calibration: Calibration) -> str:
    lines = []
    for key, value in calibration.meta.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {_toml_value(value)}")
    for name, sensor in calibration.sensors.items():
        rows = ",\n    ".join(_toml_value([float(v) for v in row]) for row in sensor.transform)
        lines += [
            "",
            f"[sensors.{name}]",
            f"serial = {_toml_value(sensor.serial)}",
            f"transform = [\n    {rows},\n]",
            f"fitness = {_toml_value(float(sensor.fitness))}",
            f"rmse_m = {_toml_value(float(sensor.rmse_m))}",
        ]
    for key, value in calibration.meta.items():
        if isinstance(value, dict):
            lines += ["", f"[{key}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def write_calibration(path: str | Path, calibration: Calibration) -> None:
    """Atomic write: temp file in the same directory, fsync, keep `.bak`, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = format_calibration(calibration)
    handle, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as temp:
            temp.write(text)
            temp.flush()
            os.fsync(temp.fileno())
        if path.exists():
            shutil.copy2(path, path.with_name(path.name + ".bak"))
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise
