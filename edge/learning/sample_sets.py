"""Training samples simulated in worker processes and kept on disk between runs.

Both training tasks (`bev_data`, `image_data`) simulate hundreds of scenes, each a
pure function of its seed pair, so any process may make them in any order and a later
run may reuse them. A sample is a dataclass of numpy arrays; `stored_sample` keeps one
in a cache file (`.npz`, one array per field) under a name its task makes of
everything the sample depends on, written whole under a name of the writing process's
own (fsynced, then renamed), so concurrent runs sharing a cache never read a torn file
nor clobber each other's. The names include `source_digest` of the code that makes the
samples (the simulator package and the task's own modules), so a cache is never read by
a simulator that renders differently from the one that filled it. `simulated_samples`
makes one sample per index, in index order. Needs no PyTorch.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

Sample = TypeVar("Sample")


#: the simulator: every rendered scene, picture and cloud depends on it
SIMULATOR_PACKAGE = "drivers.sim"


@functools.cache
def source_digest(*module_names: str) -> str:
    """SHA-256 (first 16 hex digits) of the source files of the named modules, a package
    standing for every `.py` file under it, in a fixed order; found without importing
    them. A name that is not an importable module is a programming error (ValueError):
    a key that silently left out the code it names would serve stale samples."""
    digest = hashlib.sha256()
    for name in module_names:
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ValueError(f"source_digest: no module named {name!r}")
        if spec.submodule_search_locations:
            files = sorted(path for location in spec.submodule_search_locations
                           for path in Path(location).rglob("*.py"))
        else:
            files = [Path(spec.origin)]
        for path in files:
            digest.update(f"{name}:{path.name}:".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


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
