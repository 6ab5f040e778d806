"""Surface normals: from the image structure of organized sensor frames, or by
KD-tree search for unorganized clouds read from files.

The seed (002) estimates normals on the organized ToF image with integral
images, which costs a few box filters instead of one neighbour search per
point. Here: the xyz image is box-averaged over the valid pixels (OpenCV box
filter, i.e. an integral-image mean), and the normal is the cross product of
the horizontal and vertical differences of those means (PCL's
AVERAGE_3D_GRADIENT). Normals leave oriented up (world z >= 0), the direction
the boulders' tops face and the one the merge condition compares.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d


def organized_normals(xyz_m: np.ndarray, pixels: np.ndarray, window_px: int,
                      max_step_m: float = 0.0, speckle_m: float = 0.0) -> np.ndarray:
    """Normals (unit, float32, in the image's frame) at the flat pixel indices `pixels`
    of an H x W x 3 image; NaN where a window has no valid pixel on one side, and,
    with `max_step_m` > 0, where the two sides of the window differ by more than that
    in a coordinate: the window straddles a depth edge (a boulder's outline), whose
    mixed normal would join the surfaces on both sides (PCL's depth-change test).

    With `speckle_m` > 0, a pixel further than that from its 3 x 3 median in a
    coordinate (a dust return in the air, a flying pixel at a depth edge) counts in
    no window and gets no normal: at 3 % dust half the 5 x 5 windows hold one, and
    the depth-edge test would otherwise drop their normals.

    The sign is left as the cross product gives it; `orient_up` fixes it after
    the rotation to the world frame.
    """
    height, width = xyz_m.shape[:2]
    if pixels.size == 0:
        return np.empty((0, 3), dtype=np.float32)
    image = np.array(xyz_m, dtype=np.float32, order="C")  # a copy: patchNaNs writes in place
    depth = cv2.extractChannel(image, 2)
    valid = cv2.compare(depth, depth, cv2.CMP_EQ)  # 255 where not NaN
    cv2.patchNaNs(image, 0.0)
    speckle = None
    if speckle_m > 0:
        deviation = cv2.absdiff(image, cv2.medianBlur(image, 3))
        worst = cv2.max(cv2.max(deviation[..., 0], deviation[..., 1]), deviation[..., 2])
        speckle = worst > np.float32(speckle_m)
        valid[speckle] = 0
        image[speckle] = 0.0
    size = (window_px, window_px)
    sums = cv2.boxFilter(image, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    counts = cv2.boxFilter(valid, cv2.CV_32F, size, normalize=False,  # 255 per valid pixel
                           borderType=cv2.BORDER_CONSTANT).reshape(-1)
    # One plane per axis: 1-D gathers at the pixels are several times faster than
    # gathering rows of an N x 3 array, and so are the per-axis reductions below.
    planes = [plane.reshape(-1) for plane in cv2.split(sums)]
    half = window_px // 2
    row, col = np.divmod(pixels, width)
    right = row * width + np.minimum(col + half, width - 1)
    left = row * width + np.maximum(col - half, 0)
    down = np.minimum(row + half, height - 1) * width + col
    up = np.maximum(row - half, 0) * width + col
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN: no valid pixel in a window
        scale = [np.float32(255.0) / counts[at] for at in (right, left, down, up)]
        h = [plane[right] * scale[0] - plane[left] * scale[1] for plane in planes]
        v = [plane[down] * scale[2] - plane[up] * scale[3] for plane in planes]
    normals = np.empty((len(pixels), 3), dtype=np.float32)
    normals[:, 0] = h[1] * v[2] - h[2] * v[1]
    normals[:, 1] = h[2] * v[0] - h[0] * v[2]
    normals[:, 2] = h[0] * v[1] - h[1] * v[0]
    if max_step_m > 0:
        step = np.abs(h[0])
        for component in (h[1], h[2], v[0], v[1], v[2]):
            np.maximum(step, np.abs(component), out=step)
        normals[step > max_step_m] = np.nan
    if speckle is not None:
        normals[speckle.reshape(-1)[pixels]] = np.nan
    return _unit(normals)


def kdtree_normals(points_m: np.ndarray, radius_m: float, max_neighbors: int) -> np.ndarray:
    """Normals of an unorganized cloud by Open3D's hybrid KD-tree search, oriented up."""
    if len(points_m) == 0:
        return np.empty((0, 3), dtype=np.float32)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_m, float)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m,
                                                                max_nn=max_neighbors))
    normals = np.asarray(cloud.normals, dtype=np.float32)
    if len(normals) != len(points_m):  # Open3D leaves them out when it finds no neighbours
        return np.full((len(points_m), 3), np.nan, dtype=np.float32)
    return orient_up(normals)


def orient_up(normals: np.ndarray) -> np.ndarray:
    """Flip every normal whose world z is negative (in place)."""
    normals *= np.where(normals[:, 2] < 0, -1.0, 1.0).astype(normals.dtype)[:, None]
    return normals


def _unit(vectors: np.ndarray) -> np.ndarray:
    """Unit rows of an N x 3 float32 array (NaN rows stay NaN), scaled in place."""
    x, y, z = vectors[:, 0], vectors[:, 1], vectors[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        vectors /= np.sqrt(x * x + y * y + z * z)[:, None]
    return vectors
