"""The calibration file (TOML, docs/formats.md): sensor -> world transforms and quality.

Written atomically (temp file, fsync, rename, directory fsync), so an
interrupted `edge calibrate` never leaves a half file. The file it replaces is
kept beside it as `STEM.YYYYMMDDTHHMMSSZ.SUFFIX` (dated with its own
modification time, UTC), the newest `HISTORY_KEPT` of those are kept and older
ones pruned: one `.bak` would be overwritten by the next calibration, which is
exactly the one that may be wrong. The service runs as the `rockbreaker` user
(deploy/install.sh) while `edge calibrate` usually runs as root, so a new file
is written 0640 with group `SERVICE_GROUP` when that group exists, and a
replaced file's owner, group and mode are kept.
Besides `[sensors.NAME]` it holds provenance at the top level (software
version, date), the zero adjustment's figures in `[zero_adjust]`, a stereo
pair's intrinsics and extrinsics in `[stereo]` and the measured world -> boom
base transform in `[boom]`.
"""

from __future__ import annotations

import contextlib
import grp
import math
import os
import re
import shutil
import stat
import tempfile
import tomllib
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from calibration.model import (
    BoomCalibration,
    Calibration,
    CalibrationError,
    SensorCalibration,
    StereoCalibration,
)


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


def _matrix(value: object, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        matrix = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: not a matrix of numbers") from None
    if matrix.shape != shape or not np.all(np.isfinite(matrix)):
        raise CalibrationError(f"{where}: must be a finite {' x '.join(map(str, shape))} matrix")
    return matrix


def stereo_table(stereo: StereoCalibration) -> dict[str, object]:
    """The [stereo] table as plain values (also how a recording's meta.json holds it)."""
    return {
        "sensor": stereo.sensor, "image_size": list(stereo.image_size),
        "rms_px": float(stereo.rms_px), "pairs": int(stereo.pairs),
        "left_matrix": np.asarray(stereo.left_matrix, float).tolist(),
        "left_distortion": np.asarray(stereo.left_distortion, float).tolist(),
        "right_matrix": np.asarray(stereo.right_matrix, float).tolist(),
        "right_distortion": np.asarray(stereo.right_distortion, float).tolist(),
        "right_to_left": np.asarray(stereo.right_to_left, float).tolist(),
    }


def stereo_from_table(table: object, where: str) -> StereoCalibration:
    """A [stereo] table read back; CalibrationError naming `where` when malformed."""
    return _read_stereo(table, where)


def _read_stereo(table: object, path: Path | str) -> StereoCalibration:
    where = f"{path}: stereo"
    if not isinstance(table, dict):
        raise CalibrationError(f"{where}: must be a table")
    try:
        size = table["image_size"]
        distortion_len = len(table["left_distortion"])
        stereo = StereoCalibration(
            image_size=(int(size[0]), int(size[1])),
            left_matrix=_matrix(table["left_matrix"], (3, 3), f"{where}.left_matrix"),
            left_distortion=_matrix(table["left_distortion"], (distortion_len,),
                                    f"{where}.left_distortion"),
            right_matrix=_matrix(table["right_matrix"], (3, 3), f"{where}.right_matrix"),
            right_distortion=_matrix(table["right_distortion"], (distortion_len,),
                                     f"{where}.right_distortion"),
            right_to_left=_check_transform(table["right_to_left"], f"{where}.right_to_left"),
            rms_px=float(table["rms_px"]),
            pairs=int(table.get("pairs", 0)),
            sensor=str(table.get("sensor", "")),
        )
    except KeyError as exc:
        raise CalibrationError(f"{where}: missing {exc.args[0]}") from None
    except (TypeError, ValueError, IndexError):
        raise CalibrationError(f"{where}: malformed values") from None
    return stereo


def _read_boom(table: object, path: Path) -> BoomCalibration:
    where = f"{path}: boom"
    if not isinstance(table, dict):
        raise CalibrationError(f"{where}: must be a table")
    if "transform" not in table:
        raise CalibrationError(f"{where}: missing transform")
    try:
        boom = BoomCalibration(
            transform=_check_transform(table["transform"], where),
            rmse_m=float(table.get("rmse_m", math.nan)),
            pairs=int(table.get("pairs", 0)),
            residuals_m=tuple(float(v) for v in table.get("residuals_m", ())),
            source=str(table.get("source", "")),
            date=str(table.get("date", "")),
        )
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: malformed values") from None
    if not math.isfinite(boom.rmse_m) or boom.pairs < 4:
        raise CalibrationError(f"{where}: needs rmse_m and pairs >= 4 (from `edge calibrate "
                               f"boom`)")
    return boom


def _number(value: object, where: str) -> float:
    """A finite number from the file (a bool or a string is not one)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(
            value):
        raise CalibrationError(f"{where}: must be a finite number, got {value!r}")
    return float(value)


def read_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration: {exc}") from None
    stereo = _read_stereo(data["stereo"], path) if "stereo" in data else None
    tables = data.get("sensors", {})
    if not isinstance(tables, dict) or not (tables or stereo):
        raise CalibrationError(f"{path}: no [sensors.NAME] tables")
    sensors = {}
    for name, table in tables.items():
        where = f"{path}: sensors.{name}"
        if not isinstance(table, dict) or "transform" not in table:
            raise CalibrationError(f"{where}: missing transform")
        sensors[name] = SensorCalibration(
            serial=str(table.get("serial", "")),
            transform=_check_transform(table["transform"], where),
            fitness=_number(table.get("fitness", 1.0), f"{where}.fitness"),
            rmse_m=_number(table.get("rmse_m", 0.0), f"{where}.rmse_m"),
            registered_to=str(table.get("registered_to", "")),
        )
    boom = _read_boom(data["boom"], path) if "boom" in data else None
    meta = {key: value for key, value in data.items()
            if key not in ("sensors", "stereo", "boom")}
    return Calibration(sensors, meta, stereo, boom)


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _stereo_lines(stereo: StereoCalibration) -> list[str]:
    def rows(matrix: np.ndarray) -> str:
        return _toml_value([[float(v) for v in row] for row in matrix])

    return [
        f"sensor = {_toml_value(stereo.sensor)}",
        f"image_size = {_toml_value(list(stereo.image_size))}",
        f"rms_px = {_toml_value(float(stereo.rms_px))}",
        f"pairs = {int(stereo.pairs)}",
        f"baseline_m = {_toml_value(stereo.baseline_m)}",
        f"left_matrix = {rows(stereo.left_matrix)}",
        f"left_distortion = {_toml_value([float(v) for v in stereo.left_distortion])}",
        f"right_matrix = {rows(stereo.right_matrix)}",
        f"right_distortion = {_toml_value([float(v) for v in stereo.right_distortion])}",
        "# right camera -> left camera, metres (the right camera's pose in the left's frame)",
        f"right_to_left = {rows(stereo.right_to_left)}",
    ]


def _boom_lines(boom: BoomCalibration) -> list[str]:
    rows = ",\n    ".join(_toml_value([float(v) for v in row]) for row in boom.transform)
    return [
        "# world -> boom base, metres (`edge calibrate boom`)",
        f"transform = [\n    {rows},\n]",
        f"rmse_m = {_toml_value(float(boom.rmse_m))}",
        f"pairs = {int(boom.pairs)}",
        f"residuals_m = {_toml_value([float(v) for v in boom.residuals_m])}",
        f"source = {_toml_value(boom.source)}",
        f"date = {_toml_value(boom.date)}",
    ]


def provenance() -> dict[str, object]:
    """Top-level keys every file written by `edge calibrate` carries."""
    from edge import __version__

    return {
        "software_version": __version__,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
    }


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
            f"registered_to = {_toml_value(sensor.registered_to)}",
        ]
    for key, value in calibration.meta.items():
        if isinstance(value, dict):
            lines += ["", f"[{key}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
    if calibration.stereo is not None:
        lines += ["", "[stereo]", *_stereo_lines(calibration.stereo)]
    if calibration.boom is not None:
        lines += ["", "[boom]", *_boom_lines(calibration.boom)]
    return "\n".join(lines).lstrip("\n") + "\n"


#: dated previous calibrations kept beside the current file
HISTORY_KEPT = 5
#: the service's group (deploy/install.sh): a new calibration file is readable by it
SERVICE_GROUP = "rockbreaker"
NEW_FILE_MODE = 0o640
_STAMP = "%Y%m%dT%H%M%SZ"


def history_files(path: str | Path) -> list[Path]:
    """The dated previous calibrations of `path`, oldest first."""
    path = Path(path)
    pattern = re.compile(re.escape(path.stem) + r"\.\d{8}T\d{6}Z(?:-\d+)?"
                         + re.escape(path.suffix) + "$")
    if not path.parent.is_dir():
        return []
    found = [entry for entry in path.parent.iterdir() if pattern.fullmatch(entry.name)]
    return sorted(found, key=lambda entry: _history_key(entry, path))


def _history_key(entry: Path, path: Path) -> tuple[str, int]:
    stamp, _, serial = entry.name[len(path.stem) + 1: -len(path.suffix) or None].partition("-")
    return stamp, int(serial or 0)


def _keep_history(path: Path) -> Path:
    """Link the current file under its dated name (returned)."""
    stamp = datetime.fromtimestamp(path.stat().st_mtime, UTC).strftime(_STAMP)
    target = path.with_name(f"{path.stem}.{stamp}{path.suffix}")
    serial = 0
    while target.exists():
        serial += 1
        target = path.with_name(f"{path.stem}.{stamp}-{serial}{path.suffix}")
    try:  # a hard link keeps content, owner, group and mode, and costs nothing
        os.link(path, target)
    except OSError:
        shutil.copy2(path, target)
        _chown_like(target, path.stat())
    return target


def _chown_like(path: Path | int, like: os.stat_result) -> None:
    """Give `path` (or an open descriptor) the owner and group of `like` where allowed."""
    with contextlib.suppress(PermissionError):
        if isinstance(path, int):
            os.fchown(path, like.st_uid, like.st_gid)
        else:
            os.chown(path, like.st_uid, like.st_gid)


def _set_access(handle: int, previous: os.stat_result | None) -> None:
    """Owner, group and mode of the new file: those of the file it replaces, else 0640
    with the service's group when the group exists and may be given."""
    if previous is not None:
        _chown_like(handle, previous)
        os.fchmod(handle, stat.S_IMODE(previous.st_mode))
        return
    os.fchmod(handle, NEW_FILE_MODE)
    try:
        gid = grp.getgrnam(SERVICE_GROUP).gr_gid
    except KeyError:
        return
    with contextlib.suppress(PermissionError):
        os.fchown(handle, -1, gid)


def write_calibration(path: str | Path, calibration: Calibration) -> None:
    """Atomic write keeping the replaced file in the dated history (module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = format_calibration(calibration)
    previous = path.stat() if path.exists() else None
    handle, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    kept: Path | None = None
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as temp:
            temp.write(text)
            temp.flush()
            _set_access(temp.fileno(), previous)
            os.fsync(temp.fileno())
        if previous is not None:
            kept = _keep_history(path)
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        if kept is not None:  # the current file is still the old one
            kept.unlink(missing_ok=True)
        raise
    for old in history_files(path)[:-HISTORY_KEPT]:
        old.unlink(missing_ok=True)
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)
