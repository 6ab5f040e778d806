"""Training samples kept in a cache directory: made once, read back equal, no partial
file left, a failed make or a failed write (full disk: its own temporary name, fsynced,
renamed) leaves nothing; tiny samples, no simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.learning import sample_sets
from edge.learning.bev_data import BevSample
from edge.learning.sample_sets import simulated_samples, stored_sample


def _sample(index: int) -> BevSample:
    rng = np.random.default_rng(index)
    return BevSample(rng.random((3, 8, 8)).astype(np.float32),
                     rng.integers(-1, 3, (8, 8)).astype(np.int32))


def _never() -> BevSample:
    raise AssertionError("made again although it was kept")


def test_a_kept_sample_is_read_back_equal_without_making_it_again(tmp_path: Path) -> None:
    path = tmp_path / "cache" / "bev_0_1_key.npz"
    made = stored_sample(path, BevSample, lambda: _sample(1))
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no partial file
    read = stored_sample(path, BevSample, _never)
    assert np.array_equal(read.image, made.image) and read.image.dtype == np.float32
    assert np.array_equal(read.instances, made.instances)


def test_a_sample_that_cannot_be_made_leaves_no_file(tmp_path: Path) -> None:
    with pytest.raises(AssertionError):
        stored_sample(tmp_path / "bev_0_2_key.npz", BevSample, _never)
    assert list(tmp_path.iterdir()) == []


def test_a_write_that_fails_leaves_no_sample_and_no_temporary_file(tmp_path: Path,
                                                                   monkeypatch) -> None:
    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sample_sets.np, "savez_compressed", full_disk)
    path = tmp_path / "cache" / "bev_1_0_key.npz"
    with pytest.raises(OSError, match="No space"):
        stored_sample(path, BevSample, lambda: _sample(1))
    assert list(path.parent.iterdir()) == []


def test_samples_come_in_index_order() -> None:
    samples = simulated_samples(_sample, range(3, 6), progress=False, workers=1, chunksize=2)
    assert [s.image[0, 0, 0] for s in samples] == [_sample(i).image[0, 0, 0] for i in (3, 4, 5)]
