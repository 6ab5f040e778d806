"""The grate and what surrounds it: steel bars over a pit, a floor or beside a deck.

Bars of `bar_width_m` with openings of `mesh_m` between them span the grate
area ([site.grate] x_range, y_range) along world y, their tops at `top_z`,
0.2 m deep; a grid ([site.grate] kind = "grid") has cross bars along x at the
same pitch and height, so its openings are square. A frame of 0.25 m beams
surrounds the grate. What lies around it is [sim.site] surround: "station",
a floor flush with the bar tops and a walled pit below with its floor at
`floor_z`; "floor", the grate standing free over an open floor at `floor_z`
that reaches `floor_margin_m` past it on every side (the floor is the largest
plane in view and lies below the bars); "deck", that floor plus a deck on
`deck_side`, `deck_offset_m` above or below the bar tops and larger than the
grate. A ray that misses everything returns nothing, as out of a ToF camera's
range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim.rocks import RockMesh
from edge.config import GrateConfig, SimSiteConfig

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


def bar_centres_y(grate: GrateConfig) -> np.ndarray:
    """y of each cross bar's centre (a grid's): at the same pitch as the bars, centred."""
    return bar_centres_x(grate.model_copy(update={"x_range": grate.y_range}))


@dataclass(frozen=True)
class GratePart:
    mesh: RockMesh
    reflectivity: float


def grate_parts(grate: GrateConfig, site: SimSiteConfig | None = None) -> list[GratePart]:
    """Bars (and cross bars), frame and the surroundings of `site` as closed meshes."""
    site = site or SimSiteConfig()
    (x0, x1), (y0, y1), top = grate.x_range, grate.y_range, grate.top_z
    bottom = top - BAR_DEPTH_M
    half = grate.bar_width_m / 2
    parts = [GratePart(box([x - half, y0, bottom], [x + half, y1, top]), STEEL_REFLECTIVITY)
             for x in bar_centres_x(grate)]
    if grate.kind == "grid":
        parts += [GratePart(box([x0, y - half, bottom], [x1, y + half, top]),
                            STEEL_REFLECTIVITY) for y in bar_centres_y(grate)]
    f = FRAME_WIDTH_M
    for lo, hi in (
        ([x0 - f, y0 - f, bottom], [x0, y1 + f, top]),
        ([x1, y0 - f, bottom], [x1 + f, y1 + f, top]),
        ([x0, y0 - f, bottom], [x1, y0, top]),
        ([x0, y1, bottom], [x1, y1 + f, top]),
    ):
        parts.append(GratePart(box(lo, hi), STEEL_REFLECTIVITY))
    if site.surround == "station":
        return parts + _station(grate)
    m, slab = site.floor_margin_m, 0.3
    parts.append(GratePart(box([x0 - f - m, y0 - f - m, grate.floor_z - slab],
                               [x1 + f + m, y1 + f + m, grate.floor_z]), PIT_REFLECTIVITY))
    if site.surround == "deck":
        parts.append(GratePart(_deck(grate, site), CONCRETE_REFLECTIVITY))
    return parts


def _deck(grate: GrateConfig, site: SimSiteConfig) -> RockMesh:
    """The deck beside the grate: a block from the floor up to its top, `deck_gap_m`
    from the frame on `deck_side`, `deck_width_m` deep and 2 m longer than the grate."""
    (x0, x1), (y0, y1), f = grate.x_range, grate.y_range, FRAME_WIDTH_M
    near, far = f + site.deck_gap_m, f + site.deck_gap_m + site.deck_width_m
    low, high = grate.floor_z, grate.top_z + site.deck_offset_m
    along_x, along_y = (x0 - f - 1.0, x1 + f + 1.0), (y0 - f - 1.0, y1 + f + 1.0)
    lo, hi = {
        "+x": ([x1 + near, along_y[0], low], [x1 + far, along_y[1], high]),
        "-x": ([x0 - far, along_y[0], low], [x0 - near, along_y[1], high]),
        "+y": ([along_x[0], y1 + near, low], [along_x[1], y1 + far, high]),
        "-y": ([along_x[0], y0 - far, low], [along_x[1], y0 - near, high]),
    }[site.deck_side]
    return box(lo, hi)


def _station(grate: GrateConfig) -> list[GratePart]:
    """A station floor flush with the bar tops around the grate, a walled pit below."""
    (x0, x1), (y0, y1), top = grate.x_range, grate.y_range, grate.top_z
    f, s, slab = FRAME_WIDTH_M, STATION_HALF_SIZE_M, 0.3
    parts = []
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
    parts_x, parts_y = [grid_x.ravel(), ends_x.ravel()], [grid_y.ravel(), ends_y.ravel()]
    if grate.kind == "grid":  # the cross bars' tops
        ys_cross = np.concatenate([bar + across * grate.bar_width_m
                                   for bar in bar_centres_y(grate)])
        cross_x, cross_y = np.meshgrid(np.arange(x0, x1, spacing_m), ys_cross)
        parts_x.append(cross_x.ravel())
        parts_y.append(cross_y.ravel())
    points = np.column_stack([np.concatenate(parts_x), np.concatenate(parts_y)])
    return np.column_stack([points, np.full(len(points), grate.top_z)])
