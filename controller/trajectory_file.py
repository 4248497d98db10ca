"""Trajectories from their command-line names: a built-in path, or a user's CSV file of t,x,y
read here (the law itself reads no files)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .trajectory import NAMED, SplineTrajectory, Trajectory, TrajectoryError, named_trajectory


def read_spline(path: str | Path, reverse: bool = False) -> SplineTrajectory:
    """Read `t,x,y` rows (a header line is allowed); one-line errors name the bad line."""
    path = Path(path)
    try:
        handle = path.open(newline="")
    except OSError as exc:
        raise TrajectoryError(f"{path}: cannot read: {exc.strerror}") from None
    rows: list[tuple[float, float, float]] = []
    with handle:
        for line_no, row in enumerate(csv.reader(handle), start=1):
            if not row or all(not cell.strip() for cell in row) or row[0].lstrip().startswith("#"):
                continue
            if len(row) < 3:
                raise TrajectoryError(f"{path}:{line_no}: expected 3 columns t,x,y, got {len(row)}")
            try:
                values = tuple(float(cell) for cell in row[:3])
            except ValueError:
                if not rows and line_no == 1:
                    continue  # header line
                raise TrajectoryError(f"{path}:{line_no}: not a number in {','.join(row[:3])!r}") from None
            if not all(math.isfinite(v) for v in values):
                raise TrajectoryError(f"{path}:{line_no}: NaN or infinite value")
            if rows and values[0] <= rows[-1][0]:
                raise TrajectoryError(
                    f"{path}:{line_no}: time {values[0]} does not increase (previous {rows[-1][0]})")
            rows.append(values)  # type: ignore[arg-type]
    if len(rows) < SplineTrajectory.MIN_POINTS:
        raise TrajectoryError(f"{path}: needs at least {SplineTrajectory.MIN_POINTS} points, has {len(rows)}")
    data = np.array(rows)
    return SplineTrajectory(data[:, 0], data[:, 1], data[:, 2], reverse=reverse)



def make_trajectory(spec: str, reverse: bool = False) -> Trajectory:
    """Build a trajectory from a name (eight, circle, line) or a CSV path."""
    if spec in NAMED:
        return named_trajectory(spec, reverse)
    if spec.lower().endswith(".csv") or Path(spec).exists():
        return read_spline(spec, reverse=reverse)
    return named_trajectory(spec, reverse)  # the one-line error naming the choices
