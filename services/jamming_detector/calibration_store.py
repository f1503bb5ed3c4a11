"""The detector's calibration files: validating an uploaded calibration and saving it atomically.

Pure (no zenoh). The detector service calls `validate_calibration` on a CalibrationUpload's JSON and,
when it passes, `save_atomically` into its --calibration-dir as <material>.json before installing it,
so a restart loads what is in force. Validation is stricter than `Calibration.from_dict` (which only
checks the version and the field names): every number must be a finite number in range, the engine
must exist, and the detector settings it implies must build (DetectorConfig's own checks), so a
calibration that would fail at the next rake is refused when it is uploaded, with the reason.
"""
from __future__ import annotations

import math
import os
import re
import tempfile
from pathlib import Path

from services.jamming_detector.calibration import Calibration
from services.jamming_detector.engines import ENGINES


class CalibrationRejected(ValueError):
    """An uploaded calibration that cannot be installed; the message says why."""


def _number(name: str, value, *, positive: bool = False, finite: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CalibrationRejected(f"{name} must be a number, got {value!r}")
    if finite and not math.isfinite(value):
        raise CalibrationRejected(f"{name} must be finite, got {value!r}")
    if positive and not value > 0:
        raise CalibrationRejected(f"{name} must be > 0, got {value!r}")
    return float(value)


def _one_line(exc: Exception) -> str:
    """An error text that may quote uploaded field names (any characters) as one line."""
    return str(exc).replace("\r", "\\r").replace("\n", "\\n")[:300]


def _integer(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise CalibrationRejected(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def validate_calibration(data: dict, material: str) -> Calibration:
    """The Calibration in `data` if the detector of `material` can use it; else CalibrationRejected."""
    if not isinstance(data, dict):
        raise CalibrationRejected("calibration must be a JSON object")
    try:
        cal = Calibration.from_dict(data)
    except ValueError as exc:                          # version
        raise CalibrationRejected(str(exc)) from None
    except KeyError as exc:
        raise CalibrationRejected(f"missing field {exc.args[0]!r}") from None
    except TypeError as exc:                           # unknown or missing dataclass fields
        raise CalibrationRejected(f"bad fields: {_one_line(exc)}") from None
    if not isinstance(cal.material, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", cal.material) \
            or cal.material.startswith("."):
        raise CalibrationRejected(f"material {cal.material!r} is not a plain name")
    if cal.material != material:
        raise CalibrationRejected(f"calibration is for material {cal.material!r}, this detector senses {material!r}")
    _number("threshold", cal.threshold, positive=True)
    mv = _number("mv_star", cal.mv_star, positive=True)
    if mv > 1.0:
        raise CalibrationRejected(f"mv_star must be in (0, 1], got {mv:g}")
    for name in ("t_star", "cr", "av", "fs"):
        _number(name, getattr(cal, name), positive=True)
    _number("threshold_margin", cal.threshold_margin)
    _integer("train_window", cal.train_window, 10)
    _integer("horizon", cal.horizon, 1)
    _integer("refit_every", cal.refit_every, 1)
    _integer("start_skip", cal.start_skip, 0)
    _integer("min_consecutive", cal.min_consecutive, 1)
    if not isinstance(cal.engine, str) or cal.engine not in ENGINES:    # a list is not even hashable
        raise CalibrationRejected(f"unknown engine {cal.engine!r} (known: {', '.join(ENGINES)})")
    if not cal.rows:
        raise CalibrationRejected("no calibration rows (Table 2)")
    for i, row in enumerate(cal.rows):
        for name in ("mv", "t_prior", "rmse", "max_z_sustained"):
            _number(f"rows[{i}].{name}", getattr(row, name))
        # the detector publishes it (CalibrationInfo): a non-integer here was saved, then failed the
        # detector at every start (found by the long fuzz run)
        _integer(f"rows[{i}].n_segments", row.n_segments, 0)
        if row.threshold_evt is not None:              # published per row (CalibrationInfo)
            _number(f"rows[{i}].threshold_evt", row.threshold_evt, positive=True)
    # a rake at any calibrated MV is scored with its row's tail (and a long one at MV*'s): every row
    # must give a detector, the tail model included, before the file replaces the one in force
    for mv in sorted({cal.mv_star, *(r.mv for r in cal.rows)}):
        try:
            cfg = cal.detector_config(cal.cr, cal.av, mv, scored_span=4 * cal.rake_span)
        except (ValueError, TypeError, KeyError, AttributeError, ZeroDivisionError, OverflowError) as exc:
            raise CalibrationRejected(f"unusable detector settings at MV {mv:g}: {_one_line(exc)}") from None
        _number(f"threshold at MV {mv:g}", cfg.threshold, positive=True)
    try:
        cal.info()
    except (ValueError, TypeError) as exc:            # pydantic's ValidationError is a ValueError
        raise CalibrationRejected(f"unpublishable: {_one_line(exc)}") from None
    try:
        cap = cal.skip_cap_periods                     # published too; derived from `sizing`
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise CalibrationRejected(f"bad sizing: {_one_line(exc)}") from None
    if cap is not None:
        _number("skip_cap_periods", cap)
    return cal


def save_atomically(cal: Calibration, folder: str | Path) -> Path:
    """Write `folder/<material>.json` so that a reader (or a crash) sees the old file or the new
    one, never half of one: a temporary file in the same folder, fsynced, then renamed over."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"{cal.material}.json"
    fd, tmp = tempfile.mkstemp(prefix=f".{cal.material}.", suffix=".json.tmp", dir=folder)
    os.close(fd)
    try:
        cal.save(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)                # the rename itself survives a power cut
    finally:
        os.close(dir_fd)
    return final
