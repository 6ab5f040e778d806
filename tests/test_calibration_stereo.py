"""`edge calibrate stereo` on chessboards rendered into two cameras of known geometry."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.calfile import (
    BoomCalibration,
    Calibration,
    SensorCalibration,
    read_calibration,
    write_calibration,
)
from calibration.stereo import calibrate_pair
from edge.cli import main

BOARD = (9, 6)  # inner corners
SQUARE_M = 0.04
SIZE = (640, 480)
K = np.array([[600.0, 0.0, 320.0], [0.0, 605.0, 240.0], [0.0, 0.0, 1.0]])
#: left -> right camera (x_r = R x_l + T): the right camera 0.12 m to the right, toed in 1 deg
R_LR = cv2.Rodrigues(np.radians(np.array([0.0, -1.0, 0.0])))[0]
T_LR = np.array([-0.12, 0.0, 0.0])
PIXELS_PER_SQUARE = 40


def _texture() -> tuple[np.ndarray, np.ndarray]:
    """The board image and the map from its pixels to board metres (corner (0,0) = origin)."""
    cols, rows = BOARD[0] + 1, BOARD[1] + 1
    margin = 1
    cells = np.indices((rows + 2 * margin, cols + 2 * margin)).sum(axis=0) % 2
    inside = np.zeros_like(cells, dtype=bool)
    inside[margin:-margin, margin:-margin] = True
    board = np.where(inside, cells * 215 + 20, 235).astype(np.uint8)
    image = cv2.resize(board, None, fx=PIXELS_PER_SQUARE, fy=PIXELS_PER_SQUARE,
                       interpolation=cv2.INTER_NEAREST)
    scale = SQUARE_M / PIXELS_PER_SQUARE
    offset = -(margin + 1) * SQUARE_M  # the first inner corner is one square in from the edge
    to_board = np.array([[scale, 0.0, offset], [0.0, scale, offset], [0.0, 0.0, 1.0]])
    return image, to_board


def _render(rotation: np.ndarray, translation: np.ndarray, rng: np.random.Generator
            ) -> np.ndarray:
    """The board seen by a camera K at pose (board -> camera), slightly blurred and noisy."""
    texture, to_board = _texture()
    homography = K @ np.column_stack([rotation[:, 0], rotation[:, 1], translation]) @ to_board
    image = cv2.warpPerspective(cv2.GaussianBlur(texture, (0, 0), 2.0), homography, SIZE,
                                flags=cv2.INTER_LINEAR, borderValue=128)
    image = cv2.GaussianBlur(image, (0, 0), 0.7).astype(np.float64)
    return np.clip(image + rng.normal(0.0, 2.0, image.shape), 0, 255).astype(np.uint8)


def _pairs(count: int = 10, seed: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    centre = np.array([BOARD[0] - 1, BOARD[1] - 1, 0.0]) * SQUARE_M / 2
    pairs = []
    for _ in range(count):
        angles = np.radians(rng.uniform([-25, -25, -15], [25, 25, 15]))
        rotation = cv2.Rodrigues(angles)[0]
        position = np.array([rng.uniform(-0.1, 0.1) + 0.06, rng.uniform(-0.08, 0.08),
                             rng.uniform(0.7, 1.0)])
        translation = position - rotation @ centre  # board centre at `position`
        left = _render(rotation, translation, rng)
        right = _render(R_LR @ rotation, R_LR @ translation + T_LR, rng)
        pairs.append((left, right))
    return pairs


@pytest.fixture(scope="module")
def pairs() -> list[tuple[np.ndarray, np.ndarray]]:
    return _pairs()


def test_rendered_boards_calibrate_below_half_a_pixel_with_the_true_geometry(pairs):
    stereo = calibrate_pair(pairs, BOARD, SQUARE_M, max_rms_px=0.5)
    assert stereo.rms_px < 0.5
    assert stereo.pairs == len(pairs)
    assert stereo.left_matrix[0, 0] == pytest.approx(K[0, 0], rel=0.01)
    assert stereo.right_matrix[1, 1] == pytest.approx(K[1, 1], rel=0.01)
    true_right_in_left = -R_LR.T @ T_LR
    assert np.linalg.norm(stereo.right_to_left[:3, 3] - true_right_in_left) < 0.002
    turn = np.degrees(np.linalg.norm(cv2.Rodrigues(stereo.right_to_left[:3, :3] @ R_LR)[0]))
    assert turn < 0.2


def test_stereo_cli_adds_the_stereo_table_and_keeps_the_sensors_and_boom(pairs, tmp_path,
                                                                        capsys):
    folder = tmp_path / "pairs"
    folder.mkdir()
    for index, (left, right) in enumerate(pairs):
        cv2.imwrite(str(folder / f"left_{index:02d}.png"), left)
        cv2.imwrite(str(folder / f"right_{index:02d}.png"), right)
    out = tmp_path / "cal.toml"
    boom = BoomCalibration(np.eye(4), 0.002, 5)
    write_calibration(out, Calibration({"left": SensorCalibration("SN1", np.eye(4))},
                                       boom=boom))
    code = main(["calibrate", "stereo", "--pairs", str(folder), "--board", "9x6",
                 "--square-m", str(SQUARE_M), "--sensor", "pair", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    stored = read_calibration(out)
    assert stored.sensors["left"].serial == "SN1"
    assert stored.boom is not None and stored.boom.pairs == 5
    assert stored.stereo is not None and stored.stereo.sensor == "pair"
    assert stored.stereo.rms_px < 0.5
    assert stored.stereo.baseline_m == pytest.approx(0.12, abs=0.002)


def test_wrong_board_size_is_refused_with_what_to_check(pairs, tmp_path, capsys):
    folder = tmp_path / "pairs"
    folder.mkdir()
    for index, (left, right) in enumerate(pairs[:5]):
        cv2.imwrite(str(folder / f"{index}_left.png"), left)
        cv2.imwrite(str(folder / f"{index}_right.png"), right)
    out = tmp_path / "cal.toml"
    code = main(["calibrate", "stereo", "--pairs", str(folder), "--board", "7x5",
                 "--square-m", "0.04", "--out", str(out)])
    assert code == 1
    assert "check --board" in capsys.readouterr().err
    assert not out.exists()


def test_stereo_cli_calibrates_opencvs_real_sample_pairs(tmp_path, capsys):
    """OpenCV's own chessboard photographs (tests/data/opencv-stereo, its licence note
    beside them): 13 pairs, 9 x 6 inner corners, 25 mm squares."""
    data = Path(__file__).parent / "data" / "opencv-stereo"
    out = tmp_path / "calibration.toml"
    assert main(["calibrate", "stereo", "--pairs", str(data), "--board", "9x6",
                 "--square-m", "0.025", "--sensor", "right", "--out", str(out)]) == 0
    stereo = read_calibration(out).stereo
    assert stereo is not None and stereo.pairs == 13 and stereo.sensor == "right"
    assert stereo.rms_px < 0.5
    assert stereo.baseline_m == pytest.approx(0.0836, abs=0.002)  # OpenCV's sample: 83.6 mm
    assert stereo.left_matrix[0, 0] == pytest.approx(535.9, rel=0.02)  # its left_intrinsics
    assert "13 pairs" in capsys.readouterr().out
