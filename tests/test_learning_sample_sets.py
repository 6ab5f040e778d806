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


def test_the_source_digest_changes_with_any_file_of_the_package(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    package = tmp_path / "fake_renderer"
    (package / "parts").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "parts" / "shading.py").write_text("AMBIENT = 1.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    sample_sets.source_digest.cache_clear()
    before = sample_sets.source_digest("fake_renderer")
    (package / "parts" / "shading.py").write_text("AMBIENT = 0.5\n")
    sample_sets.source_digest.cache_clear()
    assert sample_sets.source_digest("fake_renderer") != before
    sample_sets.source_digest.cache_clear()


def test_the_source_digest_refuses_a_module_that_does_not_exist() -> None:
    with pytest.raises(ValueError, match="no_such_renderer"):
        sample_sets.source_digest("no_such_renderer")


def test_an_image_cache_filled_by_another_simulator_is_not_read(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A renderer change (shadows, say) must not serve the pictures made before it: the
    cache's names hold the simulator's source digest."""
    from edge.config import load_config
    from edge.learning import image_data

    made: list[str] = []
    renderer = {"source": "unshaded"}

    def render(config: object, spec: object, seed: int, index: int) -> image_data.ImageSample:
        made.append(renderer["source"])
        return image_data.ImageSample(np.zeros((4, 4), np.uint8),
                                      np.full((4, 4), -1, np.int32), np.zeros(0, np.int32))

    monkeypatch.setattr(image_data, "simulated_sample", render)
    monkeypatch.setattr(sample_sets, "source_digest", lambda *names: renderer["source"])
    config, spec = load_config(), image_data.ImageSpec()
    image_data.cached_sample(tmp_path, config, spec, 0, 1)
    image_data.cached_sample(tmp_path, config, spec, 0, 1)
    assert made == ["unshaded"]  # the same simulator reads its own cache
    renderer["source"] = "shaded"
    image_data.cached_sample(tmp_path, config, spec, 0, 1)
    assert made == ["unshaded", "shaded"]
