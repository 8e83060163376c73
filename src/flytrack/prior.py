"""Motion prediction via scaled motion dynamics (the paper's Eqs. 7-11, Fig. 6).

A training database holds temporally ordered pose sequences. Scaled copies of every
sequence are made over a range of time scales (translation by linear interpolation,
rotations by Slerp), so that a fly beating its wings faster or slower, or filmed at another
frame rate, still finds its motion in the database: the prior is velocity invariant. To
predict frame k+1, the last ``m`` tracked wing joint states are matched against every
sublist of every scaled copy (Eq. 8, wing quaternions only, invariant to the body's
orientation), and the relative motion from the match to its next sample is applied to
the current state (Eqs. 9-10).

Decisions (DESIGN.md, and departures said here): by default the match compares the
wings' span directions (hinge -> tip, body frame), not their whole quaternions
(``match_on="quaternion"`` is the paper's Eq. 8, compared up to sign): the rotation about
the span is the least observable part of a tracked wing, and an error in it (common at
flap onset, when the wing turns fast) made every match fail exactly when the prediction
matters; the predicted relative motion (Eqs. 9-10) is still the whole rotation's;
the body, whose motion is not stereotyped like the wingbeat, is predicted at constant
velocity on the manifold by default (``body_from_database=True`` applies the database's
body motion as Eqs. 9-11 do, expressed in the body frame so that it does not depend on the
database fly's heading). Without a database, or when no sublist matches well, everything
is predicted at constant velocity.
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .errors import InputError
from .kernels import best_window
from .kinematics import finite_runs
from .model import align_state, normalize_state, wing_spans

__all__ = ["MotionDatabase", "OwnWingbeats", "constant_velocity", "default_database",
           "read_pose_csv"]

POSE_STATE_COLUMNS = ("x", "y", "z", "qb_x", "qb_y", "qb_z", "qb_w", "qlw_x", "qlw_y", "qlw_z",
                      "qlw_w", "qrw_x", "qrw_y", "qrw_z", "qrw_w")


def _rot(q):
    return Rotation.from_quat(np.asarray(q, float).reshape(-1, 4))


def constant_velocity(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """Predict the next state from two consecutive states at constant velocity.

    Translation linearly; the body's rotation by its body-frame increment
    ``Rb' = Rb (Rb_prev^T Rb)``; each wing's by its increment in the body frame
    ``Rw' = (Rw Rw_prev^T) Rw`` (the composition of Eq. 10).
    """
    prev = np.asarray(prev, float)
    cur = np.asarray(cur, float)
    out = np.empty(15)
    out[:3] = 2 * cur[:3] - prev[:3]
    r0, r1 = _rot(prev[3:15]), _rot(cur[3:15])  # body, left wing, right wing at once
    inv0 = r0.inv()
    out[3:7] = (r1[0] * (inv0[0] * r1[0])).as_quat()
    out[7:15] = ((r1[1:] * inv0[1:]) * r1[1:]).as_quat().ravel()
    return align_state(normalize_state(out), cur)


def _still_wings(h: np.ndarray, min_motion: float) -> bool:
    """True when neither wing moved over the states ``h`` (a quaternion chord under
    ``min_motion``): a still window matches any still moment of a database at any scale
    and says nothing of what comes next."""
    return all(1.0 - abs(float(h[0, s] @ h[-1, s])) <= 0.5 * min_motion ** 2
               for s in (slice(7, 11), slice(11, 15)))


def _wings_moved(before: np.ndarray, after: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """Both wings' quaternions (8,) ``cur`` moved as a match's went from ``before`` to
    ``after`` (8,): Eq. 9, ``dQ = Q~_{j+1} Q~_j^-1``, and Eq. 10, ``Q_{k+1} = dQ Q_k``."""
    dq = _rot(after) * _rot(before).inv()
    return (dq * _rot(cur)).as_quat().ravel()


def _resample(seq: np.ndarray, scale: float) -> np.ndarray:
    """A pose sequence (N, 15) played ``scale`` times slower: round(scale (N - 1)) + 1 samples."""
    n = len(seq)
    t = np.arange(n, dtype=float)
    m = max(int(round(scale * (n - 1))) + 1, 2)
    tn = np.linspace(0.0, n - 1.0, m)
    out = np.empty((m, 15))
    for i in range(3):
        out[:, i] = np.interp(tn, t, seq[:, i])
    for s in (slice(3, 7), slice(7, 11), slice(11, 15)):
        out[:, s] = Slerp(t, _rot(seq[:, s]))(tn).as_quat()
    return out


class MotionDatabase:
    """Scaled copies of training pose sequences, matched on the wings' motion (Eq. 8).

    Parameters
    ----------
    sequences : list of (N_i, 15) arrays
        Temporally ordered poses (NaN rows split a sequence).
    scales : sequence of float
        Time scales of the copies (> 1: slower than recorded). The default, 0.4 to 2.5 in
        geometric steps of 5 %, covers the wingbeat of a fly filmed at 0.4 to 2.5 times the
        database's frame rate (or beating that much slower or faster).
    m : int
        Length of the matched history (the paper's m = 5).
    max_cost : float
        Mean quaternion distance (chord, per wing and sample) above which a match is
        refused and constant velocity used instead.
    body_from_database : bool
        Also predict the body's motion from the match (as Eqs. 9-11), instead of at
        constant velocity.
    min_motion : float
        Quaternion chord (about half the angle in radians) a wing must have moved over the
        history for the database to be asked; still wings are predicted at constant
        velocity.
    """

    def __init__(self, sequences: Sequence[np.ndarray], *, scales: Sequence[float] | None = None,
                 m: int = 5, max_cost: float = 0.12, body_from_database: bool = False,
                 min_motion: float = 0.05, match_on: str = "span"):
        if m < 2:
            raise InputError(f"Expected a history length m >= 2, got {m}")
        if match_on not in ("span", "quaternion"):
            raise InputError(f"Expected match_on 'span' or 'quaternion', got {match_on!r}")
        self.m = m
        self.max_cost = max_cost
        self.match_on = match_on
        self.body_from_database = body_from_database
        self.full_search_every = 25
        self.min_motion = min_motion
        self._near: float | None = None
        self._calls = 0
        self._reversed: MotionDatabase | None = None  # made when first asked for
        if scales is None:
            scales = np.geomspace(0.4, 2.5, int(np.log(2.5 / 0.4) / np.log(1.05)) + 1)
        self.scales = np.asarray(scales, dtype=float)
        pieces = []
        for seq in sequences:
            seq = np.asarray(seq, dtype=float)
            if seq.ndim != 2 or seq.shape[1] != 15:
                raise InputError(f"Expected pose sequences of shape (N, 15), got {seq.shape}")
            ok = np.all(np.isfinite(seq), axis=1)
            # split at missing frames: each run of tracked frames is its own sequence
            for a, b in finite_runs(ok):
                if b - a > m + 1:
                    pieces.append(normalize_state(seq[a:b]))
        seqs, scale_of, valid = [], [], []
        for seq in pieces:
            for sc in self.scales:
                rs = _resample(seq, sc)
                if len(rs) <= m:
                    continue
                v = np.zeros(len(rs), bool)
                v[m - 1:-1] = True  # a window of m ends here and a next sample exists
                seqs.append(rs)
                scale_of.append(np.full(len(rs), sc))
                valid.append(v)
        self.n_sequences = len(pieces)
        self._pieces = pieces
        self._seq = np.concatenate(seqs) if seqs else np.zeros((0, 15))
        self._scale = np.concatenate(scale_of) if seqs else np.zeros(0)
        self._valid = np.concatenate(valid) if seqs else np.zeros(0, bool)
        self._wings = (self._features(self._seq[:, 7:11]), self._features(self._seq[:, 11:15]))

    def reversed(self) -> MotionDatabase:
        """The same database played backwards in time, with the same options: the prior of
        a pass that tracks a recording from its end (a wing's motion run backwards, its
        turn at each reversal before and after swapped, is what that pass sees). Made once
        per database and reset (:meth:`reset`) each time it is asked for: every backward
        pass starts from the same database."""
        rev = self._reversed
        if rev is None:
            rev = MotionDatabase([q[::-1] for q in self._pieces], scales=self.scales, m=self.m,
                                 max_cost=self.max_cost,
                                 body_from_database=self.body_from_database,
                                 min_motion=self.min_motion, match_on=self.match_on)
            self._reversed = rev
        rev.reset()
        return rev

    def __getstate__(self) -> dict:
        # (sent to a batch worker without its reversed copy, which it makes when asked)
        return {**self.__dict__, "_reversed": None}

    def __len__(self) -> int:
        return self.n_sequences

    def reset(self) -> None:
        """Forget the last matched scale (start of a new recording): results of one
        recording then do not depend on what was tracked before it."""
        self._near = None
        self._calls = 0

    def match(self, history: np.ndarray) -> tuple[float, float, int] | None:
        """Best match of the last m states (m, 15) over all scaled copies (Eq. 8).

        Returns (mean distance per wing and sample, scale, index of the matched window's
        last sample in the concatenated copies), or None without a database.
        """
        h = np.asarray(history, dtype=float)[-self.m:]
        if len(h) < self.m or not self._valid.any():
            return None
        rows = None
        if self._near is not None and self._calls % self.full_search_every:
            # the wingbeat's speed changes slowly: look near the last matched scale first
            rows = np.flatnonzero(np.abs(np.log(self._scale / self._near)) <= np.log(1.25))
        self._calls += 1
        found = self._match_rows(h, rows)
        if rows is not None and found[0] > self.max_cost:
            found = self._match_rows(h, None)
        self._near = found[1]
        return found

    def _features(self, q: np.ndarray) -> np.ndarray:
        """What a wing is matched on: its quaternion, or its span direction (y column)."""
        q = np.ascontiguousarray(q, dtype=float)
        return q if self.match_on == "quaternion" else wing_spans(q)

    def _match_rows(self, h: np.ndarray, rows) -> tuple[float, float, int]:
        """Eq. 8 over ``rows`` of the scaled copies (all when None), compiled."""
        idx = np.arange(len(self._scale)) if rows is None else np.asarray(rows, np.int64)
        wl, wr = self._wings
        j, cost = best_window(wl, wr, self._features(h[:, 7:11]), self._features(h[:, 11:15]),
                              idx, self._valid, self.match_on == "quaternion")
        if j < 0:
            return float("inf"), float("nan"), -1
        jj = int(idx[j])
        return float(cost / (2 * self.m)), float(self._scale[jj]), jj

    def predict(self, history: np.ndarray) -> tuple[np.ndarray, bool]:
        """Predict the next state from tracked states (>= 2 rows, last one current).

        Returns the prediction and whether the database was used (else constant velocity).
        """
        h = np.asarray(history, dtype=float)
        if len(h) < 2:
            raise InputError(f"Expected at least 2 states to predict from, got {len(h)}")
        cv = constant_velocity(h[-2], h[-1])
        if len(h) < self.m or _still_wings(h[-self.m:], self.min_motion):
            return cv, False
        found = self.match(h)
        if found is None or found[0] > self.max_cost:
            return cv, False
        j = found[2]
        seq = self._seq
        cur = h[-1]
        out = cv.copy()
        out[7:15] = _wings_moved(seq[j, 7:15], seq[j + 1, 7:15], cur[7:15])
        if self.body_from_database:
            # Eqs. 9 and 11, in the body frame so the database fly's heading does not matter
            b0, b1 = _rot(seq[j, 3:7]), _rot(seq[j + 1, 3:7])
            bc = _rot(cur[3:7])
            out[3:7] = (bc * (b0.inv() * b1)).as_quat()[0]
            dT = b0.inv().apply(seq[j + 1, :3] - seq[j, :3])[0]
            out[:3] = cur[:3] + bc.apply(dT)[0]
        return align_state(normalize_state(out), cur), True


def read_pose_csv(path: str | Path) -> np.ndarray:
    """The states (N, 15) of a pose.csv or truth.csv (DESIGN.md columns); NaN rows kept."""
    from .io import read_csv_columns

    cols = read_csv_columns(path, POSE_STATE_COLUMNS, what="pose file")
    return np.column_stack([cols[c] for c in POSE_STATE_COLUMNS])


def default_database(**kw) -> MotionDatabase:
    """The database shipped with flytrack (see ``flytrack/data/prior/README.md``)."""
    root = resources.files("flytrack") / "data" / "prior"
    seqs = [read_pose_csv(Path(str(p))) for p in sorted(root.iterdir(), key=lambda p: p.name)
            if p.name.endswith(".csv")]
    return MotionDatabase(seqs, **kw)


class OwnWingbeats:
    """The prediction from the track's own wingbeats before (past the paper): the last
    ``span_s`` seconds of the states the pass has tracked, but the last ``gap_s``, as a
    motion database, matched and applied as the shipped one is (Eqs. 8-10, on the span).

    A wingbeat repeats: one beat before, the same fly's wing went where it goes now, at
    this frame rate and wingbeat frequency, turning about its span as it does. Predicted
    from the truth's own history (``benchmarks/prediction.py``, three real flights), this
    foresees the wing's rotation about its span 5-6 deg off (median) at 6000 frames/s,
    where the shipped database (the generator's motion) is 7-11 deg off, and 8-11 deg at
    3000 frames/s, where the shipped database is 15-23 and constant velocity 21-32.

    The last ``gap_s`` (shorter than a wingbeat) is left out: a window ending a frame or
    two before the present matches it trivially and says only "constant velocity". The
    copies span ``scales`` (a wingbeat that quickens or slows by a tenth), made by
    normalised linear interpolation of the quaternions (steps of a few degrees: Slerp's to
    about 1e-4). Nothing is predicted before ``min_s`` of history (a wingbeat or more),
    nor for still wings.
    """

    def __init__(self, fps: float, *, m: int = 5, span_s: float = 0.015,
                 gap_s: float = 0.0015, min_s: float = 0.006, max_cost: float = 0.12,
                 scales: Sequence[float] = (0.9, 1.0, 1.1), min_motion: float = 0.05):
        self.m = m
        self.span = max(int(round(span_s * fps)), 1)
        self.gap = max(int(round(gap_s * fps)), m)
        self.min = max(int(round(min_s * fps)), self.gap + 2 * m)
        self.max_cost = max_cost
        self.scales = np.asarray(scales, float)
        self.min_motion = min_motion

    def predict(self, history) -> np.ndarray | None:
        """The next state from the tracked states ``history`` (N, 15), the last one
        current; None where the history is too short for a wingbeat before, the wings are
        still, or nothing in it matches the last ``m`` states within ``max_cost``."""
        h = np.asarray(history[-self.span:], float)
        if len(h) < self.min:
            return None
        recent = h[-self.m:]
        if _still_wings(recent, self.min_motion):
            return None
        past = h[:len(h) - self.gap, 7:15].reshape(-1, 2, 4).copy()
        # each wing's quaternions on one side (continuous), to interpolate
        flip = np.cumprod(np.where(np.sum(past[1:] * past[:-1], axis=2) < 0, -1.0, 1.0),
                          axis=0)
        past[1:] *= flip[:, :, None]
        n = len(past)
        copies, valid = [], []
        for sc in self.scales:
            t = np.linspace(0.0, n - 1.0, max(int(round(sc * (n - 1))) + 1, 2))
            i0 = np.minimum(t.astype(int), n - 2)
            f = (t - i0)[:, None, None]
            q = (1.0 - f) * past[i0] + f * past[i0 + 1]
            copies.append(q / np.linalg.norm(q, axis=2, keepdims=True))
            v = np.zeros(len(t), bool)
            v[self.m - 1:-1] = True  # a window of m ends here and a next sample exists
            valid.append(v)
        seq = np.concatenate(copies)
        valid = np.concatenate(valid)
        j, cost = best_window(wing_spans(seq[:, 0]), wing_spans(seq[:, 1]),
                              wing_spans(np.ascontiguousarray(recent[:, 7:11])),
                              wing_spans(np.ascontiguousarray(recent[:, 11:15])),
                              np.arange(len(seq)), valid, False)
        if j < 0 or cost / (2 * self.m) > self.max_cost:
            return None
        cur = h[-1]
        out = constant_velocity(h[-2], cur)
        out[7:15] = _wings_moved(seq[j].ravel(), seq[j + 1].ravel(), cur[7:15])
        return align_state(normalize_state(out), cur)
