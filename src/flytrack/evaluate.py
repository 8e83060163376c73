"""Accuracy of a track against a reference (the paper's Fig. 9D and Fig. 11 tables).

One code path for every place that reports accuracy (``flytrack evaluate``, ``flytrack
demo``, the benchmarks): r.m.s. errors of body position (% of body length), roll, pitch,
yaw, and the wings' stroke position, deviation and angle of attack (left and right pooled,
as the paper averages them). Angles are differenced on the circle. The angle of attack is
scored mid-stroke only (where the wing moves at more than 30 % of its 95th-percentile
stroke rate: it is not defined for a still wing) and from the first downstroke on, as the
paper did.

The reference is a synthetic recording's truth.csv, another pose.csv (a manual
digitization of the model), a kinematics.csv, or a DLTdv ``*xyzpts.csv`` of the six
landmarks. Against landmarks both sides are measured the same way, from landmarks: the
track's (smoothed) poses give its model's landmarks, so the errors are not those of two
different definitions of the body axis; the angle of attack is then not scored.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .io import atomic_path, check_outputs, write_table
from .kinematics import KINEMATICS_COLUMNS, landmark_kinematics, pose_kinematics, smooth_poses
from .model import LANDMARKS, FlyModel, FlyShape

__all__ = ["ERROR_COLUMNS", "EVALUATION_OUTPUTS", "QUANTITIES", "accuracy_table",
           "flag_line", "flag_scores",
           "compare_kinematics", "evaluate_against_truth", "evaluate_track", "frame_errors",
           "read_kinematics", "read_reference", "read_xyzpts", "write_evaluation"]

QUANTITIES = ("position_pct_bl", "roll", "pitch", "yaw", "stroke", "deviation", "aoa")
ERROR_COLUMNS = ("frame", "position_pct_bl", "roll_deg", "pitch_deg", "yaw_deg",
                 "left_stroke_deg", "right_stroke_deg", "left_deviation_deg",
                 "right_deviation_deg", "left_aoa_deg", "right_aoa_deg")
EVALUATION_OUTPUTS = ("errors.csv", "errors.png", "evaluation.json")


def read_kinematics(path: str | Path) -> dict[str, np.ndarray]:
    """A kinematics.csv (DESIGN.md columns) as arrays; empty cells are NaN."""
    from .io import read_csv_columns

    return read_csv_columns(path, KINEMATICS_COLUMNS, what="kinematics file")


def read_xyzpts(path: str | Path) -> dict[str, np.ndarray]:
    """The six landmarks (name -> (N, 3)) of a DLTdv ``*xyzpts.csv``, one row a frame.

    Columns ``pt{i}_X, pt{i}_Y, pt{i}_Z``, points in the order head, tail, left_hinge,
    left_tip, right_hinge, right_tip; NaN (or empty) where a point was not digitized.
    """
    from .io import read_csv_columns

    cols = [f"pt{i + 1}_{a}" for i in range(len(LANDMARKS)) for a in "XYZ"]
    c = read_csv_columns(path, cols, what="xyzpts file (DLTdv, six points: "
                         + ", ".join(LANDMARKS) + ")")
    return {name: np.column_stack([c[f"pt{i + 1}_{a}"] for a in "XYZ"])
            for i, name in enumerate(LANDMARKS)}


def _wrap(d):
    return (d + 180.0) % 360.0 - 180.0


def _rms(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def frame_errors(est: dict, truth: dict, body_length: float) -> dict[str, np.ndarray]:
    """Signed per-frame errors (ERROR_COLUMNS) of estimated minus true kinematics.

    Frames are matched by number. The angle of attack is masked (NaN) where it is not
    scored (see the module's docstring).
    """
    frames = np.intersect1d(np.asarray(est["frame"]).astype(int),
                            np.asarray(truth["frame"]).astype(int))
    ie = {int(f): i for i, f in enumerate(est["frame"])}
    it = {int(f): i for i, f in enumerate(truth["frame"])}
    E = {c: np.asarray(est[c], float)[[ie[f] for f in frames]] for c in KINEMATICS_COLUMNS}
    T = {c: np.asarray(truth[c], float)[[it[f] for f in frames]] for c in KINEMATICS_COLUMNS}
    out = {"frame": frames}
    dp = np.column_stack([E[a] - T[a] for a in ("x", "y", "z")])
    out["position_pct_bl"] = 100 * np.linalg.norm(dp, axis=1) / body_length
    for a in ("roll", "pitch", "yaw"):
        out[f"{a}_deg"] = _wrap(E[f"body_{a}_deg"] - T[f"body_{a}_deg"])
    for q in ("stroke", "deviation", "aoa"):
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
            out[f"{side}_{q}_deg"] = e
    return out


def _table(err: dict[str, np.ndarray]) -> dict[str, float]:
    res = {"frames": float(len(err["frame"])),
           "position_pct_bl": _rms(err["position_pct_bl"])}
    for a in ("roll", "pitch", "yaw"):
        res[a] = _rms(err[f"{a}_deg"])
    for q in ("stroke", "deviation", "aoa"):
        res[q] = _rms(np.concatenate([err[f"left_{q}_deg"], err[f"right_{q}_deg"]]))
    wing = np.concatenate([np.abs(err[f"{s}_{q}_deg"]) for s in ("left", "right")
                           for q in ("stroke", "deviation")])
    res["worst_wing_deg"] = float(np.nanmax(wing)) if np.isfinite(wing).any() else 0.0
    res["scored_frames"] = float(np.isfinite(err["position_pct_bl"]).sum())
    return res


def compare_kinematics(est: dict, truth: dict, body_length: float) -> dict[str, float]:
    """r.m.s. errors (QUANTITIES) of estimated against true kinematics, matched by frame."""
    return _table(frame_errors(est, truth, body_length))


def flag_scores(track_dir: str | Path, truth_kinematics: str | Path) -> dict[str, int]:
    """How well a track's statuses tell its wrong frames from its right ones.

    A frame is wrong when either wing's stroke or deviation is more than 30 deg off the
    truth, or the body roll more than 20 deg (raw errors of kinematics.csv; a frame not
    scored counts as wrong); flagged when its pose.csv status is not ``ok``. Returns the
    counts ``frames``, ``wrong``, ``wrong_flagged``, ``right_flagged``.
    """
    from .io import read_csv_columns

    track_dir = Path(track_dir)
    pose = read_csv_columns(track_dir / "pose.csv", ("frame",), what="pose file",
                            text=("status",))
    status = dict(zip(pose["frame"].astype(int).tolist(), pose["status"], strict=True))
    est, truth = read_kinematics(track_dir / "kinematics.csv"), read_kinematics(truth_kinematics)
    ie = {int(f): i for i, f in enumerate(est["frame"])}
    it = {int(f): i for i, f in enumerate(truth["frame"])}
    frames = sorted(set(status) & set(ie) & set(it))
    wrong = np.zeros(len(frames), bool)
    for key, limit in [(f"{s}_{q}_deg", 30.0) for s in ("left", "right")
                       for q in ("stroke", "deviation")] + [("body_roll_deg", 20.0)]:
        e = _wrap(np.asarray(est[key])[[ie[f] for f in frames]]
                  - np.asarray(truth[key])[[it[f] for f in frames]])
        wrong |= ~(np.abs(e) <= limit)
    flagged = np.array([status[f] != "ok" for f in frames], bool)
    return {"frames": len(frames), "wrong": int(wrong.sum()),
            "wrong_flagged": int((wrong & flagged).sum()),
            "right_flagged": int((~wrong & flagged).sum())}


def flag_line(scores: list[dict]) -> str:
    """Pooled recall and false alarms of :func:`flag_scores` results, as one line."""
    n = sum(s["frames"] for s in scores)
    w = sum(s["wrong"] for s in scores)
    wf = sum(s["wrong_flagged"] for s in scores)
    rf = sum(s["right_flagged"] for s in scores)
    false = f"{rf / (n - w):.1%}" if n > w else "none"
    caught = (f"{wf / w:.1%} of them flagged (at least 95 % wanted)" if w
              else "none to flag")
    return (f"flags: {w} of {n} frames wrong; {caught}, {false} of the right ones "
            "(at most 10 %)")


def _header(path: Path) -> list[str]:
    from .io import read_csv_rows

    rows = read_csv_rows(path, what="the reference")
    return [c.strip() for c in rows[0]] if rows else []


def read_reference(path: str | Path, *, fps: float, up=(0.0, 0.0, 1.0)
                   ) -> tuple[str, dict]:
    """A reference file's kind and its content.

    ``("poses", kinematics)`` for a truth.csv or pose.csv (unsmoothed kinematics of its
    poses), ``("kinematics", kinematics)`` for a kinematics.csv, ``("landmarks", points)``
    for a DLTdv xyzpts file (one row a frame). ``up`` is the track's.
    """
    from .analysis import read_track

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file; expected a truth.csv, pose.csv, "
                             "kinematics.csv or DLTdv xyzpts.csv")
    head = _header(path)
    if "qb_w" in head:
        poses = read_track(path, fps=fps, up=up)
        kin = pose_kinematics(poses.state, fps, first_frame=int(poses.frames[0]),
                              up=poses.up)
        kin["frame"] = poses.frames
        return "poses", kin
    if "left_stroke_deg" in head:
        return "kinematics", read_kinematics(path)
    if "pt1_X" in head:
        return "landmarks", read_xyzpts(path)
    raise RecordingError(f"{path}: not a reference; expected the columns of a pose.csv "
                         "(qb_w ...), a kinematics.csv (left_stroke_deg ...) or a DLTdv "
                         f"xyzpts.csv (pt1_X ...), got {', '.join(head[:4])} ...")


def _track_meta(track_dir: Path) -> tuple[float, FlyShape, tuple, dict]:
    import h5py

    h5 = track_dir / "track.h5"
    if not h5.exists():
        raise RecordingError(f"{h5}: no such file; expected the output folder of a track")
    with h5py.File(h5, "r") as f:
        fps = float(f.attrs["fps"])
        shape = FlyShape(**json.loads(f.attrs["shape"]))
        up = tuple(json.loads(f.attrs["up"])) if "up" in f.attrs else (0.0, 0.0, 1.0)
    smoothing = {}
    summ = track_dir / "summary.json"
    if summ.exists():
        smoothing = json.loads(summ.read_text()).get("smoothing") or {}
    return fps, shape, up, smoothing


def evaluate_track(track_dir: str | Path, truth: str | Path, *, first_frame: int = 0
                   ) -> tuple[dict[str, float], dict[str, np.ndarray], str]:
    """r.m.s. table, per-frame errors and the reference's kind for a track folder.

    The body length is the true fly's when a ``synth.json`` lies beside the reference, the
    median digitized head-tail distance for landmarks, else the tracked shape's.
    """
    from .analysis import read_track

    track_dir, truth = Path(track_dir), Path(truth)
    fps, shape, up, smoothing = _track_meta(track_dir)
    kind, ref = read_reference(truth, fps=fps, up=up)
    length = shape.length
    meta = truth.parent / "synth.json"
    if meta.exists():
        length = FlyShape(**json.loads(meta.read_text())["shape"]).length
    if kind == "landmarks":
        d = np.linalg.norm(ref["head"] - ref["tail"], axis=1)
        if not np.isfinite(d).any():
            raise RecordingError(f"{truth}: no frame has both head and tail digitized")
        length = float(np.nanmedian(d))
        ref = landmark_kinematics(ref, fps, first_frame=first_frame, up=up)
        poses = read_track(track_dir)
        state = poses.state
        if smoothing:
            state = smooth_poses(state, fps, wing_cutoff_hz=smoothing["wing_cutoff_hz"],
                                 body_cutoff_hz=smoothing["body_cutoff_hz"])
        est = landmark_kinematics(FlyModel(shape).landmarks(state), fps,
                                  first_frame=int(poses.frames[0]), up=up)
    else:
        est = read_kinematics(track_dir / "kinematics.csv")
    err = frame_errors(est, ref, length)
    if not len(err["frame"]):
        raise RecordingError(f"{truth}: no frame in common with the track in {track_dir}")
    table = _table(err)
    table["body_length_mm"] = length
    return table, err, kind


def evaluate_against_truth(track_dir: str | Path, truth: str | Path) -> dict[str, float]:
    """The r.m.s. table of :func:`evaluate_track` (what the benchmarks and demo print)."""
    return evaluate_track(track_dir, truth)[0]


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
        v = res[q]
        cell = f"{v:8.2f}" if np.isfinite(v) else f"{'n/a':>8s}"
        lines.append(f"{names[q]:24s} {cell} {paper[q]:>16s}{lim}")
    lines.append(f"{'worst wing error, deg':24s} {res['worst_wing_deg']:8.1f}")
    return "\n".join(lines)


def _histograms(err: dict[str, np.ndarray], table: dict[str, float], path: Path) -> None:
    """The error histograms of the paper's Fig. 11C, one panel a quantity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("position_pct_bl", ["position_pct_bl"], "body position error (% BL)"),
              ("roll", ["roll_deg"], "roll error (deg)"),
              ("pitch", ["pitch_deg"], "pitch error (deg)"),
              ("yaw", ["yaw_deg"], "yaw error (deg)"),
              ("stroke", ["left_stroke_deg", "right_stroke_deg"], "stroke position error (deg)"),
              ("deviation", ["left_deviation_deg", "right_deviation_deg"],
               "deviation error (deg)"),
              ("aoa", ["left_aoa_deg", "right_aoa_deg"], "angle of attack error (deg)")]
    fig, axes = plt.subplots(2, 4, figsize=(10, 4.8), constrained_layout=True)
    for ax, (q, cols, label) in zip(axes.flat, panels, strict=False):
        x = np.concatenate([err[c] for c in cols])
        x = x[np.isfinite(x)]
        if x.size:
            ax.hist(x, bins=40, color="0.35")
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("frames", fontsize=8)
        rms = table[q]
        ax.set_title(f"r.m.s. {rms:.2f}" if np.isfinite(rms) else "not scored", fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[-1].axis("off")
    fig.suptitle(f"tracking errors over {int(table['scored_frames'])} frames", fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=150)
    plt.close(fig)


def write_evaluation(track_dir: str | Path, truth: str | Path, *, out: str | Path | None = None,
                     first_frame: int = 0, overwrite: bool = False) -> dict[str, float]:
    """Evaluate a track and write errors.csv, errors.png and evaluation.json into ``out``
    (by default the track folder); return the r.m.s. table."""
    track_dir = Path(track_dir)
    out = Path(out) if out is not None else track_dir
    check_outputs(out, EVALUATION_OUTPUTS, overwrite=overwrite)
    table, err, kind = evaluate_track(track_dir, truth, first_frame=first_frame)
    out.mkdir(parents=True, exist_ok=True)
    write_table(out / "errors.csv", ERROR_COLUMNS, err)
    _histograms(err, table, out / "errors.png")
    doc = {"reference": str(truth), "reference_kind": kind,
           "rms": {k: (v if np.isfinite(v) else None) for k, v in table.items()}}
    with atomic_path(out / "evaluation.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
    return table
