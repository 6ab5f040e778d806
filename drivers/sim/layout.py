"""Random sites and sensor layouts drawn from the ranges of [sim.layouts].

Real stations differ in their grate (grizzly or grid, bar width, opening),
in what surrounds it (a flush floor, an open floor or bin below, a deck
beside at another height) and in where the cameras hang (height, baseline,
which side, how each is turned, a stereo pair's own baseline). `sample_layout`
draws one such station: a copy of the config with [site.grate], [sim.site] and
every sim sensor's `position_m`, `look_at_m`, `roll_deg` (and a stereo pair's
`baseline_m`) replaced. `edge simulate` draws one per scene when
`[sim.layouts] vary = true`; benchmarks draw them to measure calibration and
perception on stations they were not tuned on.
"""

from __future__ import annotations

import numpy as np

from edge.config import Config

DECK_SIDES = ("+x", "-x", "+y", "-y")

#: third seed word of the generator that draws a scene's station (its rocks use the pair)
LAYOUT_STREAM = 1


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def sample_layout(config: Config, rng: np.random.Generator) -> Config:
    """`config` with a site and sim-sensor layout drawn from `[sim.layouts]`.

    The sim sensors lie on one line (the baseline, `baseline_m` from the first
    to the last) at `yaw_deg` about world z, its middle `centre_offset_m` from
    the grate centre in a random direction; each hangs `sensor_height_m` above
    the bar tops, looks at a point within `aim_scatter_m` of the grate centre
    and is turned by `roll_deg` about its optical axis; a stereo pair's own
    baseline (left to right camera) is drawn from `stereo_baseline_m` where that is
    set (else the pair keeps its configured one, as the image detector's training
    scenes, which draw their own). The grate area ([site.grate] x_range, y_range) is
    kept.
    """
    ranges = config.sim.layouts
    grate = config.site.grate
    kind = ranges.kinds[int(rng.integers(len(ranges.kinds)))]
    surround = ranges.surrounds[int(rng.integers(len(ranges.surrounds)))]
    grate = grate.model_copy(update={
        "kind": kind,
        "bar_width_m": _uniform(rng, ranges.bar_width_m),
        "mesh_m": _uniform(rng, ranges.mesh_m),
        "floor_z": grate.top_z - _uniform(rng, ranges.floor_drop_m),
    })
    site = config.sim.site.model_copy(update={
        "surround": surround,
        "deck_offset_m": float(rng.choice([-1.0, 1.0])) * _uniform(rng, ranges.deck_offset_m),
        "deck_side": DECK_SIDES[int(rng.integers(len(DECK_SIDES)))],
    })
    centre = np.array([np.mean(grate.x_range), np.mean(grate.y_range)])
    away = rng.uniform(0.0, 2 * np.pi)
    middle = centre + _uniform(rng, ranges.centre_offset_m) * np.array([np.cos(away),
                                                                        np.sin(away)])
    yaw = np.radians(_uniform(rng, ranges.yaw_deg))
    along = np.array([np.cos(yaw), np.sin(yaw)])
    baseline = _uniform(rng, ranges.baseline_m)
    names = [name for name, sensor in config.sensors.items() if sensor.driver == "sim"]
    sensors = dict(config.sensors)
    for index, name in enumerate(names):
        share = index / (len(names) - 1) - 0.5 if len(names) > 1 else 0.0
        xy = middle + share * baseline * along
        height = grate.top_z + _uniform(rng, ranges.sensor_height_m)
        aim = centre + rng.uniform(-ranges.aim_scatter_m, ranges.aim_scatter_m, 2)
        sensors[name] = sensors[name].model_copy(update={
            "position_m": (float(xy[0]), float(xy[1]), float(height)),
            "look_at_m": (float(aim[0]), float(aim[1]), float(grate.top_z)),
            "roll_deg": _uniform(rng, ranges.roll_deg),
        })
    for name in names:  # drawn last: a station without stereo pairs draws as before
        if sensors[name].camera == "stereo" and ranges.stereo_baseline_m is not None:
            sensors[name] = sensors[name].model_copy(update={
                "baseline_m": _uniform(rng, ranges.stereo_baseline_m)})
    sim = config.sim.model_copy(update={"site": site})
    return config.model_copy(update={
        "site": config.site.model_copy(update={"grate": grate}),
        "sim": sim,
        "sensors": sensors,
    })


def scene_layout(config: Config, seed: int, index: int) -> Config:
    """The station of scene `index` of `seed`: drawn from the seed triple (seed, index,
    LAYOUT_STREAM), so `edge simulate` and the training scenes put a scene on the same
    station and the scene's rocks, drawn from (seed, index), do not move with it."""
    return sample_layout(config, np.random.default_rng([seed, index, LAYOUT_STREAM]))
