"""A given motion (a table with the columns of ``pose.csv``) as a function of time.

Between two rows the position is interpolated linearly and every quaternion by Slerp
(``scipy.spatial.transform.Slerp``'s geodesic), so that motion blur can sample the shutter;
at a row's own time the row itself is returned.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..io import POSE_COLUMNS, read_csv_rows
from ..model import QUAT_SLICES, align_state

__all__ = ["MotionTable", "read_motion"]

_REQUIRED = POSE_COLUMNS[:17]  # frame, time_s, x, y, z and the three quaternions
_OPTIONAL = ("residual_px", "status")
_QUATS = (("qb", slice(3, 7)), ("qlw", slice(7, 11)), ("qrw", slice(11, 15)))


@dataclass(frozen=True)
class MotionTable:
    """Poses (N, 15) at frames played back at ``fps``: ``poses(t)`` for any times (s)."""

    frames: np.ndarray  # (N,) the table's frame numbers
    table: np.ndarray   # (N, 15) sign-continuous quaternions
    fps: float
    source: str = ""

    @property
    def n(self) -> int:
        return len(self.table)

    def poses(self, t) -> np.ndarray:
        """States (..., 15) at times t (s), frame i of the table at ``i / fps``."""
        t = np.asarray(t, dtype=float)
        x = np.clip(t * self.fps, 0.0, self.n - 1)
        i0 = np.minimum(np.floor(x).astype(int), self.n - 1)
        i1 = np.minimum(i0 + 1, self.n - 1)
        f = (x - i0).reshape(-1)
        a = self.table[i0.reshape(-1)]
        b = self.table[i1.reshape(-1)]
        out = a + f[:, None] * (b - a)
        # Slerp: q(f) = q0 exp(f log(q0^-1 q1)), exact at the rows (f = 0)
        for _, s in _QUATS:
            r0 = Rotation.from_quat(a[:, s])
            rel = (r0.inv() * Rotation.from_quat(b[:, s])).as_rotvec()
            q = (r0 * Rotation.from_rotvec(rel * f[:, None])).as_quat()
            q = np.where(np.sum(q * a[:, s], -1, keepdims=True) < 0, -q, q)
            out[:, s] = np.where(f[:, None] == 0.0, a[:, s], q)
        return out.reshape(t.shape + (15,))

    def sliced(self, start: int, stop: int) -> MotionTable:
        """Rows ``start:stop`` of the table."""
        return MotionTable(self.frames[start:stop], self.table[start:stop], self.fps,
                           self.source)


def read_motion(path: str | Path, *, fps: float | None = None) -> MotionTable:
    """Read a motion table (the columns of pose.csv; residual_px and status optional).

    Every value must be a finite number and every quaternion of unit length (within 1e-3):
    a bad row is an error naming the file and its line. ``fps`` plays the rows back at that
    rate; by default the rate of the table's own ``time_s``.
    """
    path = Path(path)
    rows = read_csv_rows(path, what="motion table")
    if not rows:
        raise InputError(f"{path}: empty motion table, expected a header and rows")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        raise InputError(f"{path}: missing column {missing[0]!r}; expected the columns of "
                         f"pose.csv ({', '.join(_REQUIRED)})")
    unknown = [c for c in header if c not in _REQUIRED + _OPTIONAL]
    if unknown:
        raise InputError(f"{path}: unknown column {unknown[0]!r}; expected the columns of "
                         f"pose.csv")
    idx = [header.index(c) for c in _REQUIRED]
    data = []
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise InputError(f"{path} line {line}: expected {len(header)} values, got "
                             f"{len(row)}")
        try:
            vals = np.array([float(row[i]) for i in idx])
        except ValueError:
            bad = next(row[i] for i in idx if not _is_float(row[i]))
            raise InputError(f"{path} line {line}: expected numbers, got {bad!r}") from None
        if not np.all(np.isfinite(vals)):
            col = _REQUIRED[int(np.flatnonzero(~np.isfinite(vals))[0])]
            raise InputError(f"{path} line {line}: expected finite numbers, got "
                             f"{col} = {vals[_REQUIRED.index(col)]}")
        for name, s in _QUATS:
            norm = float(np.linalg.norm(vals[2:][s]))
            if abs(norm - 1.0) > 1e-3:
                raise InputError(f"{path} line {line}: expected unit quaternions, got "
                                 f"{name} of norm {norm:.4g}")
        data.append(vals)
    if len(data) < 1:
        raise InputError(f"{path}: no rows, expected one row a frame")
    arr = np.array(data)
    frames = arr[:, 0].astype(int)
    if np.any(np.diff(frames) <= 0):
        k = int(np.flatnonzero(np.diff(frames) <= 0)[0])
        raise InputError(f"{path}: expected increasing frame numbers, got {frames[k]} then "
                         f"{frames[k + 1]}")
    times = arr[:, 1]
    if fps is None:
        if len(arr) < 2 or not np.all(np.diff(times) > 0):
            raise InputError(f"{path}: cannot take the frame rate from time_s (expected "
                             f"increasing times); give the frame rate")
        fps = float(np.median(np.diff(frames) / np.diff(times)))
    table = arr[:, 2:].copy()
    for s in QUAT_SLICES:
        table[:, s] /= np.linalg.norm(table[:, s], axis=1, keepdims=True)
    for k in range(1, len(table)):  # sign-continuous, so that interpolation takes the short way
        table[k] = align_state(table[k], table[k - 1])
    return MotionTable(frames, table, float(fps), str(path))


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
