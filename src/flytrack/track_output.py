"""Writing a tracked recording: pose.csv, track.h5 (DESIGN.md names) and the kinematics
outputs of :mod:`flytrack.analysis` (kinematics.csv, strokes.csv, summary.json).

Every file is written under a temporary name and renamed, so a result is whole or absent.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import __version__
from .analysis import KINEMATICS_OUTPUTS, TrackPoses, run_kinematics
from .io import POSE_COLUMNS, atomic_path, check_outputs, write_table
from .quality import PART_STATUS_COLUMNS
from .track import TrackResult

__all__ = ["OUTPUTS", "POSE_FILE_COLUMNS", "write_track"]

POSE_FILE_COLUMNS = POSE_COLUMNS + ("residual_px", "status") + PART_STATUS_COLUMNS
OUTPUTS = ("pose.csv", "track.h5") + KINEMATICS_OUTPUTS


def write_track(result: TrackResult, out: str | Path, *, up=(0.0, 0.0, 1.0),
                options: dict | None = None, overwrite: bool = False,
                inputs: dict[str, str] | None = None,
                wing_cutoff_hz: float = 1000.0, body_cutoff_hz: float = 250.0
                ) -> dict[str, Path]:
    """Write the result files of a track (OUTPUTS) into folder ``out``; return their paths.

    Frames whose status is ``lost`` are gaps in the kinematics.
    """
    import h5py

    out = Path(out)
    check_outputs(out, OUTPUTS, overwrite=overwrite)
    out.mkdir(parents=True, exist_ok=True)
    n = result.n
    times = result.frames / result.fps
    data = {"frame": result.frames, "time_s": times}
    for i, c in enumerate(POSE_COLUMNS[2:]):
        data[c] = result.state[:, i] if n else np.zeros(0)
    data["residual_px"] = result.residual_px
    data["status"] = np.asarray(result.status, dtype=object)
    for c in PART_STATUS_COLUMNS:
        data[c] = np.asarray(result.part_status.get(c, result.status), dtype=object)
    write_table(out / "pose.csv", POSE_FILE_COLUMNS, data)
    with atomic_path(out / "track.h5") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("frame", data=result.frames)
            f.create_dataset("state", data=result.state, compression="gzip")
            f.create_dataset("covariance", data=result.covariance, compression="gzip")
            f.create_dataset("residual_px", data=result.residual_px)
            f.create_dataset("correspondences", data=result.correspondences)
            f.create_dataset("silhouette_iou", data=result.iou)
            f.create_dataset("iterations", data=result.iterations)
            f.create_dataset("used_prior", data=result.used_prior)
            f.create_dataset("status", data=np.asarray(result.status, dtype="S"))
            for c in PART_STATUS_COLUMNS:
                f.create_dataset(c, data=np.asarray(result.part_status.get(c, result.status),
                                                    dtype="S"))
            g = f.create_group("evidence")  # quality.py: what the statuses were judged on
            for name, v in result.evidence.items():
                g.create_dataset(name, data=np.asarray(v, float))
            f.attrs["cameras"] = json.dumps(result.camera_names)
            f.attrs["fps"] = result.fps
            f.attrs["up"] = json.dumps([float(v) for v in up])
            f.attrs["shape"] = json.dumps(asdict(result.shape))
            f.attrs["flytrack_version"] = __version__
            f.attrs["options"] = json.dumps(options or {}, default=str)
            f.attrs["message"] = result.message
            f.attrs["view_notes"] = json.dumps(result.view_notes)
            f.attrs["keyframes"] = json.dumps([int(k) for k in result.keyframes])
            f.attrs["turned_over"] = json.dumps(result.turned_over)
            f.attrs["span_searched"] = json.dumps(result.span_searched)
            if result.started_at is not None:
                f.attrs["started_at"] = int(result.started_at)
            f.attrs["inputs_sha256"] = json.dumps(inputs or {})
            f.attrs["state_layout"] = "T(3) Qb(4) Qlw(4) Qrw(4), quaternions x y z w"
    if n:
        state = result.state.copy()
        state[np.array([s == "lost" for s in result.status], bool)] = np.nan
        poses = TrackPoses(np.asarray(result.frames, int), state, float(result.fps),
                           tuple(float(v) for v in up), result.shape)
        run_kinematics(out, poses=poses, overwrite=True, wing_cutoff_hz=wing_cutoff_hz,
                       body_cutoff_hz=body_cutoff_hz)
    return {name: out / name for name in OUTPUTS if (out / name).exists()}
