"""The sieve rule: a rock is oversize when its intermediate dimension exceeds the mesh.

A particle passes a square opening when its two smallest dimensions fit
through it, i.e. when its intermediate dimension is below the opening: a long
thin rock can fall through lengthwise, a cube larger than the opening cannot.
Of the three dimensions, two come from the top view (the sides of the
minimum-area rectangle around the footprint) and one is the height above the
bar tops (see `geometry`). A rock lying on the bars rests in a stable pose,
usually with its smallest dimension vertical, so all three are seen; if it
sits partly in an opening its height is underestimated, which errs towards
"passes" only for rocks that are already on their way through.
"""

from __future__ import annotations

import numpy as np

from edge.planning.geometry import RockShape

#: slack on the bound for float32 rounding in the hull and rectangle (metres)
_BOUND_SLACK_M = 1e-3


def sieve_dimensions_m(shape: RockShape) -> tuple[float, float, float]:
    """(major, intermediate, minor) dimension of the rock, metres."""
    major, intermediate, minor = sorted(
        (shape.length_m, shape.width_m, shape.height_m), reverse=True
    )
    return major, intermediate, minor


def is_oversize(shape: RockShape, mesh_m: float) -> bool:
    """True when the rock cannot pass an opening of `mesh_m`."""
    return sieve_dimensions_m(shape)[1] > mesh_m


def may_be_oversize(
    low_m: np.ndarray, high_m: np.ndarray, top_z: float, hidden_base_m: float, mesh_m: float
) -> np.ndarray:
    """False where a rock certainly passes, judged from its axis-aligned bounds alone
    (R x 3 lowest and highest coordinates), so that it need not be measured.

    The bound: the minimum-area rectangle is no larger than the axis-aligned one, so its
    shorter side is at most sqrt(dx * dy) and its longer side at most the diagonal; the
    height (`geometry.measure_rock`) is at most the highest point minus
    max(top_z, lowest point - hidden_base_m). The intermediate of (length, width, height)
    is at most max(width bound, min(length bound, height bound)).
    """
    dx, dy = high_m[:, 0] - low_m[:, 0], high_m[:, 1] - low_m[:, 1]
    width = np.sqrt(dx * dy)
    length = np.hypot(dx, dy)
    height = high_m[:, 2] - np.maximum(top_z, low_m[:, 2] - hidden_base_m)
    return np.maximum(width, np.minimum(length, height)) > mesh_m - _BOUND_SLACK_M
