"""Object outlines from the presence map: threshold mask, connected components, polygons, IoU.

Pure library (numpy, scipy.ndimage, contourpy, matplotlib.path).

- Mask: posterior mean > OUTLINE_FRACTION * 7 (= 3.5, half-way between absence 0 and presence 7)
  of the explorer's estimate mean (workflow.py: confirmed alarms only, each 7 moved from the
  sensed surface up to one half-level radius further, so one alarm's blob starts at the surface).
  Holes enclosed by the mask are filled: the presence points (7) sit ~ the sensing range outside
  an object, so an object's interior is often an unobserved pocket (GP mean back at the prior 0)
  ringed by high mean; a hole fully surrounded by "object likely" is inside the object.
- Components: 8-connected (scipy.ndimage.label); each is one object estimate.
- Polygons: contourpy (installed with matplotlib; scikit-image is not available) traces the 0.5
  level of each component's zero-padded 0/1 mask with marching squares, giving a closed ring in
  metres through cell-edge midpoints. Tracing the binary mask (not the raw mean) keeps polygons
  and masks consistent, so the IoU reported on masks describes the drawn outline.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .presence_map import PRESENCE, GridSpec

OUTLINE_FRACTION = 0.5
_EIGHT_CONNECTED = np.ones((3, 3), dtype=bool)


def object_mask(mean: np.ndarray, fraction: float = OUTLINE_FRACTION) -> np.ndarray:
    """Cells where the object is estimated present: mean > fraction*7, enclosed holes filled."""
    return ndimage.binary_fill_holes(np.asarray(mean) > fraction * PRESENCE)


def components(mask: np.ndarray) -> list[np.ndarray]:
    """One boolean mask per 8-connected component, largest first."""
    labels, n = ndimage.label(mask, structure=_EIGHT_CONNECTED)
    parts = [labels == k for k in range(1, n + 1)]
    return sorted(parts, key=lambda m: -int(m.sum()))


def mask_polygon(mask: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Outer boundary of a single-component mask as a closed (N, 2) polygon in metres."""
    import contourpy   # with matplotlib: half a second of imports, paid by the first outline
    padded = np.pad(np.asarray(mask, dtype=float), 1)
    xs = grid.x0 + grid.dx * np.arange(-1, grid.nx + 1)
    ys = grid.y0 + grid.dx * np.arange(-1, grid.ny + 1)
    lines = contourpy.contour_generator(xs, ys, padded, line_type=contourpy.LineType.Separate).lines(0.5)
    if not lines:
        return np.zeros((0, 2))
    return np.asarray(max(lines, key=len), dtype=float)   # the outer ring is the longest


def outlines(mean: np.ndarray, grid: GridSpec, fraction: float = OUTLINE_FRACTION) -> list[np.ndarray]:
    """Polygons, one per estimated object, largest first."""
    return [mask_polygon(part, grid) for part in components(object_mask(mean, fraction))]


def rasterize(shapes, grid: GridSpec) -> np.ndarray:
    """Truth mask on the grid: cells whose centre lies in any shape (polygon array or Circle)."""
    from matplotlib.path import Path
    pts = grid.points()
    inside = np.zeros(len(pts), dtype=bool)
    for shape in shapes:
        if hasattr(shape, "radius"):
            inside |= np.hypot(pts[:, 0] - shape.center[0], pts[:, 1] - shape.center[1]) <= shape.radius
        else:
            inside |= Path(np.asarray(shape, dtype=float)).contains_points(pts)
    return inside.reshape(grid.ny, grid.nx)


def iou(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union of two boolean masks on the same grid (1.0 when both are empty)."""
    a, b = np.asarray(estimate, dtype=bool), np.asarray(truth, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)
