"""The cubic cells of a point set: the index the compiled neighbour searches share.

`cell_index` gives every point its cell, (x, y, z) counted in sides of `cell_m` from
the set's lowest corner (so all are >= 0), and the grid's extent in cells. A point's
neighbours within `cell_m` all lie in the 3 x 3 x 3 cells around its own, which is what
`mask_refine` (growing instances below the top layer) and `centroids` (statistical
outlier removal) search; each keeps the cells in the table its search needs.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def cell_index(points: np.ndarray, cell_m: float
               ) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """(N x 3 int64 cell of each of the N x 3 `points`, the 3 cell counts spanned);
    `points` has at least one row."""
    n = points.shape[0]
    low = points[0].copy()
    for i in range(n):
        for a in range(3):
            low[a] = min(low[a], points[i, a])
    cells = np.empty((n, 3), dtype=np.int64)
    dims = np.zeros(3, dtype=np.int64)
    for i in range(n):
        for a in range(3):
            cells[i, a] = int((points[i, a] - low[a]) / cell_m)
            dims[a] = max(dims[a], cells[i, a] + 1)
    return cells, dims
