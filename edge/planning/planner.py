"""One plan per fused cloud: which rocks are oversize, where to strike each, in what order."""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np

from edge.config import Config
from edge.model import FusedCloud, Plan, Rock, Segmentation, Target
from edge.planning.break_point import find_break_point
from edge.planning.difficulty import break_difficulty
from edge.planning.geometry import measure_rock
from edge.planning.order import breaking_order
from edge.planning.oversize import is_oversize, may_be_oversize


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


def _rock_point_sets(
    cloud: FusedCloud, rocks: list[Rock], max_points: int
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """Each rock's finite points and their indices into the cloud, a fixed random subset of
    about `max_points` of them for a larger rock (sizes and patches are areas, so thinning a
    dense rock changes them little and bounds the time per rock).

    The cloud is indexed once for all rocks; each rock gets a slice of that. Every rock's
    subset uses the start of the same fixed random stream. Also returned: each rock's lowest
    and highest coordinates (R x 3 each; NaN for a rock without finite points).
    """
    if not rocks:
        return [], np.empty((0, 3)), np.empty((0, 3))
    picked = [np.asarray(rock.point_indices).reshape(-1) for rock in rocks]
    longest = max(len(indices) for indices in picked)
    if longest > max_points:
        stream = _subset_stream(longest)
        picked = [
            indices[stream[: len(indices)] < max_points / len(indices)]
            if len(indices) > max_points
            else indices
            for indices in picked
        ]
    indices = np.concatenate(picked).astype(np.int64, copy=False)
    rock_of = np.repeat(np.arange(len(rocks)), [len(part) for part in picked])
    points = np.take(cloud.points_m, indices, axis=0)  # a third of the time of [indices]
    finite = np.isfinite(points[:, 0] + points[:, 1] + points[:, 2])
    if not finite.all():
        indices, rock_of = indices[finite], rock_of[finite]
        points = np.compress(finite, points, axis=0)
    sizes = np.bincount(rock_of, minlength=len(rocks))
    ends = np.cumsum(sizes)
    starts = ends - sizes
    sets = [
        (points[start:end], indices[start:end])
        for start, end in zip(starts.tolist(), ends.tolist(), strict=True)
    ]
    low, high = np.full((len(rocks), 3), np.nan), np.full((len(rocks), 3), np.nan)
    filled = sizes > 0
    if filled.any():  # reduceat needs non-empty segments
        for axis in range(3):
            column = np.ascontiguousarray(points[:, axis])
            low[filled, axis] = np.minimum.reduceat(column, starts[filled])
            high[filled, axis] = np.maximum.reduceat(column, starts[filled])
    return sets, low, high


def make_plan(cloud: FusedCloud, segmentation: Segmentation, config: Config) -> Plan:
    """The plan for `cloud`: `segmentation.rocks` in order, one oversize flag each, and a
    target per oversize rock, sorted by striking order."""
    started = time.perf_counter()
    planning = config.planning
    grate = config.site.grate
    normals = segmentation.normals if segmentation.normals is not None else cloud.normals
    point_sets, low, high = _rock_point_sets(cloud, segmentation.rocks, planning.max_rock_points)
    # Only rocks that may be oversize are measured: the others' shapes would go unused.
    candidate = may_be_oversize(low, high, grate.top_z, planning.hidden_base_m, grate.mesh_m)
    gathered = time.perf_counter()
    shapes = [
        measure_rock(points, grate.top_z, planning.hidden_base_m) if maybe else None
        for (points, _), maybe in zip(point_sets, candidate.tolist(), strict=True)
    ]
    oversize = [shape is not None and is_oversize(shape, grate.mesh_m) for shape in shapes]
    measured = time.perf_counter()
    candidates: list[tuple[float, Target]] = []
    for rock, (points, indices), shape, big in zip(
        segmentation.rocks, point_sets, shapes, oversize, strict=True
    ):
        if not big or shape is None:  # break points only where the boom has work
            continue
        rock_normals = None if normals is None else np.take(normals, indices, axis=0)
        spot = find_break_point(points, rock_normals, planning)
        target = Target(
            rock_id=rock.id,
            break_point_m=spot.point_m,
            normal=spot.normal,
            difficulty=break_difficulty(shape, spot.patch_area_m2, spot.point_m, planning),
            order=-1,
            hard=spot.hard,
        )
        candidates.append((shape.top_z_m, target))
    aimed = time.perf_counter()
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
    )
