"""Training samples simulated in worker processes and kept on disk between runs.

Both training tasks (`bev_data`, `image_data`) simulate hundreds of scenes, each a
pure function of its seed pair, so any process may make them in any order and a later
run may reuse them. A sample is a dataclass of numpy arrays; `stored_sample` keeps one
in a cache file (`.npz`, one array per field) under a name its task makes of
everything the sample depends on, written whole under a name of the writing process's
own (fsynced, then renamed), so concurrent runs sharing a cache never read a torn file
nor clobber each other's. The simulator's own version is not in the names: clear a
cache after changing it. `simulated_samples` makes one sample per index, in index
order. Needs no PyTorch.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

Sample = TypeVar("Sample")


def stored_sample(path: Path, kind: type[Sample], make: Callable[[], Sample]) -> Sample:
    """The `kind` sample kept at `path`, or `make()`'s, kept there first."""
    names = [field.name for field in dataclasses.fields(kind)]  # type: ignore[arg-type]
    if path.is_file():
        with np.load(path) as stored:
            return kind(*(stored[name] for name in names))
    sample = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.stem}.{os.getpid()}.partial.npz")
    try:
        with partial.open("wb") as handle:
            np.savez_compressed(handle, **{name: getattr(sample, name) for name in names})
            handle.flush()
            os.fsync(handle.fileno())
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)
    return sample


def simulated_samples(make: Callable[[int], Sample], indices: Iterable[int], *,
                      progress: bool, workers: int, chunksize: int) -> list[Sample]:
    """`make(index)` for every index, in index order, with a progress bar; `workers` > 1
    makes them in that many spawned processes (`make` must pickle: a module-level
    function or a partial of one), `chunksize` indices to a task."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm import tqdm

    indices = list(indices)
    bar: dict[str, Any] = {"total": len(indices), "desc": "scenes", "unit": "scene",
                           "disable": not progress, "mininterval": 5.0}
    if workers <= 1:
        return [make(index) for index in tqdm(indices, **bar)]
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        return list(tqdm(pool.map(make, indices, chunksize=chunksize), **bar))
