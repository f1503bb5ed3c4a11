"""Ground truth for the tools: how far every alarm was from a real object, and whether the outline is one.

Tools only (the demo harness, `grains explore`, the benches): they know the scene, which no onboard
process may read. Pure (numpy, the scene geometry, the explorer's mask helpers); no bus.

- `alarm_truth`: per alarm point (the rod axis where the detector fired), the gap from the rod's
  surface to the nearest object footprint (the sim's TruthSample.gap_m at the same place: axis to
  footprint boundary less the rod radius; negative inside) and to the container wall, so an alarm
  far from everything (a false alarm) and one beside a wall (wake/wall) are told apart.
- `outline_truth`: the IoU of the map's object mask and of the explorer's reported outline polygons
  against the true footprints, and whether any outline overlaps an object at all.
"""
from __future__ import annotations

import math

import numpy as np

# An alarm within this gap of an object is "near" it: just beyond the widest precursor reach, the wedge's
# 2.3 x depth at 4 cm deep = 9.2 cm (services/sim/physics.py WEDGE_REACH_MAX_DEPTHS).
NEAR_OBJECT_M = 0.095


def _rod_radius() -> float:
    from services.sim.physics import ROD_RADIUS_M

    return ROD_RADIUS_M


def nearest_object(objects, x: float, y: float) -> tuple[str | None, float]:
    """(name, rod-surface gap in m) of the nearest object footprint to a rod at (x, y); (None, inf) if none."""
    best = (None, math.inf)
    for o in objects:
        gap = o.distance(float(x), float(y)) - _rod_radius()
        if gap < best[1]:
            best = (o.name, gap)
    return best


def alarm_truth(points, scene) -> list[dict]:
    """One row per alarm point (x, y, *extra): its nearest object, gap and wall gap (m, 4 decimals)."""
    rows = []
    for p in points:
        x, y = float(p[0]), float(p[1])
        name, gap = nearest_object(scene.objects, x, y)
        wall = scene.bed.wall_distance(x, y) - _rod_radius()
        rows.append({"x": round(x, 4), "y": round(y, 4), "nearest_object": name,
                     "gap_to_object_m": round(gap, 4) if math.isfinite(gap) else None,
                     "gap_to_wall_m": round(wall, 4)})
    return rows


def alarm_summary(rows: list[dict], near_m: float = NEAR_OBJECT_M) -> dict:
    """Count of alarms, how many fired within `near_m` of an object, the median and worst gap."""
    gaps = [r["gap_to_object_m"] for r in rows]
    finite = sorted(g for g in gaps if g is not None)
    far = sum(1 for g in gaps if g is None or g > near_m)
    return {"alarms": len(rows), "near_object": len(rows) - far, "far_from_objects": far, "near_m": near_m,
            "gap_median_m": round(float(np.median(finite)), 4) if finite else None,
            "gap_max_m": None if not rows else (None if len(finite) < len(rows) else round(finite[-1], 4))}


def outline_truth(state: dict, scene) -> dict:
    """IoU against the true footprints of the map's object mask (mean > 3.5, holes filled) and of the
    outline polygons the explorer reported, and their overlap with any object (cells)."""
    from services.explorer.outline import iou, object_mask, rasterize
    from services.explorer.presence_map import GridSpec
    from services.tools.bench.explore import truth_shapes

    g = state["grid"]
    grid = GridSpec(g["x0"], g["y0"], g["dx"], g["nx"], g["ny"])
    truth = rasterize(truth_shapes(scene), grid)
    mask = object_mask(np.asarray(state["mean"]))
    polys = [np.asarray(o, dtype=float) for o in state.get("outlines") or [] if len(o) >= 3]
    drawn = rasterize(polys, grid) if polys else np.zeros_like(truth)
    per = []
    for poly in polys:
        cells = rasterize([poly], grid)
        cx, cy = poly.mean(axis=0)
        name, gap = nearest_object(scene.objects, cx, cy)
        per.append({"cells": int(cells.sum()), "overlap_cells": int((cells & truth).sum()),
                    "centroid": [round(float(cx), 4), round(float(cy), 4)], "centroid_nearest_object": name,
                    "centroid_gap_to_object_m": round(gap, 4) if math.isfinite(gap) else None})
    return {"iou": round(float(iou(mask, truth)), 3), "outline_iou": round(float(iou(drawn, truth)), 3),
            "outlines": len(polys), "outline_cells": int(drawn.sum()), "truth_cells": int(truth.sum()),
            "overlap_cells": int((drawn & truth).sum()),
            "outline_overlaps_object": bool((drawn & truth).any()), "per_outline": per}


def scene_from_truth(msg):
    """The Scene the sim says it runs (a SceneTruth from sim/truth/scene): its objects as published,
    the bed of the named scene file."""
    import dataclasses

    from services.sim.scene import load_scene, object_from_dict

    base = load_scene(msg.scene.split("[")[0])
    return dataclasses.replace(base, objects=[object_from_dict(d) for d in msg.objects])
