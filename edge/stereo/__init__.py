"""Depth from a stereo pair: rectification, plane-sweep or SGBM matching, organized clouds.

    left, right (raw) -> `Rectifier` (maps from the calibration's [stereo] table, once)
                      -> `plane_sweep` | `sgbm` (disparity, left-right checked, NaN invalid)
                      -> `StereoDepth` (depth along the rectified left optical axis, and
                         the organized H x W x 3 cloud every pipeline takes like a ToF frame)
"""
