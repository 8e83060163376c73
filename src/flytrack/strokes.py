"""Wing strokes: reversals, the per-stroke table and the summary of a flight.

A stroke (one wingbeat) runs from a dorsal reversal to the next: the wing's most backward
position (stroke position ``theta`` at a minimum; ``theta`` is forward positive), through
the downstroke to the ventral reversal (``theta`` at a maximum) and back through the
upstroke. Reversals are the prominent extrema of stroke position, placed between frames by
a parabola through the extreme sample and its neighbours, so that frequencies and
amplitudes are not quantised by the frame rate. Nothing here assumes a wingbeat frequency:
extrema are kept by prominence relative to the wing's own range of motion.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import signal

from .kinematics import finite_runs, wing_span_vectors

__all__ = ["STROKE_COLUMNS", "Reversals", "find_reversals", "flight_summary", "stroke_table"]

STROKE_COLUMNS = (
    "stroke", "wing", "start_frame", "end_frame", "start_s", "end_s", "ventral_reversal_s",
    "downstroke_ms", "upstroke_ms", "frequency_hz", "amplitude_deg", "deviation_mean_deg",
    "deviation_range_deg", "aoa_mid_downstroke_deg", "aoa_mid_upstroke_deg",
    "amplitude_lr_diff_deg", "frequency_lr_diff_hz", "deviation_mean_lr_diff_deg",
    "dorsal_wing_angle_min_deg",
)


@dataclass(frozen=True)
class Reversals:
    """Stroke reversals of one wing, in (fractional) sample indices of the series."""

    index: np.ndarray  # (R,) float, increasing
    kind: np.ndarray  # (R,) +1 ventral (maximum of stroke position), -1 dorsal (minimum)
    value: np.ndarray  # (R,) stroke position at the reversal, degrees


def _refine(x: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parabolic sub-sample position and value of extrema at integer indices i."""
    i = np.asarray(i, int)
    inner = (i > 0) & (i < len(x) - 1)
    off = np.zeros(len(i))
    val = x[i].astype(float)
    j = i[inner]
    a, b, c = x[j - 1], x[j], x[j + 1]
    den = a - 2 * b + c
    with np.errstate(invalid="ignore", divide="ignore"):
        o = np.where(np.abs(den) > 1e-12, 0.5 * (a - c) / den, 0.0)
    o = np.clip(o, -0.5, 0.5)
    off[inner] = o
    val[inner] = b - 0.25 * (a - c) * o
    return i + off, val


def _flap_onset(seg: np.ndarray, first: tuple[int, int], prom: float, tol: float
                ) -> int | None:
    """Where wings held still at the back start their first downstroke, or None.

    Before the first flap the wing rests near its dorsal position, which is no extremum.
    When the first reversal found is ventral and at least three samples before it rest
    within ``tol`` of their minimum, the last of them starts the first stroke.
    """
    i, k = first
    if k != 1 or i < 3:
        return None
    pre = seg[:i]
    m = float(pre.min())
    if seg[i] - m < prom:
        return None
    # measured wings at rest jitter: widen the tolerance to the jitter of the low samples
    low = pre[pre <= m + 0.1 * (seg[i] - m)]
    if len(low) >= 5:
        d2 = np.abs(np.diff(low, 2))
        tol = max(tol, 4 * 1.4826 * float(np.median(d2)) / np.sqrt(6))
    near = np.flatnonzero(pre <= m + tol)
    if len(near) < 3:
        return None
    return int(near[-1])


def find_reversals(stroke_deg, *, min_range_deg: float = 20.0,
                   prominence: float = 0.3) -> Reversals:
    """Dorsal and ventral reversals of a stroke position series (degrees, NaN = gap).

    Each run of finite samples is searched on its own. An extremum counts when its
    prominence exceeds ``prominence`` times the run's robust range of motion (5th to 95th
    percentile); a run moving less than ``min_range_deg`` has no strokes. Reversals
    alternate: of two extrema of one kind in a row the more extreme is kept.
    """
    x = np.asarray(stroke_deg, dtype=float)
    idx, kind, val = [], [], []
    for a, b in finite_runs(np.isfinite(x)):
        seg = x[a:b]
        if len(seg) < 5:
            continue
        lo, hi = np.percentile(seg, [5, 95])
        if hi - lo < min_range_deg:
            continue
        prom = prominence * (hi - lo)
        mx, _ = signal.find_peaks(seg, prominence=prom)
        mn, _ = signal.find_peaks(-seg, prominence=prom)
        ev = sorted([(int(i), 1) for i in mx] + [(int(i), -1) for i in mn])
        kept: list[tuple[int, int]] = []
        for i, k in ev:
            if kept and kept[-1][1] == k:
                j = kept[-1][0]
                if k * seg[i] > k * seg[j]:
                    kept[-1] = (i, k)
                continue
            kept.append((i, k))
        if not kept:
            continue
        ii = np.array([i for i, _ in kept])
        pos, v = _refine(seg, ii)
        onset = _flap_onset(seg, kept[0], prom, 0.005 * (hi - lo))
        if onset is not None:
            kept.insert(0, (onset, -1))
            pos, v = np.concatenate([[onset], pos]), np.concatenate([[seg[onset]], v])
        idx.append(pos + a)
        kind.append(np.array([k for _, k in kept]))
        val.append(v)
    if not idx:
        return Reversals(np.zeros(0), np.zeros(0, int), np.zeros(0))
    return Reversals(np.concatenate(idx), np.concatenate(kind), np.concatenate(val))


def _wing_strokes(kin: dict, side: str, fps: float) -> list[dict]:
    """Per-stroke rows of one wing (without the left-right columns)."""
    st = np.asarray(kin[f"{side}_stroke_deg"], float)
    dev = np.asarray(kin[f"{side}_deviation_deg"], float)
    aoa = np.asarray(kin[f"{side}_aoa_deg"], float)
    frame0 = float(kin["frame"][0]) if len(kin["frame"]) else 0.0
    rev = find_reversals(st)
    samples = np.arange(len(aoa))
    rows = []
    dors = np.flatnonzero(rev.kind == -1)
    for a, b in zip(dors[:-1], dors[1:], strict=True):
        if b - a != 2 or rev.kind[a + 1] != 1:
            continue  # a gap broke the stroke
        i0, iv, i1 = rev.index[a], rev.index[a + 1], rev.index[b]
        seg = slice(int(np.ceil(i0)), int(np.floor(i1)) + 1)
        if not np.all(np.isfinite(st[seg])):
            continue
        d = dev[seg]
        rows.append({
            "wing": side,
            "i0": i0, "i1": i1,
            "start_frame": int(round(frame0 + i0)), "end_frame": int(round(frame0 + i1)),
            "start_s": (frame0 + i0) / fps, "end_s": (frame0 + i1) / fps,
            "ventral_reversal_s": (frame0 + iv) / fps,
            "downstroke_ms": 1e3 * (iv - i0) / fps, "upstroke_ms": 1e3 * (i1 - iv) / fps,
            "frequency_hz": fps / (i1 - i0),
            "amplitude_deg": rev.value[a + 1] - min(rev.value[a], rev.value[b]),
            "deviation_mean_deg": float(np.nanmean(d)) if np.isfinite(d).any() else np.nan,
            "deviation_range_deg": float(np.nanmax(d) - np.nanmin(d))
            if np.isfinite(d).any() else np.nan,
            # NaN outside the series or next to a missing sample
            "aoa_mid_downstroke_deg": float(np.interp(0.5 * (i0 + iv), samples, aoa,
                                                      left=np.nan, right=np.nan)),
            "aoa_mid_upstroke_deg": float(np.interp(0.5 * (iv + i1), samples, aoa,
                                                    left=np.nan, right=np.nan)),
        })
    return rows


def _dorsal_min_angle(kin: dict, at: float, half_window: float) -> float:
    """Smallest angle (deg) between the two wings' spans within a window around index at."""
    n = len(kin["frame"])
    a, b = max(0, int(np.floor(at - half_window))), min(n, int(np.ceil(at + half_window)) + 1)
    if b <= a:
        return float("nan")
    u = {}
    for side, name in (("left", "left_wing"), ("right", "right_wing")):
        th = np.deg2rad(np.asarray(kin[f"{side}_stroke_deg"][a:b], float))
        ph = np.deg2rad(np.asarray(kin[f"{side}_deviation_deg"][a:b], float))
        u[side] = wing_span_vectors(th, ph, name)
    c = np.clip(np.sum(u["left"] * u["right"], axis=1), -1.0, 1.0)
    ang = np.degrees(np.arccos(c))
    return float(np.nanmin(ang)) if np.isfinite(ang).any() else float("nan")


def stroke_table(kin: dict, fps: float) -> list[dict]:
    """Per stroke and wing (STROKE_COLUMNS) from kinematics columns (DESIGN.md names).

    Left and right strokes are paired when their dorsal reversals are less than half a
    stroke apart; a pair shares its stroke number and its left-right differences (left
    minus right). ``dorsal_wing_angle_min_deg`` is the smallest angle between the two
    wings' spans within a quarter stroke of the pair's dorsal reversal: how close the
    wings come to a clap.
    """
    left, right = _wing_strokes(kin, "left", fps), _wing_strokes(kin, "right", fps)
    rows: list[dict] = []
    i = j = 0
    number = 0
    while i < len(left) or j < len(right):
        number += 1
        lt = left[i] if i < len(left) else None
        rt = right[j] if j < len(right) else None
        if lt is not None and rt is not None:
            dur = min(lt["i1"] - lt["i0"], rt["i1"] - rt["i0"])
            if abs(lt["i0"] - rt["i0"]) < 0.5 * dur:
                pair = {
                    "amplitude_lr_diff_deg": lt["amplitude_deg"] - rt["amplitude_deg"],
                    "frequency_lr_diff_hz": lt["frequency_hz"] - rt["frequency_hz"],
                    "deviation_mean_lr_diff_deg": lt["deviation_mean_deg"]
                    - rt["deviation_mean_deg"],
                    "dorsal_wing_angle_min_deg": _dorsal_min_angle(
                        kin, 0.5 * (lt["i0"] + rt["i0"]), 0.25 * dur),
                }
                rows += [{**lt, **pair, "stroke": number}, {**rt, **pair, "stroke": number}]
                i += 1
                j += 1
                continue
            alone = lt if lt["i0"] < rt["i0"] else rt
        else:
            alone = lt if lt is not None else rt
        if alone is lt:
            i += 1
        else:
            j += 1
        rows.append({**alone, "stroke": number, "amplitude_lr_diff_deg": np.nan,
                     "frequency_lr_diff_hz": np.nan, "deviation_mean_lr_diff_deg": np.nan,
                     "dorsal_wing_angle_min_deg": np.nan})
    for r in rows:
        r.pop("i0")
        r.pop("i1")
    return rows


def _steady_start(strokes: list[dict]) -> float | None:
    """Start time (s) of the first stroke from which every stroke is steady, or None.

    Steady: frequency within 5 % and amplitude within 10 % of the medians of the last
    third of the strokes (at least three). Strokes of both wings, in order of start.
    """
    if len(strokes) < 6:
        return None
    s = sorted(strokes, key=lambda r: r["start_s"])
    f = np.array([r["frequency_hz"] for r in s])
    a = np.array([r["amplitude_deg"] for r in s])
    tail = slice(-max(3, len(s) // 3), None)
    ok = (np.abs(f / np.median(f[tail]) - 1) <= 0.05) & (np.abs(a / np.median(a[tail]) - 1)
                                                          <= 0.10)
    bad = np.flatnonzero(~ok)
    first = 0 if not len(bad) else int(bad[-1]) + 1
    return s[first]["start_s"] if first < len(s) else None


def flight_summary(kin: dict, strokes: list[dict], fps: float) -> dict:
    """Mean wingbeat frequency and amplitude, body speed and time to steady flight."""
    t = np.asarray(kin["time_s"], float)
    pos = np.column_stack([np.asarray(kin[c], float) for c in ("x", "y", "z")])
    if len(pos) >= 2:
        v = np.gradient(pos, axis=0) * fps
        speed = np.linalg.norm(v, axis=1)
    else:
        speed = np.full(len(pos), np.nan)
    fin = np.isfinite(speed)
    out: dict = {
        "frames": int(len(t)),
        "fps": float(fps),
        "duration_s": float(len(t) / fps),
        "tracked_frames": int(np.all(np.isfinite(pos), axis=1).sum()),
        "strokes_left": sum(r["wing"] == "left" for r in strokes),
        "strokes_right": sum(r["wing"] == "right" for r in strokes),
        "wingbeat_frequency_hz": None, "stroke_amplitude_deg": None,
        "body_speed_mean_mm_s": float(np.mean(speed[fin])) if fin.any() else None,
        "body_speed_max_mm_s": float(np.max(speed[fin])) if fin.any() else None,
        "first_stroke_s": None, "time_to_steady_flight_s": None,
    }
    if strokes:
        out["wingbeat_frequency_hz"] = float(np.mean([r["frequency_hz"] for r in strokes]))
        out["stroke_amplitude_deg"] = float(np.mean([r["amplitude_deg"] for r in strokes]))
        first = min(r["start_s"] for r in strokes)
        out["first_stroke_s"] = float(first)
        steady = _steady_start(strokes)
        if steady is not None:
            out["time_to_steady_flight_s"] = float(steady - first)
    elif len(t):
        warnings.warn("no complete wingbeat found (fewer frames than one wingbeat, or the "
                      "wings do not flap): the stroke table is empty", stacklevel=2)
    return out
