"""`edge calibrate stereo`: a stereo pair's intrinsics and extrinsics from chessboard pairs.

Each camera is calibrated alone first (a good start for the joint problem),
then `cv2.stereoCalibrate` refines both cameras and the pose of the right
camera in the left together. The RMS reprojection error is the quality
figure; above [calibration] stereo_max_rms_px, or with too few boards seen by
both cameras, it refuses. The result goes into the calibration file's
[stereo] table, next to the ToF sensors' transforms.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from calibration.calfile import (
    Calibration,
    CalibrationError,
    StereoCalibration,
    provenance,
    read_calibration,
    write_calibration,
)
from edge.arguments import Number
from edge.config import Config

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
MIN_PAIRS = 5
#: inner corners a chessboard may have along each side
MIN_BOARD_CORNERS = 3
MAX_BOARD_CORNERS = 64
_SUBPIX_WINDOW = (5, 5)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)


def board_size(text: str) -> tuple[int, int]:
    """`COLSxROWS` inner corners, e.g. `9x6`, each `MIN_BOARD_CORNERS` to
    `MAX_BOARD_CORNERS`: a bigger count is a typo, whose corner grid would be allocated
    and searched for in every image before the command says anything."""
    match = re.fullmatch(r"(\d{1,6})x(\d{1,6})", text.strip().lower(), re.ASCII)
    cols, rows = (int(match[1]), int(match[2])) if match else (0, 0)
    if not (MIN_BOARD_CORNERS <= cols <= MAX_BOARD_CORNERS
            and MIN_BOARD_CORNERS <= rows <= MAX_BOARD_CORNERS):
        raise argparse.ArgumentTypeError(
            f"wants COLSxROWS inner corners, each {MIN_BOARD_CORNERS} to "
            f"{MAX_BOARD_CORNERS}, got {text!r}")
    return cols, rows


def find_pairs(directory: Path) -> list[tuple[Path, Path]]:
    """Image pairs in a directory: a file with `left` in its name and the same name with
    `right` (left_003.png + right_003.png, 003_left.png + 003_right.png)."""
    if not directory.is_dir():
        raise CalibrationError(f"--pairs {directory}: not a directory")
    files = {path.name.lower(): path for path in directory.iterdir()
             if path.suffix.lower() in IMAGE_SUFFIXES}
    pairs = []
    for lower, path in sorted(files.items()):
        if "left" in lower and lower.replace("left", "right") in files:
            pairs.append((path, files[lower.replace("left", "right")]))
    if not pairs:
        raise CalibrationError(f"--pairs {directory}: no left*/right* image pairs")
    return pairs


def board_points(board: tuple[int, int], square_m: float) -> np.ndarray:
    """The inner corners in the board's own frame (z = 0), metres, row by row."""
    cols, rows = board
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return grid


def find_corners(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners of the chessboard, None when it is not (fully) seen."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    found, corners = cv2.findChessboardCorners(
        gray, board, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    return cv2.cornerSubPix(gray, corners, _SUBPIX_WINDOW, (-1, -1), _SUBPIX_CRITERIA)


def calibrate_pair(images: Sequence[tuple[np.ndarray, np.ndarray]], board: tuple[int, int],
                   square_m: float, max_rms_px: float,
                   tick: Callable[[], None] = lambda: None) -> StereoCalibration:
    """Stereo calibration from image pairs; boards missed by either camera are skipped."""
    object_points, left_points, right_points = [], [], []
    size = None
    for left, right in images:
        if left.shape[:2] != right.shape[:2] or (size and size != left.shape[1::-1]):
            raise CalibrationError("all images of a stereo calibration must have one size")
        size = left.shape[1::-1]
        left_corners, right_corners = find_corners(left, board), find_corners(right, board)
        tick()
        if left_corners is None or right_corners is None:
            continue
        object_points.append(board_points(board, square_m))
        left_points.append(left_corners)
        right_points.append(right_corners)
    if len(object_points) < MIN_PAIRS:
        raise CalibrationError(
            f"the {board[0]}x{board[1]} board was found in both images of only "
            f"{len(object_points)} of {len(images)} pairs (need {MIN_PAIRS}): check --board "
            f"(inner corners), focus and lighting")
    _, left_matrix, left_dist, _, _ = cv2.calibrateCamera(
        object_points, left_points, size, None, None)
    _, right_matrix, right_dist, _, _ = cv2.calibrateCamera(
        object_points, right_points, size, None, None)
    rms, left_matrix, left_dist, right_matrix, right_dist, rotation, translation, _, _ = (
        cv2.stereoCalibrate(
            object_points, left_points, right_points, left_matrix, left_dist, right_matrix,
            right_dist, size, flags=cv2.CALIB_USE_INTRINSIC_GUESS,
            criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-7)))
    if rms > max_rms_px:
        raise CalibrationError(
            f"stereo RMS reprojection error {rms:.3f} px is above {max_rms_px} px: check "
            f"--square-m, --board, and that the left/right images are true pairs")
    right_to_left = np.eye(4)  # stereoCalibrate gives left -> right: x_r = R x_l + T
    right_to_left[:3, :3] = rotation.T
    right_to_left[:3, 3] = -rotation.T @ translation.ravel()
    return StereoCalibration(
        image_size=(int(size[0]), int(size[1])),
        left_matrix=left_matrix, left_distortion=left_dist.ravel(),
        right_matrix=right_matrix, right_distortion=right_dist.ravel(),
        right_to_left=right_to_left, rms_px=float(rms), pairs=len(object_points),
    )


def add_stereo_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--pairs", type=Path, metavar="DIR",
                        help="directory of left*/right* image pairs")
    source.add_argument("--left", nargs="+", type=Path, metavar="IMG",
                        help="left images (with --right, paired in order)")
    parser.add_argument("--right", nargs="+", type=Path, metavar="IMG")
    parser.add_argument("--board", type=board_size, required=True, metavar="COLSxROWS",
                        help="inner corners of the chessboard, e.g. 9x6")
    # a chessboard square over a metre is no calibration board (a wrong unit, mm for m)
    parser.add_argument("--square-m", type=Number(above=0.0, at_most=1.0), required=True,
                        metavar="S",
                        help="side of one chessboard square in metres")
    parser.add_argument("--sensor", default="", metavar="NAME",
                        help="the stereo sensor's name in the config (recorded in the file)")
    parser.add_argument("--out", dest="stereo_out", metavar="FILE",
                        help="calibration file to add [stereo] to (default [calibration] "
                             "file, else calibration.toml); its sensors are kept")


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise CalibrationError(f"{path}: not a readable image")
    return image


def run_stereo(args: argparse.Namespace, config: Config) -> int:
    """The `edge calibrate stereo` subcommand."""
    if args.pairs:
        paths = find_pairs(args.pairs)
    else:
        if not args.right or len(args.right) != len(args.left):
            raise CalibrationError("--left and --right need the same number of images")
        paths = list(zip(args.left, args.right, strict=True))
    images = [(_read_image(left), _read_image(right)) for left, right in paths]
    with tqdm(total=len(images), desc="finding corners", file=sys.stderr, leave=False,
              disable=None) as bar:
        stereo = calibrate_pair(images, args.board, args.square_m,
                                config.calibration.stereo_max_rms_px, lambda: bar.update(1))
    stereo = replace(stereo, sensor=args.sensor)
    out = Path(args.stereo_out or config.calibration.file or "calibration.toml")
    previous = read_calibration(out) if out.exists() else Calibration({})
    meta = {**previous.meta, **provenance()}
    write_calibration(out, replace(previous, meta=meta, stereo=stereo))  # [boom] kept
    print(f"stereo: {stereo.pairs} pairs, RMS {stereo.rms_px:.3f} px, baseline "
          f"{stereo.baseline_m * 1000:.1f} mm; wrote [stereo] to {out}")
    return 0
