"""Domain-randomised simulator scenes for training and held-back evaluation.

Each scene is drawn from the seed pair (seed, index), so a data set is reproducible
scene by scene. What varies (within the tolerances a site has): the station (in `layout_share` of
the scenes one drawn from `[sim.layouts]`: grate kind, bars, opening, surround, camera
heights, baseline, yaw and roll), the load (rock count, size range, gravel), dust
(0 .. `dust_max`), each sensor's mounting pose (position +-`pose_jitter_m`, a yaw about
the grate centre of +-`yaw_jitter_deg`), the fusion pixel stride (1 or 2: file clouds
and the service's checkerboard). The cloud
is fused with the poses the scene was rendered from: calibration is assumed right
(`poses_for_fusion` can say otherwise for sensitivity tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.config import Config
from edge.model import FrameSet, FusedCloud
from edge.poses import sensor_transforms


@dataclass(frozen=True)
class SceneSpec:
    """How scenes vary; the defaults are the training distribution."""

    rocks_max: tuple[int, int] = (4, 16)
    rock_size_m: tuple[float, float] = (0.25, 1.0)
    gravel: tuple[int, int] = (0, 40)
    dust_max: float = 0.05
    pose_jitter_m: float = 0.15
    yaw_jitter_deg: float = 6.0
    strides: tuple[int, ...] = (1, 2)
    #: draw the low end of each scene's size range (False: `rock_size_m` as it is)
    vary_sizes: bool = True
    #: share of scenes on a station drawn from `[sim.layouts]` (grate kind, bars, opening,
    #: surround, camera heights, baseline, yaw, roll); all when `[sim.layouts] vary`
    layout_share: float = 0.5


#: held-back evaluation: the service's own distribution, no pose jitter
EVALUATION = SceneSpec(rocks_max=(12, 12), rock_size_m=(0.3, 1.0), gravel=(20, 20),
                       dust_max=0.0, pose_jitter_m=0.0, yaw_jitter_deg=0.0, strides=(2,),
                       vary_sizes=False, layout_share=0.0)


def configured_spec(config: Config) -> SceneSpec:
    """Scenes as `config` draws them: its load, stride and poses, nothing jittered."""
    sim = config.sim
    return SceneSpec(rocks_max=(sim.rocks[1], sim.rocks[1]), rock_size_m=sim.rock_size_m,
                     gravel=(sim.gravel, sim.gravel), dust_max=0.0, pose_jitter_m=0.0,
                     yaw_jitter_deg=0.0, strides=(config.fusion.pixel_stride,),
                     vary_sizes=False, layout_share=0.0)


@dataclass(frozen=True)
class Scene:
    """One rendered, fused scene with its truth."""

    cloud: FusedCloud
    boulder_ids: frozenset[int]  # truth ids of the non-gravel rocks
    truth_centroids_m: dict[int, np.ndarray]  # visible centroid of every rock in the cloud


def yaw_about(transform: np.ndarray, centre_m: np.ndarray, yaw_deg: float) -> np.ndarray:
    """`transform` turned by `yaw_deg` about the world z axis through `centre_m`."""
    angle = np.radians(yaw_deg)
    turn = np.eye(4)
    turn[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    shift, back = np.eye(4), np.eye(4)
    shift[:3, 3], back[:3, 3] = -np.asarray(centre_m), np.asarray(centre_m)
    return back @ turn @ shift @ np.asarray(transform, dtype=float)


def scene_config(config: Config, spec: SceneSpec, rng: np.random.Generator) -> Config:
    """`config` with this scene's load and stride drawn from `spec`."""
    high = int(rng.integers(spec.rocks_max[0], spec.rocks_max[1] + 1))
    low_size = spec.rock_size_m[0]
    if spec.vary_sizes:
        low_size = float(rng.uniform(low_size, (low_size + spec.rock_size_m[1]) / 2))
    sim = config.sim.model_copy(update={
        "rocks": (min(config.sim.rocks[0], high), high),
        "rock_size_m": (low_size, spec.rock_size_m[1]),
        "gravel": int(rng.integers(spec.gravel[0], spec.gravel[1] + 1)),
    })
    fusion = config.fusion.model_copy(update={"pixel_stride": int(rng.choice(spec.strides))})
    return config.model_copy(update={"sim": sim, "fusion": fusion})


def make_scene(config: Config, spec: SceneSpec, seed: int, index: int, *,
               dust: float | None = None, rotate_sensor: tuple[str, float] | None = None,
               misregister: bool = False) -> Scene:
    """Scene `index` of `seed`. `dust` overrides the drawn level; `rotate_sensor`
    (name, degrees) turns that sensor's true pose about the vertical through its aim
    point, which fusion knows unless `misregister` (then fusion uses the configured
    pose: a 5 deg error is the rotation test of Kern et al. 2024 as a calibration fault)."""
    from drivers.sim import SimWorld
    from drivers.sim.layout import scene_layout
    from edge.perception.fusion import fuse

    rng = np.random.default_rng([seed, index, 1])
    local = scene_config(config, spec, rng)
    if config.sim.layouts.vary or rng.random() < spec.layout_share:
        # the station `edge simulate` draws for scene `index` of `seed`
        local = scene_layout(local, seed, index)
    world = SimWorld(local, seed=[seed, index])
    level = float(rng.uniform(0.0, spec.dust_max)) if dust is None else dust
    configured = sensor_transforms(local)
    grate = local.site.grate
    centre = np.array([np.mean(grate.x_range), np.mean(grate.y_range), grate.top_z])
    true_poses = {}
    for name, pose in configured.items():
        jitter = rng.uniform(-1.0, 1.0, size=3) * spec.pose_jitter_m
        yaw = float(rng.uniform(-1.0, 1.0)) * spec.yaw_jitter_deg
        moved = pose.copy()
        moved[:3, 3] += jitter
        true_poses[name] = yaw_about(moved, centre, yaw)
    if rotate_sensor is not None:
        name, degrees = rotate_sensor
        true_poses[name] = yaw_about(true_poses[name], centre, degrees)
    frames = {name: world.render(name, pose, seq=index, timestamp_s=0.0, dust=level)
              for name, pose in true_poses.items()}
    fusion_poses = configured if misregister else true_poses
    cloud = fuse(FrameSet(index, frames), fusion_poses, local)
    truth = cloud.truth_ids if cloud.truth_ids is not None else np.full(len(cloud.points_m), -1)
    centroids = {int(i): cloud.points_m[truth == i].mean(axis=0)
                 for i in np.unique(truth[truth >= 0])}
    boulders = frozenset(rock.id for rock in world.truth_rocks() if not rock.gravel)
    world.close()
    return Scene(cloud, boulders, centroids)
