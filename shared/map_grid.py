"""The presence map's grid in the downlink: one digit 0..9 per cell, written by the summariser and read
by the ground station (decode), so both ends share one quantisation; and the rounding of the map
messages' cells and outlines (the explorer's MapSummary and map_update)."""
from __future__ import annotations

import numpy as np

LEVELS = 9          # digits 0..LEVELS
CELL_DIGITS = 3     # map mean / variance cells (values 0..7: 1e-3 is far below the map's resolution)
XY_DIGITS = 4       # outline vertices, m (0.1 mm)


def round_cells(values) -> np.ndarray:
    return np.round(values, CELL_DIGITS)


def round_xy(points) -> np.ndarray:
    return np.round(points, XY_DIGITS)


def encode_digits(values, lo: float, span: float) -> str:
    """One digit per value: round(LEVELS * (v - lo) / span), capped at LEVELS."""
    return "".join(str(min(LEVELS, int(round(LEVELS * (v - lo) / span)))) for v in values)


def decode_map_grid(body: dict) -> tuple[int, int, list[float]]:
    """(nx, ny, mean values 0..1 row-major) from the summariser's quantised map body."""
    nx, ny, q = body["nx"], body["ny"], body.get("mean_q", "")
    return nx, ny, [int(c) / float(LEVELS) for c in q]
