"""The union-find root look-up the compiled kernels share (the segmenter's merge rounds,
the planner's flat patches): one forest as an array, `parent[node]` its parent."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def find_root(parent: np.ndarray, node: int) -> int:
    """The root of `node` in the forest `parent`, halving the path on the way."""
    while parent[node] != node:
        parent[node] = parent[parent[node]]
        node = parent[node]
    return node
