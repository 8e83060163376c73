"""From a track's pose.csv to what a biologist publishes: kinematics.csv, strokes.csv and
summary.json (``flytrack kinematics OUT``, also run at the end of ``flytrack track``).

Lost frames (status ``lost``, empty cells, or frames missing from pose.csv) are gaps: they
stay empty in every output and nothing is interpolated across them.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import RecordingError
from .io import POSE_COLUMNS, atomic_path, check_outputs, read_csv_columns, write_table
from .kinematics import KINEMATICS_COLUMNS, pose_kinematics, smooth_poses
from .model import FlyShape
from .strokes import STROKE_COLUMNS, flight_summary, stroke_table

__all__ = ["KINEMATICS_OUTPUTS", "TrackPoses", "file_checksum", "kinematics_from_poses",
           "read_strokes", "recording_checksums",
           "read_track", "run_kinematics"]

KINEMATICS_OUTPUTS = ("kinematics.csv", "strokes.csv", "summary.json", "kinematics.h5")
#: strokes.csv: the stroke table, and how many of the stroke's frames are flagged
STROKES_FILE_COLUMNS = STROKE_COLUMNS + ("flagged_frames",)
_STATES = POSE_COLUMNS[2:]


@dataclass
class TrackPoses:
    """The poses of a track on a gap-free frame grid (missing or lost frames are NaN)."""

    frames: np.ndarray  # (N,) int, consecutive
    state: np.ndarray  # (N, 15)
    fps: float
    up: tuple[float, float, float]
    shape: FlyShape


def read_track(out: str | Path, *, fps: float | None = None, up=None) -> TrackPoses:
    """The poses of ``out/pose.csv`` (or a pose.csv file itself), with rate, up and shape.

    The frame rate, up direction and shape come from ``track.h5`` beside it when there is
    one; ``fps`` and ``up`` given here win. Without either, the rate is read from the
    time_s column.
    """
    out = Path(out)
    pose = out / "pose.csv" if out.is_dir() else out
    if not pose.exists():
        raise RecordingError(f"{pose}: no such file; expected the pose.csv of a track")
    cols = read_csv_columns(pose, POSE_COLUMNS, what="pose file", optional_text=("status",))
    status = cols.get("status")
    meta = track_meta(pose.parent)
    shape = FlyShape(**meta["shape"]) if "shape" in meta else FlyShape()
    h5_fps = meta.get("fps")
    h5_up = tuple(float(v) for v in meta["up"]) if "up" in meta else None
    frames = cols["frame"]
    if len(frames) == 0:
        raise RecordingError(f"{pose}: no rows; expected one row per tracked frame")
    if not np.all(np.isfinite(frames)) or np.any(frames != np.round(frames)):
        raise RecordingError(f"{pose}: the frame column must hold whole numbers")
    frames = frames.astype(int)
    if np.any(np.diff(frames) <= 0):
        raise RecordingError(f"{pose}: frames must increase from row to row")
    fps = fps or h5_fps
    if fps is None:
        dt = np.diff(cols["time_s"]) / np.diff(frames) if len(frames) > 1 else np.array([])
        dt = dt[np.isfinite(dt)]
        if not len(dt) or not np.median(dt) > 0:
            raise RecordingError(f"{pose}: cannot tell the frame rate from time_s; pass --fps")
        fps = float(1.0 / np.median(dt))
    grid = np.arange(frames[0], frames[-1] + 1)
    state = np.full((len(grid), 15), np.nan)
    rows = np.column_stack([cols[c] for c in _STATES])
    if status is not None:
        rows[np.array([s == "lost" for s in status], bool)] = np.nan
    state[frames - frames[0]] = rows
    return TrackPoses(grid, state, float(fps), tuple(up or h5_up or (0.0, 0.0, 1.0)), shape)


def kinematics_from_poses(poses: TrackPoses, *, wing_cutoff_hz: float = 1000.0,
                          body_cutoff_hz: float = 250.0, smooth: bool = True
                          ) -> dict[str, np.ndarray]:
    """kinematics.csv columns of a track, smoothed (zero-phase Butterworth) unless asked."""
    state = poses.state
    if smooth:
        state = smooth_poses(state, poses.fps, wing_cutoff_hz=wing_cutoff_hz,
                             body_cutoff_hz=body_cutoff_hz)
    kin = pose_kinematics(state, poses.fps, first_frame=int(poses.frames[0]), up=poses.up)
    kin["frame"] = poses.frames
    return kin


def run_kinematics(out: str | Path, *, fps: float | None = None, up=None,
                   wing_cutoff_hz: float = 1000.0, body_cutoff_hz: float = 250.0,
                   smooth: bool = True, overwrite: bool = False,
                   poses: TrackPoses | None = None) -> dict:
    """Write kinematics.csv, strokes.csv and summary.json into track folder ``out``.

    Returns the summary. Warnings (runs too short to smooth, no wingbeat) are not issued
    but collected into the summary's ``warnings`` list, for the caller to show.
    """
    out = Path(out)
    check_outputs(out, KINEMATICS_OUTPUTS, overwrite=overwrite)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        poses = poses or read_track(out, fps=fps, up=up)
        kin = kinematics_from_poses(poses, wing_cutoff_hz=wing_cutoff_hz,
                                    body_cutoff_hz=body_cutoff_hz, smooth=smooth)
        strokes = stroke_table(kin, poses.fps)
        summary = flight_summary(kin, strokes, poses.fps)
    messages = [str(w.message) for w in caught]
    summary["lost_frames"] = int((~np.all(np.isfinite(poses.state), axis=1)).sum())
    summary["smoothing"] = ({"filter": "Butterworth, order 4, zero phase (forward-backward)",
                             "wing_cutoff_hz": wing_cutoff_hz,
                             "body_cutoff_hz": body_cutoff_hz} if smooth else None)
    summary["warnings"] = messages
    meta = track_meta(out)
    summary["unusable_views"] = meta.get("view_notes", [])
    # frames where a wing was found turned over about its span and set right (wingflip.py)
    summary["turned_over_frames"] = {w: len(f) for w, f in meta.get("turned_over", {}).items()}
    # frames where a wing's rotation about its span was searched again and changed
    # (span_search.py)
    summary["span_searched_frames"] = {w: len(f)
                                       for w, f in meta.get("span_searched", {}).items()}
    quality = frame_quality(out, poses.frames)
    summary["flagged_frames"] = int(sum(q != "ok" for q in quality))
    write_table(out / "kinematics.csv", KINEMATICS_COLUMNS + ("quality",),
                {**kin, "quality": np.asarray(quality, dtype=object)})
    for r in strokes:
        r["flagged_frames"] = _flagged_in(quality, poses.frames, r)
    table = {c: np.array([r[c] for r in strokes], dtype=object if c == "wing" else None)
             for c in STROKES_FILE_COLUMNS}
    write_table(out / "strokes.csv", STROKES_FILE_COLUMNS, table if strokes else
                {c: np.zeros(0) for c in STROKES_FILE_COLUMNS})
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
    _write_kinematics_h5(out, kin, strokes, summary)
    return summary


def frame_quality(out: str | Path, frames) -> list[str]:
    """Per frame of ``frames``: ``ok``, the flagged parts joined by ``+`` (``left_wing``,
    ``body+right_wing``), or ``predicted`` / ``lost``; from the statuses in pose.csv (a
    frame not in it is ``lost``; a pose.csv without per-part columns gives ``poor_fit``)."""
    from .quality import PART_STATUS_COLUMNS

    pose = Path(out) / "pose.csv"
    by_frame: dict[int, str] = {}
    if pose.exists():
        cols = read_csv_columns(pose, ("frame",), what="pose file",
                                optional_text=("status", *PART_STATUS_COLUMNS))
        status = cols.get("status") or ["ok"] * len(cols["frame"])
        for i, f in enumerate(cols["frame"].astype(int)):
            st = status[i]
            if st in ("ok", "predicted", "lost"):
                by_frame[f] = st
                continue
            parts = [c[: -len("_status")] for c in PART_STATUS_COLUMNS
                     if c in cols and cols[c][i] != "ok"]
            by_frame[f] = "+".join(parts) or st
    return [by_frame.get(int(f), "lost") for f in frames]


def _flagged_in(quality: list[str], frames, stroke: dict) -> int:
    """How many frames of a stroke (start_frame..end_frame) have a flag on its wing, the
    body, or the whole frame."""
    f0 = int(frames[0])
    side = f"{stroke['wing']}_wing"
    n = 0
    for k in range(int(stroke["start_frame"]), int(stroke["end_frame"]) + 1):
        i = k - f0
        if 0 <= i < len(quality) and quality[i] != "ok":
            parts = quality[i].split("+")
            n += "body" in parts or side in parts or parts[0] in ("predicted", "lost",
                                                                   "poor_fit")
    return n


def track_meta(out: str | Path) -> dict:
    """The attributes of a track's ``track.h5`` (JSON ones decoded): options, inputs_sha256,
    cameras, view_notes, keyframes, turned_over, span_searched, up, shape, fps, message,
    flytrack_version;
    empty without a track.h5."""
    h5 = Path(out) / "track.h5"
    if not h5.exists():
        return {}
    import h5py

    meta: dict = {}
    with h5py.File(h5, "r") as f:
        for k in ("options", "inputs_sha256", "cameras", "view_notes", "keyframes",
                  "turned_over", "span_searched", "up", "shape"):
            if k in f.attrs:
                meta[k] = json.loads(f.attrs[k])
        if "fps" in f.attrs:
            meta["fps"] = float(f.attrs["fps"])
        for k in ("message", "flytrack_version"):
            meta[k] = str(f.attrs.get(k, ""))
    return meta


def read_track_files(out: str | Path) -> dict:
    """A track folder's poses (:func:`read_track`), every frame's status and residual (by
    frame number), the per-part statuses where pose.csv has them (``part_status``: column
    -> frame -> status) and :func:`track_meta`; an error naming the folder when it holds no
    track."""
    from .quality import PART_STATUS_COLUMNS

    out = Path(out)
    pose = out / "pose.csv"
    if not pose.exists():
        raise RecordingError(f"{out}: no track here (expected pose.csv from flytrack track)")
    cols = read_csv_columns(pose, ("frame", "residual_px"), what="pose file",
                            optional_text=("status", *PART_STATUS_COLUMNS))
    frames = cols["frame"].astype(int).tolist()
    status = cols.get("status", ["ok"] * len(frames))
    return {"poses": read_track(out),
            "status": dict(zip(frames, status, strict=True)),
            "part_status": {c: dict(zip(frames, cols.get(c, status), strict=True))
                            for c in PART_STATUS_COLUMNS},
            "residual": dict(zip(frames, cols["residual_px"].tolist(), strict=True)),
            "meta": track_meta(out)}


def view_notes_lines(notes: list) -> list[str]:
    """One line per camera summarising the frames in which it was unusable, and why."""
    by_cam: dict = {}
    for n in notes:
        by_cam.setdefault(n["camera"], []).append(n)
    out = []
    for cam, ns in by_cam.items():
        frames = [n["frame"] for n in ns]
        shown = ", ".join(str(f) for f in frames[:8]) + (" ..." if len(frames) > 8 else "")
        out.append(f"camera {cam!r} unusable in {len(frames)} frame"
                   f"{'s' if len(frames) != 1 else ''} ({shown}): {ns[0]['why']}")
    return out


def file_checksum(path: str | Path) -> str:
    """SHA-256 of a file, hex."""
    import hashlib

    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _unit(column: str) -> str:
    if column.endswith("_deg"):
        return "degree"
    if column.endswith("_s"):
        return "second"
    if column.endswith("_ms"):
        return "millisecond"
    if column.endswith("_hz"):
        return "hertz"
    if column in ("x", "y", "z"):
        return "millimetre (calibration units)"
    return "1"


def _write_kinematics_h5(out: Path, kin: dict, strokes: list[dict], summary: dict) -> None:
    """kinematics.h5: the kinematics and stroke tables with units, and their provenance."""
    import h5py

    from . import __version__

    with atomic_path(out / "kinematics.h5") as tmp:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("kinematics")
            for c in KINEMATICS_COLUMNS:
                d = g.create_dataset(c, data=np.asarray(kin[c]))
                d.attrs["unit"] = _unit(c)
            s = f.create_group("strokes")
            for c in STROKE_COLUMNS:
                vals = [r[c] for r in strokes]
                data = np.asarray(vals, dtype="S8" if c == "wing" else float)
                s.create_dataset(c, data=data).attrs["unit"] = _unit(c)
            f.attrs["flytrack_version"] = __version__
            f.attrs["summary"] = json.dumps(summary)
            f.attrs["conventions"] = ("angles as DESIGN.md: stroke plane 62 deg, body yaw/"
                                      "pitch/roll intrinsic Z-Y-X against the level frame")
            inputs = {}
            for name in ("pose.csv", "track.h5"):
                if (out / name).exists():
                    inputs[name] = file_checksum(out / name)
            h5 = out / "track.h5"
            if h5.exists():
                with h5py.File(h5, "r") as t:
                    f.attrs["track_options"] = t.attrs.get("options", "{}")
                    inputs.update(json.loads(t.attrs.get("inputs_sha256", "{}")))
            f.attrs["inputs_sha256"] = json.dumps(inputs)


def read_strokes(path: str | Path) -> list[dict]:
    """The rows of a strokes.csv (STROKE_COLUMNS) as dicts of numbers (and the wing)."""
    numeric = [c for c in STROKE_COLUMNS if c != "wing"]
    cols = read_csv_columns(path, numeric, what="stroke table", text=("wing",))
    return [{c: (cols[c][i] if c == "wing" else float(cols[c][i])) for c in STROKE_COLUMNS}
            for i in range(len(cols["wing"]))]


def recording_checksums(recording_toml: str | Path) -> dict[str, str]:
    """SHA-256 of a recording's description, calibration and init points files."""
    import tomllib

    path = Path(recording_toml)
    if path.is_dir():
        path = path / "recording.toml"
    out = {path.name: file_checksum(path)}
    doc = tomllib.loads(path.read_text())
    for key in ("calibration", "init_points"):
        if key in doc:
            p = path.parent / str(doc[key])
            if p.is_file():
                out[str(doc[key])] = file_checksum(p)
    return out
