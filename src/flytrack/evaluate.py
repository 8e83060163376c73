"""Accuracy of a track against a reference (the paper's Fig. 9D and Fig. 11 tables).

One code path for every place that reports accuracy (``flytrack demo``, the benchmarks):
r.m.s. errors of body position (% of body length), roll, pitch, yaw, and the wings' stroke
position, deviation and angle of attack (left and right pooled, as the paper averages
them). Angles are differenced on the circle. The angle of attack is scored mid-stroke only
(where the wing moves at more than 30 % of its 95th-percentile stroke rate: it is not
defined for a still wing) and from the first downstroke on, as the paper did.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .kinematics import KINEMATICS_COLUMNS, pose_kinematics
from .model import FlyShape
from .prior import read_pose_csv

__all__ = ["QUANTITIES", "accuracy_table", "compare_kinematics", "evaluate_against_truth",
           "read_kinematics"]

QUANTITIES = ("position_pct_bl", "roll", "pitch", "yaw", "stroke", "deviation", "aoa")


def read_kinematics(path: str | Path) -> dict[str, np.ndarray]:
    """A kinematics.csv (DESIGN.md columns) as arrays; empty cells are NaN."""
    from .io import read_csv_columns

    return read_csv_columns(path, KINEMATICS_COLUMNS, what="kinematics file")


def _wrap(d):
    return (d + 180.0) % 360.0 - 180.0


def _rms(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def compare_kinematics(est: dict, truth: dict, body_length: float) -> dict[str, float]:
    """r.m.s. errors (QUANTITIES) of estimated against true kinematics, matched by frame."""
    frames = np.intersect1d(est["frame"], truth["frame"]).astype(int)
    ie = {int(f): i for i, f in enumerate(est["frame"])}
    it = {int(f): i for i, f in enumerate(truth["frame"])}
    E = {c: np.asarray(est[c])[[ie[f] for f in frames]] for c in KINEMATICS_COLUMNS}
    T = {c: np.asarray(truth[c])[[it[f] for f in frames]] for c in KINEMATICS_COLUMNS}
    res = {"frames": float(len(frames))}
    dp = np.column_stack([E[a] - T[a] for a in ("x", "y", "z")])
    res["position_pct_bl"] = _rms(100 * np.linalg.norm(dp, axis=1) / body_length)
    for a in ("roll", "pitch", "yaw"):
        res[a] = _rms(_wrap(E[f"body_{a}_deg"] - T[f"body_{a}_deg"]))
    worst = 0.0
    for q in ("stroke", "deviation", "aoa"):
        errs = []
        for side in ("left", "right"):
            e = _wrap(E[f"{side}_{q}_deg"] - T[f"{side}_{q}_deg"])
            if q == "aoa":
                st = T[f"{side}_stroke_deg"]
                rate = np.gradient(st) if len(st) > 1 else np.zeros_like(st)
                fin = np.isfinite(rate)
                lim = 0.3 * np.percentile(np.abs(rate[fin]), 95) if fin.any() else np.inf
                first_down = int(np.argmax(rate > lim)) if np.any(rate > lim) else len(e)
                keep = (np.abs(rate) > lim) & (np.arange(len(e)) >= first_down)
                e = np.where(keep, e, np.nan)
            else:
                if np.isfinite(e).any():
                    worst = max(worst, float(np.nanmax(np.abs(e))))
            errs.append(e)
        res[q] = _rms(np.concatenate(errs))
    res["worst_wing_deg"] = worst
    return res


def evaluate_against_truth(track_dir: str | Path, truth: str | Path) -> dict[str, float]:
    """Errors of ``track_dir/kinematics.csv`` against a truth.csv (poses) or kinematics file.

    The body length is the true fly's when a ``synth.json`` lies beside the truth, else the
    tracked shape's (track.h5).
    """
    track_dir, truth = Path(track_dir), Path(truth)
    est = read_kinematics(track_dir / "kinematics.csv")
    length = None
    meta = truth.parent / "synth.json"
    if meta.exists():
        length = FlyShape(**json.loads(meta.read_text())["shape"]).length
        fps = float(json.loads(meta.read_text())["config"]["fps"])
    else:
        fps = None
    if length is None:
        import h5py

        with h5py.File(track_dir / "track.h5") as f:
            length = FlyShape(**json.loads(f.attrs["shape"])).length
            fps = float(f.attrs["fps"])
    with truth.open() as fh:
        header = fh.readline()
    if "qb_w" in header:
        states = read_pose_csv(truth)
        frames = np.genfromtxt(truth, delimiter=",", names=True, usecols=0)["frame"]
        tk = pose_kinematics(states, fps or 1.0, first_frame=int(frames[0]) if len(frames)
                             else 0)
        tk["frame"] = frames.astype(int)
    else:
        tk = read_kinematics(truth)
    return compare_kinematics(est, tk, length)


def accuracy_table(res: dict[str, float], *, limits: dict[str, float] | None = None) -> str:
    """The r.m.s. table as text (paper's synthetic figures beside ours)."""
    paper = {"position_pct_bl": "4.4 (vs manual)", "roll": "6.5 (vs manual)",
             "pitch": "3.2 (vs manual)", "yaw": "3.4 (vs manual)", "stroke": "3.3",
             "deviation": "4.8", "aoa": "17.2"}
    names = {"position_pct_bl": "body position, % BL", "roll": "roll, deg", "pitch": "pitch, deg",
             "yaw": "yaw, deg", "stroke": "stroke position, deg", "deviation": "deviation, deg",
             "aoa": "angle of attack, deg"}
    lines = [f"{'quantity':24s} {'r.m.s.':>8s} {'paper':>16s}" + ("  limit" if limits else "")]
    for q in QUANTITIES:
        lim = "" if not limits or q not in limits else f"  {limits[q]:g}"
        lines.append(f"{names[q]:24s} {res[q]:8.2f} {paper[q]:>16s}{lim}")
    lines.append(f"{'worst wing error, deg':24s} {res['worst_wing_deg']:8.1f}")
    return "\n".join(lines)
