"""The dust index from its four signs, and the hysteresis that turns it into a level."""

from __future__ import annotations

import numpy as np
import pytest

from edge.config import Config, HealthConfig
from edge.geometry import look_at_transform
from edge.health.dust import DustHysteresis, DustLevel, DustMonitor
from edge.model import Frame

HEIGHT, WIDTH = 480, 640
POSE = look_at_transform(np.array([0.0, 0.0, 3.0]), np.array([0.0, 0.0, 0.0]))


def _rays() -> np.ndarray:
    """Unit-z pinhole rays of a blaze-101 (67 x 51 degrees), sensor frame."""
    fx = (WIDTH / 2) / np.tan(np.radians(67 / 2))
    fy = (HEIGHT / 2) / np.tan(np.radians(51 / 2))
    u, v = np.meshgrid(np.arange(WIDTH) - WIDTH / 2 + 0.5, np.arange(HEIGHT) - HEIGHT / 2 + 0.5)
    return np.stack([u / fx, v / fy, np.ones_like(u)], axis=-1)


def _frame(rng: np.random.Generator, *, seq: int, missing: float = 0.0, air: float = 0.0,
           noise_m: float = 0.002, confidence: int = 20000) -> Frame:
    """A camera 3 m above the bar tops (world z = 0), with dust effects dialled in."""
    depth = 3.0 + rng.normal(0.0, noise_m, (HEIGHT, WIDTH))
    in_air = rng.random((HEIGHT, WIDTH)) < air
    depth[in_air] = rng.uniform(0.4, 1.2, int(in_air.sum()))
    xyz = (_rays() * depth[..., None]).astype(np.float32)
    xyz[rng.random((HEIGHT, WIDTH)) < missing] = np.nan
    conf = np.full((HEIGHT, WIDTH), confidence, dtype=np.uint16)
    return Frame(sensor="top", serial="T", seq=seq, timestamp_s=float(seq), xyz_m=xyz,
                 confidence=conf)


def _index_after(frames: int, **dust) -> float:
    rng = np.random.default_rng(3)
    monitor = DustMonitor(Config(), POSE)
    reading = None
    for seq in range(frames):
        reading = monitor.update(_frame(rng, seq=seq, **dust))
    assert reading is not None
    return reading.index


def test_clear_air_scores_near_zero() -> None:
    assert _index_after(10) < 0.05


def test_missing_returns_raise_the_index() -> None:
    assert _index_after(10, missing=0.6) > 0.5


def test_returns_in_the_air_raise_the_index() -> None:
    assert _index_after(10, air=0.15) > 0.5


def test_low_confidence_raises_the_index() -> None:
    assert _index_after(10, confidence=200) > 0.9


def test_temporal_noise_on_the_bar_tops_raises_the_index() -> None:
    rng = np.random.default_rng(5)
    monitor = DustMonitor(Config(), POSE)
    readings = [monitor.update(_frame(rng, seq=seq, noise_m=0.045)) for seq in range(20)]
    assert readings[-1] is not None
    assert readings[-1].bar_noise > 0.3
    assert readings[-1].missing == 0.0 and readings[-1].air == 0.0


def test_a_frame_without_a_range_image_is_not_scored() -> None:
    frame = Frame(sensor="stereo", serial="S", seq=0, timestamp_s=0.0, xyz_m=None)
    assert DustMonitor(Config(), POSE).update(frame) is None


def test_smoothing_keeps_one_dusty_frame_from_reaching_blind() -> None:
    rng = np.random.default_rng(1)
    monitor = DustMonitor(Config(), POSE)
    for seq in range(5):
        monitor.update(_frame(rng, seq=seq))
    reading = monitor.update(_frame(rng, seq=5, missing=0.95))
    assert reading is not None
    assert reading.raw > 0.9
    assert reading.index < Config().health.dust_blind


@pytest.mark.parametrize(
    ("indices", "levels"),
    [
        ([0.1, 0.3, 0.6], [DustLevel.CLEAR, DustLevel.DEGRADED, DustLevel.BLIND]),
        # inside the hysteresis band below dust_blind (0.5 - 0.05) BLIND holds
        ([0.6, 0.47, 0.46, 0.44], [DustLevel.BLIND] * 3 + [DustLevel.DEGRADED]),
        # and below dust_degraded (0.25 - 0.05) DEGRADED holds
        ([0.3, 0.22, 0.19], [DustLevel.DEGRADED, DustLevel.DEGRADED, DustLevel.CLEAR]),
        ([0.6, 0.1], [DustLevel.BLIND, DustLevel.CLEAR]),
    ],
)
def test_hysteresis_enters_at_the_threshold_and_leaves_below_the_band(
        indices: list[float], levels: list[DustLevel]) -> None:
    hysteresis = DustHysteresis(Config())
    assert [hysteresis.update(index) for index in indices] == levels


def test_degraded_threshold_must_be_below_blind() -> None:
    with pytest.raises(ValueError, match="dust_degraded must be below dust_blind"):
        HealthConfig(dust_degraded=0.6, dust_blind=0.5)
