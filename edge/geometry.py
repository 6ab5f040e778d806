"""Pure pose geometry shared by the simulator, calibration and the service: no file I/O,
no config, so the simulator does not pull in the calibration file's reader."""

from __future__ import annotations

import numpy as np


def look_at_transform(position_m: np.ndarray, target_m: np.ndarray,
                      roll_deg: float = 0.0) -> np.ndarray:
    """Sensor -> world transform of a camera at `position_m` looking at `target_m`.

    Camera axes follow the blaze: x right, y down, z along the optical axis.
    The image's "up" is kept as close to world +y as the view direction allows,
    then turned by `roll_deg` about the optical axis (a camera mounted rotated).
    """
    position = np.asarray(position_m, dtype=float)
    forward = np.asarray(target_m, dtype=float) - position
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ValueError("look_at point coincides with the camera position")
    z_axis = forward / norm
    up_hint = np.array([0.0, 1.0, 0.0])
    if abs(float(z_axis @ up_hint)) > 0.99:
        up_hint = np.array([1.0, 0.0, 0.0])
    x_axis = np.cross(z_axis, up_hint)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    transform = np.eye(4)
    if roll_deg:
        turn = np.radians(roll_deg)
        x_axis, y_axis = (np.cos(turn) * x_axis + np.sin(turn) * y_axis,
                          -np.sin(turn) * x_axis + np.cos(turn) * y_axis)
    transform[:3, 0], transform[:3, 1], transform[:3, 2] = x_axis, y_axis, z_axis
    transform[:3, 3] = position
    return transform
