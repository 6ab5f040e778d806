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

from edge.planning.geometry import RockShape


def sieve_dimensions_m(shape: RockShape) -> tuple[float, float, float]:
    """(major, intermediate, minor) dimension of the rock, metres."""
    major, intermediate, minor = sorted(
        (shape.length_m, shape.width_m, shape.height_m), reverse=True
    )
    return major, intermediate, minor


def is_oversize(shape: RockShape, mesh_m: float) -> bool:
    """True when the rock cannot pass an opening of `mesh_m`."""
    return sieve_dimensions_m(shape)[1] > mesh_m
