"""Break planning: oversize rule, break point, difficulty, order, and target gating.

`make_plan(cloud, segmentation, config)` turns one segmentation into a plan;
`TargetGate(config.planning).update(plan, now_s, allowed=...)` releases only
targets confirmed over consecutive frame sets. The rules are in docs/planning.md.
"""

from edge.planning.gating import TargetGate
from edge.planning.planner import make_plan

__all__ = ["TargetGate", "make_plan"]
