"""The simulated station: a grizzly, the rocks on it, and how they change over a shift.

One `SimWorld` is shared by every simulated sensor of a service (see
`shared_world`), so the cameras see the same rocks and the simulated boom
controller breaks them for everyone. It is deterministic for a seed: the
same seed and the same calls give the same loads, breaks and frames.

Thread safety: geometry is immutable (`_Geometry`); a change (a load, a
break) builds the next geometry outside the state lock and swaps it in, so
sensor threads rendering never wait for a pile to settle.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d

from drivers.sim.grate import grate_parts, support_samples
from drivers.sim.optics import (
    CleanView,
    NoisePool,
    Optics,
    ToFModel,
    ViewUpdate,
    cast,
    pixels_seeing,
)
from drivers.sim.pile import Pile
from drivers.sim.rocks import RockMesh, make_rock, split
from drivers.sim.shapes import choose_family, make_shape
from drivers.sim.stereo_camera import ImageModel, StereoCamera, StereoRig
from drivers.sim.tof import measure
from edge.config import Config, ConfigError
from edge.geometry import look_at_transform
from edge.model import Frame

#: a strike further than this from every rock misses
BREAK_REACH_M = 0.35
#: struck pieces shrink by this factor about their centroids: the crack between them
CRACK_FACTOR = 0.97
GRAVEL_SIZE_M = (0.05, 0.25)
SURFACE_SAMPLES = 300
#: a dumped boulder resting this high above the bars tries to roll off ...
ROLL_ABOVE_M = 0.25
#: ... to this many positions this far away, and keeps the lowest
ROLL_TRIES = 3
ROLL_DISTANCE_M = 0.35
#: steps a boulder above `[sim] slump_above_m` walks on downhill, at most
SLUMP_STEPS = 12
#: a rock that falls again by no more than this stays where it was (rounding, not falling)
UNMOVED_M = 1e-6


@dataclass(frozen=True)
class SimRock:
    id: int
    mesh: RockMesh
    samples: np.ndarray  # surface points, for contact and proximity
    gravel: bool
    reflectivity: float
    shape: str = "faceted"  # its family (drivers/sim/shapes.py); pieces keep it


@dataclass(frozen=True)
class TruthRock:
    """Ground truth of one rock in the world frame (whole rock, visible or not)."""

    id: int
    oversize: bool  # sieve rule: intermediate dimension > [site.grate] mesh_m
    gravel: bool
    centroid_m: np.ndarray
    extent_m: np.ndarray  # axis-aligned dx, dy, dz
    bounds_m: np.ndarray  # axis-aligned box: [[x, y, z] min, [x, y, z] max]
    dims_m: np.ndarray  # principal long, intermediate, short
    shape: str = "faceted"  # shape family (drivers/sim/shapes.py)
    reflectivity: float = 0.5  # its albedo's scale (940 nm and the stereo pictures)


@dataclass(frozen=True)
class _Geometry:
    version: int
    rocks: tuple[SimRock, ...]
    scene: o3d.t.geometry.RaycastingScene
    rock_ids: np.ndarray  # per Open3D geometry id: rock id or -1
    reflectivity: np.ndarray  # per Open3D geometry id


class SimWorld:
    """Rocks on a grizzly, rendered through simulated blaze-101 optics."""

    def __init__(self, config: Config, *, seed: int | Sequence[int] | None = None,
                 optics: Optics | None = None, model: ToFModel | None = None,
                 stereo_left_only: bool = False) -> None:
        """`stereo_left_only`: the stereo sensors cast and deliver their left pictures
        alone (`StereoCamera`'s `left_only`), for a user of those only."""
        self._config = config
        self._stereo_left_only = stereo_left_only
        self._grate = config.site.grate
        seed = config.sim.seed if seed is None else seed
        self._seed = [int(seed)] if isinstance(seed, int | np.integer) else [int(s) for s in seed]
        self._rng = np.random.default_rng(self._seed)
        self.optics = optics or Optics()
        self.model = model or ToFModel()
        self.start_s = time.monotonic()
        self._parts = grate_parts(self._grate, config.sim.site)
        self._part_samples = support_samples(self._grate)
        self._lock = threading.Lock()
        self._mutate = threading.Lock()
        #: sensor -> ((geometry version, pose bytes), its view, pose)
        self._views: dict[str, tuple[tuple[int, bytes], CleanView, np.ndarray]] = {}
        self._loading = False
        self._pools: dict[str, NoisePool] = {}
        self._stereo: dict[str, StereoCamera] = {}
        self._next_id = 0
        self._last_load_s: float | None = None
        self._cleared_since_s: float | None = None
        self._geometry = self._build(0, self._load(()))

    # --- queries ----------------------------------------------------------------------

    @property
    def version(self) -> int:
        """Increments whenever the geometry changes (a load dumped, a rock broken)."""
        with self._lock:
            return self._geometry.version

    @property
    def rocks(self) -> tuple[SimRock, ...]:
        """The rocks of the current geometry."""
        with self._lock:
            return self._geometry.rocks

    def is_oversize(self, rock: SimRock) -> bool:
        return (not rock.gravel) and float(rock.mesh.dims_m[1]) > self._grate.mesh_m

    def truth_rocks(self) -> list[TruthRock]:
        with self._lock:
            rocks = self._geometry.rocks
        return [
            TruthRock(
                id=rock.id,
                oversize=self.is_oversize(rock),
                gravel=rock.gravel,
                centroid_m=rock.mesh.centroid_m,
                extent_m=np.ptp(rock.mesh.vertices, axis=0),
                bounds_m=np.array([rock.mesh.vertices.min(axis=0), rock.mesh.vertices.max(axis=0)]),
                dims_m=rock.mesh.dims_m.copy(),
                shape=rock.shape,
                reflectivity=rock.reflectivity,
            )
            for rock in rocks
        ]

    def render(self, sensor_name: str, sensor_to_world: np.ndarray, *, seq: int,
               timestamp_s: float, dust: float | None = None) -> Frame:
        """One frame of `sensor_name` at a pose: ray cast once per geometry version and
        pose, then this frame's noise, dropout, flying pixels and dust."""
        sensor = self._config.sensors.get(sensor_name)
        if sensor is not None and sensor.driver == "sim" and sensor.camera == "stereo":
            return self._render_stereo(sensor_name, sensor_to_world, seq=seq,
                                       timestamp_s=timestamp_s, dust=dust)
        view = self.view(sensor_name, sensor_to_world)
        with self._lock:
            pool = self._pools.get(sensor_name)
        if pool is None:
            pool = NoisePool(self._seed, sensor_name, self.optics.width * self.optics.height)
            with self._lock:
                pool = self._pools.setdefault(sensor_name, pool)
        level = self._config.sim.dust if dust is None else float(dust)
        measured = measure(view, self.optics, self.model, pool, pool.frame_rng(seq),
                           float(np.clip(level, 0.0, 1.0)),
                           sensor.confidence_min if sensor else 0,
                           interference=self._shares_channel(sensor_name))
        return Frame(
            sensor=sensor_name,
            serial=sim_serial(self._config, sensor_name),
            seq=seq,
            timestamp_s=timestamp_s,
            xyz_m=measured.xyz_m,
            intensity=measured.intensity,
            confidence=measured.confidence,
            truth_ids=measured.truth_ids,
        )

    def _render_stereo(self, sensor_name: str, sensor_to_world: np.ndarray, *, seq: int,
                       timestamp_s: float, dust: float | None) -> Frame:
        """A simulated stereo sensor's pair (drivers/sim/stereo_camera.py)."""
        sensor = self._config.sensors[sensor_name]
        with self._lock:
            geometry = self._geometry
            camera = self._stereo.get(sensor_name)
        if camera is None:
            camera = StereoCamera(sensor_name, stereo_rig(self._config, sensor_name),
                                  ImageModel(), self._seed, left_only=self._stereo_left_only)
            with self._lock:
                camera = self._stereo.setdefault(sensor_name, camera)
        level = self._config.sim.dust if dust is None else float(dust)
        return camera.render(geometry.version, geometry.scene, geometry.rock_ids,
                             geometry.reflectivity, sensor_to_world,
                             serial=sim_serial(self._config, sensor_name), seq=seq,
                             timestamp_s=timestamp_s, dust=float(np.clip(level, 0.0, 1.0)),
                             exposure_s=sensor.exposure_time_s,
                             exposure_auto=sensor.auto_exposed)

    def view(self, sensor_name: str, sensor_to_world: np.ndarray) -> CleanView:
        """`sensor_name`'s noise-free view of the current geometry from a pose: cast once
        per geometry version and pose, and kept current by every change from then on."""
        transform = np.asarray(sensor_to_world, dtype=float)
        with self._lock:
            geometry = self._geometry
            cached = self._views.get(sensor_name)
        key = (geometry.version, transform.tobytes())
        if cached is not None and cached[0] == key:
            return cached[1]
        view = cast(geometry.scene, self.optics, transform, geometry.rock_ids,
                    geometry.reflectivity, self.model)
        with self._lock:
            if self._geometry is geometry:  # not overtaken by a change meanwhile
                self._views[sensor_name] = (key, view, transform)
        return view

    def views(self) -> tuple[int, dict[str, tuple[np.ndarray, CleanView]]]:
        """(geometry version, the kept views of it by sensor: (pose, view)), from which
        another world's `adopt` is given `ViewUpdate`s."""
        with self._lock:
            version = self._geometry.version
            return version, {name: (pose, view) for name, ((seen, _), view, pose)
                             in self._views.items() if seen == version}

    def frame(self, sensor_name: str, sensor_to_world: np.ndarray, *, seq: int,
              timestamp_s: float, dust: float | None = None) -> Frame:
        """What a simulated sensor asks for: station life advanced to `timestamp_s` (a
        due load dumped in the background), then that frame rendered."""
        self.advance(timestamp_s, wait=False)
        return self.render(sensor_name, sensor_to_world, seq=seq, timestamp_s=timestamp_s,
                           dust=dust)

    def close(self) -> None:
        """Nothing to release: this world lives in the caller's process (see SimStation)."""

    def _shares_channel(self, sensor_name: str) -> bool:
        """Whether another simulated camera is set to this one's `multi_camera_channel`
        (unset: the cameras are assumed synchronised, as with PTP free run)."""
        sensor = self._config.sensors.get(sensor_name)
        if sensor is None or sensor.multi_camera_channel is None:
            return False
        return any(
            other.driver == "sim" and other.multi_camera_channel == sensor.multi_camera_channel
            for name, other in self._config.sensors.items()
            if name != sensor_name
        )

    # --- changes ----------------------------------------------------------------------

    def break_rock_near(self, point_m: np.ndarray) -> bool:
        """A strike at a world point: the nearest oversize rock within 0.35 m of it (else
        the nearest rock in reach) breaks into pieces, or falls through when it is
        small enough to pass; the pile settles. False when nothing was in reach."""
        point = np.asarray(point_m, dtype=float).reshape(-1)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            return False
        with self._mutate:
            with self._lock:
                rocks = list(self._geometry.rocks)
                version = self._geometry.version
            if not rocks:
                return False
            distances = np.array([np.min(np.linalg.norm(r.samples - point, axis=1))
                                  for r in rocks])
            if distances.min() > BREAK_REACH_M:
                return False
            # the hammer pushes gravel and small pieces aside to reach a boulder in reach
            boulders = [i for i, rock in enumerate(rocks)
                        if self.is_oversize(rock) and distances[i] <= BREAK_REACH_M]
            nearest = (min(boulders, key=lambda i: distances[i]) if boulders
                       else int(np.argmin(distances)))
            struck = rocks.pop(nearest)
            pieces = self._break(struck, point) if self.is_oversize(struck) else []
            self._commit(version + 1, tuple(self._settle(rocks + pieces, removed=[struck])))
        return True

    def advance(self, now_s: float, *, wait: bool = True) -> bool:
        """Station life: dump a new load `clear_delay_s` after the last oversize rock is
        gone, or every `load_interval_s`. True when the geometry changed.

        With `wait=False` (sensor threads) a due load is dumped by a worker thread and
        the call returns at once: a sensor keeps delivering frames of the old scene
        while the new load settles.
        """
        with self._mutate:
            if not self._load_due(now_s):
                return False
            if wait:
                return self._dump_load()
            if not self._loading:
                self._loading = True
                threading.Thread(target=self._dump_load_in_background, name="sim-load",
                                 daemon=True).start()
            return False

    def adopt(self, version: int, rocks: tuple[SimRock, ...],
              updates: dict[str, tuple[np.ndarray, int, ViewUpdate]] | None = None) -> None:
        """Take rocks worked out by another world (the station's physics process) as
        this world's geometry `version`, with what the change did to that world's views
        (per sensor: pose, the version the update starts from, the update). A sensor's
        view of that pose and version is updated without a cast; any other is cast as
        a change of this world's own would be. Rocks that did not change must be this
        world's own `SimRock` objects."""
        with self._mutate:
            self._commit(version, rocks, updates or {})

    # --- internals --------------------------------------------------------------------

    def _load_due(self, now_s: float) -> bool:
        """Whether a load is due at `now_s` (bookkeeping of the clear time included)."""
        sim = self._config.sim
        with self._lock:
            rocks = self._geometry.rocks
        if self._last_load_s is None:
            self._last_load_s = now_s
        if any(self.is_oversize(rock) for rock in rocks):
            self._cleared_since_s = None
        elif self._cleared_since_s is None:
            self._cleared_since_s = now_s
        cleared = (self._cleared_since_s is not None
                   and now_s - self._cleared_since_s >= sim.clear_delay_s)
        if not cleared and now_s - self._last_load_s < sim.load_interval_s:
            return False
        self._last_load_s = now_s
        self._cleared_since_s = None
        return True

    def _dump_load(self) -> bool:
        with self._lock:
            geometry = self._geometry
        rocks = self._load(geometry.rocks)
        if rocks is geometry.rocks:
            return False
        self._commit(geometry.version + 1, rocks)
        return True

    def _dump_load_in_background(self) -> None:
        with self._mutate:
            try:
                self._dump_load()
            finally:
                self._loading = False

    def _commit(self, version: int, rocks: tuple[SimRock, ...],
                updates: dict[str, tuple[np.ndarray, int, ViewUpdate]] | None = None
                ) -> None:
        """Build the next geometry, ray-cast it for every sensor seen so far (but those
        given an update of their view, see `adopt`), swap both in.

        Only the pixels that can see a rock that left, came or moved are cast again
        (a strike: a few percent of the image); the others keep the last view's values."""
        geometry = self._build(version, rocks)
        updates = updates or {}
        with self._lock:
            old = self._geometry
            views = dict(self._views)
        before = {rock.id: rock for rock in old.rocks}
        after = {rock.id: rock for rock in rocks}
        changed = [rock for rock in old.rocks if after.get(rock.id) is not rock]
        changed += [rock for rock in rocks if before.get(rock.id) is not rock]
        boxes = np.array([_box(rock) for rock in changed]).reshape(-1, 2, 3)
        updated = {}
        for name, ((seen_version, pose_bytes), view, pose) in views.items():
            update_pose, base_version, update = updates.get(name, (None, None, None))
            if (update is not None and seen_version == base_version
                    and np.asarray(update_pose, dtype=float).tobytes() == pose_bytes):
                updated[name] = ((version, pose_bytes), update.applied_to(view), pose)
                continue
            current = seen_version == old.version
            updated[name] = ((version, pose.tobytes()), cast(
                geometry.scene, self.optics, pose, geometry.rock_ids, geometry.reflectivity,
                self.model, previous=view if current else None,
                pixels=pixels_seeing(self.optics, pose, boxes) if current else None), pose)
        with self._lock:
            self._geometry = geometry
            self._views.update(updated)

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def _load(self, present: tuple[SimRock, ...]) -> tuple[SimRock, ...]:
        """`present` plus a new load dumped over it: boulders in a pile, gravel on top.

        The impact of a load pushes the pieces that can pass through the grate and
        the older half of the gravel; at most `[sim] rocks` max oversize rocks stay.
        """
        sim, grate, rng = self._config.sim, self._grate, self._rng
        low, high = min(sim.rocks), max(sim.rocks)
        oversize_present = sum(self.is_oversize(rock) for rock in present)
        count = min(int(rng.integers(low, high + 1)), max(high - oversize_present, 0))
        if count == 0:
            return present
        gravel_present = [rock for rock in present if rock.gravel]
        stay = {rock.id for rock in gravel_present[len(gravel_present) // 2:]}
        pushed = [rock for rock in present if not self.is_oversize(rock) and rock.id not in stay]
        settled = self._settle([rock for rock in present
                                if self.is_oversize(rock) or rock.id in stay], removed=pushed)
        (x0, x1), (y0, y1) = grate.x_range, grate.y_range
        centre = np.array([rng.uniform(x0 + 0.3 * (x1 - x0), x1 - 0.3 * (x1 - x0)),
                           rng.uniform(y0 + 0.3 * (y1 - y0), y1 - 0.3 * (y1 - y0))])
        spread_lo, spread_hi = sim.pile_spread
        spread = (spread_lo if spread_lo == spread_hi else rng.uniform(spread_lo, spread_hi)
                  ) * min(x1 - x0, y1 - y0)
        size_lo, size_hi = sorted(sim.rock_size_m)
        new: list[SimRock] = []
        for _ in range(count):
            family = choose_family(rng, sim.rock_shapes)
            mesh = make_shape(family, rng, rng.uniform(size_lo, size_hi))
            new.append(self._new_rock(mesh, centre + rng.normal(0, spread, 2), gravel=False,
                                      shape=family))
        anchors = [rock.mesh.centroid_m[:2] for rock in new] or [centre]
        for _ in range(sim.gravel):
            mesh = make_rock(rng, rng.uniform(*GRAVEL_SIZE_M), max_tilt_deg=30.0)
            anchor = anchors[int(rng.integers(len(anchors)))]
            new.append(self._new_rock(mesh, anchor + rng.normal(0, 0.25, 2), gravel=True))
        return tuple(self._settle(settled, dropped=new))

    def _clipped_xy(self, mesh: RockMesh, xy_m: np.ndarray) -> np.ndarray:
        """`xy_m` moved so that a rock of `mesh`'s footprint centred there stays on the grate."""
        grate = self._grate
        half = 0.5 * np.ptp(mesh.vertices[:, :2], axis=0)
        lo = np.array([grate.x_range[0], grate.y_range[0]]) + half
        hi = np.array([grate.x_range[1], grate.y_range[1]]) - half
        return np.clip(xy_m, lo, np.maximum(lo, hi))

    def _new_rock(self, mesh: RockMesh, xy_m: np.ndarray, *, gravel: bool,
                  shape: str = "faceted") -> SimRock:
        """A rock above the grate at `xy_m` (kept inside the grate area), not yet dropped."""
        xy = self._clipped_xy(mesh, xy_m)
        z = self._grate.top_z + 4.0 - mesh.vertices[:, 2].min()
        placed = mesh.translated(np.array([xy[0], xy[1], z]) - np.r_[mesh.centroid_m[:2], 0.0])
        return SimRock(
            id=self._new_id(),
            mesh=placed,
            samples=placed.surface_samples(self._rng, SURFACE_SAMPLES),
            gravel=gravel,
            reflectivity=float(self._rng.uniform(*self._config.sim.rock_reflectivity)),
            shape=shape,
        )

    def _landing(self, pile: Pile, rock: SimRock, *, roll: bool
                 ) -> tuple[RockMesh, np.ndarray] | None:
        """Where `rock` comes to rest. A dumped boulder that lands high on the pile
        rolls: of ROLL_TRIES positions around the first, it takes the lowest, so
        piles slump instead of growing into towers."""
        landed = pile.land(rock.mesh, rock.samples)
        if not roll or rock.gravel or landed is None:
            return landed
        for _ in range(ROLL_TRIES):
            if landed is None or landed[0].vertices[:, 2].min() < self._grate.top_z + ROLL_ABOVE_M:
                break
            angle = self._rng.uniform(0, 2 * np.pi)
            start = rock.mesh.centroid_m[:2]
            xy = self._clipped_xy(rock.mesh, start + ROLL_DISTANCE_M * np.array(
                [np.cos(angle), np.sin(angle)]))
            offset = np.r_[xy - start, 0.0]
            rolled = pile.land(rock.mesh.translated(offset), rock.samples + offset)
            if rolled is not None and (rolled[0].vertices[:, 2].min()
                                       < landed[0].vertices[:, 2].min()):
                landed = rolled
        return self._slumped(pile, rock, landed)

    def _slumped(self, pile: Pile, rock: SimRock, landed: tuple[RockMesh, np.ndarray] | None
                 ) -> tuple[RockMesh, np.ndarray] | None:
        """With `[sim] slump_above_m` > 0, a dumped boulder still resting that high above
        the bars after its rolls walks on downhill: up to SLUMP_STEPS steps of
        ROLL_DISTANCE_M from its lowest landing so far, each kept when lower, so tight
        loads of many rocks slump into a heap instead of a tower."""
        limit = self._config.sim.slump_above_m
        if limit <= 0 or landed is None:
            return landed
        for _ in range(SLUMP_STEPS):
            if landed[0].vertices[:, 2].min() < self._grate.top_z + limit:
                break
            angle = self._rng.uniform(0, 2 * np.pi)
            start = landed[0].centroid_m[:2]
            xy = self._clipped_xy(landed[0], start + ROLL_DISTANCE_M * np.array(
                [np.cos(angle), np.sin(angle)]))
            offset = np.r_[xy - rock.mesh.centroid_m[:2], 0.0]
            rolled = pile.land(rock.mesh.translated(offset), rock.samples + offset)
            if rolled is not None and (rolled[0].vertices[:, 2].min()
                                       < landed[0].vertices[:, 2].min()):
                landed = rolled
        return landed

    def _settle(self, resting: list[SimRock], dropped: Sequence[SimRock] = (),
                removed: Sequence[SimRock] = ()) -> list[SimRock]:
        """Let the rocks fall (lowest first, then `dropped` in order) until they rest;
        rocks that end below the bars fell through and rocks off the grate were
        pushed off: both leave the scene.

        Only the resting rocks that something changed may have held up fall again:
        those over a `removed` rock, over those, and so on (footprints overlapping,
        the lower one starting below the other's top). The others keep their place
        and their `SimRock`, which is how `_commit` knows what to re-cast."""
        grate = self._grate
        pile = Pile([part.mesh for part in self._parts], self._part_samples)
        changed = [_box(rock) for rock in removed]  # grows with every rock that falls
        order = sorted(resting, key=lambda rock: float(rock.mesh.vertices[:, 2].min()))
        still = list(order)
        falling: list[SimRock] = []
        grown = True
        while grown:  # the rocks over a falling rock may fall too
            grown = False
            for rock in list(still):
                if _rests_on_any(rock, changed):
                    still.remove(rock)
                    falling.append(rock)
                    changed.append(_box(rock))
                    grown = True
        for rock in still:
            pile.add(rock.mesh, rock.samples)
        rested = {rock.id: rock for rock in still}
        falling.sort(key=lambda rock: float(rock.mesh.vertices[:, 2].min()))
        for rock, roll in [*((r, False) for r in falling), *((r, True) for r in dropped)]:
            landed = self._landing(pile, rock, roll=roll)
            if landed is None:
                continue
            mesh, samples = landed
            x, y = mesh.centroid_m[:2]
            if mesh.vertices[:, 2].max() < grate.top_z:
                continue
            if not (grate.x_range[0] <= x <= grate.x_range[1]
                    and grate.y_range[0] <= y <= grate.y_range[1]):
                continue
            pile.add(mesh, samples)
            unmoved = np.abs(mesh.vertices - rock.mesh.vertices).max() <= UNMOVED_M
            rested[rock.id] = rock if unmoved else replace(rock, mesh=mesh, samples=samples)
        return [rested[rock.id] for rock in [*order, *dropped] if rock.id in rested]

    def _break(self, rock: SimRock, point_m: np.ndarray) -> list[SimRock]:
        """Split a struck boulder by near-vertical fracture planes through (close to)
        the strike; long rocks break twice."""
        rng = self._rng
        centre = rock.mesh.centroid_m
        through = centre + 0.3 * np.r_[(point_m - centre)[:2], 0.0]
        meshes = [rock.mesh]
        for _ in range(1 if rock.mesh.dims_m[0] < 2 * self._grate.mesh_m else 2):
            angle = rng.uniform(0, np.pi)
            normal = np.array([np.cos(angle), np.sin(angle), rng.normal(0, 0.2)])
            biggest = max(range(len(meshes)), key=lambda i: meshes[i].dims_m[0])
            target = meshes.pop(biggest)
            cut_at = through if target is rock.mesh else target.centroid_m
            meshes.extend(split(target, cut_at, normal))
        return [
            SimRock(
                id=self._new_id(),
                mesh=mesh.scaled(CRACK_FACTOR),
                samples=mesh.scaled(CRACK_FACTOR).surface_samples(rng, SURFACE_SAMPLES),
                gravel=False,
                reflectivity=rock.reflectivity,
                shape=rock.shape,
            )
            for mesh in meshes
        ]

    def _build(self, version: int, rocks: tuple[SimRock, ...]) -> _Geometry:
        scene = o3d.t.geometry.RaycastingScene()
        for part in self._parts:
            scene.add_triangles(part.mesh.to_tensor_mesh())
        for rock in rocks:
            scene.add_triangles(rock.mesh.to_tensor_mesh())
        # Commit now, in the changing thread: the first query builds the BVH.
        scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 10, 0, 0, -1]], dtype=np.float32)))
        rock_ids = np.array([-1] * len(self._parts) + [rock.id for rock in rocks], dtype=np.int32)
        reflectivity = np.array([part.reflectivity for part in self._parts]
                                + [rock.reflectivity for rock in rocks], dtype=np.float32)
        return _Geometry(version, tuple(rocks), scene, rock_ids, reflectivity)


def _box(rock: SimRock) -> np.ndarray:
    """A rock's axis-aligned box: [[x, y, z] min, [x, y, z] max]."""
    return np.array([rock.mesh.vertices.min(axis=0), rock.mesh.vertices.max(axis=0)])


def _rests_on_any(rock: SimRock, boxes: Sequence[np.ndarray]) -> bool:
    """Whether any box could hold `rock` up: it overlaps the rock's footprint and
    starts below the rock's top (all boxes at once: a strike asks this thousands of
    times)."""
    if not boxes:
        return False
    lo, hi = _box(rock)
    stacked = np.asarray(boxes)
    return bool(np.any((stacked[:, 0, :2] <= hi[:2]).all(axis=1)
                       & (stacked[:, 1, :2] >= lo[:2]).all(axis=1)
                       & (stacked[:, 0, 2] < hi[2])))


def sim_serial(config: Config, sensor_name: str) -> str:
    """The configured serial of a simulated sensor, or SIM-<NAME>."""
    sensor = config.sensors.get(sensor_name)
    return (sensor.serial if sensor and sensor.serial else f"SIM-{sensor_name.upper()}")


def sim_pose(config: Config, sensor_name: str) -> np.ndarray:
    """The sensor -> world pose of a simulated sensor from its position_m and look_at_m
    (its true pose; calibration estimates it); ConfigError naming the key when unusable."""
    sensor = config.sensors[sensor_name]
    try:
        return look_at_transform(np.array(sensor.position_m), np.array(sensor.look_at_m),
                                 sensor.roll_deg)
    except ValueError as exc:
        raise ConfigError(f"config key sensors.{sensor_name}.look_at_m: {exc}") from None


def stereo_rig(config: Config, sensor_name: str) -> StereoRig:
    """The optics of a simulated stereo sensor (its configured baseline)."""
    return StereoRig(baseline_m=config.sensors[sensor_name].baseline_m)


def is_sim_tof(config: Config, sensor_name: str) -> bool:
    """Whether the sensor is a simulated blaze (not a simulated stereo pair)."""
    sensor = config.sensors[sensor_name]
    return sensor.driver == "sim" and sensor.camera == "tof"
