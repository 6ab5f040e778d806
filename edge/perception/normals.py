"""Surface normals from the image structure of organized sensor frames (clouds read
from files get theirs on the segmenter's voxel grid, `geometric.py`).

Lampinen & Mattila 2021 estimate normals on the organized ToF image with
integral images, which costs a few box filters instead of one neighbour search per
point. Here: the xyz image is box-averaged over the valid pixels (OpenCV box
filter, i.e. an integral-image mean), and the normal is the cross product of
the horizontal and vertical differences of those means (PCL's
AVERAGE_3D_GRADIENT). Normals leave oriented towards the sensor that saw them
(`orient_towards`): every surface a camera sees faces it, so the sign is that of the
surface's outside on a steep or overhanging flank too, where "up" is a coin toss.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

#: compiled per-pixel loops: one pass instead of a temporary image per numpy step;
#: error_model "numpy": 0 / 0 is NaN (a window without valid pixels), not an exception
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


def _region_margin_px(window_px: int) -> int:
    """How far beyond its pixels `organized_normals` needs the image: the window's reach,
    its sums' reach and the 3 x 3 median's."""
    return 2 * (window_px // 2) + 1


def organized_normals(xyz_m: np.ndarray, pixels: np.ndarray, window_px: int,
                      max_step_m: float = 0.0, speckle_m: float = 0.0, *,
                      pixel_bounds: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Normals (unit, float32, in the image's frame) at the flat pixel indices `pixels`
    of an H x W x 3 image; NaN where a window has no valid pixel on one side, and,
    with `max_step_m` > 0, where the two sides of the window differ by more than that
    in a coordinate: the window straddles a depth edge (a boulder's outline), whose
    mixed normal would join the surfaces on both sides (PCL's depth-change test).

    With `speckle_m` > 0, a pixel further than that from its 3 x 3 median in a
    coordinate (a dust return in the air, a flying pixel at a depth edge) counts in
    no window and gets no normal: at 3 % dust half the 5 x 5 windows hold one, and
    the depth-edge test would otherwise drop their normals.

    With `pixel_bounds` (the pixels' first and last row, first and last column) the
    image work is done only on the rectangle around them, grown by the reach of the
    window, its sums and the median (a camera sees the grate in part of its image);
    every pixel gets the normal the whole image gives it.

    The sign is left as the cross product gives it; `orient_towards` fixes it.
    """
    if pixels.size == 0:
        return np.empty((0, 3), dtype=np.float32)
    height, width = xyz_m.shape[:2]
    top, bottom, left, right = 0, height, 0, width
    if pixel_bounds is not None:
        margin = _region_margin_px(window_px)
        first_row, last_row, first_col, last_col = pixel_bounds
        top, bottom = max(first_row - margin, 0), min(last_row + 1 + margin, height)
        left, right = max(first_col - margin, 0), min(last_col + 1 + margin, width)
    image, valid = _zero_invalid(xyz_m[top:bottom, left:right])
    speckle = np.zeros(image.shape[:2], dtype=np.bool_)
    if speckle_m > 0:
        _drop_speckles(image, cv2.medianBlur(image, 3), valid, np.float32(speckle_m), speckle)
    size = (window_px, window_px)
    sums = cv2.boxFilter(image, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    counts = cv2.boxFilter(valid, cv2.CV_32F, size, normalize=False,  # 255 per valid pixel
                           borderType=cv2.BORDER_CONSTANT)
    return _window_normals(sums, counts, speckle, np.asarray(pixels, dtype=np.int64), width,
                           top, left, window_px // 2, np.float32(max_step_m))


@_jit
def _zero_invalid(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(float32 copy of the image, any layout (the region of a larger one), with invalid
    pixels zeroed; 255 where valid): box sums over the copy and the mask give the valid
    pixels' sum and count per window. The one pass is the region's only copy (a
    contiguous copy made first cost as much again)."""
    height, width = xyz.shape[:2]
    image = np.empty((height, width, 3), dtype=np.float32)
    valid = np.empty((height, width), dtype=np.uint8)
    for row in range(height):
        for col in range(width):
            valid[row, col] = 255 if xyz[row, col, 2] == xyz[row, col, 2] else 0
            for axis in range(3):
                value = xyz[row, col, axis]
                image[row, col, axis] = value if value == value else 0.0
    return image, valid


@_jit
def _drop_speckles(image: np.ndarray, median: np.ndarray, valid: np.ndarray,
                   speckle_m: np.float32, speckle: np.ndarray) -> None:
    """Mark (`speckle`), zero and invalidate the pixels further than `speckle_m` from
    their 3 x 3 median in some coordinate."""
    height, width = image.shape[:2]
    for row in range(height):
        for col in range(width):
            worst = np.float32(0.0)
            for axis in range(3):
                worst = max(worst, abs(image[row, col, axis] - median[row, col, axis]))
            if worst > speckle_m:
                speckle[row, col] = True
                valid[row, col] = 0
                image[row, col, :] = 0.0


@_jit
def _window_normals(sums: np.ndarray, counts: np.ndarray, speckle: np.ndarray,
                    pixels: np.ndarray, image_width: int, row0: int, col0: int, half: int,
                    max_step_m: np.float32) -> np.ndarray:
    """Cross product of the horizontal and vertical differences of the window means
    (PCL's AVERAGE_3D_GRADIENT) at each pixel, unit length; NaN as documented above.
    `pixels` index the whole image (`image_width` wide), the other arrays the region
    from row `row0`, column `col0`."""
    height, width = counts.shape
    normals = np.empty((pixels.shape[0], 3), dtype=np.float32)
    h = np.empty(3, dtype=np.float32)
    v = np.empty(3, dtype=np.float32)
    full = np.float32(255.0)
    for at in range(pixels.shape[0]):
        row, col = pixels[at] // image_width - row0, pixels[at] % image_width - col0
        right, left = min(col + half, width - 1), max(col - half, 0)
        down, up = min(row + half, height - 1), max(row - half, 0)
        scale_right, scale_left = full / counts[row, right], full / counts[row, left]
        scale_down, scale_up = full / counts[down, col], full / counts[up, col]
        for axis in range(3):
            h[axis] = sums[row, right, axis] * scale_right - sums[row, left, axis] * scale_left
            v[axis] = sums[down, col, axis] * scale_down - sums[up, col, axis] * scale_up
        x = h[1] * v[2] - h[2] * v[1]
        y = h[2] * v[0] - h[0] * v[2]
        z = h[0] * v[1] - h[1] * v[0]
        if speckle[row, col] or (max_step_m > 0 and max(
                abs(h[0]), abs(h[1]), abs(h[2]), abs(v[0]), abs(v[1]), abs(v[2])) > max_step_m):
            x = y = z = np.float32(np.nan)
        length = np.sqrt(x * x + y * y + z * z)
        normals[at, 0], normals[at, 1], normals[at, 2] = x / length, y / length, z / length
    return normals


@_jit
def orient_towards(normals: np.ndarray, points_m: np.ndarray, viewpoint_m: np.ndarray
                   ) -> np.ndarray:
    """Flip (in place) every normal that points away from `viewpoint_m` (the sensor's
    origin, in the points' frame): n . (viewpoint - p) < 0.

    A surface a camera sees faces the camera, so this is the side the rock's outside
    is on, whatever the face's slope. Oriented "up" (world z >= 0) instead, a face
    within a few degrees of vertical got a sign by its noise, pixel by pixel: the mean
    normal of a voxel on it cancelled to a short, arbitrary vector, and an overhanging
    face seen from the side pointed into its rock, so the fill's angle and concavity
    tests read steep flanks wrongly. For every face seen from above the two agree."""
    for at in range(normals.shape[0]):
        facing = np.float32(0.0)
        for axis in range(3):
            facing += normals[at, axis] * np.float32(viewpoint_m[axis] - points_m[at, axis])
        if facing < 0:
            for axis in range(3):
                normals[at, axis] = -normals[at, axis]
    return normals
