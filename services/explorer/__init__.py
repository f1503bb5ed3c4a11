"""BPES explorer core: presence map (GP + bayes_opt EI), fig. S4 workflow, safety rule, outlines.

Pure library (numpy, scipy, scikit-learn, bayes_opt, contourpy/matplotlib); never imports zenoh.
The explorer service wraps it; benchmarks drive it in-process against a `RakeWorld`.
"""
from .outline import components, iou, mask_polygon, object_mask, outlines, rasterize
from .presence_map import ABSENCE, PRESENCE, GridSpec, MapConfig, PresenceMap
from .safety import SafetyPolicy, Shadow, Verdict
from .workflow import (
    Action, Done, Explorer, ExplorerConfig, Rake, RakeOutcome, RakeWorld, RasterPlanner, decode_grid,
    run_exploration,
)

__all__ = [
    "ABSENCE", "PRESENCE", "Action", "Done", "Explorer", "ExplorerConfig", "GridSpec", "MapConfig",
    "PresenceMap", "Rake", "RakeOutcome", "RakeWorld", "RasterPlanner", "SafetyPolicy", "Shadow",
    "Verdict", "components", "decode_grid", "iou", "mask_polygon", "object_mask", "outlines",
    "rasterize", "run_exploration",
]
