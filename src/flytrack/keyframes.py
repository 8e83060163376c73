"""Keyframes: poses a person set by hand, the anchors of a re-track.

A user corrects a frame the way flight labs digitize: clicks a part's landmarks in two or
more views (the body: head and tail; a wing: its tip and a point on its leading edge).
The landmarks are triangulated and the part's pose is set from them; the other parts keep
the track's pose. ``keyframes.csv`` has pose.csv's state columns and ``parts``, the parts
that were set (``body``, ``left_wing``, ``right_wing``, joined by ``+``).

``flytrack track REC --keyframes keyframes.csv`` tracks with every keyframe as an anchor:
the forward pass is reset to each keyframe it reaches, a backward pass runs from each
keyframe back to the one before it (or to the first frame), and each frame between keeps
the pass that fits the images better. A keyframe's frame keeps the pose the user set.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import triangulate
from .errors import RecordingError
from .io import POSE_COLUMNS, read_csv_rows, write_table
from .model import FlyModel, normalize_state, split_state

__all__ = ["CLICKS", "KEYFRAME_COLUMNS", "PARTS_SET", "Keyframe", "correct_part",
           "keyframe_work", "keyframes_shape", "read_keyframes", "track_with_keyframes",
           "triangulate_clicks", "write_keyframes"]

KEYFRAME_COLUMNS = POSE_COLUMNS + ("parts",)
PARTS_SET = ("body", "left_wing", "right_wing")
#: the landmarks a user clicks to set each part
CLICKS = {"body": ("head", "tail"), "left_wing": ("tip", "edge"),
          "right_wing": ("tip", "edge")}


@dataclass
class Keyframe:
    frame: int
    state: np.ndarray  # (15,)
    parts: tuple[str, ...]


def triangulate_clicks(cameras, clicks: dict[str, dict], part: str, *,
                       max_error_px: float | None = None) -> dict[str, np.ndarray]:
    """World points of a part's clicked landmarks: ``clicks[landmark][camera index]`` is a
    pixel (u, v); each landmark needs two or more views."""
    names = CLICKS[part]
    if max_error_px is None:
        max_error_px = max(4.0, 0.015 * max(max(c.width, c.height) for c in cameras))
    px = np.full((len(cameras), len(names), 2), np.nan)
    for j, name in enumerate(names):
        for c, uv in (clicks.get(name) or {}).items():
            c = int(c)
            if not 0 <= c < len(cameras):
                raise RecordingError(f"clicks: camera {c} out of range (0-{len(cameras) - 1})")
            px[c, j] = np.asarray(uv, float)
    X, err = triangulate(cameras, px)
    out = {}
    for j, name in enumerate(names):
        views = int(np.all(np.isfinite(px[:, j]), axis=1).sum())
        if views < 2:
            raise RecordingError(f"clicks: the {part}'s {name} is in {views} view"
                                 f"{'s' if views != 1 else ''}; click it in two or more")
        if not err[j] <= max_error_px:
            raise RecordingError(f"clicks: the {part}'s {name} does not triangulate (its "
                                 f"views' rays miss by {err[j]:.1f} px, at most "
                                 f"{max_error_px:.1f} expected)")
        out[name] = X[j]
    return out


def correct_part(model: FlyModel, x: np.ndarray, part: str, points: dict[str, np.ndarray]
                 ) -> np.ndarray:
    """State x with ``part`` set from its world landmarks (``CLICKS[part]``).

    The body: its axis from tail to head, turned from the current axis by the smallest
    rotation (two points do not give the roll, which stays), its middle between them; the
    wings keep their pose relative to the body. A wing: its span from the hinge to the tip,
    its chord towards the clicked leading-edge point.
    """
    x = np.asarray(x, float).copy()
    T, qb, _, _ = split_state(x)
    Rb = Rotation.from_quat(qb)
    s = model.shape
    if part == "body":
        head, tail = points["head"], points["tail"]
        axis = head - tail
        if not np.linalg.norm(axis) > 0:
            raise RecordingError("clicks: head and tail coincide")
        axis /= np.linalg.norm(axis)
        old = Rb.apply((s.head_tip - s.tail) / np.linalg.norm(s.head_tip - s.tail))
        turn = _smallest_rotation(old, axis)
        Rb2 = turn * Rb
        x[0:3] = 0.5 * (head + tail) - Rb2.apply(0.5 * (s.head_tip + s.tail))
        x[3:7] = Rb2.as_quat()
        return normalize_state(x)
    if part not in ("left_wing", "right_wing"):
        raise RecordingError(f"clicks: unknown part {part!r}; expected one of {PARTS_SET}")
    hinge = model.transform(x, part, np.zeros((1, 3)))[0]
    u = Rb.inv().apply(points["tip"] - hinge)
    e = Rb.inv().apply(points["edge"] - hinge)
    if not np.linalg.norm(u) > 0:
        raise RecordingError(f"clicks: the {part}'s tip is at its hinge")
    u /= np.linalg.norm(u)
    c = e - (e @ u) * u
    if not np.linalg.norm(c) > 1e-3 * np.linalg.norm(e):
        raise RecordingError(f"clicks: the {part}'s edge point lies on its span; click a "
                             "point on the leading edge, off the line from hinge to tip")
    c /= np.linalg.norm(c)
    ywing = u if part == "right_wing" else -u
    R = np.column_stack([c, ywing, np.cross(c, ywing)])
    sl = slice(7, 11) if part == "left_wing" else slice(11, 15)
    x[sl] = Rotation.from_matrix(R).as_quat()
    return normalize_state(x)


def _smallest_rotation(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The rotation by the smallest angle taking unit vector a to unit vector b."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return Rotation.identity()
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp))
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c))


def read_keyframes(path: str | Path, *, n_frames: int | None = None,
                   first_frame: int = 0) -> dict[int, Keyframe]:
    """Keyframes of ``keyframes.csv``: frame -> Keyframe. One-line errors for unknown or
    missing columns, frames outside the recording (when ``n_frames`` is given), repeated
    frames, non-finite poses and unknown parts."""
    path = Path(path)
    rows = read_csv_rows(path, what="keyframes file")
    if not rows:
        raise RecordingError(f"{path}: empty keyframes file; expected the header "
                             f"{','.join(KEYFRAME_COLUMNS)}")
    header = [c.strip() for c in rows[0]]
    unknown = [c for c in header if c not in KEYFRAME_COLUMNS]
    if unknown:
        raise RecordingError(f"{path}: unknown column {unknown[0]!r}; a keyframes file has "
                             f"the columns {','.join(KEYFRAME_COLUMNS)}")
    missing = [c for c in KEYFRAME_COLUMNS if c not in header]
    if missing:
        raise RecordingError(f"{path}: missing column {missing[0]!r}; a keyframes file has "
                             f"the columns {','.join(KEYFRAME_COLUMNS)}")
    idx = {c: header.index(c) for c in KEYFRAME_COLUMNS}
    out: dict[int, Keyframe] = {}
    for line, r in enumerate(rows[1:], start=2):
        if not any(v.strip() for v in r):
            continue
        try:
            frame_f = float(r[idx["frame"]])
            state = np.array([float(r[idx[c]]) for c in POSE_COLUMNS[2:]])
        except (ValueError, IndexError):
            raise RecordingError(f"{path}: line {line}: expected numbers in the pose "
                                 "columns") from None
        if not frame_f == round(frame_f):
            raise RecordingError(f"{path}: line {line}: frame {frame_f} is not a whole number")
        frame = int(frame_f)
        if n_frames is not None and not first_frame <= frame < n_frames:
            raise RecordingError(f"{path}: line {line}: frame {frame} is outside the "
                                 f"recording (frames {first_frame}-{n_frames - 1})")
        if not np.all(np.isfinite(state)):
            raise RecordingError(f"{path}: line {line}: the pose has empty or NaN cells")
        for sl in (slice(3, 7), slice(7, 11), slice(11, 15)):
            nq = np.linalg.norm(state[sl])
            if not abs(nq - 1.0) < 1e-3:
                raise RecordingError(f"{path}: line {line}: a quaternion has norm {nq:.4f}; "
                                     "expected unit quaternions")
        parts = tuple(p for p in r[idx["parts"]].strip().split("+") if p)
        bad = [p for p in parts if p not in PARTS_SET]
        if bad or not parts:
            raise RecordingError(f"{path}: line {line}: parts {r[idx['parts']]!r}; expected "
                                 f"some of {'+'.join(PARTS_SET)}")
        if frame in out:
            raise RecordingError(f"{path}: line {line}: frame {frame} has a keyframe already")
        out[frame] = Keyframe(frame, normalize_state(state), parts)
    return dict(sorted(out.items()))


def write_keyframes(path: str | Path, keyframes: dict[int, Keyframe], fps: float) -> Path:
    """Write keyframes (sorted by frame) to ``path``, atomically."""
    path = Path(path)
    kfs = [keyframes[k] for k in sorted(keyframes)]
    data = {"frame": np.array([k.frame for k in kfs], int),
            "time_s": np.array([k.frame / fps for k in kfs], float)}
    state = np.array([k.state for k in kfs], float).reshape(-1, 15)
    for i, c in enumerate(POSE_COLUMNS[2:]):
        data[c] = state[:, i]
    data["parts"] = np.array(["+".join(k.parts) for k in kfs], dtype=object)
    write_table(path, KEYFRAME_COLUMNS, data)
    return path


def track_with_keyframes(rec, frames: range, keyframes: dict[int, Keyframe], *, prior=None,
                         config=None, shape=None, progress=None):
    """Track ``frames`` of ``rec`` with every keyframe as an anchor (module docstring).

    Returns one TrackResult over ``frames``; its ``keyframes`` lists the anchored frames.
    """
    from .track import (
        TrackConfig,
        frame_rank,
        frame_rows,
        merge_results,
        target_store,
        track_recording,
        turn_body_frame,
        with_clicked_axis,
    )

    anchors = {k: kf.state for k, kf in keyframes.items() if k in frames}
    if not anchors:
        raise RecordingError(f"keyframes: none of the keyframes ({_span(keyframes)}) is in "
                             f"the tracked frames {frames.start}:{frames.stop}")
    # tracked in the model's own body frame (its motion database and thresholds are), the
    # keyframes and the shape set in the clicked axis's turned to it, and turned back after
    axis = shape.axis_pitch_deg if shape is not None else 0.0
    if axis:
        keys = sorted(anchors)
        states, shape = turn_body_frame(np.array([anchors[k] for k in keys]), shape, axis)
        anchors = dict(zip(keys, states, strict=True))
    cfg = config or TrackConfig()
    store = target_store(cfg)  # the forward pass's targets, for the backward ones
    fwd = track_recording(rec, frames=frames, prior=prior, config=config, shape=shape,
                          anchors=anchors, progress=progress, store=store)
    shape = fwd.shape
    rows = frame_rows(fwd)
    for k, lo in _backward_spans(frames, anchors):
        back = track_recording(rec, frames=range(k, lo - 1, -1), prior=prior, config=config,
                               shape=shape, anchors={k: anchors[k]}, progress=progress,
                               store=store)
        for i, f in enumerate(back.frames):
            f = int(f)
            if f == k or f not in rows or frame_rank(back, i) < frame_rank(*rows[f]):
                rows[f] = (back, i)
    from .track import with_cut_flagged
    from .wingflip import flip_result

    merged = merge_results(fwd, rows, keyframes=sorted(anchors))
    return with_clicked_axis(with_cut_flagged(flip_result(merged, cfg.flip), cfg.quality), -axis)


def _backward_spans(frames: range, keyframes) -> list[tuple[int, int]]:
    """(keyframe, lowest frame) of each backward pass: from each keyframe in ``frames``
    down to the frame after the keyframe before it, or to the first frame."""
    keys = sorted(k for k in keyframes if k in frames)
    lows = [frames.start] + [k + 1 for k in keys[:-1]]
    return [(k, lo) for k, lo in zip(keys, lows, strict=True) if k > lo]


def keyframe_work(frames: range, keyframes) -> int:
    """How many frames a keyframed track processes: the forward pass and the backward ones
    (for a progress bar)."""
    return len(frames) + sum(k - lo + 1 for k, lo in _backward_spans(frames, keyframes))


def keyframes_shape(path: str | Path):
    """The fly shape the keyframes in ``path`` were set with: that of the track beside
    them (its track.h5), or None (the tracker's own start then gives it)."""
    from .analysis import track_meta
    from .model import FlyShape

    meta = track_meta(Path(path).parent)
    return FlyShape(**meta["shape"]) if "shape" in meta else None


def _span(keyframes) -> str:
    ks = sorted(keyframes)
    return f"frames {ks[0]}-{ks[-1]}" if ks else "none"
