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


@numba.njit(cache=True, nogil=True)
def component_labels(parent: np.ndarray) -> np.ndarray:
    """Each node's component, numbered 0, 1, ... in the order of the components' lowest
    nodes, from a forest whose roots are their trees' lowest nodes."""
    labels = np.empty(parent.shape[0], dtype=np.int64)
    components = 0
    for node in range(parent.shape[0]):
        root = find_root(parent, node)
        if root == node:
            labels[node] = components
            components += 1
        else:
            labels[node] = labels[root]  # root < node: numbered already
    return labels
