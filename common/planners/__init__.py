"""The paper's classical baselines, MoveBase (no map) and Oracle (MoveBase with the map).

`grid` (occupancy grids and their clearances), `global_plan` (A* on the grid, path following),
`dwa` (the local planner), `move_base` (the two controllers built from them).
"""

from sguide.common.planners.move_base import PLANNERS, MoveBase, PlannerSettings

__all__ = ["PLANNERS", "MoveBase", "PlannerSettings"]
