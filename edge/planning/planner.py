"""One plan per fused cloud: which rocks are oversize, where to strike each, in what order."""

from __future__ import annotations

import dataclasses
import functools
import time

import numba
import numpy as np

from edge.config import Config
from edge.model import FusedCloud, Plan, Rock, Segmentation, Target
from edge.planning.break_point import find_break_point
from edge.planning.difficulty import break_difficulty
from edge.planning.geometry import measure_rock
from edge.planning.order import breaking_order
from edge.planning.oversize import is_oversize, may_be_oversize, sieve_dimensions_m
from edge.planning.staying import StayWatch

#: compiled loops (release the GIL, cached on disk)
_jit = numba.njit(cache=True, nogil=True)


@functools.cache
def _fixed_stream(length: int) -> np.ndarray:
    """`length` uniform numbers from a fixed seed (read-only: shared by every call)."""
    stream = np.random.default_rng(0).random(length)
    stream.flags.writeable = False
    return stream


def _subset_stream(length: int) -> np.ndarray:
    """The first `length` numbers of the fixed stream, drawn in power-of-two lengths and
    cached: drawing 25 000 cost 0.4 ms per frame set, and every prefix is the same."""
    return _fixed_stream(1 << max(length - 1, 0).bit_length())[:length]


@_jit
def _gather(
    points_m: np.ndarray, indices: np.ndarray, starts: np.ndarray, stream: np.ndarray,
    max_points: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """One pass over every rock's point indices (rock r's are indices[starts[r]:starts[r+1]]):
    (the kept points, their indices, how many each rock kept, each rock's lowest and highest
    coordinates (NaN where it kept none), whether an index was outside the cloud: then the
    rest is incomplete). A rock of n > max_points keeps its t-th point where
    stream[t] < max_points / n; a point that is not finite is dropped."""
    rocks = len(starts) - 1
    kept_m = np.empty((len(indices), 3))
    kept = np.empty(len(indices), dtype=np.int64)
    sizes = np.zeros(rocks, dtype=np.int64)
    low = np.full((rocks, 3), np.nan)
    high = np.full((rocks, 3), np.nan)
    count = 0
    for rock in range(rocks):
        length = starts[rock + 1] - starts[rock]
        thinned = length > max_points
        share = max_points / length if thinned else 1.0
        first = count
        low_x = low_y = low_z = np.inf  # scalars, not low[rock]: kept in registers
        high_x = high_y = high_z = -np.inf
        for step in range(length):
            if thinned and not stream[step] < share:
                continue
            index = indices[starts[rock] + step]
            if index < 0 or index >= points_m.shape[0]:  # no raise: it slows the loop
                return kept_m[:count], kept[:count], sizes, low, high, True
            x, y, z = points_m[index, 0], points_m[index, 1], points_m[index, 2]
            if not np.isfinite(x + y + z):
                continue
            low_x = x if x < low_x else low_x  # finite: no NaN-aware min needed
            low_y = y if y < low_y else low_y
            low_z = z if z < low_z else low_z
            high_x = x if x > high_x else high_x
            high_y = y if y > high_y else high_y
            high_z = z if z > high_z else high_z
            kept_m[count, 0], kept_m[count, 1], kept_m[count, 2] = x, y, z
            kept[count] = index
            count += 1
        sizes[rock] = count - first
        if count > first:
            low[rock, 0], low[rock, 1], low[rock, 2] = low_x, low_y, low_z
            high[rock, 0], high[rock, 1], high[rock, 2] = high_x, high_y, high_z
    return kept_m[:count], kept[:count], sizes, low, high, False


@_jit
def _rows_as_float64(values: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """values[indices] (K x 3) as float64 in one pass: np.take copies 3-value rows slowly,
    and the break point wants float64 (the segmenter's normals are float32)."""
    rows = np.empty((len(indices), 3))
    for row in range(len(indices)):
        at = indices[row]
        rows[row, 0], rows[row, 1], rows[row, 2] = values[at, 0], values[at, 1], values[at, 2]
    return rows


def _rock_point_sets(
    cloud: FusedCloud, rocks: list[Rock], max_points: int
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """Each rock's finite points and their indices into the cloud, a fixed random subset of
    about `max_points` of them for a larger rock (sizes and patches are areas, so thinning a
    dense rock changes them little and bounds the time per rock).

    The cloud is read once for all rocks (`_gather`); each rock gets a slice of that. Every
    rock's subset uses the start of the same fixed random stream. Also returned: each rock's
    lowest and highest coordinates (R x 3 each; NaN for a rock without finite points).
    """
    if not rocks:
        return [], np.empty((0, 3)), np.empty((0, 3))
    picked = [np.asarray(rock.point_indices).reshape(-1) for rock in rocks]
    lengths = [len(indices) for indices in picked]
    starts = np.zeros(len(rocks) + 1, dtype=np.int64)
    np.cumsum(lengths, out=starts[1:])
    points = np.ascontiguousarray(cloud.points_m, dtype=np.float64)
    points, indices, sizes, low, high, outside = _gather(
        points,
        np.concatenate(picked).astype(np.int64, copy=False),
        starts,
        _subset_stream(max(lengths)),
        max_points,
    )
    if outside:
        raise IndexError(
            f"a rock's point index is outside the cloud of {len(cloud.points_m)} points"
        )
    ends = np.cumsum(sizes).tolist()
    sets = [
        (points[start:end], indices[start:end])
        for start, end in zip([0, *ends[:-1]], ends, strict=True)
    ]
    return sets, low, high


def make_plan(cloud: FusedCloud, segmentation: Segmentation, config: Config, *,
              aim: bool = True, stays: StayWatch | None = None) -> Plan:
    """The plan for `cloud`: `segmentation.rocks` in order, one oversize flag each, and a
    target per oversize rock, sorted by striking order. `aim` False: no targets, so no
    break points (the most of a plan's time), for a frame set no target may leave from.
    A rock the segmentation aimed (`Segmentation.aims`) is struck there; with
    `Segmentation.order_keys` targets go in ascending key order.

    With `stays` (the service's loop; one frame set after another, aimed or not) the
    rocks measured passing but near the mesh are handed to it at the cloud's time, and
    those that stayed in place are oversize too (`Plan.stayed`)."""
    started = time.perf_counter()
    planning = config.planning
    grate = config.site.grate
    normals = segmentation.normals if segmentation.normals is not None else cloud.normals
    if normals is not None:
        normals = np.ascontiguousarray(normals)
    point_sets, low, high = _rock_point_sets(cloud, segmentation.rocks, planning.max_rock_points)
    watching = stays is not None and stays.enabled
    # the smallest intermediate dimension a rock that stays must have to count
    near_m = grate.mesh_m - (planning.stay_margin_m if watching else 0.0)
    # Only rocks that may be oversize (or near it, watched) are measured: the others'
    # shapes would go unused.
    candidate = may_be_oversize(low, high, grate.top_z, planning.hidden_base_m, near_m)
    gathered = time.perf_counter()
    shapes = [
        measure_rock(points, grate.top_z, planning.hidden_base_m) if maybe else None
        for (points, _), maybe in zip(point_sets, candidate.tolist(), strict=True)
    ]
    oversize = [shape is not None and is_oversize(shape, grate.mesh_m) for shape in shapes]
    stayed = [False] * len(shapes)
    if stays is not None and watching:
        near = [index for index, (shape, big) in enumerate(zip(shapes, oversize, strict=True))
                if shape is not None and not big and sieve_dimensions_m(shape)[1] >= near_m]
        centroids = np.array([segmentation.rocks[index].centroid_m for index in near],
                             dtype=float).reshape(-1, 3)
        for index, stays_here in zip(near, stays.update(centroids, cloud.timestamp_s),
                                     strict=True):
            stayed[index] = stays_here
        oversize = [big or stays_here for big, stays_here in zip(oversize, stayed, strict=True)]
    measured = time.perf_counter()
    candidates: list[tuple[float, Target]] = []
    for rock, (points, indices), shape, big, stays_here in zip(
        segmentation.rocks, point_sets, shapes, oversize, stayed, strict=True
    ):
        if not aim or not big or shape is None:  # break points only where the boom has work
            continue
        given = None if segmentation.aims is None else segmentation.aims.get(rock.id)
        if given is not None:  # the segmenter aimed (image pipeline: Niu et al. 2019)
            point, normal = (np.asarray(value, dtype=np.float64) for value in given)
            # no flat patch was searched: the patch term is the least, as for a flat top
            target = Target(rock_id=rock.id, break_point_m=point, normal=normal,
                            difficulty=break_difficulty(shape, shape.footprint_area_m2, point,
                                                        planning),
                            order=-1, stayed=stays_here)
        else:
            rock_normals = None if normals is None else _rows_as_float64(normals, indices)
            spot = find_break_point(points, rock_normals, planning)
            target = Target(
                rock_id=rock.id,
                break_point_m=spot.point_m,
                normal=spot.normal,
                difficulty=break_difficulty(shape, spot.patch_area_m2, spot.point_m, planning),
                order=-1,
                hard=spot.hard,
                stayed=stays_here,
            )
        candidates.append((shape.top_z_m, target))
    aimed = time.perf_counter()
    if segmentation.order_keys is not None:  # the segmenter's order (nearest the camera)
        keys = segmentation.order_keys
        sequence = sorted(range(len(candidates)),
                          key=lambda at: (keys.get(candidates[at][1].rock_id, np.inf), at))
    else:
        sequence = breaking_order(
            [top for top, _ in candidates],
            [target.difficulty for _, target in candidates],
            planning.order_tie_m,
        )
    targets = [
        dataclasses.replace(candidates[index][1], order=position)
        for position, index in enumerate(sequence)
    ]
    elapsed_ms = (time.perf_counter() - started) * 1000.0
    timing = dict(segmentation.timing_ms)
    # planning's own stages, so a slow frame set shows where (`planning` is their sum + order)
    timing["planning_points"] = (gathered - started) * 1000.0
    timing["planning_measure"] = (measured - gathered) * 1000.0
    timing["planning_break_points"] = (aimed - measured) * 1000.0
    timing["planning"] = elapsed_ms
    if "total" in timing:
        timing["total"] += elapsed_ms
    return Plan(
        frame_set_id=cloud.frame_set_id,
        timestamp_s=cloud.timestamp_s,
        rocks=list(segmentation.rocks),
        oversize=oversize,
        targets=targets,
        timing_ms=timing,
        aimed=aim,
        stayed=stayed,
    )
