"""The blaze-101 as a ray bundle, and what its time-of-flight measurement does to a range.

Optics: a pinhole of 640 x 480 pixels with a 67 x 51 degree field of view,
0.3 to 10 m, axes as the blaze delivers them (x right, y down, z along the
optical axis); each pixel's ray goes through its centre.

The measurement model (all per pixel, numbers in `ToFModel`):
- returned signal a = reflectivity * cos(incidence) / range^2;
- confidence = 65535 * a / (a + a_half): falls with range and incidence;
- intensity (Mono16) proportional to a;
- range noise, Gaussian along the ray: sigma = (1 mm + 0.4 mm/m^2 * r^2) /
  sqrt(cos): about +-5 mm at 3 m, growing quadratically;
- dropout: weak signal (a far below a_floor) and grazing incidence
  (cos < 0.17, always lost below 0.05) lose the return;
- flying pixels: a pixel across a depth edge sees both surfaces and reports a
  range between the foreground's and the background's;
- interference: two cameras set to the same `multi_camera_channel` see each
  other's modulated light: three times the noise and 3 % of the pixels per
  frame at a wrong range, with plausible confidence.

Ray casting is expensive (about 30 ms per image on two cores), so it is done
once per geometry version and pose (`CleanView`); a frame only draws noise,
which comes from pre-drawn pools at random offsets (`NoisePool`).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np
import open3d as o3d

#: rays per Open3D call when a view is cast (a frame is 307 200): a few ms of GIL each
CAST_CHUNK_RAYS = 32_768
#: compiled per-pixel loops (release the GIL, cached on disk)
_jit = numba.njit(cache=True, nogil=True)


@dataclass(frozen=True)
class Optics:
    width: int = 640
    height: int = 480
    hfov_deg: float = 67.0
    vfov_deg: float = 51.0
    min_range_m: float = 0.3
    max_range_m: float = 10.0

    @property
    def fx(self) -> float:
        return 0.5 * self.width / np.tan(np.radians(self.hfov_deg) / 2)

    @property
    def fy(self) -> float:
        return 0.5 * self.height / np.tan(np.radians(self.vfov_deg) / 2)

    @cached_property
    def directions(self) -> np.ndarray:
        """Unit ray direction of every pixel in the sensor frame, (H*W) x 3 float32."""
        u = (np.arange(self.width) + 0.5 - self.width / 2) / self.fx
        v = (np.arange(self.height) + 0.5 - self.height / 2) / self.fy
        grid_u, grid_v = np.meshgrid(u, v)
        rays = np.stack([grid_u, grid_v, np.ones_like(grid_u)], axis=-1).reshape(-1, 3)
        return (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)


@dataclass(frozen=True)
class ToFModel:
    noise_base_m: float = 0.001
    noise_quadratic_m_per_m2: float = 0.0004
    signal_half: float = 0.01  # confidence is half scale at this signal
    signal_floor: float = 0.0008  # half the returns are lost at this signal
    intensity_gain: float = 12.0
    grazing_cos_start: float = 0.17  # dropout begins below this cos(incidence)
    grazing_cos_all: float = 0.05  # and takes every return below this
    edge_jump_m: float = 0.03  # a neighbour this much (+2 % of range) further: depth edge
    edge_jump_relative: float = 0.02
    flying_fraction: float = 0.5  # of the edge pixels, per frame
    flying_confidence_factor: float = 0.3
    # two cameras on one MultiCameraChannel modulate alike and read each other's light
    interference_noise_factor: float = 3.0
    interference_fraction: float = 0.03  # of the pixels, per frame, report a wrong range
    interference_confidence: tuple[float, float] = (2000.0, 20000.0)


@dataclass(frozen=True)
class CleanView:
    """One sensor's noise-free view of one geometry version (flat pixel arrays)."""

    range_m: np.ndarray  # float32, NaN: no surface in range
    truth_ids: np.ndarray  # int32, -1 not a rock
    sigma_m: np.ndarray  # float32 range noise
    confidence: np.ndarray  # float32, 0..65535
    intensity: np.ndarray  # uint16
    drop_probability: np.ndarray  # float32
    edge_pixels: np.ndarray  # int64 indices of pixels across a depth edge
    edge_near_m: np.ndarray  # float32 foreground range there
    edge_far_m: np.ndarray  # float32 background range there
    #: per-(dust level, confidence threshold) arrays derived once (see tof.measure)
    prepared: dict = field(default_factory=dict, compare=False, repr=False)


#: the per-pixel fields of a `CleanView` (its depth edges are lists of pixels)
PIXEL_FIELDS = ("range_m", "truth_ids", "sigma_m", "confidence", "intensity",
                "drop_probability")


@dataclass(frozen=True)
class ViewUpdate:
    """What a change did to one view: the pixels it altered with their new values, and
    the view's new depth edges. The station's physics process sends these instead of
    whole views (14 MB for two cameras, 16-30 ms of the receiver's interpreter lock)."""

    pixels: np.ndarray  # int64 flat indices
    values: dict[str, np.ndarray]  # PIXEL_FIELDS at those pixels
    edge_pixels: np.ndarray
    edge_near_m: np.ndarray
    edge_far_m: np.ndarray

    @classmethod
    def between(cls, old: CleanView, new: CleanView) -> ViewUpdate:
        altered = np.zeros(len(new.range_m), dtype=bool)
        for name in PIXEL_FIELDS:
            before, after = getattr(old, name), getattr(new, name)
            differs = before != after
            if after.dtype.kind == "f":
                differs &= ~(np.isnan(before) & np.isnan(after))
            altered |= differs
        pixels = np.flatnonzero(altered)
        return cls(pixels, {name: getattr(new, name)[pixels] for name in PIXEL_FIELDS},
                   new.edge_pixels, new.edge_near_m, new.edge_far_m)

    def applied_to(self, view: CleanView) -> CleanView:
        """`view` (the one this update was worked out from) as the change left it."""
        return CleanView(**_with_pixels(view, self.pixels, self.values),
                         edge_pixels=self.edge_pixels, edge_near_m=self.edge_near_m,
                         edge_far_m=self.edge_far_m)


def _with_pixels(view: CleanView, pixels: np.ndarray, values: dict[str, np.ndarray]
                 ) -> dict[str, np.ndarray]:
    """Copies of the view's per-pixel fields with `values` (a field each) at `pixels`."""
    fields = {name: getattr(view, name).copy() for name in values}
    for name, at_pixels in values.items():
        fields[name][pixels] = at_pixels
    return fields


def _cast_in_chunks(scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_hit, geometry ids, primitive normals) of the rays, cast CAST_CHUNK_RAYS at a
    time: Open3D holds the GIL for a whole call (~60 ms for a full frame), and the
    service's other threads run between chunks instead of waiting that long after
    every strike or new load."""
    t_hit = np.empty(len(rays), dtype=np.float32)
    geometry = np.empty(len(rays), dtype=np.uint32)
    normals = np.empty((len(rays), 3), dtype=np.float32)
    for start in range(0, len(rays), CAST_CHUNK_RAYS):
        chunk = slice(start, start + CAST_CHUNK_RAYS)
        hits = scene.cast_rays(o3d.core.Tensor(rays[chunk]))
        t_hit[chunk] = hits["t_hit"].numpy()
        geometry[chunk] = hits["geometry_ids"].numpy()
        normals[chunk] = hits["primitive_normals"].numpy()
    return t_hit, geometry, normals


def cast(
    scene: o3d.t.geometry.RaycastingScene,
    optics: Optics,
    sensor_to_world: np.ndarray,
    geometry_rock_ids: np.ndarray,
    geometry_reflectivity: np.ndarray,
    model: ToFModel,
    *,
    previous: CleanView | None = None,
    pixels: np.ndarray | None = None,
) -> CleanView:
    """Ray-cast the scene from a pose and derive everything that does not change per frame.

    With `previous` (this pose's view before a change) and `pixels` (flat indices of
    the only pixels whose rays can meet the change, see `pixels_seeing`), only those
    rays are cast and every other pixel keeps its value: a strike re-casts the
    pixels around one rock instead of the whole image."""
    everything = previous is None or pixels is None
    chosen = slice(None) if everything else pixels
    rotation = np.asarray(sensor_to_world, dtype=np.float32)[:3, :3]
    directions_world = optics.directions[chosen] @ rotation.T
    rays = np.empty((len(directions_world), 6), dtype=np.float32)
    rays[:, :3] = np.asarray(sensor_to_world, dtype=np.float32)[:3, 3]
    rays[:, 3:] = directions_world
    t_hit, geometry, normals = _cast_in_chunks(scene, rays)
    terms = _surface_terms(optics, model, t_hit, geometry, normals, directions_world,
                           geometry_rock_ids, geometry_reflectivity)
    if not everything:
        terms = _with_pixels(previous, pixels, terms)
    near, far, edges = _depth_edges(terms["range_m"].reshape(optics.height, optics.width), model)
    return CleanView(**terms, edge_pixels=edges, edge_near_m=near, edge_far_m=far)


def _surface_terms(
    optics: Optics,
    model: ToFModel,
    t_hit: np.ndarray,
    geometry: np.ndarray,
    normals: np.ndarray,
    directions_world: np.ndarray,
    geometry_rock_ids: np.ndarray,
    geometry_reflectivity: np.ndarray,
) -> dict[str, np.ndarray]:
    """The per-pixel fields of a `CleanView` from the hits of its rays."""
    hit = np.isfinite(t_hit) & (t_hit >= optics.min_range_m) & (t_hit <= optics.max_range_m)
    hit &= geometry < len(geometry_rock_ids)
    safe_geometry = np.where(hit, geometry, 0).astype(np.int64)
    range_m = np.where(hit, t_hit, np.nan).astype(np.float32)
    cos = np.abs(np.einsum("ij,ij->i", normals, directions_world)).astype(np.float32)
    cos = np.where(hit, np.clip(cos, 1e-3, 1.0), 1.0)
    reflectivity = np.where(hit, geometry_reflectivity[safe_geometry], 0.0)
    with np.errstate(invalid="ignore"):
        signal = np.where(hit, reflectivity * cos / np.square(range_m), 0.0)
    confidence = 65535.0 * signal / (signal + model.signal_half)
    intensity = np.clip(65535.0 * model.intensity_gain * signal, 0, 65535).astype(np.uint16)
    weak = 1.0 / (1.0 + (signal / model.signal_floor) ** 3)
    grazing = np.clip(
        (model.grazing_cos_start - cos) / (model.grazing_cos_start - model.grazing_cos_all),
        0.0,
        1.0,
    )
    drop = np.where(hit, 1.0 - (1.0 - weak) * (1.0 - grazing), 1.0)
    sigma = (model.noise_base_m + model.noise_quadratic_m_per_m2 * np.square(range_m)) / np.sqrt(
        np.maximum(cos, 0.1)
    )
    return {
        "range_m": range_m,
        "truth_ids": np.where(hit, geometry_rock_ids[safe_geometry], -1).astype(np.int32),
        "sigma_m": np.nan_to_num(sigma, nan=0.0).astype(np.float32),
        "confidence": confidence.astype(np.float32),
        "intensity": intensity,
        "drop_probability": drop.astype(np.float32),
    }


def pixels_seeing(optics: Optics, sensor_to_world: np.ndarray, boxes_m: np.ndarray
                  ) -> np.ndarray | None:
    """Flat indices of the pixels whose rays can pass through any of the world boxes
    (N x 2 x 3: [[x, y, z] min, [x, y, z] max]); None when a box reaches behind the
    camera (then any pixel can). A ray meets a box only inside the box's projected
    corners, so their bounding rectangle (one pixel wider) is a safe superset."""
    mask = np.zeros((optics.height, optics.width), dtype=bool)
    world_to_sensor = np.linalg.inv(np.asarray(sensor_to_world, dtype=float))
    corner_index = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T
    for box in np.asarray(boxes_m, dtype=float).reshape(-1, 2, 3):
        corners = box[corner_index, [0, 1, 2]]
        sensor = corners @ world_to_sensor[:3, :3].T + world_to_sensor[:3, 3]
        if np.any(sensor[:, 2] <= 1e-6):
            return None
        u = optics.fx * sensor[:, 0] / sensor[:, 2] + optics.width / 2
        v = optics.fy * sensor[:, 1] / sensor[:, 2] + optics.height / 2
        # pixel i's ray goes through u = i + 0.5
        u0, u1 = int(np.floor(u.min() - 0.5)) - 1, int(np.ceil(u.max() - 0.5)) + 1
        v0, v1 = int(np.floor(v.min() - 0.5)) - 1, int(np.ceil(v.max() - 0.5)) + 1
        mask[max(v0, 0):max(v1 + 1, 0), max(u0, 0):max(u1 + 1, 0)] = True
    return np.flatnonzero(mask)


def _depth_edges(image: np.ndarray, model: ToFModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels next to a range jump, with the near and far range they straddle."""
    near, far = _straddled_ranges(np.ascontiguousarray(image, dtype=np.float32),
                                  np.float32(model.edge_jump_m),
                                  np.float32(model.edge_jump_relative))
    edges = np.flatnonzero(np.isfinite(near.ravel()) & np.isfinite(far.ravel()))
    return near.ravel()[edges], far.ravel()[edges], edges


@_jit
def _straddled_ranges(image: np.ndarray, jump_m: np.float32, relative: np.float32
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the nearest and farthest range of the jumps to its four neighbours
    (a jump: the two ranges differ by more than `jump_m` + `relative` x the nearer;
    +inf / -inf where there is none). One pass, where numpy took eight over the image
    (3.7 ms a sensor, twice per strike)."""
    height, width = image.shape
    near = np.full((height, width), np.inf, dtype=np.float32)
    far = np.full((height, width), -np.inf, dtype=np.float32)
    for row in range(height):
        for col in range(width):
            a = image[row, col]
            for other_row, other_col in ((row + 1, col), (row, col + 1)):
                if other_row == height or other_col == width:
                    continue
                b = image[other_row, other_col]
                low, high = min(a, b), max(a, b)
                if not abs(a - b) > jump_m + relative * low:  # NaN on either side: none
                    continue
                near[row, col] = min(near[row, col], low)
                far[row, col] = max(far[row, col], high)
                near[other_row, other_col] = min(near[other_row, other_col], low)
                far[other_row, other_col] = max(far[other_row, other_col], high)
    return near, far


class NoisePool:
    """Pre-drawn Gaussian and uniform numbers, read at a random offset per frame.

    Drawing 300 000 fresh normals per frame costs more than the rest of a
    frame; a window into a pool twice that size is temporally independent per
    pixel (two frames use different offsets) at a fraction of the cost.
    """

    def __init__(self, seed: Sequence[int], name: str, size: int) -> None:
        self._key = [*seed, zlib.crc32(name.encode())]
        rng = np.random.default_rng(self._key)
        self.size = size
        self.normal = rng.standard_normal(2 * size, dtype=np.float32)
        self.uniform = rng.random(3 * size, dtype=np.float32)

    def frame_rng(self, seq: int) -> np.random.Generator:
        """The generator of frame `seq`: the same frame renders the same, in any order."""
        return np.random.default_rng([*self._key, seq])

    def normals(self, rng: np.random.Generator) -> np.ndarray:
        offset = int(rng.integers(0, self.size))
        return self.normal[offset : offset + self.size]

    def uniforms(self, rng: np.random.Generator) -> np.ndarray:
        offset = int(rng.integers(0, 2 * self.size))
        return self.uniform[offset : offset + self.size]
