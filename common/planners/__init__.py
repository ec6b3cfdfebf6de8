"""The paper's classical baselines, MoveBase (no map) and Oracle (MoveBase with the map).

`grid` (occupancy grids and their clearances), `global_plan` (A* on the grid, path following),
`dwa` (the local planner), `move_base` (the two controllers built from them). This file only
names them, so that listing the choices does not import networkx.
"""

PLANNERS = ("oracle", "movebase")
