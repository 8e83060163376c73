"""The wingbeat before and after: where a finished track's wing is not where the same
moment of the neighbouring wingbeats puts it (past the paper).

A flying insect's wingbeat repeats: one beat later the wing is, to a few degrees, where it
was. A track that lost a wing for a few frames (a reversal the prediction missed, a wing
two views see along the same lines) has it there far from where the beats before and
after had it at the same phase, while those two agree; and the images, offered that
pose, often prefer it. So the search about the span (span_search.py) fits such a wing,
in a frame two views see, again from its poses one wingbeat before and one after
(near the track's ends, one and two beats on the side that has them), and takes a fit
whose silhouettes overlap the foreground better and whose edges fit no worse.

The wingbeat's period is measured from the track itself, per frame: the shift that best
repeats both wings' stroke positions over a window of two beats (the average magnitude
difference function), so that a take-off's beat that quickens, or another frame rate,
needs no setting; a stretch of a few frames that repeats less (where the track lost a
wing) takes the period of the frames within a beat of it. Where the wings do not beat
(folded, held still) no frame is offered anything.
"""

from __future__ import annotations

import numpy as np

from .kinematics import wing_angles, wing_vectors
from .model import WING_SIDES, WING_SLICES

__all__ = ["local_period", "wingbeat_starts"]


def _row_mean(a: np.ndarray) -> np.ndarray:
    """Mean of each row's finite values (N, W) -> (N,), NaN where a row has none."""
    ok = np.isfinite(a)
    count = ok.sum(axis=1)
    total = np.where(ok, a, 0.0).sum(axis=1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _window_mean(values: np.ndarray, half: int) -> np.ndarray:
    """Mean of the finite values in the window [i - half, i + half] about each i (NaN
    where it holds none)."""
    ok = np.isfinite(values)
    total = np.r_[0.0, np.cumsum(np.where(ok, values, 0.0))]
    count = np.r_[0, np.cumsum(ok)]
    i = np.arange(len(values))
    lo, hi = np.clip(i - half, 0, len(values)), np.clip(i + half + 1, 0, len(values))
    n = count[hi] - count[lo]
    return np.where(n > 0, (total[hi] - total[lo]) / np.maximum(n, 1), np.nan)


def local_period(stroke: np.ndarray, fps: float, *, min_hz: float = 60.0,
                 max_hz: float = 600.0, beats: float = 2.0, max_mismatch: float = 0.4,
                 min_spread_deg: float = 10.0) -> np.ndarray:
    """Per frame, the wingbeat period (frames, int; 0 where the stroke does not repeat).

    ``stroke`` (N, W): the stroke position of each of W wings per frame (rad, NaN where not
    tracked). For each candidate period T, from ``fps / max_hz`` to ``fps / min_hz``
    frames, the mean absolute difference between the stroke at a frame and T frames before
    is averaged over a window of ``beats`` wingbeats (of the period found over the whole
    track) about each frame; the period is the T that minimises it, where that minimum is
    within ``max_mismatch`` of twice the stroke's mean absolute deviation there (what it is
    between unrelated frames) and that deviation at least ``min_spread_deg`` (wings that
    beat, not held still). Elsewhere a frame within a period of such a frame takes that
    frame's, and the others have none: 0.
    """
    stroke = np.asarray(stroke, float)
    if stroke.ndim == 1:
        stroke = stroke[:, None]
    n = len(stroke)
    lo = max(2, int(np.floor(fps / max_hz)))
    hi = min(n // 2, int(np.ceil(fps / min_hz)))
    if hi <= lo:
        return np.zeros(n, int)
    periods = np.arange(lo, hi + 1)

    def diff(T):  # |s(j) - s(j - T)|, the wings' mean, at frame j (NaN for j < T)
        d = np.full(n, np.nan)
        d[T:] = _row_mean(np.abs(stroke[T:] - stroke[:-T]))
        return d

    diffs = [diff(int(T)) for T in periods]
    overall = np.array([d[np.isfinite(d)].mean() if np.isfinite(d).any() else np.inf
                        for d in diffs])
    if not np.isfinite(overall).any():
        return np.zeros(n, int)
    # the track's own period: the shortest shift about as good as the best (its multiples
    # repeat the stroke as well; a period between two whole frames repeats it less well at
    # either), and each frame's sought within a factor 1.5 of it
    fin = overall[np.isfinite(overall)]
    near = np.flatnonzero(overall <= fin.min() + 0.2 * (fin.max() - fin.min()))
    T0 = int(periods[near[0]])
    keep = (periods >= T0 / 1.5) & (periods <= T0 * 1.5)
    periods, diffs = periods[keep], [d for d, k in zip(diffs, keep, strict=True) if k]
    half = max(1, int(round(beats * T0 / 2)))
    # a difference at j compares frames j - T and j: centred on them, the window about
    # frame i holds the differences at i + T / 2 - half .. i + T / 2 + half
    local = np.stack([_window_mean(np.r_[d, np.full(int(T) // 2, np.nan)], half)
                      [int(T) // 2:int(T) // 2 + n] for d, T in zip(diffs, periods, strict=True)])
    centred = stroke - _window_mean(_row_mean(stroke), half)[:, None]
    spread = _window_mean(_row_mean(np.abs(centred)), half)
    filled = np.where(np.isfinite(local), local, np.inf)
    best = np.argmin(filled, axis=0)
    value = filled[best, np.arange(n)]
    good = (np.isfinite(value) & (spread >= np.deg2rad(min_spread_deg))
            & (value <= max_mismatch * 2.0 * spread))
    out = np.where(good, periods[best], 0)
    # a stretch that repeats less (a few frames the track lost) takes the period of the
    # nearest frame that repeats, within a beat of it
    have = np.flatnonzero(good)
    if have.size and not good.all():
        i = np.flatnonzero(~good)
        right = np.clip(np.searchsorted(have, i), 0, have.size - 1)
        left = np.clip(right - 1, 0, have.size - 1)
        near = np.where(np.abs(have[left] - i) <= np.abs(have[right] - i), have[left],
                        have[right])
        carried = np.abs(near - i) <= out[near]
        out[i[carried]] = out[near[carried]]
    return out


def wingbeat_starts(state: np.ndarray, usable: np.ndarray, fps: float, *,
                    agree_deg: float = 20.0, min_deg: float = 20.0
                    ) -> dict[tuple[int, str], list[np.ndarray]]:
    """Per (row, wing), the wing's orientations (wing -> body quaternions) one wingbeat
    before and one after that row (near the track's ends, one and two beats on the side
    that has them), where those two point its span within ``agree_deg`` of each other and
    both more than ``min_deg`` from the track's: the starts the search fits it again from
    (see the module).

    ``state`` (N, 15): a finished track's poses in frame order (consecutive frames);
    ``usable`` (N,) bool: its rows fitted (not predicted or lost), the only ones read or
    offered anything.
    """
    state = np.asarray(state, float)
    usable = np.asarray(usable, bool) & np.all(np.isfinite(state), axis=1)
    n = len(state)
    out: dict[tuple[int, str], list[np.ndarray]] = {}
    if usable.sum() < 8:
        return out
    stroke = np.full((n, len(WING_SIDES)), np.nan)
    spans = {}
    for w, side in enumerate(WING_SIDES):
        q = state[:, WING_SLICES[side]]
        stroke[usable, w] = wing_angles(q[usable], side)[:, 0]
        spans[side] = wing_vectors(q, side)[0]
    period = local_period(stroke, fps)
    rows = np.flatnonzero(usable & (period > 0))
    T = period[rows]
    # the beats either side, or where there is none (a track's first and last beats) the
    # two beats on the side that has them
    pairs = [(rows - T, rows + T), (rows - T, rows - 2 * T), (rows + T, rows + 2 * T)]
    cos_agree, cos_min = np.cos(np.deg2rad(agree_deg)), np.cos(np.deg2rad(min_deg))
    for side in WING_SIDES:
        u = spans[side]
        done = np.zeros(len(rows), bool)
        for p, q in pairs:
            have = ~done & (p >= 0) & (p < n) & (q >= 0) & (q < n)
            have[have] &= usable[p[have]] & usable[q[have]]
            r, jp, jq = rows[have], p[have], q[have]
            agree = np.einsum("ij,ij->i", u[jp], u[jq]) >= cos_agree
            odd = (agree & (np.einsum("ij,ij->i", u[r], u[jp]) < cos_min)
                   & (np.einsum("ij,ij->i", u[r], u[jq]) < cos_min))
            for i, a, b in zip(r[odd], jp[odd], jq[odd], strict=True):
                out[(int(i), side)] = [state[a, WING_SLICES[side]].copy(),
                                       state[b, WING_SLICES[side]].copy()]
            done |= have  # the first pair the track has decides
    return out
