"""Run a DEM rake deck with LIGGGHTS on one core and turn the probe's force into a project CSV.

The CSV has the columns of the simulator's (`grains sim-trace`) but f_xy_N (= hypot(fx_N, fy_N), left
out to keep the set small), with the gap named for what it is:
    t_s, x_m, y_m, fx_N, fy_N, fz_N, dist_to_object_m, contact
(`grains calibrate --csv` / `grains detect --csv` read t_s, fx_N, fy_N; services/jamming_detector/
csvio.py). t_s is probe time: the DEM's output times mapped by arc length to a path followed at
V0 * MV (deck.py module docstring), sampled at fs; each sample is the mean of the DEM outputs of
its 1/fs of probe time (a box filter: the DEM writes every `output_every` steps, ~4 per sample at
the defaults). fx, fy, fz: the force of the grains on the probe (LIGGGHTS' mesh/surface/stress).
dist_to_object_m: horizontal gap from the probe's surface to the object's (inf without one);
contact: 1 from the first sample at which that gap is <= 0 (the rake ends there).
"""
from __future__ import annotations

import gzip
import io
import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.tools.dem.deck import FORCE_FILE, SURFACE_FILE, DemScene, write
from shared.trajectory import FS_FT_HZ, V0_M_S

CSV_COLUMNS = ("t_s", "x_m", "y_m", "fx_N", "fy_N", "fz_N", "dist_to_object_m", "contact")


class DemError(RuntimeError):
    """LIGGGHTS missing or a run that failed (the message names the log)."""


def liggghts_binary() -> str | None:
    return shutil.which("liggghts") or shutil.which("lmp_liggghts")


def liggghts_version(binary: str | None = None) -> str | None:
    """The banner's version string, e.g. 'LIGGGHTS-PUBLIC 3.8.0' (from `dpkg-query` when possible:
    running the binary only to print its banner needs an input)."""
    try:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Version}", "liggghts"], capture_output=True, text=True,
                             timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return f"LIGGGHTS-PUBLIC {out.stdout.strip()} (Debian package)"
    except (OSError, subprocess.TimeoutExpired):
        pass
    return None


@dataclass
class DemTrace:
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    fx_N: np.ndarray
    fy_N: np.ndarray
    fz_N: np.ndarray
    dist_m: np.ndarray
    contact: np.ndarray
    surface_z_m: float | None = None
    wall_s: float | None = None
    cpu_s: float | None = None

    @property
    def f_xy_N(self) -> np.ndarray:
        return np.hypot(self.fx_N, self.fy_N)

    def __len__(self) -> int:
        return len(self.t_s)

    def to_csv(self, path) -> None:
        # 1/62.5 s = 16 ms: 3 decimals are exact; 10 um and 1 mN are far below the DEM's own scatter
        cols = [self.t_s, self.x_m, self.y_m, self.fx_N, self.fy_N, self.fz_N, self.dist_m, self.contact.astype(int)]
        fmt = ["%.3f", "%.5f", "%.5f", "%.3f", "%.3f", "%.3f", "%.5f", "%d"]
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack(cols), delimiter=",", header=",".join(CSV_COLUMNS), comments="", fmt=fmt)
        data = buf.getvalue().encode("utf-8")
        path = str(path)
        if path.endswith(".gz"):
            # mtime 0, no name: the same trace gives the same bytes (the committed set stays stable)
            with open(path, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
                gz.write(data)
        else:
            Path(path).write_bytes(data)


def read_dem_csv(path) -> DemTrace:
    """Read a CSV written by DemTrace.to_csv (plain or .gz)."""
    path = str(path)
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt", encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
        data = np.loadtxt(fh, delimiter=",", ndmin=2)
    col = {name: data[:, header.index(name)] for name in header}
    return DemTrace(col["t_s"], col["x_m"], col["y_m"], col["fx_N"], col["fy_N"], col["fz_N"],
                    col["dist_to_object_m"], col["contact"].astype(bool))


def arc_length(scene: DemScene, theta: np.ndarray) -> np.ndarray:
    """Path length from theta = 0 (trapezoid on a fine grid, interpolated)."""
    th_max = float(np.max(theta)) if len(theta) else 0.0
    grid = np.linspace(0.0, max(th_max, 1e-9), max(4096, int(th_max / (2 * math.pi) * 4096)) + 1)
    a, cr = scene.a, scene.cr
    speed = np.sqrt(a * a + cr * cr + 2 * a * cr * np.cos(grid))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(grid))])
    return np.interp(theta, grid, s)


def resample(scene: DemScene, steps: np.ndarray, force: np.ndarray, fs: float = FS_FT_HZ) -> DemTrace:
    """DEM outputs (step of each average's end, force (n, 3)) -> samples at fs of probe time."""
    oe = scene.output_every
    # Mid-point of each average, in steps since the spiral began; theta at the mesh's position then.
    mid = steps - scene.spiral_first_step - 0.5 * (oe - 1)
    theta = np.clip(scene.omega * mid * scene.dt_s, 0.0, None)
    t_probe = arc_length(scene, theta) / (V0_M_S * scene.mv)
    n = int(math.floor(t_probe[-1] * fs)) + 1
    idx = np.clip(np.rint(t_probe * fs).astype(int), 0, n - 1)
    counts = np.bincount(idx, minlength=n).astype(float)
    out = np.empty((n, 3))
    filled = counts > 0
    for k in range(3):
        sums = np.bincount(idx, weights=force[:, k], minlength=n)
        out[filled, k] = sums[filled] / counts[filled]
        if not filled.all():   # a sample between two outputs (coarse output_every): interpolate
            out[~filled, k] = np.interp(np.flatnonzero(~filled), np.flatnonzero(filled), out[filled, k])
    t = np.arange(n) / fs
    th_s = np.interp(t, t_probe, theta)
    xy = scene.path_xy(th_s)
    gap = scene.gap_m(xy)
    contact = np.zeros(n, dtype=bool)
    hit = np.flatnonzero(gap <= 0.0)
    if len(hit):
        contact[hit[0]:] = True
    return DemTrace(t, xy[:, 0], xy[:, 1], out[:, 0], out[:, 1], out[:, 2], gap, contact)


def read_force_file(path) -> tuple[np.ndarray, np.ndarray]:
    data = np.loadtxt(path, comments="#", ndmin=2)
    if data.shape[0] == 0:
        raise DemError(f"{path}: no force output")
    return data[:, 0].astype(int), data[:, 1:4]


def run_scene(scene: DemScene, workdir=None, keep: bool = False, fs: float = FS_FT_HZ,
              timeout_s: float = 1800.0, nice: int = 10, binary: str | None = None) -> DemTrace:
    """Write the deck, run LIGGGHTS (one process, niced), resample its probe force. Raises DemError."""
    binary = binary or liggghts_binary()
    if binary is None:
        raise DemError("liggghts not found (apt-get install liggghts)")
    tmp = None
    if workdir is None:
        tmp = tempfile.mkdtemp(prefix="grains_dem_")
        workdir = tmp
    workdir = Path(workdir)
    write(scene, workdir)
    env = dict(os.environ, OMPI_MCA_mca_base_component_show_load_errors="0", OMP_NUM_THREADS="1")
    cmd = (["nice", "-n", str(nice)] if nice else []) + [binary, "-in", "in.rake", "-log", "log.liggghts"]
    t0, c0 = time.monotonic(), os.times()
    try:
        proc = subprocess.run(cmd, cwd=workdir, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise DemError(f"liggghts did not finish within {timeout_s:.0f} s (log: {workdir}/log.liggghts)") from None
    c1 = os.times()
    wall, cpu = time.monotonic() - t0, (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system)
    if proc.returncode != 0 or not (workdir / FORCE_FILE).exists():
        tail = (workdir / "log.liggghts").read_text(errors="replace")[-800:] if (workdir / "log.liggghts").exists() else ""
        raise DemError(f"liggghts failed (exit {proc.returncode}) in {workdir}: {tail or proc.stderr[-800:]}")
    steps, force = read_force_file(workdir / FORCE_FILE)
    trace = resample(scene, steps, force, fs)
    try:
        trace.surface_z_m = float((workdir / SURFACE_FILE).read_text().split()[-1])
    except (OSError, ValueError, IndexError):
        pass
    trace.wall_s, trace.cpu_s = wall, cpu
    if tmp is not None and not keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return trace
