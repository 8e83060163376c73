"""Export a track to Neurodata Without Borders (NWB), with the ``ndx-pose`` extension.

The file holds, in its ``behavior`` processing module:

- ``flytrack_pose``: a ``MultiCameraPoseEstimation`` of the six landmarks (head, tail, both
  hinges and wing tips) in the calibration's world frame, metres, each a
  ``PoseEstimationSeries`` whose confidence comes from the frame's status, with the
  ``Skeleton`` that joins them; one ``PoseEstimation`` a camera with the landmarks'
  projections in its pixels, linked to the camera as a ``CalibratedCamera`` (K, R, t in
  metres, lens distortion) and to its source video file;
- ``body_position`` (a ``Position`` with one ``SpatialSeries``, metres), and the
  orientations of body and wings as quaternion time series (scalar-last, unitless);
- the kinematics as time series in radians: body roll, pitch and yaw, and per wing stroke
  position, deviation and angle of attack (as kinematics.csv: smoothed unless the track
  was written unsmoothed);
- ``frame_status``: a table of every frame's number, status and residual.

The NWB file's ``notes`` hold flytrack's version, the tracking options and the checksums of
the inputs. Lengths are converted from millimetres to metres, angles from degrees to
radians, as NWB expects.
"""

from __future__ import annotations

import json
import uuid
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from . import __version__
from .errors import InputError, OutputExistsError
from .kinematics import KINEMATICS_COLUMNS
from .model import LANDMARKS, FlyModel
from .quality import PART_STATUS_COLUMNS

__all__ = ["STATUS_CONFIDENCE", "export_nwb"]

#: confidence of a landmark by its frame's status
STATUS_CONFIDENCE = {"ok": 1.0, "poor_fit": 0.5, "predicted": 0.25, "lost": 0.0}
ANGLES = {
    "body_roll": "body_roll_deg", "body_pitch": "body_pitch_deg", "body_yaw": "body_yaw_deg",
    "left_stroke_position": "left_stroke_deg", "left_stroke_deviation": "left_deviation_deg",
    "left_angle_of_attack": "left_aoa_deg", "right_stroke_position": "right_stroke_deg",
    "right_stroke_deviation": "right_deviation_deg", "right_angle_of_attack": "right_aoa_deg",
}
#: the part whose status is a landmark's confidence
_PART_OF = {"head": "body_status", "tail": "body_status", "left_hinge": "left_wing_status",
            "left_tip": "left_wing_status", "right_hinge": "right_wing_status",
            "right_tip": "right_wing_status"}
_SKELETON_EDGES = [[0, 1], [2, 3], [4, 5]]  # body axis, left wing span, right wing span


def _track_files(track_dir: Path) -> dict:
    """:func:`~flytrack.analysis.read_track_files` and the track's kinematics.csv."""
    from .analysis import read_track_files
    from .io import read_csv_columns

    out = read_track_files(track_dir)
    out["kin"] = None
    if (track_dir / "kinematics.csv").exists():
        out["kin"] = read_csv_columns(track_dir / "kinematics.csv", KINEMATICS_COLUMNS,
                                      what="kinematics")
    return out


def _video(nwb, cam, src, fps: float, nwb_path: Path):
    """The camera's frames as an external-file ImageSeries in acquisition (paths relative to
    the NWB file; one entry a frame for an image sequence, one file otherwise)."""
    import os

    from pynwb.image import ImageSeries

    files = list(getattr(src, "files", None) or [src.path])
    rel = [os.path.relpath(Path(f).resolve(), nwb_path.resolve().parent) for f in files]
    series = ImageSeries(
        name=f"{cam.name}_video", description=f"the frames of {cam.name} that were tracked",
        external_file=rel, format="external", starting_frame=list(range(len(rel)))
        if len(rel) > 1 else [0], rate=fps, starting_time=0.0, num_samples=len(src),
        unit="n.a.")
    nwb.add_acquisition(series)
    return series


def export_nwb(track_dir: str | Path, nwb_path: str | Path, *, recording: str | Path | None = None,
               session_description: str | None = None, subject_id: str | None = None,
               subject_age: str = "P0D/", subject_sex: str = "U",
               species: str = "Drosophila melanogaster",
               session_start_time: datetime | None = None, overwrite: bool = False) -> Path:
    """Write the track in folder ``track_dir`` as an NWB file; return its path.

    ``recording`` (its recording.toml or folder) gives the cameras and the source videos;
    by default the one the track was made from. ``subject_age`` is an ISO 8601 duration
    (``P3D``; ``P0D/``, the default, says no more than that the fly was born),
    ``subject_sex`` one of F, M, U (unknown), O; the subject id is by default the
    recording's folder name.
    """
    from hdmf.common import DynamicTable, VectorData
    from ndx_pose import (
        CalibratedCamera,
        MultiCameraPoseEstimation,
        PoseEstimation,
        PoseEstimationSeries,
        Skeleton,
        Skeletons,
    )
    from pynwb import NWBHDF5IO, NWBFile, TimeSeries
    from pynwb.behavior import Position, SpatialSeries
    from pynwb.file import Subject

    from .io import atomic_path, load_recording

    track_dir, nwb_path = Path(track_dir), Path(nwb_path)
    if nwb_path.suffix.lower() != ".nwb":
        raise InputError(f"--nwb: expected a file name ending in .nwb, got {nwb_path.name!r}")
    if nwb_path.exists() and not overwrite:
        raise OutputExistsError(f"{nwb_path}: already exists (pass --overwrite to replace it)")
    if subject_sex not in ("F", "M", "U", "O"):
        raise InputError(f"--subject-sex: expected F, M, U or O, got {subject_sex!r}")
    if not (subject_age.startswith("P") and len(subject_age) >= 3):
        raise InputError(f"--subject-age: expected an ISO 8601 duration such as P3D or P2D/P5D, "
                         f"got {subject_age!r}")
    t = _track_files(track_dir)
    poses, meta = t["poses"], t["meta"]
    if recording is None:
        recording = (meta.get("options") or {}).get("recording")
        if recording is None:
            raise InputError(f"{track_dir}: the track does not say which recording it was made "
                             "from; pass --recording REC")
    rec = load_recording(recording)
    names = meta.get("cameras") or rec.camera_names
    if list(names) != rec.camera_names:
        raise InputError(f"{rec.path}: its cameras {rec.camera_names} are not the track's "
                         f"{list(names)}")
    frames, fps = poses.frames, float(poses.fps)
    start = float(frames[0] / fps)
    status = [t["status"].get(int(f), "lost") for f in frames]
    # each landmark's confidence from the status of its part (body: head and tail)
    conf = {n: np.array([STATUS_CONFIDENCE.get(t["part_status"][_PART_OF[n]].get(
        int(f), "lost"), 0.0) for f in frames]) for n in LANDMARKS}
    state = poses.state
    model = FlyModel(poses.shape)
    lm = model.landmarks(state)  # name -> (N, 3) mm
    up = ", ".join(f"{v:g}" for v in poses.up)
    world = (f"the calibration's world frame (right-handed), metres; up (against gravity) is "
             f"({up})")

    nwb = NWBFile(
        session_description=session_description or f"flytrack track of {rec.path.parent.name}",
        identifier=str(uuid.uuid4()),
        session_start_time=session_start_time or datetime.now(UTC),
        notes=json.dumps({"software": f"flytrack {__version__}",
                          "track_made_by": meta.get("flytrack_version"),
                          "options": meta.get("options"), "message": meta.get("message"),
                          "inputs_sha256": meta.get("inputs_sha256"),
                          "fly_shape_mm": {"body_length": poses.shape.length,
                                           "wing_length": poses.shape.wing_length}}),
        source_script="flytrack export", source_script_file_name="flytrack",
        experiment_description="Synchronized high-speed video of an insect in flight from "
        "calibrated cameras; body and wing motion tracked by flytrack.",
        keywords=["insect flight", "wing kinematics", "pose estimation", "high-speed video"],
    )
    nwb.subject = Subject(subject_id=subject_id or rec.path.parent.name, species=species,
                          description="the tracked fly", age=subject_age, sex=subject_sex)
    skeleton = Skeleton(name="fly", nodes=list(LANDMARKS),
                        edges=np.array(_SKELETON_EDGES, dtype="uint8"))
    behavior = nwb.create_processing_module(
        name="behavior", description="3D body and wing motion tracked by flytrack")
    behavior.add(Skeletons(skeletons=[skeleton]))
    conf_def = ("the tracker's status of the landmark's part (body, left wing, right wing) "
                "in the frame: " + ", ".join(f"{k} {v:g}" for k, v in STATUS_CONFIDENCE.items()))
    series3d = [PoseEstimationSeries(
        name=n, description=f"the {n.replace('_', ' ')} of the fitted model", data=lm[n] * 1e-3,
        unit="meters", reference_frame=world, rate=fps, starting_time=start,
        confidence=conf[n], confidence_definition=conf_def) for n in LANDMARKS]
    per_camera = []
    for cam, src in zip(rec.cameras, rec.frames, strict=True):
        dist = np.array(cam.dist if cam.dist else [0.0, 0.0, 0.0, 0.0, 0.0])
        device = CalibratedCamera(
            name=cam.name, description=f"{cam.width}x{cam.height} pixels, pixel (u, v) = "
            "(column, row) from the centre of the top-left pixel; distortion k1 k2 p1 p2 k3",
            intrinsic_matrix=np.asarray(cam.K), rotation_matrix=np.asarray(cam.R),
            translation_vector=np.asarray(cam.t) * 1e-3, distortion_coefficients=dist)
        nwb.add_device(device)
        series2d = [PoseEstimationSeries(
            name=n, description=f"projection of the {n.replace('_', ' ')} in {cam.name}",
            data=cam.project(lm[n]), unit="pixels",
            reference_frame="(0, 0) is the centre of the top-left pixel, u right, v down",
            rate=fps, starting_time=start, confidence=conf[n], confidence_definition=conf_def)
            for n in LANDMARKS]
        per_camera.append(PoseEstimation(
            name=f"{cam.name}_projections", pose_estimation_series=series2d,
            description=f"the 3D landmarks projected into {cam.name}",
            source_video=_video(nwb, cam, src, fps, nwb_path), device=device,
            skeleton=skeleton,
            scorer="flytrack", source_software="flytrack", source_software_version=__version__))
    behavior.add(MultiCameraPoseEstimation(
        name="flytrack_pose", pose_estimation_series=series3d, pose_estimations=per_camera,
        description="Model-based tracking of body and wings (Fontaine et al. 2009) from "
        "synchronized calibrated views: the six landmarks of the fitted model.",
        scorer="flytrack", source_software="flytrack", source_software_version=__version__,
        skeleton=skeleton))
    behavior.add(Position(spatial_series=SpatialSeries(
        name="body_position", description="the body's centre (head-tail midpoint)",
        data=state[:, :3] * 1e-3, reference_frame=world, rate=fps, starting_time=start)))
    for name, sl, what in (("body_orientation", slice(3, 7), "body -> world"),
                           ("left_wing_orientation", slice(7, 11), "left wing -> body"),
                           ("right_wing_orientation", slice(11, 15), "right wing -> body")):
        behavior.add(TimeSeries(
            name=name, data=state[:, sl], unit="n.a.", rate=fps, starting_time=start,
            description=f"unit quaternion {what}, scalar-last (x, y, z, w); body frame x "
            "forward, y right, z down"))
    kin = t["kin"]
    if kin is not None:
        kf = kin["frame"].astype(int)
        index = {int(f): i for i, f in enumerate(kf)}
        for name, col in ANGLES.items():
            v = np.array([kin[col][index[f]] if f in index else np.nan for f in frames])
            behavior.add(TimeSeries(
                name=name, data=np.deg2rad(v), unit="radians", rate=fps, starting_time=start,
                description=f"{col[:-4].replace('_', ' ')} (kinematics.csv; stroke plane 62 "
                "deg, DESIGN.md conventions)"))
    behavior.add(DynamicTable(
        name="frame_status", description="every frame's tracking status and edge residual",
        columns=[VectorData(name="frame", description="frame number", data=frames),
                 VectorData(name="status", description="ok, poor_fit, predicted or lost",
                            data=status),
                 *[VectorData(name=c, description=f"the {c[:-7].replace('_', ' ')}'s "
                              "status: ok, poor_fit, predicted or lost",
                              data=[t["part_status"][c].get(int(f), "lost") for f in frames])
                   for c in PART_STATUS_COLUMNS],
                 VectorData(name="residual_px", description="r.m.s. edge residual, pixels",
                            data=np.array([t["residual"].get(int(f), np.nan)
                                           for f in frames]))]))
    nwb_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(nwb_path) as tmp:
        with NWBHDF5IO(str(tmp), "w") as io:
            io.write(nwb)
    return nwb_path
