"""Initialization of the model on the first frame from clicked points.

The paper's user clicks six points (head, tail, both wing hinges and tips) in two of three
views; flytrack triangulates them, builds the body frame from head, tail and hinges and
each wing from hinge to tip, scales the default shape to the clicked body length, and
resolves the wings' rotation about their span (which points do not give) by trying chord
orientations against the first frame's silhouettes.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Camera, triangulate
from .errors import RecordingError
from .model import LANDMARKS, FlyModel, FlyShape, make_state, normalize_state

__all__ = ["pose_from_landmarks", "triangulate_init_points"]


def triangulate_init_points(cameras: list[Camera], points: dict[str, np.ndarray], *,
                            max_error_px: float | None = None, source: str = "init points"
                            ) -> dict[str, np.ndarray]:
    """World positions of the six init points, each clicked in two or more views.

    Raises a RecordingError naming the point when it is in fewer than two views or when
    its views do not meet (reprojection error above ``max_error_px``, by default 1.5 % of
    the larger image side, at least 4 px).
    """
    missing = [p for p in LANDMARKS if p not in points]
    if missing:
        raise RecordingError(f"{source}: missing point {missing[0]!r}; expected {LANDMARKS}")
    if max_error_px is None:
        max_error_px = max(4.0, 0.015 * max(max(c.width, c.height) for c in cameras))
    px = np.stack([np.asarray(points[p], float) for p in LANDMARKS], axis=1)  # (C, 6, 2)
    views = np.all(np.isfinite(px), axis=2).sum(axis=0)
    for name, v in zip(LANDMARKS, views, strict=True):
        if v < 2:
            raise RecordingError(
                f"{source}: point {name!r} is in {v} view{'s' if v != 1 else ''}; expected "
                "two or more to triangulate it"
            )
    X, err = triangulate(cameras, px)
    for name, e in zip(LANDMARKS, err, strict=True):
        if not e <= max_error_px:
            raise RecordingError(
                f"{source}: point {name!r} does not triangulate: its views' rays miss by "
                f"{e:.1f} px (expected at most {max_error_px:.1f} px); check the clicks and "
                "the calibration"
            )
    return {n: X[i] for i, n in enumerate(LANDMARKS)}


def _wing_rotation(u_body: np.ndarray, side: str, psi: float = 0.0) -> np.ndarray:
    """Wing -> body quaternion with span along u and the chord turned by psi about it.

    At psi = 0 the chord is the body x axis made perpendicular to the span (leading edge
    forward, wing flat).
    """
    u = u_body / np.linalg.norm(u_body)
    ref = np.array([1.0, 0.0, 0.0])
    if abs(ref @ u) > 0.95:
        ref = np.array([0.0, 0.0, -1.0])
    c = ref - (ref @ u) * u
    c /= np.linalg.norm(c)
    c = Rotation.from_rotvec(psi * u).apply(c)
    ywing = u if side == "right_wing" else -u
    R = np.column_stack([c, ywing, np.cross(c, ywing)])
    return Rotation.from_matrix(R).as_quat()


def pose_from_landmarks(X: dict[str, np.ndarray], shape: FlyShape | None = None, *,
                        psi_left: float = 0.0, psi_right: float = 0.0, rescale: bool = True
                        ) -> tuple[np.ndarray, FlyShape]:
    """State (15,) and shape from six world points.

    The shape is scaled to the clicked body length, and its wings to the clicked
    hinge-to-tip length, unless ``rescale`` is False; ``psi_*`` turn each wing's chord about
    its span.
    """
    shape = shape or FlyShape()
    head, tail = X["head"], X["tail"]
    length = float(np.linalg.norm(head - tail))
    if not length > 0:
        raise RecordingError("init points: head and tail coincide; cannot find the body axis")
    if rescale:
        shape = shape.scaled(length / shape.length)
        # the wings' own length, from the clicked hinges and tips
        span = np.mean([np.linalg.norm(X[f"{s}_tip"] - X[f"{s}_hinge"]) for s in ("left",
                                                                              "right")])
        k = float(np.clip(span / shape.wing_length, 0.6, 1.6))
        shape = replace(shape, wing_outline=tuple((x * k, y * k)
                                                  for x, y in shape.wing_outline))
    x = (head - tail) / length
    lr = X["right_hinge"] - X["left_hinge"]
    y = lr - (lr @ x) * x
    if np.linalg.norm(y) < 1e-6 * length:
        raise RecordingError("init points: the hinges lie on the body axis; cannot find roll")
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    Rb = np.column_stack([x, y, z])
    mid_body = 0.5 * (shape.head_tip + shape.tail)
    T = 0.5 * (head + tail) - Rb @ mid_body
    qb = Rotation.from_matrix(Rb).as_quat()
    quats = {}
    for side, hinge, tip, psi in (("left_wing", "left_hinge", "left_tip", psi_left),
                                  ("right_wing", "right_hinge", "right_tip", psi_right)):
        u = Rb.T @ (X[tip] - X[hinge])
        if np.linalg.norm(u) < 1e-9:
            raise RecordingError(f"init points: {hinge} and {tip} coincide")
        quats[side] = _wing_rotation(u, side, psi)
    return normalize_state(make_state(T, qb, quats["left_wing"], quats["right_wing"])), shape


def registration_model(shape: FlyShape) -> FlyModel:
    """The densely sampled model the tracker registers (occluding contours need density)."""
    return FlyModel(shape, n_u=24, n_v=24, n_wing=64)
