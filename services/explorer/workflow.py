"""The explorer's workflow, one module per idea: actions.py (action types, the world protocol,
run_exploration), config.py (ExplorerConfig), planner.py (the evidence bookkeeping shared by the
planners), bpes.py (the BPES policy, paper fig. S4 / text S8), raster.py (the raster baseline).
This module keeps every name importable from its old home."""
from __future__ import annotations

from .actions import Action, Done, Rake, RakeOutcome, RakeWorld, XY, run_exploration  # noqa: F401
from .config import ExplorerConfig, PRESENCE_OFFSET_M, free_frame  # noqa: F401
from .planner import MIN_PATH_EI, N_EDGE_DIRECTIONS, OUTLINE_RUN_STEP_M, RESTART_SCAN, _Planner, _dist, _xy, decode_grid  # noqa: F401
from .bpes import Explorer  # noqa: F401
from .raster import RasterPlanner  # noqa: F401
