"""Reading force traces from CSV: columns t_s, fx_N, fy_N (others ignored); |F_xy| = hypot(fx, fy).

Empty cells and 'nan' become NaN samples (the detector skips and counts them); anything else that is
not a number is an error naming the line and column. Errors are `ForceCsvError` with a one-line
message, for the CLI to print without a traceback.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass

import numpy as np

REQUIRED_COLUMNS = ("t_s", "fx_N", "fy_N")


class ForceCsvError(ValueError):
    """A CSV that cannot be used as a force trace."""


@dataclass
class ForceTrace:
    t_s: np.ndarray
    f_xy: np.ndarray
    path: str

    @property
    def n_valid(self) -> int:
        return int(np.sum(np.isfinite(self.t_s) & np.isfinite(self.f_xy)))


def _number(text: str, path: str, line: int, column: str) -> float:
    text = text.strip()
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ForceCsvError(f"{path}: line {line}: column {column}: {text[:30]!r} is not a number") from None


def read_force_csv(path: str) -> ForceTrace:
    try:
        fh = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise ForceCsvError(f"{path}: cannot read ({exc.strerror or exc})") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader, None)
            if header is None or not any(h.strip() for h in header):
                raise ForceCsvError(f"{path}: empty file (expected a header with {', '.join(REQUIRED_COLUMNS)})")
            names = [h.strip() for h in header]
            lower = [n.lower() for n in names]
            cols = []
            for want in REQUIRED_COLUMNS:
                if want in names:
                    cols.append(names.index(want))
                elif want.lower() in lower:
                    cols.append(lower.index(want.lower()))
            missing = [w for w in REQUIRED_COLUMNS if w not in names and w.lower() not in lower]
            if missing:
                # header cells escaped and cut: a quoted cell may hold a newline, the message is one line
                found = ", ".join(repr(n)[1:-1][:30] for n in names[:12])
                raise ForceCsvError(f"{path}: missing column(s) {', '.join(missing)} (found: {found or 'none'})")
            t, fx, fy = [], [], []
            for row in reader:
                line = reader.line_num
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) <= max(cols):
                    raise ForceCsvError(f"{path}: line {line}: {len(row)} fields, header has {len(names)}")
                t.append(_number(row[cols[0]], path, line, REQUIRED_COLUMNS[0]))
                fx.append(_number(row[cols[1]], path, line, REQUIRED_COLUMNS[1]))
                fy.append(_number(row[cols[2]], path, line, REQUIRED_COLUMNS[2]))
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ForceCsvError(f"{path}: not a readable CSV ({exc})") from None
    if not t:
        raise ForceCsvError(f"{path}: no data rows")
    return ForceTrace(np.asarray(t), np.hypot(np.asarray(fx), np.asarray(fy)), path)


def write_force_csv(path: str, t_s: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> None:
    """Counterpart used by tests and tools: the columns read_force_csv expects."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(REQUIRED_COLUMNS)
        for row in zip(t_s, fx, fy):
            w.writerow([repr(float(v)) for v in row])
