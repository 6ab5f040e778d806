"""Breaking order: the highest rock first (Niu et al. 2019 order by depth from the camera).

The rock on top of a pile must go first: it covers the others and would fall
into the hole left by breaking one beneath it. Rocks whose tops are within
`order_tie_m` of the highest remaining one count as equally high, and the
easiest of them (lowest difficulty) goes first, so the boom clears the simple
work while a hard rock waits. The choice is greedy against the highest
remaining rock, so it has no arbitrary height bins.
"""

from __future__ import annotations

from collections.abc import Sequence


def breaking_order(
    tops_m: Sequence[float], difficulties: Sequence[float], tie_m: float
) -> list[int]:
    """Indices into `tops_m` in striking order."""
    if len(tops_m) != len(difficulties):
        raise ValueError("one difficulty per rock is needed")
    remaining = list(range(len(tops_m)))
    order: list[int] = []
    while remaining:
        highest = max(tops_m[index] for index in remaining)
        level = [index for index in remaining if tops_m[index] >= highest - tie_m]
        chosen = min(level, key=lambda index: (difficulties[index], -tops_m[index], index))
        order.append(chosen)
        remaining.remove(chosen)
    return order
