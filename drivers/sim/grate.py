"""The grizzly: steel bars along world y over a pit, in a station floor.

Bars of `bar_width_m` with openings of `mesh_m` between them span the grate
area ([site.grate] x_range, y_range), their tops at `top_z`, 0.2 m deep.
A frame of 0.25 m beams surrounds the grate; the station floor around it is
at `top_z`, and the pit (or crusher mouth) below it, walled, has its floor at
`floor_z`. Everything a camera can see is closed, so every ray ends on a
surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim.rocks import RockMesh
from edge.config import GrateConfig

BAR_DEPTH_M = 0.2
FRAME_WIDTH_M = 0.25
STATION_HALF_SIZE_M = 12.0
#: reflectivity at 940 nm (relative): worn steel, station concrete, pit floor
STEEL_REFLECTIVITY = 0.55
CONCRETE_REFLECTIVITY = 0.35
PIT_REFLECTIVITY = 0.2


def box(lo: np.ndarray, hi: np.ndarray) -> RockMesh:
    """An axis-aligned closed box (outward normals)."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    triangles = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],  # x low, x high
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],  # y low, y high
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],  # z low, z high
        ],
        dtype=np.int32,
    )
    return RockMesh(corners, triangles)


def bar_centres_x(grate: GrateConfig) -> np.ndarray:
    """x of each bar's centre: as many bars at pitch mesh + width as fit, centred."""
    pitch = grate.mesh_m + grate.bar_width_m
    width = grate.x_range[1] - grate.x_range[0]
    count = int(np.floor((width - grate.bar_width_m) / pitch)) + 1
    span = (count - 1) * pitch
    centre = 0.5 * (grate.x_range[0] + grate.x_range[1])
    return centre - 0.5 * span + pitch * np.arange(count)


@dataclass(frozen=True)
class GratePart:
    mesh: RockMesh
    reflectivity: float


def grate_parts(grate: GrateConfig) -> list[GratePart]:
    """Bars, frame, station floor, pit floor and pit walls as closed meshes."""
    (x0, x1), (y0, y1), top = grate.x_range, grate.y_range, grate.top_z
    bottom = top - BAR_DEPTH_M
    parts = [
        GratePart(
            box([x - grate.bar_width_m / 2, y0, bottom], [x + grate.bar_width_m / 2, y1, top]),
            STEEL_REFLECTIVITY,
        )
        for x in bar_centres_x(grate)
    ]
    f = FRAME_WIDTH_M
    for lo, hi in (
        ([x0 - f, y0 - f, bottom], [x0, y1 + f, top]),
        ([x1, y0 - f, bottom], [x1 + f, y1 + f, top]),
        ([x0, y0 - f, bottom], [x1, y0, top]),
        ([x0, y1, bottom], [x1, y1 + f, top]),
    ):
        parts.append(GratePart(box(lo, hi), STEEL_REFLECTIVITY))
    s, slab = STATION_HALF_SIZE_M, 0.3
    for lo, hi in (
        ([-s, -s, top - slab], [x0 - f, s, top]),
        ([x1 + f, -s, top - slab], [s, s, top]),
        ([x0 - f, -s, top - slab], [x1 + f, y0 - f, top]),
        ([x0 - f, y1 + f, top - slab], [x1 + f, s, top]),
    ):
        parts.append(GratePart(box(lo, hi), CONCRETE_REFLECTIVITY))
    parts.append(
        GratePart(
            box([x0 - f, y0 - f, grate.floor_z - 0.3], [x1 + f, y1 + f, grate.floor_z]),
            PIT_REFLECTIVITY,
        )
    )
    low, high, w = grate.floor_z - 0.3, top - slab, 0.3
    for lo, hi in (
        ([x0 - f - w, y0 - f - w, low], [x0 - f, y1 + f + w, high]),
        ([x1 + f, y0 - f - w, low], [x1 + f + w, y1 + f + w, high]),
        ([x0 - f, y0 - f - w, low], [x1 + f, y0 - f, high]),
        ([x0 - f, y1 + f, low], [x1 + f, y1 + f + w, high]),
    ):
        parts.append(GratePart(box(lo, hi), CONCRETE_REFLECTIVITY))
    return parts


def support_samples(grate: GrateConfig, spacing_m: float = 0.02) -> np.ndarray:
    """Points on the bar and frame tops: probes that keep a settling rock from
    sinking into a bar between its own sample points."""
    (x0, x1), (y0, y1) = grate.x_range, grate.y_range
    ys = np.arange(y0 - FRAME_WIDTH_M, y1 + FRAME_WIDTH_M + 1e-9, spacing_m)
    across = np.linspace(-0.5, 0.5, max(2, int(np.ceil(grate.bar_width_m / spacing_m)) + 1))
    xs = [bar + across * grate.bar_width_m for bar in bar_centres_x(grate)]
    xs.append(np.linspace(x0 - FRAME_WIDTH_M, x0, 5))
    xs.append(np.linspace(x1, x1 + FRAME_WIDTH_M, 5))
    x_all = np.concatenate(xs)
    grid_x, grid_y = np.meshgrid(x_all, ys)
    ends_x, ends_y = np.meshgrid(
        np.arange(x0, x1, spacing_m),
        np.concatenate(
            [np.linspace(y0 - FRAME_WIDTH_M, y0, 5), np.linspace(y1, y1 + FRAME_WIDTH_M, 5)]
        ),
    )
    points = np.column_stack(
        [
            np.concatenate([grid_x.ravel(), ends_x.ravel()]),
            np.concatenate([grid_y.ravel(), ends_y.ravel()]),
        ]
    )
    return np.column_stack([points, np.full(len(points), grate.top_z)])
