"""The fitted model drawn on the recording's own frames, every view side by side.

Per frame and view: the outline of body and head (yellow), of the left wing (blue) and the
right wing (red), each wing's leading edge drawn thick, so that a wing turned over about
its span shows; the frame number, time and status. Written as an H.264 MP4 through PyAV,
or as PNG frames.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import InputError, OutputExistsError
from .model import FlyModel
from .render import render_rings

__all__ = ["COLOURS", "draw_camera", "draw_view", "draw_views", "write_overlay"]

COLOURS = {"body": (0, 215, 255), "left_wing": (255, 140, 0), "right_wing": (40, 40, 230)}
_SHIFT = 4


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * (1 << _SHIFT)).astype(np.int32)


def draw_view(img: np.ndarray, model: FlyModel, x: np.ndarray, cam, *, scale: float = 1.0,
              thickness: int = 1) -> np.ndarray:
    """BGR image (uint8) of one view with the model at state x drawn on it; ``scale`` is
    the image's size relative to the camera's."""
    out = img
    if not np.all(np.isfinite(x)):
        return out
    body = np.zeros((cam.height, cam.width), np.uint8)
    for part in ("body", "head"):
        render_rings(model.world_rings(x, part), cam, body, antialias=False)
    contours, _ = cv2.findContours(body, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = [np.round((c.reshape(-1, 2) + 0.5) * scale - 0.5).astype(np.int32) for c in contours]
    cv2.polylines(out, pts, True, COLOURS["body"], thickness, cv2.LINE_AA)
    for side in ("left_wing", "right_wing"):
        ring = model.world_rings(x, side)[0]
        if np.any(cam.depth(ring) <= 0):
            continue
        px = (cam.project(ring) + 0.5) * scale - 0.5
        cv2.polylines(out, [_fixed(px)], True, COLOURS[side], thickness, cv2.LINE_AA, _SHIFT)
        lead = model.parts[side].points[:-1, 0] > 0  # the outline's leading-edge half
        if lead.sum() >= 2:
            order = np.flatnonzero(lead)
            # the leading half as one run along the closed outline
            start = order[np.argmax(np.diff(np.r_[order[-1] - len(lead), order]))]
            run = np.roll(np.arange(len(lead)), -start)
            run = run[lead[run]]
            cv2.polylines(out, [_fixed(px[run])], False, COLOURS[side], thickness + 2,
                          cv2.LINE_AA, _SHIFT)
    return out


def draw_camera(rec, c: int, k: int, model: FlyModel, x: np.ndarray, *, tile: int
                ) -> np.ndarray:
    """Camera c's frame k, ``tile`` px wide, with the model at state x drawn and the
    camera's name written on it (BGR uint8)."""
    cam = rec.cameras[c]
    g = np.clip(rec.frames[c].read_float(k) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    s = tile / cam.width
    g = cv2.resize(g, (tile, int(round(cam.height * s))), interpolation=cv2.INTER_AREA
                   if s < 1 else cv2.INTER_LINEAR)
    v = draw_view(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR), model, x, cam, scale=s)
    cv2.putText(v, cam.name, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    return v


def draw_views(rec, model: FlyModel, x: np.ndarray, k: int, status: str, *,
               tile: int) -> np.ndarray:
    """Every camera's frame k with the model drawn, side by side, each ``tile`` px wide,
    with a caption; BGR uint8 with even width and height."""
    views = [draw_camera(rec, c, k, model, x, tile=tile) for c in range(len(rec.cameras))]
    h = max(v.shape[0] for v in views)
    views = [cv2.copyMakeBorder(v, 0, h - v.shape[0], 0, 0, cv2.BORDER_CONSTANT) for v in views]
    sheet = np.hstack(views)
    bar = np.zeros((22, sheet.shape[1], 3), np.uint8)
    colour = (120, 220, 120) if status == "ok" else (60, 160, 255)
    cv2.putText(bar, f"frame {k}   {1e3 * k / rec.fps:.2f} ms   {status}", (6, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    out = np.vstack([bar, sheet])
    H, W = out.shape[:2]
    return cv2.copyMakeBorder(out, 0, H % 2, 0, W % 2, cv2.BORDER_CONSTANT)


def write_overlay(track_dir: str | Path, out: str | Path, *, recording=None, frames=None,
                  tile: int = 384, png: bool = False, rate: float = 30.0,
                  overwrite: bool = False, progress=None) -> Path:
    """Write the overlay of the track in ``track_dir`` as an MP4 (or, with ``png``, a folder
    of PNG frames) at ``out``; ``frames`` a range of recording frames (default: all the
    track's); ``rate`` the playback rate (frames/s)."""
    from .analysis import read_track_files
    from .io import atomic_path, load_recording

    track_dir, out = Path(track_dir), Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out}: already exists (pass --overwrite to replace it)")
    if not png and out.suffix.lower() != ".mp4":
        raise InputError(f"-o: expected a file name ending in .mp4 (or --png), got {out.name!r}")
    track = read_track_files(track_dir)
    meta, poses, status = track["meta"], track["poses"], track["status"]
    recording = recording or (meta.get("options") or {}).get("recording")
    if recording is None:
        raise InputError(f"{track_dir}: the track does not say which recording it was made "
                         "from; pass --recording REC")
    rec = load_recording(recording)
    tracked = [int(f) for f in poses.frames if int(f) in status]
    if frames is not None:
        bad = [f for f in frames if f not in status]
        if bad:
            raise InputError(f"--frames: frame {bad[0]} is not in the track ({tracked[0]}:"
                             f"{tracked[-1] + 1})")
        tracked = list(frames)
    if tracked and tracked[-1] >= rec.n_frames:
        raise InputError(f"{rec.path}: has {rec.n_frames} frames, the track goes to frame "
                         f"{tracked[-1]}: not this track's recording?")
    model = FlyModel(poses.shape)
    index = {int(f): i for i, f in enumerate(poses.frames)}
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, directory=png) as tmp:
        if png:
            for k in tracked:
                img = draw_views(rec, model, poses.state[index[k]], k, status[k], tile=tile)
                if not cv2.imwrite(str(tmp / f"{k:06d}.png"), img):
                    raise OSError(f"{out}: could not write frame {k}")
                if progress:
                    progress(1)
        else:
            _write_mp4(tmp, rec, model, poses, index, status, tracked, tile, rate, progress)
    return out


def _write_mp4(path: Path, rec, model, poses, index, status, frames, tile, rate,
               progress) -> None:
    import av

    with av.open(str(path), mode="w", format="mp4") as container:
        stream = None
        for k in frames:
            img = draw_views(rec, model, poses.state[index[k]], k, status[k], tile=tile)
            if stream is None:
                stream = container.add_stream("libx264", rate=int(round(rate)))
                stream.width, stream.height = img.shape[1], img.shape[0]
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": "18"}
            frame = av.VideoFrame.from_ndarray(img, format="bgr24")
            for packet in stream.encode(frame):
                container.mux(packet)
            if progress:
                progress(1)
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
