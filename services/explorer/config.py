"""The explorer's configuration: one line of why per field; the measurements behind the defaults
are in docs/explorer.md."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .presence_map import MapConfig
from .actions import XY


# Expected sensing range per material, m: rod centre to object surface at a GRAINS alarm (the
# explorer's MV 0.2, CR 2 cm, AV 1 cm, 4 cm deep; how it was measured: docs/explorer.md).
# ExplorerConfig.presence_offset_m.
PRESENCE_OFFSET_M = {"sand": 0.053, "cat_litter": 0.049, "cassia_seed": 0.024, "soybean": 0.028}


@dataclass(frozen=True)
class ExplorerConfig:
    bounds: tuple[tuple[float, float], tuple[float, float]]
    x_init: XY
    max_slides: int = 20
    # Done as soon as the map holds this many outlines (a "find it" mission: the rest of the slide
    # budget is saved); 0 = rake the whole budget, mapping as much as it can.
    until_outlines: int = 0
    kind: Literal["spiral", "linear"] = "spiral"
    cr: float = 0.02                 # spiral radius used for the swept-band check
    step_m: float = 0.02             # x_e step towards the goal after a failed penetration
    xp_range_m: float = 0.04         # x_e this close to x_p: abandon the swap
    min_first_goal_m: float = 0.10
    restart: Literal["nearest", "init"] = "nearest"
    n_goal_candidates: int = 96
    keep_fraction: float = 0.5       # BO goal kept if the safety clip leaves this much of it
    restart_pool: int = 8            # restart points with an admissible rake scored (nearest first)
    max_actions_per_slide: int = 4
    # The stop advanced along the heading by this much (m) is where a 7 goes, so presence marks the
    # object, not the stop before it (PRESENCE_OFFSET_M). 0 = at the stop (the paper).
    presence_offset_m: float = 0.0
    # A confirmed alarm's 7 moves on by this much (m) for the outline only, so its blob starts at the
    # sensed surface; None = half_level_radius(map, OUTLINE_FRACTION). Measured IoUs: docs/explorer.md.
    outline_extent_m: float | None = None
    # Wake alarms (m): an alarm whose rod was within wake_radius_m of raked ground during the last
    # wake_lookback_m of advance may be a wake exit (loosened ground drags less); it enters the map
    # but never confirms another wake alarm. 0 turns it off. docs/explorer.md, "Outline evidence".
    wake_lookback_m: float = 0.03
    wake_radius_m: float = 0.01
    # Alarm confidence (planner.alarm_confidence, outline_support; docs/explorer.md, "Alarm
    # confidence"): a wake alarm's confidence; the detector's margin (score / threshold) at which an
    # alarm is fully trusted, confidence falling to margin_floor at the threshold (1 = the margin is
    # not used: at the stop it measured 1.01-1.31 on alarms 0-3 mm from the brick, so it says more
    # about the stop rule than the object); the combined confidence, 1 - prod(1 - c), of agreeing
    # alarms that the outline needs. The outline weighs each confirmed 7 by it; the map's EI and
    # safety keep every 7 at full value (it may be an object).
    wake_confidence: float = 0.5
    full_margin: float = 1.5
    margin_floor: float = 1.0
    confirm_support: float = 0.7
    explore_unconfirmed: bool = False   # rakes may explore into unconfirmed alarms (_Planner._refresh)
    confirm_radius_m: float = 0.08      # another alarm this close (m, one object's size) confirms ...
    confirm_angle_deg: float = 20.0     # ... if it approached at least this far from this one's heading
    container: tuple[tuple[float, float], tuple[float, float]] | None = None   # inner walls, m; None = unknown
    # alarms with the rod this close to a wall may be the wall's (the wedge's reach, ~2.3 depths, + the
    # rod radius): confidence falls from 1 at wall_influence_m to wake_confidence at half of it and below
    wall_influence_m: float = 0.10
    # Free margin (safety.py): with `container` known, the ground between the search area and the
    # walls moved in by wall_clearance_m (rod centre, m) is assumed object-free. docs/explorer.md.
    free_margin: bool = True
    wall_clearance_m: float = 0.01
    margin_spacing_m: float = 0.02   # restart candidates along the free margin, this far apart
    # Longest rake, start to goal (m; 0 = no limit): the threshold grows with the scored length, so a
    # long rake senses later. docs/explorer.md, "Longest rake".
    max_rake_m: float = 0.20
    seed: int = 0
    map: MapConfig = MapConfig()


def free_frame(config: ExplorerConfig) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The container moved in by the wall clearance, if the free margin is in use."""
    if not config.free_margin or config.container is None:
        return None
    (x0, x1), (y0, y1) = config.container
    c = config.wall_clearance_m
    return ((x0 + c, x1 - c), (y0 + c, y1 - c))
