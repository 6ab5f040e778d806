"""The training sample cache: a sample is kept whole or not at all (its own temporary
name, fsynced, renamed), and read back instead of simulated again."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from edge.learning import sample_sets
from edge.learning.sample_sets import stored_sample


@dataclass(frozen=True)
class _Sample:
    image: np.ndarray
    labels: np.ndarray


def _make(calls: list[int]) -> _Sample:
    calls.append(1)
    return _Sample(np.arange(12, dtype=np.float32).reshape(3, 4), np.array([1, -1, 2]))


def test_a_write_that_fails_leaves_no_sample_and_no_temporary_file(tmp_path, monkeypatch):
    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sample_sets.np, "savez_compressed", full_disk)
    path = tmp_path / "cache" / "bev_1_0_key.npz"
    with pytest.raises(OSError, match="No space"):
        stored_sample(path, _Sample, lambda: _make([]))
    assert list(path.parent.iterdir()) == []


def test_a_kept_sample_is_read_back_instead_of_made_again(tmp_path):
    path = tmp_path / "cache" / "bev_1_0_key.npz"
    calls: list[int] = []
    made = stored_sample(path, _Sample, lambda: _make(calls))
    again = stored_sample(path, _Sample, lambda: _make(calls))
    assert len(calls) == 1 and [p.name for p in path.parent.iterdir()] == [path.name]
    np.testing.assert_array_equal(again.image, made.image)
    np.testing.assert_array_equal(again.labels, made.labels)
