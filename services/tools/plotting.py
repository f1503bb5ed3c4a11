"""PNG of an explorer state like the paper's Fig. 5: mean and variance panels with outlines.

Pure library (matplotlib, Agg backend; no display needed). Works on the plain dict of
`map_update()` so any process holding the message can draw it.
"""
from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (backend first)
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from services.explorer.workflow import decode_grid  # noqa: E402
from shared.messages import PRESENCE  # noqa: E402


def _closed(poly) -> np.ndarray:
    p = np.asarray(poly, dtype=float).reshape(-1, 2)
    return np.vstack([p, p[:1]]) if len(p) else p


def _truth_ring(shape) -> np.ndarray:
    if hasattr(shape, "radius"):
        a = np.linspace(0, 2 * np.pi, 73)
        return np.column_stack([shape.center[0] + shape.radius * np.cos(a), shape.center[1] + shape.radius * np.sin(a)])
    return _closed(shape)


def plot_map(state: dict, truth_shapes=(), path=None, title: str = "") -> bytes:
    """PNG bytes: [mean | variance], true outline dashed white, estimate solid, path dotted; presence
    points filled when confirmed (the outline's evidence), hollow otherwise."""
    g = state["grid"]
    extent = (g["x0"] - g["dx"] / 2, g["x0"] + g["dx"] * (g["nx"] - 0.5),
              g["y0"] - g["dx"] / 2, g["y0"] + g["dx"] * (g["ny"] - 0.5))
    fig = Figure(figsize=(10, 4.4), dpi=100)
    for k, (key, cmap, label) in enumerate((("mean", "jet", "mean"), ("var", "viridis", "variance"))):
        ax = fig.add_subplot(1, 2, k + 1)
        im = ax.imshow(decode_grid(state, key), origin="lower", extent=extent, cmap=cmap,
                       vmin=0.0 if key == "var" else -1.0, vmax=None if key == "var" else PRESENCE)
        fig.colorbar(im, ax=ax, shrink=0.85, label=label)
        for shape in truth_shapes:
            ring = _truth_ring(shape)
            ax.plot(ring[:, 0], ring[:, 1], "w--", lw=1.5)
        for poly in state.get("outlines", []):
            ring = _closed(poly)
            ax.plot(ring[:, 0], ring[:, 1], "-", color="magenta", lw=1.5)
        for segment in (path or []):
            seg = np.asarray(segment, dtype=float).reshape(-1, 2)
            ax.plot(seg[:, 0], seg[:, 1], ":", color="0.85", lw=0.6)
        pp = np.asarray(state.get("presence_points", []), dtype=float).reshape(-1, 2)
        confirmed = np.zeros(len(pp), dtype=bool)
        confirmed[list(state.get("confirmed_presence", range(len(pp))))] = True
        ax.plot(pp[confirmed, 0], pp[confirmed, 1], "k^", ms=4)             # outline evidence
        ax.plot(pp[~confirmed, 0], pp[~confirmed, 1], "^", mfc="none", mec="k", ms=4)   # unconfirmed / wall
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{label} after {state['slides_done']} slides" + (f" - {title}" if title else ""))
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close("all")
    return buf.getvalue()
