"""Simulated stereo cameras: the simulated world seen by two 2D pinhole cameras.

A sensor with `driver = "sim"` and `camera = "stereo"` is a pair of grey 2D
cameras, the left one at `position_m` looking at `look_at_m` (axes as the
blaze: x right, y down, z along the optical axis), the right one `baseline_m`
further along the left camera's x axis, parallel to it. They image the same
`SimWorld` as the simulated ToF sensors:

- optics (`StereoRig`): 640 x 480 pixels, 60 degree horizontal field of view,
  the principal point at the image centre, and lens distortion (OpenCV's
  k1, k2, p1, p2, k3; a little different per camera). Each pixel's ray is cast
  through its distorted position, so an image is what a real lens delivers and
  rectification has real work to do;
- surfaces: a procedural albedo per surface (three octaves of 3D value noise
  in world coordinates, 2 to 12 cm cells, seeded per rock or grate part, so
  texture moves with the rock and both cameras see the same texture) under
  Lambertian shading from a floodlight above the station, whose shadows are
  cast (a shadow ray to the light from every point), plus ambient light less
  what the surroundings within `sky_reach_m` hide (`_sky_fraction`): the
  crevices between touching rocks and the ground under an overhang are dark,
  as on a real pile;
- exposure (set from the scene, `auto_exposure`, as a camera's auto exposure,
  unless `exposure_time_s` fixes it; 4 ms with `exposure_auto = false` alone)
  scales the image; the sensor's photon shot noise and read noise, counted in
  electrons (`ImageModel`), 8-bit quantisation and saturation follow;
- dust of level L (0..1): haze, the surface seen through a transmission
  exp(-0.5 L r) over the range r blended with a bright airlight (contrast
  loss growing with distance), and speckle, bright motes of dust close to the
  lens on 1.5 % x L of the pixels, different in each camera;
- truth: the left camera's per-pixel rock id and depth (metres along its
  optical axis), in `Frame.truth_ids` and `Frame.truth_depth_m`.

The rig is parallel (no rotation between the cameras), so the rectified left
camera's frame is the left camera's own: only the intrinsics change.

Ray casting (the view, its shadow rays and the sky's directions) costs about
1.5 s of processor time per camera, so it is done once per geometry
version and pose (`CleanImage`), after a change in the background while the
last scene's images are still delivered; a frame only draws noise, haze and
speckle.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import cv2
import numba
import numpy as np
import open3d as o3d

from calibration.model import StereoCalibration
from drivers.sim.optics import CAST_CHUNK_RAYS, NoisePool, _cast_in_chunks
from edge.model import Frame

_jit = numba.njit(cache=True, nogil=True)
SIDES = ("left", "right")


@dataclass(frozen=True)
class StereoRig:
    """The pair's optics: one pinhole model for both, distortion per camera."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 60.0
    baseline_m: float = 0.3
    left_distortion: tuple[float, ...] = (-0.08, 0.03, 0.0004, -0.0003, 0.0)
    right_distortion: tuple[float, ...] = (-0.075, 0.028, -0.0003, 0.0002, 0.0)
    min_range_m: float = 0.3
    max_range_m: float = 15.0

    @property
    def focal_px(self) -> float:
        return 0.5 * self.width / np.tan(np.radians(self.hfov_deg) / 2)

    @property
    def matrix(self) -> np.ndarray:
        """OpenCV camera matrix (pixel centres at integer coordinates)."""
        return np.array([[self.focal_px, 0.0, (self.width - 1) / 2],
                         [0.0, self.focal_px, (self.height - 1) / 2],
                         [0.0, 0.0, 1.0]])

    def distortion(self, side: str) -> np.ndarray:
        return np.array(self.left_distortion if side == "left" else self.right_distortion)

    @property
    def right_to_left(self) -> np.ndarray:
        """The right camera's pose in the left camera's frame: baseline_m along x."""
        transform = np.eye(4)
        transform[0, 3] = self.baseline_m
        return transform

    def calibration(self, sensor: str = "") -> StereoCalibration:
        """The rig's exact calibration, as `edge calibrate stereo` would estimate it."""
        return StereoCalibration(
            image_size=(self.width, self.height),
            left_matrix=self.matrix, left_distortion=self.distortion("left"),
            right_matrix=self.matrix, right_distortion=self.distortion("right"),
            right_to_left=self.right_to_left, rms_px=0.0, pairs=0, sensor=sensor)

    def directions(self, side: str) -> np.ndarray:
        """Unit ray of every pixel (through its distorted position) in its camera's
        frame, (H*W) x 3 float32, row by row."""
        return self._directions[side]

    @cached_property
    def _directions(self) -> dict[str, np.ndarray]:
        cols, rows = np.meshgrid(np.arange(self.width, dtype=np.float64),
                                 np.arange(self.height, dtype=np.float64))
        pixels = np.stack([cols.ravel(), rows.ravel()], axis=1).reshape(-1, 1, 2)
        out = {}
        for side in SIDES:
            normalized = cv2.undistortPoints(
                pixels, self.matrix, self.distortion(side), None, None, None,
                (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)).reshape(-1, 2)
            rays = np.column_stack([normalized, np.ones(len(normalized))])
            out[side] = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)
        return out


@dataclass(frozen=True)
class ImageModel:
    """Light, exposure, sensor noise and dust of the simulated 2D cameras."""

    exposure_s: float = 0.004
    full_scale_exposure_s: float = 0.0055  # radiance 1 saturates at this exposure
    light_m: tuple[float, float, float] = (2.0, -3.0, 9.0)  # floodlight, world frame
    ambient: float = 0.25  # of an open surface's light; less where the sky is hidden
    #: rays a surface point's share of the ambient light is counted with (about half of
    #: them in its hemisphere), and how far an occluder still hides that light: the
    #: neighbouring rocks' reach
    sky_rays: int = 24
    sky_reach_m: float = 1.0
    albedo_per_reflectivity: float = 1.3
    texture_contrast_rock: float = 0.55
    texture_contrast_other: float = 0.35
    texture_cells_m: tuple[float, ...] = (0.02, 0.045, 0.12)
    texture_weights: tuple[float, ...] = (0.45, 0.35, 0.2)
    #: the sensor in electrons (EMVA 1288's model): full scale (255 DN) holds
    #: `full_well_e` at unit gain; shot noise is Poisson in the electrons, read noise
    #: `read_noise_e` electrons; `gain` amplifies both into grey levels
    full_well_e: float = 10000.0
    read_noise_e: float = 10.0
    gain: float = 1.0
    haze_per_m: float = 0.5  # at dust level 1
    #: the haze's scattered floodlight, a radiance as the surfaces' (0.8 of full scale
    #: at the fixed 4 ms): it is light, so it scales with the exposure as they do
    airlight: float = 1.1
    speckle_fraction: float = 0.015  # at dust level 1

    @property
    def electrons_per_dn(self) -> float:
        return self.full_well_e / 255.0 / self.gain

    def noise_dn(self, signal_dn: np.ndarray) -> np.ndarray:
        """Temporal noise (standard deviation, grey levels) of a pixel at `signal_dn`:
        photon shot noise (variance = the electrons) and read noise, in grey levels."""
        per_dn = self.electrons_per_dn
        return np.sqrt(signal_dn / per_dn + (self.read_noise_e / per_dn) ** 2)


@dataclass(frozen=True)
class CleanImage:
    """One camera's noise-free view of one geometry version (flat pixel arrays)."""

    radiance: np.ndarray  # float32, 0..~1 (albedo x shading)
    range_m: np.ndarray  # float32 along the ray, NaN: nothing in range
    depth_m: np.ndarray  # float32 along the optical axis, NaN: nothing in range
    truth_ids: np.ndarray  # int32, -1 not a rock
    prepared: dict = field(default_factory=dict, compare=False, repr=False)


@_jit
def _lattice(ix: np.int64, iy: np.int64, iz: np.int64, seed: np.int64) -> float:
    h = (ix * np.int64(73856093)) ^ (iy * np.int64(19349663)) ^ (iz * np.int64(83492791))
    h = h ^ (seed * np.int64(2654435761))
    h = (h ^ (h >> np.int64(13))) * np.int64(1274126177)
    h = h ^ (h >> np.int64(16))
    return float(h & np.int64(0xFFFFFF)) / 16777216.0


@_jit
def _value_noise(points: np.ndarray, seeds: np.ndarray, cells_m: np.ndarray,
                 weights: np.ndarray) -> np.ndarray:
    """Octaves of trilinear value noise at world points, 0..1 (seeded per surface)."""
    out = np.zeros(len(points), dtype=np.float32)
    for at in range(len(points)):
        total = 0.0
        for octave in range(len(cells_m)):
            px = points[at, 0] / cells_m[octave]
            py = points[at, 1] / cells_m[octave]
            pz = points[at, 2] / cells_m[octave]
            fx, fy, fz = np.floor(px), np.floor(py), np.floor(pz)
            tx, ty, tz = px - fx, py - fy, pz - fz
            tx = tx * tx * (3 - 2 * tx)
            ty = ty * ty * (3 - 2 * ty)
            tz = tz * tz * (3 - 2 * tz)
            ix, iy, iz = np.int64(fx), np.int64(fy), np.int64(fz)
            seed = np.int64(seeds[at]) * np.int64(7) + np.int64(octave)
            value = 0.0
            for dx in range(2):
                wx = tx if dx else 1 - tx
                for dy in range(2):
                    wy = ty if dy else 1 - ty
                    for dz in range(2):
                        wz = tz if dz else 1 - tz
                        value += wx * wy * wz * _lattice(ix + dx, iy + dy, iz + dz, seed)
            total += weights[octave] * value
        out[at] = total
    return out


#: metres a shadow or sky ray starts off its surface (along the normal), so that it does
#: not hit the triangle it leaves
SURFACE_OFFSET_M = 1e-3


def _occluded(scene: Any, origins: np.ndarray, directions: np.ndarray, reach: float,
              cast: np.ndarray) -> np.ndarray:
    """Whether each ray of `cast` (a mask: the others are not occluded) meets the scene
    within `reach` times its direction's length (Open3D's any-hit test, cheaper than a
    cast; CAST_CHUNK_RAYS at a time, so the service's other threads run between)."""
    out = np.zeros(len(origins), dtype=bool)
    which = np.flatnonzero(cast)
    rays = np.empty((len(which), 6), dtype=np.float32)
    rays[:, :3] = origins[which]
    rays[:, 3:] = directions[which] if directions.ndim == 2 else directions
    for start in range(0, len(which), CAST_CHUNK_RAYS):
        chunk = slice(start, start + CAST_CHUNK_RAYS)
        out[which[chunk]] = scene.test_occlusions(o3d.core.Tensor(rays[chunk]),
                                                  tfar=reach).numpy()
    return out


def sky_directions(count: int) -> np.ndarray:
    """`count` directions spread evenly over the sphere (a Fibonacci lattice), count x 3."""
    index = np.arange(count) + 0.5
    z = 1.0 - 2.0 * index / count
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * index
    ring = np.sqrt(1.0 - z * z)
    return np.column_stack([ring * np.cos(azimuth), ring * np.sin(azimuth), z])


def _sky_fraction(scene: Any, origins: np.ndarray, normals: np.ndarray, hit: np.ndarray,
                  model: ImageModel) -> np.ndarray:
    """The share of each surface point's ambient irradiance that reaches it: over the
    `sky_directions` in its normal's hemisphere, weighted by their cosine to the normal,
    those whose ray meets no surface within `sky_reach_m` (1 where nothing is hit).

    Why: the ambient light comes from all around (sky, the station's lamps and walls),
    and a point in the crevice between two touching rocks or under an overhang sees
    little of it: a real pile's contacts are dark. The directions are the same for every
    point, so the shading is a function of the surface alone and both cameras see it
    alike, as they see the albedo."""
    total = np.zeros(len(origins), dtype=np.float64)
    open_ = np.zeros(len(origins), dtype=np.float64)
    for direction in sky_directions(model.sky_rays):
        cos = normals @ direction
        toward = hit & (cos > 0)
        weight = np.where(toward, cos, 0.0)
        total += weight
        blocked = _occluded(scene, origins, direction.astype(np.float32),
                            model.sky_reach_m, toward)
        open_ += np.where(blocked, 0.0, weight)
    return np.where(total > 0, open_ / np.maximum(total, 1e-12), 1.0)


def cast_image(scene: Any, rock_ids: np.ndarray, reflectivity: np.ndarray,
               camera_to_world: np.ndarray, directions: np.ndarray, rig: StereoRig,
               model: ImageModel) -> CleanImage:
    """Ray-cast one camera and shade every hit: albedo texture x Lambert + ambient."""
    pose = np.asarray(camera_to_world, dtype=np.float64)
    directions_world = (directions.astype(np.float64) @ pose[:3, :3].T).astype(np.float32)
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3] = pose[:3, 3]
    rays[:, 3:] = directions_world
    t_hit, geometry, normals = _cast_in_chunks(scene, rays)
    hit = (np.isfinite(t_hit) & (t_hit >= rig.min_range_m) & (t_hit <= rig.max_range_m)
           & (geometry < len(rock_ids)))
    safe = np.where(hit, geometry, 0).astype(np.int64)
    t = np.where(hit, t_hit, 0.0).astype(np.float64)
    points = pose[:3, 3] + directions_world.astype(np.float64) * t[:, None]
    ids = np.where(hit, rock_ids[safe], -1).astype(np.int32)
    # surface seeds: rocks by id, grate parts by (negative) geometry index
    seeds = np.where(ids >= 0, ids.astype(np.int64) + 1000, -safe - 1)
    texture = _value_noise(points, seeds, np.asarray(model.texture_cells_m, dtype=np.float64),
                           np.asarray(model.texture_weights, dtype=np.float64))
    contrast = np.where(ids >= 0, model.texture_contrast_rock, model.texture_contrast_other)
    albedo = (model.albedo_per_reflectivity * reflectivity[safe]
              * (1.0 - contrast + 2.0 * contrast * texture))
    facing = np.where((np.einsum("ij,ij->i", normals, directions_world) > 0)[:, None],
                      -normals, normals).astype(np.float64)
    to_light = np.asarray(model.light_m, dtype=np.float64) - points
    light_distance_m = np.linalg.norm(to_light, axis=1)
    to_light /= light_distance_m[:, None]
    lambert = np.clip(np.einsum("ij,ij->i", facing, to_light), 0.0, 1.0)
    origins = points + SURFACE_OFFSET_M * facing
    to_light_m = to_light * (light_distance_m - SURFACE_OFFSET_M)[:, None]
    lit = ~_occluded(scene, origins, to_light_m, 1.0, hit & (lambert > 0))
    sky = _sky_fraction(scene, origins, facing, hit, model)
    radiance = np.where(hit, albedo * (model.ambient * sky
                                       + (1 - model.ambient) * lambert * lit), 0.0)
    range_m = np.where(hit, t_hit, np.nan).astype(np.float32)
    return CleanImage(radiance=radiance.astype(np.float32), range_m=range_m,
                      depth_m=(range_m * directions[:, 2]).astype(np.float32), truth_ids=ids)


#: auto exposure: this percentile of the left picture's radiance ...
AUTO_PERCENTILE = 98.0
#: ... lands at this fraction of full scale, within these exposure times (seconds)
AUTO_TARGET = 0.9
AUTO_RANGE_S = (0.001, 0.02)


def hazed_radiance(image: CleanImage, model: ImageModel, dust: float) -> np.ndarray:
    """The radiance reaching the camera through dust of level `dust`: the surface's
    through the transmission exp(-haze_per_m dust r) over its range r, the airlight
    over the rest (the farthest range where nothing is in range)."""
    if dust <= 0:
        return image.radiance
    path = np.nan_to_num(image.range_m, nan=image.range_m[np.isfinite(image.range_m)]
                         .max(initial=10.0))
    transmission = np.exp(-model.haze_per_m * dust * path).astype(np.float32)
    return image.radiance * transmission + np.float32(model.airlight) * (1 - transmission)


def auto_exposure(radiance: np.ndarray, model: ImageModel) -> float:
    """The exposure a camera's auto exposure settles on for a picture of `radiance`
    (what reaches the camera, haze included: the camera meters its own picture): its
    brightest (100 - AUTO_PERCENTILE) % of pixels at AUTO_TARGET of full scale
    ("expose to the right": the most signal, so the least relative noise on dark
    rocks, that clips only those few pixels), within AUTO_RANGE_S. Why: at a fixed
    exposure a dark load lies at 15-25 grey levels, its texture barely above the
    noise, and the matching fails on it while the grate leaves headroom."""
    level = float(np.percentile(radiance, AUTO_PERCENTILE))
    if level <= 0:
        return AUTO_RANGE_S[1]
    exposure = AUTO_TARGET * model.full_scale_exposure_s / level
    return float(np.clip(exposure, *AUTO_RANGE_S))


def expose(image: CleanImage, model: ImageModel, exposure_s: float, dust: float,
           pool: NoisePool, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """One 8-bit picture of a clean image: exposure, haze, speckle, noise, quantisation."""
    key = (round(dust, 6), exposure_s)
    if key not in image.prepared:
        signal = hazed_radiance(image, model, dust) * np.float32(
            255.0 * exposure_s / model.full_scale_exposure_s)
        sigma = model.noise_dn(signal)
        image.prepared.clear()  # one (dust, exposure) at a time: the latest
        image.prepared[key] = (signal.astype(np.float32), sigma.astype(np.float32))
    signal, sigma = image.prepared[key]
    values = signal + sigma * pool.normals(rng)
    picture = np.clip(values + 0.5, 0, 255).astype(np.uint8).reshape(shape)
    count = int(rng.binomial(picture.size, model.speckle_fraction * dust)) if dust > 0 else 0
    if count:
        height, width = shape
        rows = rng.integers(0, height - 1, size=count)
        cols = rng.integers(0, width - 1, size=count)
        brightness = rng.uniform(180, 255, size=count).astype(np.uint8)
        for drow in (0, 1):  # motes of 2 x 2 pixels
            for dcol in (0, 1):
                picture[rows + drow, cols + dcol] = np.maximum(
                    picture[rows + drow, cols + dcol], brightness)
    return picture


class StereoCamera:
    """One simulated stereo sensor: its rig, cached clean images and noise pools.

    With `left_only` it casts and delivers the left camera alone (`Frame.images` has no
    "right"): for a user of the left picture only (the image detector's training), as
    the right camera's cast is half a pair's cost. The left picture is the same either
    way, pixel for pixel: its cast, exposure (a synced pair's is metered on the left
    picture), noise pool and truth are the left camera's own."""

    def __init__(self, name: str, rig: StereoRig, model: ImageModel, seed: list[int],
                 left_only: bool = False) -> None:
        self.name = name
        self.rig = rig
        self.model = model
        self.sides = SIDES[:1] if left_only else SIDES
        size = rig.width * rig.height
        self._pools = {side: NoisePool(seed, f"{name}.{side}", size) for side in self.sides}
        #: (geometry version, pose bytes) and its cameras' clean images of it
        self._current: tuple[tuple[int, bytes], dict[str, CleanImage]] | None = None
        self._casting: tuple[int, bytes] | None = None
        self._lock = threading.Lock()

    def _cast(self, scene: Any, rock_ids: np.ndarray, reflectivity: np.ndarray,
              pose: np.ndarray) -> dict[str, CleanImage]:
        left_to_world = np.asarray(pose, dtype=float)
        poses = {"left": left_to_world, "right": left_to_world @ self.rig.right_to_left}
        return {side: cast_image(scene, rock_ids, reflectivity, poses[side],
                                 self.rig.directions(side), self.rig, self.model)
                for side in self.sides}

    def _cast_in_background(self, key: tuple[int, bytes], scene: Any, rock_ids: np.ndarray,
                            reflectivity: np.ndarray, pose: np.ndarray) -> None:
        try:
            images = self._cast(scene, rock_ids, reflectivity, pose)
        finally:
            with self._lock:
                self._casting = None
        with self._lock:
            self._current = (key, images)

    def clean(self, version: int, scene: Any, rock_ids: np.ndarray, reflectivity: np.ndarray,
              pose: np.ndarray) -> dict[str, CleanImage]:
        """The cameras' clean images of geometry `version` from the left camera's `pose`.

        The first are cast at once. After a change the last ones are delivered while the
        new ones are cast in a background thread (two casts: 0.1-2 s on a loaded
        machine, during which the sensor would otherwise deliver nothing and be
        counted down), and both cameras switch together: as a camera keeps imaging
        while a load settles, a pair never mixes two scenes."""
        key = (version, np.asarray(pose, dtype=float).tobytes())
        with self._lock:
            current = self._current
            start = current is not None and current[0] != key and self._casting is None
            if start:
                self._casting = key
        if current is None:
            images = self._cast(scene, rock_ids, reflectivity, pose)
            with self._lock:
                self._current = (key, images)
            return images
        if start:
            threading.Thread(target=self._cast_in_background, name=f"sim-stereo-{self.name}",
                             args=(key, scene, rock_ids, reflectivity, pose),
                             daemon=True).start()
        return current[1]

    def render(self, version: int, scene: Any, rock_ids: np.ndarray, reflectivity: np.ndarray,
               pose: np.ndarray, *, serial: str, seq: int, timestamp_s: float, dust: float,
               exposure_s: float | None, exposure_auto: bool = False) -> Frame:
        shape = (self.rig.height, self.rig.width)
        images, clean = {}, self.clean(version, scene, rock_ids, reflectivity, pose)
        exposure = self.model.exposure_s if exposure_s is None else exposure_s
        if exposure_auto:  # both cameras at the left one's setting, as a synced pair
            exposure = auto_exposure(hazed_radiance(clean["left"], self.model, dust),
                                     self.model)
        for side in self.sides:
            images[side] = expose(clean[side], self.model, exposure, dust, self._pools[side],
                                  self._pools[side].frame_rng(seq), shape)
        return Frame(sensor=self.name, serial=serial, seq=seq, timestamp_s=timestamp_s,
                     xyz_m=None, images=images,
                     truth_ids=clean["left"].truth_ids.reshape(shape),
                     truth_depth_m=clean["left"].depth_m.reshape(shape))
